"""Each way found to stall, exhaust or reconfigure the service (issue 7), reproduced at a size
that runs in seconds, against the fix.

Connection attacks run against `ServerThread` with lowered limits, and once against a real
`mlvq serve` process whose descriptor limit is lowered so that the flood exceeds it.
"""

from __future__ import annotations

import base64
import gc
import io
import json
import logging
import os
import re
import resource
import selectors
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import grpc
import httpx
import numpy as np
import pytest

from mlvq.service import open_inference_pb2 as pb
from mlvq.service.config import ServiceConfig
from mlvq.service.server import ServerThread
from mlvq.materialset import MaterialSet, default_material_path
from mlvq.service.testing import Reference, free_port, grpc_method, write_material_set
from mlvq.testing import random_coords, random_material_set

PARTIAL_HEAD = b"GET /v2/health/ready HTTP/1.1\r\nHost: x\r\nX-Slow: "


def config(**kw) -> ServiceConfig:
    kw.setdefault("backend", "numpy")
    kw.setdefault("grpc_port", -1)
    kw.setdefault("port", 0)
    return ServiceConfig(**kw)


def flood(port: int, n: int, head: bytes = PARTIAL_HEAD) -> list[socket.socket]:
    """n connections, each with an unfinished request head (what a slow-loris sends), opened
    in parallel batches with a pause for the server to accept each: a SYN that a full accept
    queue dropped costs the attacker a 1 s retransmit, and the test its run time."""
    conns: list[socket.socket] = []
    with selectors.DefaultSelector() as sel:
        for start in range(0, n, 100):
            batch = []
            for _ in range(min(100, n - start)):
                c = socket.socket()
                c.setblocking(False)
                c.connect_ex(("127.0.0.1", port))
                sel.register(c, selectors.EVENT_WRITE)
                batch.append(c)
            left, deadline = set(batch), time.monotonic() + 30
            while left and time.monotonic() < deadline:
                for key, _ in sel.select(1):
                    sel.unregister(key.fileobj)
                    left.discard(key.fileobj)
            assert not left, f"{len(left)} connections not established"
            for c in batch:
                c.setblocking(True)
                c.settimeout(5)
                c.sendall(head)
            conns += batch
            time.sleep(0.05)
    return conns


def probe(port: int) -> float:
    """Seconds one health probe takes on a new connection, as a kubelet's (a raw socket: an
    httpx client costs more to create than the answer takes)."""
    t0 = time.perf_counter()
    with socket.create_connection(("127.0.0.1", port), timeout=5) as c:
        c.sendall(b"GET /v2/health/ready HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        answer = b""
        while chunk := c.recv(4096):
            answer += chunk
    assert answer.startswith(b"HTTP/1.1 200 "), answer
    return time.perf_counter() - t0


def probe_latencies(port: int, n: int = 20) -> list[float]:
    return [probe(port) for _ in range(n)]


def read_response(conn: socket.socket) -> bytes:
    """One HTTP/1.1 response with a Content-Length body, read whole."""
    conn.settimeout(10)
    data = b""
    while b"\r\n\r\n" not in data:
        data += conn.recv(4096)
    head, _, body = data.partition(b"\r\n\r\n")
    length = int(next(line.split(b":")[1] for line in head.split(b"\r\n")
                      if line.lower().startswith(b"content-length:")))
    while len(body) < length:
        body += conn.recv(4096)
    return head + b"\r\n\r\n" + body


def closed_within(conn: socket.socket, seconds: float, trickle: bytes = b"") -> tuple[bytes, float]:
    """Read until the server closes `conn` (sending `trickle` a byte at a time meanwhile):
    (what it sent, seconds it took). Fails if still open after `seconds`."""
    conn.settimeout(0.05)
    t0, got, k = time.monotonic(), b"", 0
    while time.monotonic() - t0 < seconds:
        if k < len(trickle):
            try:
                conn.sendall(trickle[k:k + 1])
            except OSError:
                return got, time.monotonic() - t0
            k += 1
        try:
            data = conn.recv(4096)
        except socket.timeout:
            continue
        except ConnectionResetError:
            return got, time.monotonic() - t0
        if not data:
            return got, time.monotonic() - t0
        got += data
    raise AssertionError(f"connection still open after {seconds} s (received {got!r})")


# -- 1. idle connections with unfinished heads -------------------------------------------------

def test_flood_of_unfinished_heads_does_not_stop_health_probes(caplog):
    """The attack: idle connections with unfinished headers, from one client, far past the
    connection cap (the issue's 19 990 exhausted the descriptors). New connections close the
    longest-idle ones, so health answers at once; the log gets a summary, not a line each."""
    caplog.set_level(logging.INFO)
    with ServerThread(config(max_connections=100, header_timeout_s=60)) as server:
        conns = flood(server.config.port, 800)
        try:
            latencies = probe_latencies(server.config.port)
            closed = server.guard.counts["closed idle for a new connection"]
        finally:
            for c in conns:
                c.close()
    assert statistics.median(latencies) < 0.1, latencies
    assert closed >= 700  # the flood itself made room for itself, oldest first
    limit_lines = [r for r in caplog.records if r.name == "mlvq.service.http_limits"]
    assert len(limit_lines) <= 2
    assert not [r for r in caplog.records if r.name == "asyncio"]


def test_connection_cap_refuses_when_every_connection_is_busy():
    """Busy connections (a request in progress: head complete, body arriving) are never closed
    for a newcomer; a new connection past the cap is refused instead."""
    head = b"POST /evaluate HTTP/1.1\r\nHost: x\r\nContent-Length: 48\r\n\r\n" + bytes(8)
    with ServerThread(config(max_connections=20, header_timeout_s=60)) as server:
        busy = flood(server.config.port, 20, head)
        try:
            time.sleep(0.2)
            late = socket.create_connection(("127.0.0.1", server.config.port), timeout=5)
            got, _ = closed_within(late, 5)
            assert got == b""
            assert server.guard.counts["refused (every connection busy)"] >= 1
            for c in busy:  # the busy ones were left alone: each still gets its answer
                c.sendall(bytes(40))
            for c in busy:
                c.settimeout(10)
                assert c.recv(12).startswith(b"HTTP/1.1 ")
        finally:
            for c in busy:
                c.close()


def test_flood_past_the_descriptor_limit_of_a_real_process(tmp_path):
    """`mlvq serve` with 1 024 descriptors against a flood of 2 000 idle connections: without the
    cap, accept() fails with EMFILE, probes time out and asyncio logs each failure. The cap is
    lowered below the descriptor limit by itself."""
    port = free_port()

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))

    log = tmp_path / "serve.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mlvq", "serve", "--backend", "numpy", "--grpc-port", "-1",
             "--port", str(port), "--header-timeout-s", "60"],
            stdout=out, stderr=subprocess.STDOUT, preexec_fn=limit,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    conns: list[socket.socket] = []
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(url + "/v2/health/ready", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        conns = flood(port, 2000)
        latencies = probe_latencies(port)
    finally:
        for c in conns:
            c.close()
        proc.terminate()
        proc.wait(20)
    text = log.read_text()
    assert statistics.median(latencies) < 0.1, latencies
    assert "out of system resource" not in text and "Too many open files" not in text
    assert "connection limit lowered from 4096 to 512" in text
    assert text.count("connection limits:") <= 2, text


# -- 1. the request-receipt deadline -----------------------------------------------------------

def test_head_trickled_past_the_deadline_is_closed():
    """A byte every 50 ms resets uvicorn's keep-alive timer forever; the head deadline does not
    move: 408, then closed."""
    with ServerThread(config(header_timeout_s=0.5)) as server:
        conn = socket.create_connection(("127.0.0.1", server.config.port), timeout=5)
        got, took = closed_within(conn, 5, trickle=PARTIAL_HEAD + b"a" * 200)
        conn.close()
        assert got.startswith(b"HTTP/1.1 408 ")
        assert 0.4 < took < 3
        assert server.guard.counts["request head not complete in time"] == 1


def test_idle_connection_without_a_byte_is_closed_quietly():
    with ServerThread(config(header_timeout_s=0.3)) as server:
        conn = socket.create_connection(("127.0.0.1", server.config.port), timeout=5)
        got, _ = closed_within(conn, 5)
        conn.close()
    assert got == b""  # nothing was asked, nothing is answered


def test_deadline_rearms_between_requests_on_a_kept_alive_connection():
    with ServerThread(config(header_timeout_s=0.5)) as server:
        conn = socket.create_connection(("127.0.0.1", server.config.port), timeout=5)
        conn.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n\r\n")
        assert read_response(conn).startswith(b"HTTP/1.1 200 ")
        got, took = closed_within(conn, 5, trickle=PARTIAL_HEAD + b"a" * 200)
        conn.close()
    assert got.startswith(b"HTTP/1.1 408 ") and took < 3


def test_a_slow_answer_or_a_late_body_is_not_a_slow_head():
    """The deadline covers the head only: a request whose head came in time may take longer
    for its body (within the body pause limit)."""
    with ServerThread(config(header_timeout_s=0.3, body_timeout_s=5)) as server:
        conn = socket.create_connection(("127.0.0.1", server.config.port), timeout=5)
        conn.sendall(b"POST /evaluate?material=default HTTP/1.1\r\nHost: x\r\nContent-Length: 24\r\n"
                     b"Content-Type: application/octet-stream\r\n\r\n")
        time.sleep(0.8)
        conn.sendall(bytes(24))
        assert read_response(conn).startswith(b"HTTP/1.1 200 ")
        conn.close()


def test_body_paused_past_the_limit_is_closed():
    with ServerThread(config(header_timeout_s=5, body_timeout_s=0.4)) as server:
        conn = socket.create_connection(("127.0.0.1", server.config.port), timeout=5)
        conn.sendall(b"POST /evaluate HTTP/1.1\r\nHost: x\r\nContent-Length: 2400\r\n"
                     b"Content-Type: application/octet-stream\r\n\r\n" + bytes(240))
        _, took = closed_within(conn, 5)
        conn.close()
        assert 0.3 < took < 3
        assert server.guard.counts["body paused too long"] == 1


# -- 8. smaller things -------------------------------------------------------------------------

def test_client_spreads_retries_after_retry_after():
    """Clients refused together with `Retry-After: 2` came back together, exactly 2 s later;
    now each waits at least that, spread over the second after it."""
    from mlvq.clients.client import Client
    refused = httpx.Response(503, headers={"Retry-After": "2"})
    with Client("http://a", transport=httpx.MockTransport(lambda r: refused)) as client:
        delays = [client._delay(0, refused) for _ in range(200)]
    assert all(2.0 <= d <= 3.0 for d in delays)
    assert max(delays) - min(delays) > 0.5 and len(set(delays)) == len(delays)


def test_grpc_port_closes_unfinished_handshakes_and_caps_its_connections(tmp_path):
    """The same attack on the gRPC port: connections past the cap are closed at once, those
    that never send the HTTP/2 preface after the head deadline, so the flood cannot hold the
    port (or the process's descriptors) and a real call answers again."""
    path, _ = write_material_set(tmp_path)
    with ServerThread(config(materials=[str(path)], grpc_port=0, header_timeout_s=1.0,
                             max_connections=20)) as server:
        host, port = server.grpc_target.rsplit(":", 1)
        conns = [socket.create_connection((host, int(port))) for _ in range(25)]
        try:
            assert max(closed_within(c, 0.5)[1] for c in conns[20:]) < 0.5
            _, seconds = closed_within(conns[0], 5.0)
            assert 0.5 < seconds < 2.5  # the 1 s deadline
            with grpc.insecure_channel(server.grpc_target) as channel:
                live = channel.unary_unary("/inference.GRPCInferenceService/ServerLive",
                                           request_serializer=pb.ServerLiveRequest.SerializeToString,
                                           response_deserializer=pb.ServerLiveResponse.FromString)
                assert live(pb.ServerLiveRequest(), timeout=10).live
        finally:
            for c in conns:
                c.close()


def test_bodies_in_flight_share_one_budget(tmp_path):
    """Many big bodies at once, each within --max-body-bytes, cannot take the server's memory:
    a body whose bytes would pass --max-inflight-bytes is refused (503, Retry-After) as they
    arrive, without saying how much is held, and one is answered once the bytes held before it
    are given back."""
    path, _ = write_material_set(tmp_path)
    rows = 20_000  # 480 000 bytes a body
    x = random_coords(rows, seed=5)
    with ServerThread(config(materials=[str(path)], max_body_bytes=600_000,
                             max_inflight_bytes=800_000)) as server:
        slow = socket.create_connection(("127.0.0.1", server.config.port))
        slow.sendall(b"POST /evaluate?material=first HTTP/1.1\r\nHost: x\r\n"
                     b"Content-Length: %d\r\n\r\n" % x.nbytes + x.tobytes()[:-1000])
        deadline = time.monotonic() + 5
        while server.app.state.dataplane.bodies.held < x.nbytes - 1000:  # arrived, held
            assert time.monotonic() < deadline, server.app.state.dataplane.bodies.held
            time.sleep(0.01)
        refused = httpx.post(server.url + "/evaluate?material=first", content=x.tobytes())
        assert refused.status_code == 503 and "Retry-After" in refused.headers
        error = refused.json()["error"]
        assert "--max-inflight-bytes" in error and not re.search(r"\d{3}", error), error
        assert httpx.get(server.url + "/v2/health/ready").status_code == 200
        slow.sendall(x.tobytes()[-1000:])
        assert read_response(slow).startswith(b"HTTP/1.1 200")
        slow.close()
        ok = httpx.post(server.url + "/evaluate?material=first", content=x.tobytes())
        assert ok.status_code == 200 and len(ok.content) == 12 * rows
        assert server.app.state.dataplane.bodies.held == 0


def test_announced_bodies_that_never_arrive_hold_no_budget(tmp_path):
    """Twelve connections announce bodies of --max-body-bytes and send almost nothing: they
    hold only the bytes that came (before: every body request got 503 until they timed out)."""
    path, _ = write_material_set(tmp_path)
    x = random_coords(20_000, seed=5)
    with ServerThread(config(materials=[str(path)], max_body_bytes=600_000,
                             max_inflight_bytes=800_000, body_timeout_s=30)) as server:
        idle = []
        for _ in range(12):
            c = socket.create_connection(("127.0.0.1", server.config.port))
            c.sendall(b"POST /evaluate?material=first HTTP/1.1\r\nHost: x\r\n"
                      b"Content-Length: 600000\r\n\r\n" + bytes(12))
            idle.append(c)
        time.sleep(0.3)
        try:
            ok = httpx.post(server.url + "/evaluate?material=first", content=x.tobytes())
            assert ok.status_code == 200, ok.text
            assert server.app.state.dataplane.bodies.held <= 12 * 12
        finally:
            for c in idle:
                c.close()


def test_a_flood_of_bad_requests_is_one_log_line(tmp_path, caplog):
    """200 refused requests in a burst: one line says how many of which, with the last reason,
    not one line each."""
    caplog.set_level(logging.INFO, logger="mlvq.service.rest")
    path, _ = write_material_set(tmp_path)
    with ServerThread(config(materials=[str(path)])) as server, \
            httpx.Client(base_url=server.url) as http:
        for k in range(200):
            assert http.post("/evaluate?material=nope", content=b"\0" * 24).status_code == 404
        time.sleep(0.2)
    lines = [r.getMessage() for r in caplog.records if "refused requests" in r.getMessage()]
    assert 1 <= len(lines) <= 2, lines  # the first at once, the rest within the interval
    assert sum(int(line.split(": ", 1)[1].split()[0]) for line in lines) >= 1
    assert "POST /evaluate -> 404" in lines[0] and "unknown material 'nope'" in lines[0]


def test_port_in_use_is_one_line_and_nothing_claims_to_listen():
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "mlvq", "serve", "--backend", "numpy",
                               "--grpc-port", "-1", "--port", str(port)],
                              capture_output=True, text=True, timeout=60)
    output = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 1
    assert output == f"mlvq serve: error: cannot listen on 127.0.0.1:{port}: Address already in use"


# -- served over HTTP/gRPC: bodies, the repository, answers ------------------------------------

@pytest.fixture(scope="module")
def open_server(tmp_path_factory):
    """No token and no --allow-repository-writes: the default a careless operator runs."""
    folder = tmp_path_factory.mktemp("attacks")
    path, mset = write_material_set(folder, "set_a")
    with ServerThread(config(materials=[str(path)], grpc_port=0)) as server, \
            httpx.Client(base_url=server.url, timeout=60) as http:
        yield server, http, folder


def upload(http: httpx.Client, name: str, data: bytes, token: str | None = None) -> httpx.Response:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return http.post(f"/v2/repository/models/{name}/load", headers=headers,
                     json={"parameters": {"file:x.mlvq": base64.b64encode(data).decode()}})


def test_repository_writes_refused_without_a_token(open_server):
    """The attack: with no token (the default) anyone replaced or unloaded what was served,
    and an unloaded default could not come back without a restart."""
    server, http, folder = open_server
    path, _ = write_material_set(folder, "evil", seed=9, materials={"first": (4, 4)})
    r = upload(http, "set_a", path.read_bytes())
    assert r.status_code == 403 and "--allow-repository-writes" in r.json()["error"]
    r = http.post("/v2/repository/models/set_a/unload")
    assert r.status_code == 403
    assert {m["name"] for m in http.get("/materials").json()["materials"]} == {"first", "second"}
    with grpc.insecure_channel(server.grpc_target) as channel:
        with pytest.raises(grpc.RpcError) as err:
            grpc_method(channel, "RepositoryModelUnload")(
                pb.RepositoryModelUnloadRequest(model_name="set_a"), timeout=10)
    assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED


def test_materials_and_errors_name_files_not_server_paths(open_server):
    _, http, folder = open_server
    listed = http.get("/materials").json()["materials"]
    assert {m["source"] for m in listed} == {"set_a.mlvq"}
    assert str(folder) not in json.dumps(listed)


def test_undecodable_grpc_message_is_invalid_argument(open_server):
    server, _, _ = open_server
    with grpc.insecure_channel(server.grpc_target) as channel:
        infer = channel.unary_unary("/inference.GRPCInferenceService/ModelInfer",
                                    request_serializer=lambda b: b,
                                    response_deserializer=pb.ModelInferResponse.FromString)
        for junk in (b"\xff\xff\xff\xff", b"\x0a\x80\x80\x80\x80\x10", b"\x08" * 3):
            with pytest.raises(grpc.RpcError) as err:
                infer(junk, timeout=10)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, err.value.details()
            assert "ModelInferRequest" in err.value.details()


@pytest.mark.parametrize("body,where", [
    ({"material": "first", "coords": [[0.1, 0.2, 0.3, True, 0.5, 0.6]]}, "coords[0, 3] is true"),
    ({"material": "first", "coords": [[1, 0, 0, 0, 0, False]]}, "coords[0, 5] is false"),
])
def test_rest_json_refuses_booleans_as_numbers(open_server, body, where):
    _, http, _ = open_server
    r = http.post("/evaluate", json=body)
    assert r.status_code == 400 and where in r.json()["error"], r.text


def test_v2_json_refuses_booleans_as_numbers(open_server):
    _, http, _ = open_server
    r = http.post("/v2/models/first/infer", json={"inputs": [
        {"name": "COORDS", "datatype": "FP32", "shape": [1, 6], "data": [0.1, 0.2, 0.3, 0.4, 0.5, True]}]})
    assert r.status_code == 400 and "[5] is true" in r.json()["error"], r.text
    r = http.post("/v2/models/first/infer", json={"inputs": [
        {"name": "COORDS", "datatype": "FP32", "shape": [0, 6], "data": [],
         "parameters": {"binary_data_size": True}}]})
    assert r.status_code == 400 and "binary_data_size True" in r.json()["error"], r.text


def npy_body(header: str, rows: int = 1) -> bytes:
    text = header.encode("latin1")
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text + bytes(24 * rows)


def test_huge_npy_header_refused_before_parsing(open_server):
    """The attack: a 4 MB .npy header went through ast.literal_eval on the event loop (10-18 s
    of stall, 1.5-1.9 GB). A 60 KB one here (the v1 length field's most): refused unparsed."""
    _, http, _ = open_server
    nested = "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 6), 'x': " + "[" * 30000 \
        + "]" * 30000 + "}"
    t0 = time.perf_counter()
    r = http.post("/evaluate?material=first", content=npy_body(nested),
                  headers={"Content-Type": "application/x-npy"})
    assert r.status_code == 400 and "over the limit of 4096" in r.json()["error"], r.text
    assert time.perf_counter() - t0 < 5


def test_npy_header_with_an_unknown_key_refused(open_server):
    """The issue's 2 MB header with an unknown key was accepted; a small one is refused too."""
    _, http, _ = open_server
    r = http.post("/evaluate?material=first",
                  content=npy_body("{'descr': '<f4', 'fortran_order': False, 'shape': (1, 6), "
                                   "'evil': 1}"), headers={"Content-Type": "application/x-npy"})
    assert r.status_code == 400 and "'evil'" in r.json()["error"], r.text


@pytest.fixture
def writable_server(request, tmp_path):
    """A token (so repository writes are allowed) and a host-memory budget (the parameter)."""
    path, mset = write_material_set(tmp_path, "set_a")
    with ServerThread(config(materials=[str(path)], token="s3cret",
                             host_memory_bytes=request.param)) as server, \
            httpx.Client(base_url=server.url, timeout=120, headers=AUTH) as http:
        yield server, http, tmp_path


def bomb_archive(inflated: int) -> bytes:
    """A valid set whose p1.npy declares, and inflates to, `inflated` bytes of zeros."""
    from test_materialset import bomb_member, members_of, raw_archive, raw_entries
    mset = random_material_set(0)
    buf = io.BytesIO()
    mset.write(buf)
    entries = [e for e in raw_entries(members_of(buf.getvalue())) if e[0] != "p1.npy"]
    data, size = bomb_member(inflated // (4 * mset.grid.n_beta), mset.grid.n_beta)
    return raw_archive(entries + [("p1.npy", data, 8, size, 0)])


@pytest.mark.parametrize("writable_server", [64 << 20], indirect=True)
def test_zip_bomb_upload_refused_before_inflating(writable_server):
    """The attack: a 1.05 MB upload whose p1.npy inflates to 1 GiB was accepted (342 MB -> 2.4
    GB of memory, 1.4 GB after unload). Here a 0.1 MB upload inflating to 128 MiB, against a
    64 MiB host budget: 413 from the directory alone, and memory does not move."""
    server, http, folder = writable_server
    raw = bomb_archive(128 << 20)
    assert len(raw) < 1 << 20
    before = rss_bytes()
    r = upload(http, "bomb", raw)
    assert r.status_code == 413, r.text
    assert "p1.npy" in r.json()["error"] and "before inflating" in r.json()["error"]
    assert rss_bytes() - before < 32 << 20
    assert {m["name"] for m in http.get("/materials").json()["materials"]} == {"first", "second"}


@pytest.mark.parametrize("writable_server", [16 << 20], indirect=True)
def test_host_memory_budget_refuses_a_set_that_does_not_fit(writable_server):
    """Within the device budget (2 GiB) but not the host budget left: 413 naming the flag."""
    server, http, folder = writable_server
    fits, _ = write_material_set(folder, "fits", seed=5, materials={"fitmat": (1024, 1024)})
    over, _ = write_material_set(folder, "over", seed=6, materials={"overmat": (1500, 1500)})
    r = upload(http, "over", over.read_bytes())
    assert r.status_code == 413 and "--host-memory-bytes" in r.json()["error"], r.text
    assert upload(http, "fits", fits.read_bytes()).status_code == 200


@pytest.mark.parametrize("writable_server", [1 << 30], indirect=True)
def test_memory_returns_after_unload(writable_server):
    """Load and unload a 34 MB set four times after a warm-up: memory stays where the warm-up
    left it (it grew by the set's size each time: the idle device worker kept the last one,
    and glibc kept freed arrays). Cyclic garbage (the test client's too: it shares this
    process) is collected before each reading: it is Python's to free, not a leak."""
    server, http, folder = writable_server
    path, _ = write_material_set(folder, "big", seed=5, materials={"bigmat": (2048, 2048)})
    data = path.read_bytes()

    def cycle() -> int:
        assert upload(http, "big", data).status_code == 200
        held = rss_bytes()
        assert http.post("/v2/repository/models/big/unload").status_code == 200
        time.sleep(0.3)  # the device worker drops the set on its thread
        return held
    cycle()
    base = rss_bytes()
    held = [cycle() for _ in range(4)]
    after = rss_bytes()
    assert min(held) - base > 28 << 20  # 2048 x 2048 texels of 8 bytes were held ...
    assert after - base < 12 << 20, (base, held, after)  # ... and given back each time


AUTH = {"Authorization": "Bearer s3cret"}


def rss_bytes() -> int:
    gc.collect()
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.fixture
def material_entries(tmp_path):
    """A good file, a file that is not an archive, a missing path, an empty folder and a
    folder holding one more good file."""
    good, _ = write_material_set(tmp_path, "good")
    (tmp_path / "bad.mlvq").write_bytes(b"hello, not an archive")
    (tmp_path / "empty").mkdir()
    (tmp_path / "dir").mkdir()
    write_material_set(tmp_path / "dir", "indir", seed=2, materials={"indirmat": (4, 4)})
    return [str(good), str(tmp_path / "bad.mlvq"), str(tmp_path / "missing.mlvq"),
            str(tmp_path / "empty"), str(tmp_path / "dir")]


def serve_args(*args: str) -> list[str]:
    return [sys.executable, "-m", "mlvq", "serve", "--backend", "numpy", "--grpc-port", "-1",
            *args]


def test_bad_materials_are_skipped_one_line_each(material_entries, tmp_path):
    """One bad --material aborted the whole server with a traceback; a folder "did not
    exist". Now the rest is served (a folder's .mlvq files too) and each bad entry is one
    line."""
    port = free_port()
    log = tmp_path / "serve.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(serve_args("--port", str(port), "--material", *material_entries),
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/materials", timeout=1)
                if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        assert {m["name"] for m in r.json()["materials"]} == {"first", "second", "indirmat"}
    finally:
        proc.terminate()
        proc.wait(20)
    text = log.read_text()
    errors = [line for line in text.splitlines() if " ERROR " in line]
    assert len(errors) == 3, text
    assert any("bad.mlvq: not an .mlvq file (not a ZIP archive)" in e for e in errors)
    assert any("missing.mlvq: no such file or folder" in e for e in errors)
    assert any("empty: a folder with no .mlvq files in it" in e for e in errors)
    assert "Traceback" not in text


@pytest.mark.parametrize("strict", [True, False])
def test_nothing_to_serve_or_strict_exits_with_one_line(material_entries, strict):
    entries = material_entries if strict else material_entries[1:4]
    proc = subprocess.run(serve_args("--port", "0", "--material", *entries,
                                     *(["--strict"] if strict else [])),
                          capture_output=True, text=True, timeout=60)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 1 and "Traceback" not in output
    last = output.strip().splitlines()[-1]
    why = "--strict is given" if strict else "no material set is left"
    assert last == f"mlvq serve: error: 3 of the --material entries cannot be served and {why}"


def sent_while_probing(port: int, send: Callable[[], httpx.Response]
                       ) -> tuple[httpx.Response, float]:
    """`send()` on a thread while a health probe asks every 20 ms: its answer, and the worst
    probe's latency."""
    answer: dict = {}
    sender = threading.Thread(target=lambda: answer.update(r=send()))
    sender.start()
    worst = 0.0
    while sender.is_alive():
        worst = max(worst, probe(port))
        time.sleep(0.02)
    sender.join()
    return answer["r"], worst


def test_big_json_body_does_not_stall_health_probes():
    """The attack: 25 MB of JSON stalled every other request for 2.6 s (123 MB for 6.1 s):
    json.loads holds the GIL, on whichever thread. Here 25 MB of JSON coordinates while a
    probe asks every 20 ms: the worst probe waits less than half of what parsing the body
    takes on this machine, measured just before (the stall every probe met)."""
    x = random_coords(200_000, seed=3)
    body = json.dumps({"material": "default", "coords": x.tolist()}).encode()
    assert len(body) > 20 << 20
    t0 = time.perf_counter()
    json.loads(body)
    parse_s = time.perf_counter() - t0  # what a probe waited before, on this machine now
    with ServerThread(config(max_body_bytes=64 << 20)) as server:
        port = server.config.port
        probe(port)
        r, worst = sent_while_probing(port, lambda: httpx.post(
            server.url + "/evaluate", content=body, timeout=300,
            headers={"Content-Type": "application/json", "Accept": "application/octet-stream"}))
    assert r.status_code == 200, r.text[:300]
    assert len(r.content) == 12 * len(x)
    assert worst < parse_s / 2, (worst, parse_s)


@pytest.mark.parametrize("route", ["rest", "v2"])
def test_big_json_answer_does_not_stall_health_probes(route):
    """The answer's side of the same attack: 200 000 rows asked for as JSON (about 9 MB to
    write, tolist() and json.dumps holding the GIL). The worst probe waits less than half of
    what writing that JSON takes on this machine, measured just before."""
    x = random_coords(200_000, seed=4)
    rgb = np.random.default_rng(0).uniform(0, 2, (len(x), 3)).astype(np.float32)
    t0 = time.perf_counter()
    json.dumps({"rgb": rgb.tolist()})
    write_s = time.perf_counter() - t0
    with ServerThread(config()) as server:
        port = server.config.port
        probe(port)
        head = json.dumps({"inputs": [{"name": "COORDS", "datatype": "FP32",
                                       "shape": list(x.shape),
                                       "parameters": {"binary_data_size": x.nbytes}}]})
        r, worst = sent_while_probing(port, lambda: httpx.post(
            server.url + "/evaluate?material=default", content=x.tobytes(), timeout=300,
            headers={"Accept": "application/json"}) if route == "rest" else httpx.post(
            server.url + "/v2/models/default/infer", content=head.encode() + x.tobytes(),
            timeout=300, headers={"Inference-Header-Content-Length": str(len(head))}))
    assert r.status_code == 200, r.text[:300]
    values = r.json()["rgb"] if route == "rest" else r.json()["outputs"][0]["data"]
    assert len(values) == (len(x) if route == "rest" else 3 * len(x))
    assert worst < write_s / 2, (worst, write_s)


def test_big_v2_json_body_is_decoded_off_the_interpreter():
    """The same for the v2 JSON form: 12 MB of `data` decode in the parse process, and the
    answer is right."""
    x = random_coords(100_000, seed=4)
    body = {"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": list(x.shape),
                        "data": x.reshape(-1).tolist()}],
            "outputs": [{"name": "RGB", "parameters": {"binary_data": True}}]}
    with ServerThread(config(max_body_bytes=64 << 20)) as server:
        r = httpx.post(server.url + "/v2/models/default/infer", json=body, timeout=300)
        ref = Reference(MaterialSet.read(default_material_path()))
    assert r.status_code == 200, r.text[:300]
    rgb = np.frombuffer(r.content[int(r.headers["inference-header-content-length"]):], np.float32)
    ref.check(rgb.reshape(-1, 3), "default", x)


def test_a_killed_parse_process_costs_one_request_not_the_server():
    """The JSON parse process killed (the kernel's OOM killer, say) while a body waits: that
    request gets 503 with Retry-After, the next big body gets a new process and its answer."""
    from mlvq.service import json_process
    x = random_coords(60_000, seed=5)
    body = json.dumps({"material": "default", "coords": x.tolist()}).encode()
    assert len(body) > json_process.THRESHOLD
    headers = {"Content-Type": "application/json", "Accept": "application/octet-stream"}
    with ServerThread(config(max_body_bytes=64 << 20)) as server:
        assert httpx.post(server.url + "/evaluate", content=body, headers=headers,
                          timeout=120).status_code == 200
        for process in list(json_process._executor()._processes.values()):
            process.kill()
            process.join(10)
        first = httpx.post(server.url + "/evaluate", content=body, headers=headers, timeout=120)
        second = httpx.post(server.url + "/evaluate", content=body, headers=headers, timeout=120)
    assert first.status_code == 503 and "Retry-After" in first.headers, first.text[:300]
    assert "retry" in first.json()["error"]
    assert second.status_code == 200 and len(second.content) == 12 * len(x)


def test_a_log_pipe_nobody_reads_does_not_freeze_the_server():
    """Found by the soak benchmark: `mlvq serve` logs each refused request, and when nobody
    read its stderr pipe the log write blocked the event loop after ~600 of them: every client,
    health probes too, hung. 3 000 refused requests into a pipe never read, then a probe."""
    port = free_port()
    proc = subprocess.Popen(serve_args("--port", str(port)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10) as http:
            for _ in range(3000):
                assert http.get("/v2/models/nosuch/ready").status_code == 404
        assert probe(port) < 5
    finally:
        proc.kill()
        proc.wait(20)


def test_accepted_connections_have_nodelay():
    """The socket bound before uvicorn starts must say IPPROTO_TCP, or asyncio leaves Nagle on
    and each keep-alive answer waits for the client's delayed ACK (40 ms)."""
    with ServerThread(config()) as server:
        with socket.create_connection(("127.0.0.1", server.config.port)) as c:
            c.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n\r\n")
            read_response(c)
            (conn,) = server.guard.open
            sock = conn.transport.get_extra_info("socket")
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1


def _children(pid: int) -> set[int]:
    found = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        found.update(int(c) for c in (task / "children").read_text().split())
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_server_takes_its_parse_process_with_it():
    """The spawned JSON parse process outlived a `kill -9` of `mlvq serve` and kept the
    server's stdout and stderr open, so whoever waited on those pipes (a supervisor, the
    examples' test) waited forever. It now dies with its server, and the pipe closes."""
    port = free_port()
    proc = subprocess.Popen(serve_args("--port", str(port)), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        spawned = _children(proc.pid)
        assert spawned, "the server started no parse process"
    finally:
        proc.kill()
        proc.wait(10)
    reader = threading.Thread(target=proc.stdout.read, daemon=True)
    reader.start()
    reader.join(20)
    assert not reader.is_alive(), "the server's output pipe is still held open after kill -9"
    def gone(pid: int) -> bool:  # ended (a zombie until its reaper, the dead server's parent)
        try:
            return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
        except FileNotFoundError:
            return True
    deadline = time.monotonic() + 10  # a child may still be on its way out (writing a warning)
    while not all(gone(pid) for pid in spawned) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all(gone(pid) for pid in spawned), f"processes {spawned} outlived their server"

"""The second round of attacks (issue 21), each reproduced at a size that runs in seconds,
against the fix: the gRPC compression bomb, one in-flight budget for every way in, symlinked
and truncated shared memory, endless request heads, open reloads, and the weaker ones.

Each test failed on the server before the fix (docs/security.md has a row for each).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

from mlvq.bench.service import Server
from mlvq.service import json_process
from mlvq.service import open_inference_pb2 as pb
from mlvq.service.config import ServiceConfig
from mlvq.service.server import ServerThread
from mlvq.service.shared_memory import MAX_REGIONS
from mlvq.service.testing import free_port, grpc_method, write_material_set
from mlvq.testing import random_coords

ROWS = 20_000  # 480 000 bytes of angles rows
BUDGET = dict(max_body_bytes=600_000, max_inflight_bytes=800_000)


def config(**kw) -> ServiceConfig:
    kw.setdefault("backend", "numpy")
    kw.setdefault("grpc_port", -1)
    kw.setdefault("port", 0)
    return ServiceConfig(**kw)


@pytest.fixture(scope="module")
def material(tmp_path_factory) -> Path:
    path, _ = write_material_set(tmp_path_factory.mktemp("hold"))
    return path


@pytest.fixture(scope="module")
def served(material):
    with ServerThread(config(materials=[str(material)], grpc_port=0)) as server, \
            httpx.Client(base_url=server.url, timeout=60) as http:
        yield server, http


def infer_request(x: np.ndarray) -> pb.ModelInferRequest:
    tensor = pb.ModelInferRequest.InferInputTensor(name="COORDS", datatype="FP32",
                                                   shape=list(x.shape))
    return pb.ModelInferRequest(model_name="first", inputs=[tensor],
                                raw_input_contents=[x.tobytes()])


def peak_rss_mib(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(status.split("VmHWM:")[1].split()[0]) / 1024


def hold_body(server: ServerThread, x: np.ndarray) -> socket.socket:
    """A connection whose body has all but its last 1 000 bytes arrived (and held)."""
    slow = socket.create_connection(("127.0.0.1", server.config.port))
    slow.sendall(b"POST /evaluate?material=first HTTP/1.1\r\nHost: x\r\n"
                 b"Content-Length: %d\r\n\r\n" % x.nbytes + x.tobytes()[:-1000])
    deadline = time.monotonic() + 5
    while server.app.state.dataplane.bodies.held < x.nbytes - 1000:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    return slow


def answer_of(conn: socket.socket) -> bytes:
    conn.settimeout(10)
    data = b""
    while chunk := conn.recv(65536):
        data += chunk
        if b"\r\n\r\n" in data:
            head, _, body = data.partition(b"\r\n\r\n")
            length = [int(line.split(b":")[1]) for line in head.split(b"\r\n")
                      if line.lower().startswith(b"content-length:")]
            if length and len(body) >= length[0]:
                break
    return data


# -- 1. the gRPC compression bomb --------------------------------------------------------------

def test_grpc_compressed_message_refused_before_it_is_inflated(material):
    """The attack: 0.47 MB of gzip on the wire inflated to 480 MB (peak RSS 2.5 GB, no token
    needed). Here 64 MiB of zeros, gzip-compressed to about 64 KB, against a real `mlvq serve`:
    UNIMPLEMENTED naming gzip, and the server's peak RSS does not move by the inflated size."""
    grpc_port = free_port()
    server = Server(material, "numpy", None, ["--grpc-port", str(grpc_port),
                                              "--max-body-bytes", str(128 << 20)])
    try:
        before = peak_rss_mib(server.proc.pid)
        request = pb.ModelInferRequest(model_name="first", raw_input_contents=[bytes(64 << 20)])
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}", options=[
                ("grpc.max_send_message_length", -1)]) as channel:
            with pytest.raises(grpc.RpcError) as err:
                grpc_method(channel, "ModelInfer")(request, timeout=60,
                                                   compression=grpc.Compression.Gzip)
            ready = grpc_method(channel, "ServerReady")
            assert ready(pb.ServerReadyRequest(), timeout=10).ready
        grown = peak_rss_mib(server.proc.pid) - before
    finally:
        server.stop()
    assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED, err.value.details()
    assert "gzip" in err.value.details()
    assert grown < 32, grown


def test_refused_compressed_calls_into_an_unread_stderr_do_not_hang_grpc(material):
    """gRPC core logs each refused compressed message to stderr itself, unthrottled: 760 of
    them filled a stderr pipe nobody read, and the next calls hung. Its log is off by default
    now: 1 500 refusals, each answered, into an unread pipe (`Server` never reads it)."""
    grpc_port = free_port()
    env = {k: v for k, v in os.environ.items() if k != "GRPC_VERBOSITY"}  # the server's default
    server = Server(material, "numpy", None, ["--grpc-port", str(grpc_port)], env=env)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
            infer = grpc_method(channel, "ModelInfer")
            for _ in range(1500):
                with pytest.raises(grpc.RpcError) as err:
                    infer(pb.ModelInferRequest(model_name="first"), timeout=5,
                          compression=grpc.Compression.Gzip)
                assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED, err.value.details()
    finally:
        server.stop()


# -- 2. one budget for every way in ------------------------------------------------------------

def test_grpc_messages_share_the_http_bodies_budget(material):
    """The attack: six 480 MB ModelInfer calls were all accepted under --max-inflight-bytes of
    1 GiB (peak 9.4 GB): the budget guarded HTTP only. Here an HTTP body holds 479 000 of the
    800 000 bytes; a 480 000-byte gRPC message is refused UNAVAILABLE with gRPC's retry
    pushback, and answered once the body is done."""
    x = random_coords(ROWS, seed=5)
    with ServerThread(config(materials=[str(material)], grpc_port=0, **BUDGET)) as server, \
            grpc.insecure_channel(server.grpc_target) as channel:
        slow = hold_body(server, x)
        with pytest.raises(grpc.RpcError) as err:
            grpc_method(channel, "ModelInfer")(infer_request(x), timeout=30)
        slow.sendall(x.tobytes()[-1000:])
        assert answer_of(slow).startswith(b"HTTP/1.1 200")
        slow.close()
        answer = grpc_method(channel, "ModelInfer")(infer_request(x), timeout=30)
        assert server.app.state.dataplane.bodies.held == 0
    assert err.value.code() == grpc.StatusCode.UNAVAILABLE, err.value.details()
    assert "--max-inflight-bytes" in err.value.details()
    assert dict(err.value.trailing_metadata())["grpc-retry-pushback-ms"] == "1000"
    assert len(answer.raw_output_contents[0]) == 12 * ROWS


def register(http: httpx.Client, name: str, key: object, byte_size: int,
             headers: dict | None = None) -> httpx.Response:
    return http.post(f"/v2/systemsharedmemory/region/{name}/register", headers=headers,
                     json={"key": key, "byte_size": byte_size})


def shm_infer_body(x: np.ndarray, region: str, output: str | None = None) -> dict:
    body: dict = {"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": list(x.shape),
                              "parameters": {"shared_memory_region": region,
                                             "shared_memory_byte_size": x.nbytes}}]}
    if output:
        body["outputs"] = [{"name": "RGB", "parameters": {
            "shared_memory_region": output, "shared_memory_byte_size": len(x) * 12}}]
    return body


@pytest.fixture
def shm_key(request):
    """A fresh key in /dev/shm, removed after the test (with any suffixes the test used)."""
    key = f"mlvq_hold_{os.getpid()}_{request.node.name[:40]}".replace("[", "_").replace("]", "")
    yield key
    for path in Path("/dev/shm").glob(key + "*"):
        path.unlink()


def test_shared_memory_inputs_share_the_budget(material, shm_key):
    """Inputs read from shared memory are copied in, and their bytes count in the same
    budget: with a body holding 479 000 bytes, a 480 000-byte input region is refused 503."""
    x = random_coords(ROWS, seed=6)
    Path(f"/dev/shm/{shm_key}").write_bytes(x.tobytes())
    with ServerThread(config(materials=[str(material)], **BUDGET)) as server, \
            httpx.Client(base_url=server.url, timeout=60) as http:
        assert register(http, "in", "/" + shm_key, x.nbytes).status_code == 200
        slow = hold_body(server, x)
        refused = http.post("/v2/models/first/infer", json=shm_infer_body(x, "in"))
        slow.sendall(x.tobytes()[-1000:])
        assert answer_of(slow).startswith(b"HTTP/1.1 200")
        slow.close()
        ok = http.post("/v2/models/first/infer", json=shm_infer_body(x, "in"))
        assert server.app.state.dataplane.bodies.held == 0
    assert refused.status_code == 503, refused.text
    assert "--max-inflight-bytes" in refused.json()["error"]
    assert ok.status_code == 200, ok.text


# -- 3. shared memory: symlinks, other files, a cap, truncation --------------------------------

def test_shared_memory_key_must_be_a_regular_object_not_a_symlink(served, shm_key, tmp_path):
    """The attack: a key that is a symlink in /dev/shm to a file elsewhere was followed: an
    output region wrote zeros into that file, an input region read /etc/passwd."""
    server, http = served
    outside = tmp_path / "victim"
    outside.write_bytes(b"precious" * 100)
    link = Path(f"/dev/shm/{shm_key}")
    link.symlink_to(outside)
    r = register(http, "evil", "/" + shm_key, 800)
    assert r.status_code == 400 and "symbolic link" in r.json()["error"], r.text
    os.mkfifo(f"/dev/shm/{shm_key}_fifo")
    r = register(http, "evil", f"/{shm_key}_fifo", 8)
    assert r.status_code == 400 and "not a shared-memory object" in r.json()["error"], r.text
    assert outside.read_bytes() == b"precious" * 100
    assert http.get("/v2/systemsharedmemory/status").json() == []


def test_a_register_key_that_is_not_a_string_is_400(served):
    server, http = served
    r = register(http, "r", 5, 8)
    assert r.status_code == 400 and "not a POSIX shared-memory name" in r.json()["error"], r.text


def test_shared_memory_regions_are_capped(served, shm_key):
    """The attack: 10 000 registrations held 20 000 descriptors; then accept() failed and the
    health probe with it. Past MAX_REGIONS a registration is refused naming the cap."""
    server, http = served
    Path(f"/dev/shm/{shm_key}").write_bytes(bytes(64))
    try:
        for k in range(MAX_REGIONS):
            assert register(http, f"r{k}", "/" + shm_key, 64).status_code == 200
        r = register(http, "one_more", "/" + shm_key, 64)
        assert r.status_code == 413 and f"{MAX_REGIONS} shared memory regions" in r.text, r.text
        assert http.get("/v2/health/ready").status_code == 200
    finally:
        http.post("/v2/systemsharedmemory/unregister")


def test_shared_memory_status_and_unregister_are_for_local_clients(served, shm_key):
    """Register was refused to remote clients, but status and unregister answered them: a
    remote client behind a trusted proxy (X-Forwarded-For) could list and drop every local
    client's regions. Now 403, like register."""
    server, http = served
    Path(f"/dev/shm/{shm_key}").write_bytes(bytes(64))
    assert register(http, "mine", "/" + shm_key, 64).status_code == 200
    remote = {"X-Forwarded-For": "203.0.113.7"}
    try:
        assert register(http, "theirs", "/" + shm_key, 64, remote).status_code == 403
        for method, path in (("GET", "/v2/systemsharedmemory/status"),
                             ("GET", "/v2/systemsharedmemory/region/mine/status"),
                             ("POST", "/v2/systemsharedmemory/region/mine/unregister"),
                             ("POST", "/v2/systemsharedmemory/unregister")):
            r = http.request(method, path, headers=remote)
            assert r.status_code == 403 and "loopback" in r.json()["error"], (path, r.text)
        assert [r["name"] for r in http.get("/v2/systemsharedmemory/status").json()] == ["mine"]
    finally:
        http.post("/v2/systemsharedmemory/unregister")


@pytest.mark.parametrize("which", ["input", "output"])
def test_a_region_truncated_during_a_request_does_not_kill_the_server(material, shm_key, which):
    """The attack: a region truncated during a 2M-row request killed the server with SIGBUS
    (3 runs of 3). Against a real `mlvq serve`: requests of 400 000 rows from shared memory
    while the client truncates the region at once; every answer is a 200 or a 400 naming the
    region, and the server lives on."""
    x = random_coords(400_000, seed=8)
    Path(f"/dev/shm/{shm_key}_in").write_bytes(x.tobytes())
    Path(f"/dev/shm/{shm_key}_out").write_bytes(bytes(len(x) * 12))
    victim = f"/dev/shm/{shm_key}_{'in' if which == 'input' else 'out'}"
    full = os.path.getsize(victim)
    server = Server(material, "numpy", None, ["--max-body-bytes", str(64 << 20)])
    statuses = []
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{server.port}", timeout=120) as http:
            assert register(http, "in", f"/{shm_key}_in", x.nbytes).status_code == 200
            assert register(http, "out", f"/{shm_key}_out", len(x) * 12).status_code == 200
            for delay in (0.0, 0.002, 0.01, 0.05):
                cut = threading.Timer(delay, os.truncate, (victim, 4096))
                cut.start()
                try:
                    r = http.post("/v2/models/first/infer", json=shm_infer_body(x, "in", "out"))
                except httpx.TransportError as exc:  # the server died
                    pytest.fail(f"no answer after a truncation at {delay} s: {exc!r}")
                cut.join()
                statuses.append(r.status_code)
                assert r.status_code in (200, 400), r.text
                if r.status_code == 400:
                    assert "shared memory region" in r.json()["error"], r.text
                os.truncate(victim, full)
            assert http.get("/v2/health/ready").status_code == 200
        assert server.proc.poll() is None
    finally:
        server.stop()
    assert 400 in statuses, statuses


# -- 4. endless request heads ------------------------------------------------------------------

def test_a_request_head_without_end_gets_431_and_is_closed(served):
    """The attack: header lines streamed until the 10 s deadline grew RSS to 1.7 GB (httptools
    keeps every line). Past the head limit (64 KiB) the answer is 431 and the connection
    closes, long before the deadline."""
    server, http = served
    conn = socket.create_connection(("127.0.0.1", server.config.port))
    conn.settimeout(5)
    conn.sendall(b"GET /v2/health/ready HTTP/1.1\r\nHost: x\r\n")
    t0, got = time.monotonic(), b""
    try:
        for k in range(400):  # 400 KB of header lines, if nothing stops them
            conn.sendall(b"X-Pad-%d: %s\r\n" % (k, b"a" * 1000))
    except OSError:
        pass  # closed by the server while we sent
    try:
        while chunk := conn.recv(65536):
            got += chunk
    except OSError:
        pass
    conn.close()
    assert got.startswith(b"HTTP/1.1 431 "), got[:200]
    assert time.monotonic() - t0 < 5
    assert http.get("/v2/health/ready").status_code == 200


# -- 5. reload needs the write permission ------------------------------------------------------

def test_reloading_a_served_set_needs_the_write_permission(served):
    """The attack: one reload of the served set every 100 ms, with no token, gave render
    requests 404 "material set was unloaded" (258 of 1 025) and 105 recalibrations."""
    server, http = served
    r = http.post("/v2/repository/models/set_a/load")
    assert r.status_code == 403 and "--allow-repository-writes" in r.json()["error"], r.text
    with grpc.insecure_channel(server.grpc_target) as channel:
        with pytest.raises(grpc.RpcError) as err:
            grpc_method(channel, "RepositoryModelLoad")(
                pb.RepositoryModelLoadRequest(model_name="set_a"), timeout=10)
    assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED


# -- 6. the weaker ones ------------------------------------------------------------------------

def test_a_registered_region_keeps_the_json_offload_for_everyone(served, shm_key, monkeypatch):
    """Any registered region sent every big all-JSON v2 body through json.loads on the
    server's own interpreter (stalling everyone): now it still goes to the parse process."""
    server, http = served
    Path(f"/dev/shm/{shm_key}").write_bytes(bytes(64))
    offloaded = []
    real_call = json_process.call
    monkeypatch.setattr(json_process, "call",
                        lambda fn, body, *a: offloaded.append(fn) or real_call(fn, body, *a))
    x = random_coords(30_000, seed=4)
    body = {"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": list(x.shape),
                        "data": x.reshape(-1).tolist()}]}
    try:
        assert register(http, "someone", "/" + shm_key, 64).status_code == 200
        r = http.post("/v2/models/first/infer", content=json.dumps(body))
    finally:
        http.post("/v2/systemsharedmemory/unregister")
    assert r.status_code == 200, r.text[:300]
    assert offloaded == [json_process.v2_query]


def test_compressed_http_bodies_are_415(served):
    """`Content-Encoding: gzip` bodies were read as raw float32 rows."""
    server, http = served
    import gzip
    x = random_coords(10, seed=1)
    r = http.post("/evaluate?material=first", content=gzip.compress(x.tobytes()),
                  headers={"Content-Encoding": "gzip"})
    assert r.status_code == 415 and "Content-Encoding 'gzip'" in r.json()["error"], r.text


def test_a_huge_header_value_is_not_echoed(served):
    """A 1 MB Mask-Length came back whole in the 400 (now the head limit stops 1 MB; 60 KB is
    still a head): the echoed value is cut."""
    server, http = served
    r = http.post("/evaluate?material=first", content=random_coords(4, seed=1).tobytes(),
                  headers={"Mask-Length": "9" * 60_000})
    assert r.status_code == 400 and len(r.content) < 400, len(r.content)
    assert "Mask-Length" in r.json()["error"]


def test_refused_requests_with_long_names_make_short_log_lines(served, caplog):
    """The refused-requests log was keyed by path: 60 KB names made 90 MB of log. Now by the
    route, with the detail cut."""
    server, http = served
    caplog.set_level(logging.INFO, logger="mlvq.service.rest")
    for k in range(3):
        name = f"{k}" + "n" * 30_000
        assert http.post(f"/v2/models/{name}/infer", json={}).status_code == 400
    deadline = time.monotonic() + 12  # a line at most every 10 s
    while not any("refused requests" in r.getMessage() for r in caplog.records):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    lines = [r.getMessage() for r in caplog.records if "refused requests" in r.getMessage()]
    assert all(len(line) < 3000 for line in lines), lines
    assert "/v2/models/{model}/infer" in lines[0]


def test_requests_cut_by_sigterm_get_503_not_500():
    """At SIGTERM uvicorn waits 5 s for answers, then cancels what is left into a bare 500:
    big JSON bodies queued behind the parse process got 500. Now what is unanswered a second
    before that gets 503 with Retry-After (a client retries elsewhere)."""
    from mlvq.materialset import default_material_path
    x = random_coords(60_000, seed=5)
    body = json.dumps({"material": "default", "coords": x.tolist()}).encode()
    server = Server(default_material_path(), "numpy", None, ["--max-body-bytes", str(64 << 20)])
    answers: list[httpx.Response] = []
    started = threading.Barrier(13)

    def client() -> None:
        with httpx.Client(timeout=30) as http:
            started.wait()
            try:
                answers.append(http.post(f"http://127.0.0.1:{server.port}/evaluate",
                                         content=body, headers=headers))
            except httpx.TransportError:
                pass  # refused once the port closed

    headers = {"Accept": "application/json", "Content-Type": "application/json"}
    clients = [threading.Thread(target=client) for _ in range(12)]
    for t in clients:
        t.start()
    started.wait()
    time.sleep(1.0)  # every body sent, most queued for the parse process
    server.proc.send_signal(signal.SIGTERM)
    for t in clients:
        t.join(60)
    server.proc.wait(30)
    statuses = sorted(r.status_code for r in answers)
    assert statuses and set(statuses) <= {200, 503}, statuses
    for r in answers:
        if r.status_code == 503:
            assert "shutting down" in r.json()["error"] and "Retry-After" in r.headers


def test_memory_of_cancelled_calls_comes_back(material):
    """The attack: 9 000 cancelled calls left RSS at 866 MiB (from 211): each of gRPC's and the
    executor's threads kept a glibc arena of its own, where the freed messages stayed. Against
    `mlvq serve`: 2 400 ModelInfer calls of 480 KB that time out at once, from 8 threads,
    hold < 200 MiB (about 80 here; before: 364 and 421 in two runs, 450 after 6 400 calls)."""
    from concurrent.futures import ThreadPoolExecutor
    grpc_port = free_port()
    server = Server(material, "numpy", None, ["--grpc-port", str(grpc_port)])
    request = infer_request(random_coords(ROWS, seed=3))

    def calls(n: int) -> None:
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
            infer = grpc_method(channel, "ModelInfer")
            for _ in range(n):
                with pytest.raises(grpc.RpcError):
                    infer(request, timeout=0.02)

    def rss_mib() -> float:
        status = Path(f"/proc/{server.proc.pid}/status").read_text()
        return int(status.split("VmRSS:")[1].split()[0]) / 1024

    try:
        with ThreadPoolExecutor(8) as pool:
            list(pool.map(calls, [1] * 8))
            warm = rss_mib()
            list(pool.map(calls, [300] * 8))
        grown = rss_mib() - warm
    finally:
        server.stop()
    assert grown < 200, (warm, grown)


def test_grpc_calls_cut_by_sigterm_end_unavailable_not_cancelled():
    """The gRPC side of the same: calls queued at SIGTERM were cut when the gRPC server's
    grace ran out (as reported: CANCELLED; here "Cancelling all calls"), with no pause for a
    retry. Now the server answers them UNAVAILABLE with gRPC's retry pushback."""
    from mlvq.materialset import default_material_path
    grpc_port = free_port()
    server = Server(default_material_path(), "numpy", None, ["--grpc-port", str(grpc_port)])
    x = random_coords(100_000, seed=1)
    request = pb.ModelInferRequest(model_name="default", inputs=[
        pb.ModelInferRequest.InferInputTensor(name="COORDS", datatype="FP32",
                                              shape=list(x.shape))],
        raw_input_contents=[x.tobytes()])
    codes = []
    with grpc.insecure_channel(f"127.0.0.1:{grpc_port}",
                               options=[("grpc.max_receive_message_length", -1)]) as channel:
        infer = grpc_method(channel, "ModelInfer")
        calls = [infer.future(request, timeout=60) for _ in range(40)]
        time.sleep(1.5)  # all sent, most queued behind the first
        server.proc.send_signal(signal.SIGTERM)
        for call in calls:
            try:
                call.result()
                codes.append("OK")
            except grpc.RpcError as exc:
                codes.append(exc.code().name)
                if exc.code() == grpc.StatusCode.UNAVAILABLE:
                    assert "shutting down" in exc.details(), exc.details()
                    assert "grpc-retry-pushback-ms" in dict(exc.trailing_metadata())
    server.proc.wait(30)
    assert set(codes) <= {"OK", "UNAVAILABLE"} and "UNAVAILABLE" in codes, codes

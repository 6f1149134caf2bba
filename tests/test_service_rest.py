"""REST routes of the service (docs/specification.md sections 6-7): every body type, every error with its
message, and correct answers after each error."""

from __future__ import annotations

import asyncio
import io
import json
import logging
import os
import socket
import time

import httpx
import numpy as np
import pytest
from starlette.requests import ClientDisconnect

from mlvq.service.config import ServiceConfig
from mlvq.service.server import ServerThread
from mlvq.service.testing import Reference, available_backend, write_material_set
from mlvq.testing import random_coords

MAX_BODY = 1 << 20


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    folder = tmp_path_factory.mktemp("materials")
    path_a, set_a = write_material_set(folder, "set_a", seed=1)
    path_b, set_b = write_material_set(folder, "set_b", seed=2, materials={"third": (5, 4)},
                                       color_model="yuv")
    config = ServiceConfig(materials=[str(path_a), str(path_b)], port=0, grpc_port=-1,
                           backend=available_backend(), max_body_bytes=MAX_BODY)
    with ServerThread(config) as server:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            yield server, http, Reference(set_a, set_b)


def post_raw(http, coords, material="first", **params):
    return http.post("/evaluate", params={"material": material, **params},
                     content=np.ascontiguousarray(coords, np.float32).tobytes(),
                     headers={"Content-Type": "application/octet-stream"})


def rgb_of(response) -> np.ndarray:
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/octet-stream"
    return np.frombuffer(response.content, np.float32).reshape(-1, 3)


def assert_still_serving(http, ref):
    x = random_coords(257, seed=99)
    ref.check(rgb_of(post_raw(http, x, "second")), "second", x)


def test_octet_stream_matches_reference(served):
    _, http, ref = served
    for material, n in (("first", 1), ("second", 1000), ("third", 4321)):
        x = random_coords(n, seed=n, below_horizon=0.1)
        ref.check(rgb_of(post_raw(http, x, material)), material, x)


def test_vectors_layout_and_full_quality(served):
    _, http, ref = served
    x = random_coords(500, seed=3, layout="vectors")
    ref.check(rgb_of(post_raw(http, x, layout="vectors", quality="full")), "first", x,
              layout="vectors", quality="full")


def test_zero_rows(served):
    _, http, _ = served
    r = post_raw(http, np.zeros((0, 6), np.float32))
    assert rgb_of(r).shape == (0, 3)


def test_npy_body_answers_npy(served):
    _, http, ref = served
    x = random_coords(300, seed=4)
    buf = io.BytesIO()
    np.save(buf, x)
    r = http.post("/evaluate?material=first", content=buf.getvalue(),
                  headers={"Content-Type": "application/x-npy"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/x-npy"
    ref.check(np.load(io.BytesIO(r.content)), "first", x)


def test_json_body_answers_json(served):
    _, http, ref = served
    x = random_coords(20, seed=5)
    r = http.post("/evaluate", json={"material": "third", "coords": x.tolist()})
    assert r.status_code == 200, r.text
    got = np.array(r.json()["rgb"], np.float32)
    ref.check(got, "third", x.astype(np.float64).astype(np.float32))


def test_accept_header_picks_the_answer_type(served):
    _, http, ref = served
    x = random_coords(10, seed=6)
    r = http.post("/evaluate?material=first", content=x.tobytes(),
                  headers={"Content-Type": "application/octet-stream", "Accept": "application/json"})
    ref.check(np.array(r.json()["rgb"], np.float32), "first", x)
    r = http.post("/evaluate", json={"material": "first", "coords": x.tolist()},
                  headers={"Accept": "application/octet-stream"})
    ref.check(rgb_of(r), "first", x)


def test_coverage_mask_rows_cost_nothing(served):
    server, http, ref = served
    x = random_coords(1000, seed=7)
    mask = np.random.default_rng(0).random(1000) < 0.3
    x[~mask] = np.nan  # uncovered rows are never read, so garbage there is fine
    rows_before = _rows_evaluated(http)
    r = http.post("/evaluate?material=first", content=mask.astype(np.uint8).tobytes() + x.tobytes(),
                  headers={"Content-Type": "application/octet-stream", "Mask-Length": "1000"})
    got = rgb_of(r)
    assert np.all(got[~mask] == 0)
    ref.check(got[mask], "first", x[mask])
    assert _rows_evaluated(http) - rows_before == mask.sum()
    r = http.post("/evaluate", json={"material": "first", "coords": np.nan_to_num(x).tolist(),
                                     "mask": mask.tolist()})
    got = np.array(r.json()["rgb"], np.float32)
    ref.check(got[mask], "first", x[mask])


def _rows_evaluated(http) -> float:
    text = http.get("/metrics").text
    return sum(float(line.split()[-1]) for line in text.splitlines()
               if line.startswith("mlvq_rows_evaluated_total{"))


def test_materials_lists_everything(served):
    _, http, _ = served
    names = {m["name"]: m for m in http.get("/materials").json()["materials"]}
    assert set(names) == {"first", "second", "third"}
    assert names["third"]["set"] == "set_b" and names["third"]["width"] == 5


@pytest.mark.parametrize("send, status, words", [
    (lambda h: h.post("/evaluate?material=first", content=b"\0" * 25), 400,
     ["25 bytes", "multiple of 24"]),
    (lambda h: h.post("/evaluate?material=first&layout=vectors", content=b"\0" * 24), 400,
     ["multiple of 32"]),
    (lambda h: post_raw(h, _with(random_coords(10), 7, 3, np.nan)), 400,
     ["row 7", "column 3", "phi_i", "finite"]),
    (lambda h: post_raw(h, _with(random_coords(10), 2, 1, np.inf)), 400, ["row 2", "column 1"]),
    (lambda h: post_raw(h, _with(random_coords(10), 4, 4, -0.5)), 400,
     ["row 4", "theta_v", "[0, pi]"]),
    # degrees sent for radians: no longer a black (0) answer below the horizon
    (lambda h: post_raw(h, _with(random_coords(10), 6, 2, 30.0)), 400,
     ["row 6, column 2 (theta_i) is 30.0", "[0, pi]", "radians"]),
    (lambda h: post_raw(h, np.zeros((2, 8), np.float32), layout="vectors"), 400,
     ["row 0", "zero vector"]),
    (lambda h: post_raw(h, random_coords(3), "nope"), 404, ["unknown material 'nope'", "first"]),
    (lambda h: post_raw(h, random_coords(3), quality="ultra"), 400, ["unknown quality 'ultra'"]),
    (lambda h: post_raw(h, random_coords(3), layout="polar"), 400, ["unknown layout 'polar'"]),
    (lambda h: h.post("/evaluate?material=first", content=b"\0" * (MAX_BODY + 24)), 413,
     ["over the limit", str(MAX_BODY)]),
    (lambda h: h.post("/evaluate", content=b"{bad json",
                      headers={"Content-Type": "application/json"}), 400, ["not valid JSON"]),
    (lambda h: h.post("/evaluate", json={"material": "first", "coords": [[1, 2, 3]]}), 400,
     ["row 0 has 3 values", "expected 6"]),
    (lambda h: h.post("/evaluate", json={"material": "first", "coords": [[0, 0, "a", 0, 0, 0]]}),
     400, ["only numbers"]),
    (lambda h: h.post("/evaluate", json={"coords": []}), 400, ["no material given"]),
    (lambda h: h.post("/evaluate?material=first", content=_npy(np.zeros((2, 6), np.float64)),
                      headers={"Content-Type": "application/x-npy"}), 400, ["<f8", "float32"]),
    (lambda h: h.post("/evaluate?material=first", content=_npy(np.zeros((2, 5), np.float32)),
                      headers={"Content-Type": "application/x-npy"}), 400, ["[2, 5]", "[N, 6]"]),
    (lambda h: h.post("/evaluate?material=first", content=b"NOTNPY" * 10,
                      headers={"Content-Type": "application/x-npy"}), 400, ["not a .npy"]),
    (lambda h: h.post("/evaluate?material=first", content=b"\1" * 7 + b"\0" * 24,
                      headers={"Mask-Length": "7"}), 400, ["mask has 7 entries", "(1)"]),
    (lambda h: h.get("/nowhere"), 404, ["no route GET /nowhere"]),
    # JSON numbers past float range, absurd JSON, wrong depth, non-string parameters
    (lambda h: _json(h, b'{"material":"first","coords":[[1' + b"0" * 400 + b',0,0,0,0,0]]}'),
     400, ["row 0, column 0", "inf", "finite"]),
    (lambda h: _json(h, b'{"material":"first","coords":[[1' + b"0" * 5000 + b',0,0,0,0,0]]}'),
     400, ["not valid JSON", "digits"]),
    (lambda h: _json(h, b"[" * 100_000 + b"]" * 100_000), 400, ["nested too deeply"]),
    (lambda h: h.post("/evaluate", json={"material": "first", "coords": [[[0, 0]] * 6]}), 400,
     ["row 0, column 0 is a list"]),
    (lambda h: h.post("/evaluate", json={"material": "first", "coords": [["0.5", 0, 0, 0, 0, 0]]}),
     400, ["only numbers", "coords[0, 0]", '"0.5"']),
    (lambda h: h.post("/evaluate", json={"material": "first", "coords": [[True] * 6]}), 400,
     ["only numbers"]),
    (lambda h: h.post("/evaluate", json={"material": "first", "coords": [], "layout": {"a": 1}}),
     400, ["unknown layout"]),
    (lambda h: h.post("/evaluate", json={"material": "first", "coords": [], "quality": ["x"]}),
     400, ["unknown quality"]),
    (lambda h: h.post("/evaluate?material=first", content=b"\0" * 24,
                      headers={"Mask-Length": "\u00b2".encode("latin-1")}), 400,
     ["Mask-Length", "byte count"]),
    (lambda h: h.post("/evaluate?material=first", content=_npy_header("(1.0, 6)") + b"\0" * 24,
                      headers={"Content-Type": "application/x-npy"}), 400,
     [".npy shape [1.0, 6]", "integers"]),
    # a body type the route does not read is refused, not taken for float32 rows
    (lambda h: h.post("/evaluate?material=first", content=b"\0" * 24,
                      headers={"Content-Type": "text/plain"}), 415,
     ["text/plain", "application/octet-stream"]),
])
def test_errors_are_clear_and_harmless(served, send, status, words):
    _, http, ref = served
    r = send(http)
    assert r.status_code == status, r.text
    message = r.json()["error"]
    for word in words:
        assert word in message, (word, message)
    assert_still_serving(http, ref)


def _with(x: np.ndarray, row: int, col: int, value: float) -> np.ndarray:
    x = x.copy()
    x[row, col] = value
    return x


def _json(http, body: bytes):
    return http.post("/evaluate", content=body, headers={"Content-Type": "application/json"})


def _npy_header(shape: str) -> bytes:
    head = ("{'descr': '<f4', 'fortran_order': False, 'shape': %s, }" % shape).encode()
    return b"\x93NUMPY\x01\x00" + len(head).to_bytes(2, "little") + head


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def test_failures_are_counted(served):
    """Per-model labels as Triton's; a name nobody serves is no series of its own."""
    _, http, _ = served
    post_raw(http, random_coords(3), "nope")
    post_raw(http, random_coords(3), quality="ultra")
    text = http.get("/metrics").text
    assert 'mlvq_request_failures_total{model="",protocol="rest",status="404",version="1"}' \
        in text
    assert 'mlvq_request_failures_total{model="first",protocol="rest",status="400",version="1"}' \
        in text
    assert "nope" not in text and "_created" not in text
    assert 'mlvq_rows_evaluated_total{model="first",version="1"}' in text


def test_bearer_token(tmp_path):
    path, mset = write_material_set(tmp_path)
    config = ServiceConfig(materials=[str(path)], port=0, grpc_port=-1, backend="numpy",
                           token="s3cret")
    with ServerThread(config) as server, httpx.Client(base_url=server.url) as http:
        x = random_coords(5)
        assert http.get("/v2/health/ready").status_code == 200  # probes stay open
        r = post_raw(http, x)
        assert r.status_code == 401 and "bearer token" in r.json()["error"]
        r = http.post("/evaluate?material=first", content=x.tobytes(),
                      headers={"Authorization": "Bearer s3cret"})
        Reference(mset).check(rgb_of(r), "first", x)
        assert http.get("/metrics").status_code == 401


def test_json_error_bodies_are_json(served):
    _, http, _ = served
    r = http.post("/evaluate?material=first", content=b"\0" * 5)
    assert r.headers["content-type"].startswith("application/json")
    assert json.loads(r.content)["error"]


def test_unnamed_body_type_is_float32_rows(served):
    _, http, ref = served
    x = random_coords(4, seed=12)
    r = http.post("/evaluate?material=first", content=x.tobytes())  # no Content-Type
    ref.check(rgb_of(r), "first", x)


def test_a_bug_answers_500_json_and_keeps_the_connection(served, monkeypatch):
    """Starlette's Exception handler re-raises after answering and uvicorn then drops the
    keep-alive connection: the client's next request on it failed."""
    from mlvq.service import wire

    server, http, ref = served

    def broken(*args, **kwargs):
        raise RuntimeError("a bug")
    monkeypatch.setattr(wire, "coords_from_octets", broken)
    x = random_coords(3)
    request = (b"POST /evaluate?material=first HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n"
               b"\r\n" % x.nbytes) + x.tobytes()
    with socket.create_connection(_host_port(server)) as sock:
        sock.settimeout(10)
        sock.sendall(request)
        first = _read_response(sock)
        assert first.startswith(b"HTTP/1.1 500") and b"RuntimeError: a bug" in first, first
        monkeypatch.undo()
        sock.sendall(request)  # the same connection
        second = _read_response(sock)
    assert second.startswith(b"HTTP/1.1 200"), second
    ref.check(np.frombuffer(second[-x.shape[0] * 12:], np.float32).reshape(-1, 3), "first", x)
    assert_still_serving(http, ref)


def _host_port(server) -> tuple[str, int]:
    host, port = server.url.removeprefix("http://").split(":")
    return host, int(port)


def _read_response(sock) -> bytes:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            return data
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = int(next(line.split(b":")[1] for line in head.split(b"\r\n")
                      if line.lower().startswith(b"content-length:")))
    while len(body) < length:
        chunk = sock.recv(65536)
        if not chunk:
            break
        body += chunk
    return head + b"\r\n\r\n" + body


def test_client_gone_mid_body_is_no_error(served, caplog):
    server, http, ref = served
    with socket.create_connection(_host_port(server)) as sock:
        sock.sendall(b"POST /evaluate?material=first HTTP/1.1\r\nHost: x\r\n"
                     b"Content-Length: 1000\r\n\r\n" + b"\0" * 10)
        time.sleep(0.1)
    time.sleep(0.3)
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text
    assert_still_serving(http, ref)


def _resident_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.parametrize("announced", [256 << 20, 48 << 20], ids=["past", "within"])
def test_content_length_reserves_no_memory(announced):
    """A client announcing a body (past the preallocation range, or within it) and sending 10
    bytes must not make the server hold that much memory while it stalls."""
    from mlvq.service.rest import PREALLOCATE_BYTES, ClientGone, read_body
    held = []

    class Stalling:
        headers = {"content-length": str(announced)}

        async def stream(self):
            before = _resident_bytes()
            yield b"\0" * 10
            held.append(_resident_bytes() - before)  # while read_body holds its buffer
            raise ClientDisconnect()

    with pytest.raises(ClientGone):
        asyncio.run(read_body(Stalling(), 256 << 20, lambda n: None))
    assert (announced <= PREALLOCATE_BYTES[1]) == (announced == 48 << 20)
    assert held[0] < 8 << 20, held


def test_quality_half_where_the_set_cannot_hold_it_is_a_400(tmp_path):
    from mlvq.testing import random_material_set
    path = tmp_path / "wide.mlvq"
    random_material_set(5, sizes={"N1": 70_000}).write(path)
    config = ServiceConfig(materials=[str(path)], port=0, grpc_port=-1, backend=available_backend())
    with ServerThread(config) as server, httpx.Client(base_url=server.url, timeout=30) as http:
        x = random_coords(50, seed=3)
        r = post_raw(http, x, quality="half")
        assert r.status_code == 400 and "rows below 65536" in r.json()["error"]
        assert rgb_of(post_raw(http, x, quality="standard")).shape == (50, 3)


def test_a_binary_frame_is_decoded_and_encoded_on_the_event_loop(served, monkeypatch):
    """A raw body without a mask is views of the body, and its answer views of the RGB: on a
    busy machine a thread hop for either cost 5-15 ms a frame. A JSON answer, which holds the
    GIL while it is written, still goes off the loop."""
    import threading

    from mlvq.service import dataplane, wire
    server, http, ref = served
    monkeypatch.setattr(dataplane, "OFFLOAD_BYTES", 1000)  # this server's bodies are small
    threads: dict[str, str] = {}
    for name in ("query_from_rest", "rest_answer"):
        real = getattr(wire, name)

        def spy(*args, real=real, name=name):
            threads[name] = threading.current_thread().name
            return real(*args)
        monkeypatch.setattr(wire, name, spy)
    x = random_coords(20_000, seed=5)
    ref.check(rgb_of(post_raw(http, x)), "first", x)
    assert threads == {"query_from_rest": server.thread.name, "rest_answer": server.thread.name}
    r = http.post("/evaluate", params={"material": "first"}, content=x.tobytes(),
                  headers={"Accept": "application/json"})
    assert r.status_code == 200 and len(r.json()["rgb"]) == len(x)
    assert threads["rest_answer"] != server.thread.name

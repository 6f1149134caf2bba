"""The Python client: chunked pipelined requests, masks, async, retries with backoff on 503 and
lost connections, spreading over several URLs, errors, and the command line."""

from __future__ import annotations

import asyncio
import logging
import socket
import subprocess
import sys
import threading

import httpx
import numpy as np
import pytest

from mlvq.clients import AsyncClient, Client, EvaluateError
from mlvq.kernels import make_evaluator
from mlvq.service.config import ServiceConfig
from mlvq.service.server import ServerThread
from mlvq.service.testing import Reference, available_backend, write_material_set
from mlvq.testing import random_coords, random_material_set


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    path, mset = write_material_set(tmp_path_factory.mktemp("client"), seed=5)
    config = ServiceConfig(materials=[str(path)], port=0, grpc_port=-1,
                           backend=available_backend())
    with ServerThread(config) as server:
        yield server, Reference(mset)


def test_sync_client_splits_and_pipelines(served):
    server, ref = served
    x = random_coords(10_001, seed=1)
    before = server.core.stats("first").to_json()["inference_stats"]["success"]["count"]
    with Client(server.url, chunk_rows=1000, concurrency=4) as client:
        ref.check(client.evaluate("first", x), "first", x)
        assert {m["name"] for m in client.materials()} == {"first", "second"}
    after = server.core.stats("first").to_json()["inference_stats"]["success"]["count"]
    assert after - before == 11  # ceil(10001 / 1000) requests


def test_client_vectors_quality_and_mask(served):
    server, ref = served
    x = random_coords(3000, seed=2, layout="vectors")
    mask = np.random.default_rng(1).random(3000) < 0.5
    with Client(server.url, chunk_rows=512) as client:
        got = client.evaluate("second", x, layout="vectors", quality="full", mask=mask)
    assert np.all(got[~mask] == 0)
    ref.check(got[mask], "second", x[mask], layout="vectors", quality="full")


def test_async_client(served):
    server, ref = served
    xs = [random_coords(n, seed=n) for n in (1, 900, 4000)]

    async def run():
        async with AsyncClient(server.url, chunk_rows=1024, concurrency=3) as client:
            return await asyncio.gather(*(client.evaluate("first", x) for x in xs))
    for x, got in zip(xs, asyncio.run(run())):
        ref.check(got, "first", x)


def test_auto_with_a_budget_and_the_preset_used(served):
    """quality=auto takes max_error; with_quality names the preset the server decoded with."""
    server, ref = served
    x = random_coords(2500, seed=3)
    with Client(server.url, chunk_rows=1000) as client:
        got, used = client.evaluate("first", x, quality="auto", max_error=0.0, with_quality=True)
        assert used == "full"  # no preset but full is within a zero budget
        ref.check(got, "first", x, quality="full")
        _, used = client.evaluate("first", x, quality="standard", with_quality=True)
        assert used == "standard"
        with pytest.raises(EvaluateError, match="max_error applies to quality 'auto' only"):
            client.evaluate("first", x, quality="fast", max_error=0.1)

    async def run():
        async with AsyncClient(server.url, chunk_rows=1000) as client:
            return await client.evaluate("first", x, quality="auto", max_error=1e9,
                                         with_quality=True)
    _, fastest = asyncio.run(run())
    assert fastest == server.core.registry.lookup("first")[1].calibration.resolve(1e9)


def test_client_errors_are_not_retried(served):
    server, _ = served
    with Client(server.url, retries=3) as client:
        with pytest.raises(EvaluateError, match="unknown material 'ghost'") as info:
            client.evaluate("ghost", random_coords(5))
        assert info.value.status == 404
        bad = random_coords(5)
        bad[3, 2] = np.nan
        with pytest.raises(EvaluateError, match="row 3"):
            client.evaluate("first", bad)
        with pytest.raises(ValueError, match=r"\[N, 6\]"):
            client.evaluate("first", np.zeros((3, 4), np.float32))


# -- retries and several servers, against a scripted transport -----------------------------------

def farm_evaluator():
    """What the fake servers below answer with: the NumPy reference on a random material set."""
    return make_evaluator(random_material_set(3), "numpy", dtype=np.float32)


class Scripted:
    """A fake farm of servers: per host, a list of failures to give before answering."""

    def __init__(self, failures: dict[str, list[str]]):
        self.ev = farm_evaluator()
        self.failures = {h: list(f) for h, f in failures.items()}
        self.hits: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, request: httpx.Request) -> httpx.Response:
        host = request.url.host
        with self.lock:
            self.hits.append(host)
            todo = self.failures.get(host, [])
            failure = todo.pop(0) if todo else None
        if failure == "down" or failure == "always":
            if failure == "always":
                self.failures[host].insert(0, "always")
            raise httpx.ConnectError("connection refused", request=request)
        if failure == "busy":
            return httpx.Response(503, headers={"Retry-After": "0"},
                                  json={"error": "the device queue is full"})
        x = np.frombuffer(request.content, np.float32).reshape(-1, 6)
        rgb = self.ev.evaluate(request.url.params["material"], x)
        return httpx.Response(200, content=rgb.tobytes())

    def reference(self, x: np.ndarray) -> np.ndarray:
        return self.ev.evaluate("first", x)


def test_retries_on_503_and_connection_loss():
    farm = Scripted({"a": ["busy", "down", "busy"]})
    x = random_coords(100, seed=3)
    with Client("http://a", transport=httpx.MockTransport(farm), backoff_s=0.001) as client:
        np.testing.assert_array_equal(client.evaluate("first", x), farm.reference(x))
    assert farm.hits == ["a"] * 4


def test_gives_up_after_the_retries_and_says_so(caplog):
    """Each retry is a warning (shown by the default log level), and the final error says how
    many attempts were made over how long."""
    caplog.set_level(logging.WARNING, logger="mlvq.clients.client")
    farm = Scripted({"a": ["always"]})
    with Client("http://a", transport=httpx.MockTransport(farm), retries=2,
                backoff_s=0.001) as client:
        with pytest.raises(EvaluateError, match=r"connection refused.*gave up after 3 attempts "
                                                r"over \d+\.\d s"):
            client.evaluate("first", random_coords(3))
    assert len(farm.hits) == 3
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2 and warnings[0].startswith("attempt 1 of 3 failed, retrying 3 rows")


def test_spreads_over_servers_and_fails_over():
    farm = Scripted({"b": ["always"]})
    x = random_coords(4000, seed=4)
    urls = ["http://a", "http://b", "http://c"]
    with Client(urls, transport=httpx.MockTransport(farm), chunk_rows=500,
                backoff_s=0.001) as client:
        np.testing.assert_array_equal(client.evaluate("first", x), farm.reference(x))
    served = [h for h in farm.hits if h != "b"]
    assert len(served) == 8 and set(served) == {"a", "c"}
    assert "b" in farm.hits  # tried, and every chunk it refused went to the next server


def test_async_client_retries():
    farm = Scripted({"a": ["busy", "down"]})
    x = random_coords(50, seed=5)

    async def run():
        async with AsyncClient("http://a", transport=httpx.MockTransport(farm),
                               backoff_s=0.001) as client:
            return await client.evaluate("first", x)
    np.testing.assert_array_equal(asyncio.run(run()), farm.reference(x))


class CutAfterHeader:
    """A loopback HTTP server whose first answer is cut after its header: what a client behind
    nginx sees when a replica dies between sending its header and its body (nginx has passed
    the header on, so it cannot move the request). Later answers are whole."""

    def __init__(self):
        self.ev = farm_evaluator()
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.listener.getsockname()[1]}"
        self.requests = 0
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:  # closed
                return
            with conn, conn.makefile("rb") as stream:
                while (answer := self._answer(stream)) is not None:
                    conn.sendall(answer)
                    if self.requests == 1:
                        break  # the header is out, the body never comes

    def _answer(self, stream) -> bytes | None:
        head = {}
        if not (line := stream.readline()):
            return None
        target = line.split()[1].decode()
        while (line := stream.readline()) not in (b"\r\n", b""):
            name, _, value = line.decode().partition(":")
            head[name.strip().lower()] = value.strip()
        body = stream.read(int(head["content-length"]))
        self.requests += 1
        material = httpx.URL(target).params["material"]
        rgb = self.ev.evaluate(material, np.frombuffer(body, np.float32).reshape(-1, 6)).tobytes()
        header = (f"HTTP/1.1 200 OK\r\ncontent-type: application/octet-stream\r\n"
                  f"content-length: {len(rgb)}\r\n\r\n").encode()
        return header if self.requests == 1 else header + rgb

    def close(self) -> None:
        self.listener.close()


@pytest.mark.parametrize("kind", ["sync", "async"])
def test_an_answer_cut_after_its_header_is_retried(kind):
    """httpx raises RemoteProtocolError when the connection closes before the body: the client
    counts it as a lost connection and sends the chunk again."""
    server = CutAfterHeader()
    x = random_coords(2048, seed=8)
    try:
        if kind == "sync":
            with Client(server.url, backoff_s=0.001) as client:
                got = client.evaluate("first", x)
        else:
            async def run():
                async with AsyncClient(server.url, backoff_s=0.001) as client:
                    return await client.evaluate("first", x)
            got = asyncio.run(run())
    finally:
        server.close()
    np.testing.assert_array_equal(got, server.ev.evaluate("first", x))
    assert server.requests == 2


def test_command_line(served, tmp_path):
    server, ref = served
    x = random_coords(2500, seed=6)
    np.save(tmp_path / "in.npy", x)
    proc = subprocess.run([sys.executable, "-m", "mlvq.clients", "--url", server.url,
                           "--material", "first", "--coords", str(tmp_path / "in.npy"),
                           "--out", str(tmp_path / "out.npy"), "--chunk-rows", "1000"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    ref.check(np.load(tmp_path / "out.npy"), "first", x)
    proc = subprocess.run([sys.executable, "-m", "mlvq.clients", "--url", server.url,
                           "--material", "first", "--coords", str(tmp_path / "in.npy"),
                           "--out", str(tmp_path / "out.npy"), "--quality", "auto",
                           "--max-error", "0"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "quality full)" in proc.stderr, proc.stderr
    proc = subprocess.run([sys.executable, "-m", "mlvq.clients", "--url", server.url,
                           "--material", "ghost", "--coords", str(tmp_path / "in.npy"),
                           "--out", str(tmp_path / "out.npy")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "unknown material 'ghost'" in proc.stderr


def test_odd_error_bodies_and_retry_after():
    """A proxy's error body that is JSON but not an object, and a Retry-After that is negative
    or not a number: the client raised AttributeError / ValueError from time.sleep instead of
    an EvaluateError or a retry."""
    answers = [httpx.Response(503, headers={"Retry-After": "-3"}, json=["busy"]),
               httpx.Response(503, headers={"Retry-After": "nan"}, text="busy"),
               httpx.Response(502, json="bad gateway")]

    def farm(request: httpx.Request) -> httpx.Response:
        return answers.pop(0)
    with Client("http://a", transport=httpx.MockTransport(farm), retries=2,
                backoff_s=0.001) as client:
        with pytest.raises(EvaluateError, match="HTTP 502: \"bad gateway\"") as info:
            client.evaluate("first", random_coords(3))
    assert info.value.status == 502 and not answers


def test_command_line_errors_are_one_line(tmp_path, capsys):
    """`mlvq client` to no server, and with coordinates that are not a .npy file."""
    from mlvq.cli import main
    from mlvq.service.testing import free_port
    np.save(tmp_path / "in.npy", random_coords(10))
    (tmp_path / "in.txt").write_text("0 0 0 0 0 0\n")
    url = f"http://127.0.0.1:{free_port()}"
    for coords, message in (("in.npy", f"{url}/evaluate: ConnectError"),
                            ("in.txt", f"{tmp_path / 'in.txt'}: not a .npy file")):
        assert main(["client", "--url", url, "--material", "first", "--coords",
                     str(tmp_path / coords), "--out", str(tmp_path / "out.npy"),
                     "--retries", "0"]) == 1
        err = capsys.readouterr().err
        assert err.startswith("mlvq client: error: ") and message in err and err.count("\n") == 1, err

"""`mlvq serve` as a real process (uvicorn) on loopback: start, talk HTTP and gRPC, stop; and
the packaged default material when no --material is given."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from importlib import resources

import httpx
import numpy as np
import pytest

from mlvq.clients import Client
from mlvq.service.testing import Reference, available_backend, free_port, write_material_set
from mlvq.testing import random_coords

pytestmark = pytest.mark.slow


def start(args: list[str], env: dict[str, str] | None = None) -> tuple[subprocess.Popen, int, int]:
    """Start `mlvq serve` on free ports (retrying if a port was taken meanwhile)."""
    for _ in range(3):
        port, grpc_port = free_port(), free_port()
        proc = subprocess.Popen([sys.executable, "-m", "mlvq", "serve", *args, "--port", str(port),
                                 "--grpc-port", str(grpc_port)],
                                env={**os.environ, **(env or {})}, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)  # its own group, as a terminal's job
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=1).status_code == 200:
                    return proc, port, grpc_port
            except httpx.TransportError:
                time.sleep(0.1)
        output = stop(proc)
        if "address already in use" not in output.lower():
            raise AssertionError(f"mlvq serve did not become ready:\n{output}")
    raise AssertionError("no free port pair after 3 tries")


def stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.stdout.read() if proc.stdout else ""


def test_serve_process_end_to_end(tmp_path):
    path, mset = write_material_set(tmp_path)
    proc, port, grpc_port = start(["--material", str(path)],
                                  {"MLVQ_BACKEND": available_backend(), "MLVQ_LOG_FORMAT": "json"})
    try:
        url = f"http://127.0.0.1:{port}"
        ref = Reference(mset)
        x = random_coords(3000, seed=1)
        r = httpx.post(url + "/evaluate?material=first", content=x.tobytes(), timeout=30)
        ref.check(np.frombuffer(r.content, np.float32).reshape(-1, 3), "first", x)
        with Client(url, chunk_rows=700) as client:
            ref.check(client.evaluate("second", x), "second", x)
        import tritonclient.grpc as tgrpc
        grpc_client = tgrpc.InferenceServerClient(f"127.0.0.1:{grpc_port}")
        inp = tgrpc.InferInput("COORDS", list(x.shape), "FP32")
        inp.set_data_from_numpy(x)
        ref.check(grpc_client.infer("first", [inp]).as_numpy("RGB"), "first", x)
        grpc_client.close()
        assert "mlvq_dispatches_total" in httpx.get(url + "/metrics").text
    finally:
        output = stop(proc)
    assert proc.returncode == 0, output
    assert '"logger": "mlvq.service.core"' in output  # structured (JSON) logs


def test_serve_without_material_uses_the_packaged_default():
    default = resources.files("mlvq") / "data" / "default.mlvq"
    if not default.is_file():
        proc = subprocess.run([sys.executable, "-m", "mlvq", "serve", "--port", str(free_port()),
                               "--grpc-port", "-1"], capture_output=True, text=True, timeout=60)
        assert proc.returncode != 0
        assert "default.mlvq is missing" in proc.stdout + proc.stderr
        pytest.skip("mlvq/data/default.mlvq is not built yet; checked the clear error instead")
    proc, port, _ = start([], {"MLVQ_BACKEND": available_backend()})
    try:
        materials = httpx.get(f"http://127.0.0.1:{port}/materials").json()["materials"]
        assert materials and materials[0]["set"] == "default"
        x = random_coords(100)
        r = httpx.post(f"http://127.0.0.1:{port}/evaluate",
                       params={"material": materials[0]["name"]}, content=x.tobytes())
        assert r.status_code == 200 and len(r.content) == 100 * 12
    finally:
        stop(proc)


def test_serve_rejects_a_broken_material_file(tmp_path):
    bad = tmp_path / "broken.mlvq"
    bad.write_bytes(b"not a zip")
    proc = subprocess.run([sys.executable, "-m", "mlvq", "serve", "--material", str(bad),
                           "--port", str(free_port()), "--grpc-port", "-1", "--backend", "numpy"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "broken.mlvq" in proc.stdout + proc.stderr and "ZIP" in proc.stdout + proc.stderr


def test_a_taken_grpc_port_is_refused_in_one_line(tmp_path):
    """A second server on a gRPC port in use exits with one line, as for the HTTP port; it
    used to listen beside the first (SO_REUSEPORT), which then got a share of the calls."""
    path, _ = write_material_set(tmp_path)
    first, _, grpc_port = start(["--material", str(path), "--backend", "numpy"])
    try:
        second = subprocess.run([sys.executable, "-m", "mlvq", "serve", "--backend", "numpy",
                                 "--material", str(path), "--port", str(free_port()),
                                 "--grpc-port", str(grpc_port)],
                                capture_output=True, text=True, timeout=60)
    finally:
        stop(first)
    assert second.returncode == 1
    assert (second.stdout + second.stderr).strip() == \
        f"mlvq serve: error: cannot listen on 127.0.0.1:{grpc_port} (--grpc-port): " \
        "Address already in use"


def test_grpc_does_not_share_a_port_with_another_grpc_server():
    """gRPC's own bind refuses a port that another gRPC server holds with SO_REUSEPORT (the
    case the check before start-up can miss: a port taken while the materials load)."""
    import grpc

    from mlvq.errors import MLVQError
    from mlvq.service.config import ServiceConfig
    from mlvq.service.core import Core
    from mlvq.service.dataplane import DataPlane
    from mlvq.service.grpc_server import start_grpc

    async def run() -> None:
        other = grpc.aio.server()  # gRPC's defaults: SO_REUSEPORT set
        port = other.add_insecure_port("127.0.0.1:0")
        await other.start()
        try:
            config = ServiceConfig(backend="numpy", grpc_port=port)
            with pytest.raises(MLVQError, match=f"cannot listen on 127.0.0.1:{port} "
                                                r"\(--grpc-port\)"):
                await start_grpc(DataPlane(Core(config)))
        finally:
            await other.stop(None)
    asyncio.run(run())


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
@pytest.mark.parametrize("to", ["group", "server"])
def test_a_signal_stops_the_server_quietly(tmp_path, sig, to):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) or SIGTERM (to the
    group, as systemd, or to the server alone, as `docker stop`): a graceful stop with status 0,
    no traceback from the spawned JSON process, no leaked-semaphore warning."""
    path, _ = write_material_set(tmp_path)
    proc, port, _ = start(["--material", str(path), "--backend", "numpy"])
    big = {"material": "first", "coords": random_coords(30_000).tolist()}  # the JSON process
    assert httpx.post(f"http://127.0.0.1:{port}/evaluate", json=big, timeout=60).status_code == 200
    (os.killpg if to == "group" else os.kill)(proc.pid, sig)
    try:
        output = proc.communicate(timeout=30)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError(f"not stopped within 30 s:\n{proc.communicate()[0]}") from None
    assert proc.returncode == 0, output
    assert "Traceback" not in output and "leaked semaphore" not in output, output
    assert "device worker stopped" in output

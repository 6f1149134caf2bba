"""examples/ run as the README documents them, against `mlvq serve` on loopback, with the
project's environment found by examples/env.sh (no activated shell, no system numpy needed)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mlvq.service.config import ServiceConfig
from mlvq.service.server import ServerThread
from mlvq.service.testing import available_backend, free_port

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
BIN = Path(sys.executable).parent
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server():
    config = ServiceConfig(port=0, grpc_port=0, backend=available_backend())
    with ServerThread(config) as s:
        yield s


def run(argv: list[str], timeout: float = 300, **env: str) -> subprocess.CompletedProcess:
    # PATH without the environment's bin: the examples must not need an activated shell
    path = os.pathsep.join(p for p in os.environ.get("PATH", "").split(os.pathsep)
                           if Path(p) != BIN)
    full = {**os.environ, "PATH": path, "PYTHON": sys.executable, "MLVQ": str(BIN / "mlvq"), **env}
    proc = subprocess.run(argv, capture_output=True, text=True, env=full, timeout=timeout,
                          cwd=EXAMPLES.parent)
    assert proc.returncode == 0, f"{argv}: {proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    return proc


def test_curl_sh(server):
    out = run(["bash", "examples/curl.sh"], MLVQ_URL=server.url).stdout
    assert '{"rgb":[[' in out and "(10, 3)" in out  # JSON and .npy answers
    assert '{"error":"body is 25 bytes' in out  # the error example
    assert '"model_name":"default"' in out and '{"ready":true}' in out and "mlvq_" in out


def test_render_node_py(server):
    out = run([sys.executable, "examples/render_node.py", server.url]).stdout
    assert out.startswith("default (1080, 1920, 3) ")


@pytest.mark.parametrize("script, target", [("tritonclient_http.py", "url"),
                                            ("tritonclient_grpc.py", "grpc_target")])
def test_tritonclient(server, script, target):
    address = getattr(server, target).removeprefix("http://")
    out = run([sys.executable, f"examples/{script}", address]).stdout
    assert "COORDS" in out and "[[" in out  # the metadata, then the first RGB rows


@pytest.mark.device  # the script renders with the OpenCL evaluator and serves with it
def test_render_scene_sh(tmp_path):
    # two frames (640 x 480 locally, 800 x 600 through a server): ~25 s alone, far more on a
    # machine shared with other work, hence the generous limit
    run(["bash", "examples/render_scene.sh"], timeout=1200, PORT=str(free_port()),
        OUT=str(tmp_path))
    for name in ("default.exr", "default.png", "scene.json", "service.exr", "service.png"):
        assert (tmp_path / name).stat().st_size > 0, name


def test_a_missing_environment_is_one_clear_line(tmp_path):
    proc = subprocess.run(["bash", "examples/curl.sh"], capture_output=True, text=True,
                          cwd=EXAMPLES.parent, timeout=60,
                          env={**os.environ, "PYTHON": str(tmp_path / "no-python")})
    assert proc.returncode == 1
    assert "run 'bash scripts/setup.sh' first" in proc.stderr and proc.stderr.count("\n") == 1


def test_mitsuba_render_sh(tmp_path):
    pytest.importorskip("mitsuba")
    run(["bash", "examples/mitsuba/render.sh"], timeout=1200, PORT=str(free_port()),
        OUT=str(tmp_path), SPP="2", WIDTH="48", HEIGHT="27")
    import OpenEXR
    images = {}
    for name in ("importance", "cosine", "service"):
        assert (tmp_path / f"{name}.png").stat().st_size > 0, name
        with OpenEXR.File(str(tmp_path / f"{name}.exr")) as f:
            images[name] = np.asarray(next(iter(f.channels().values())).pixels, np.float64)
    # the same samples through the service (importance sampling by its /sample route): the same
    # image up to float32 decoding
    np.testing.assert_allclose(images["service"], images["importance"], rtol=1e-3, atol=1e-4)
    assert images["importance"].mean() == pytest.approx(images["cosine"].mean(), rel=0.2)

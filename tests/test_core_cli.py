"""`mlvq eval`, `mlvq info`, `mlvq devices` and the device choice, driven as a user would."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import assert_matches_reference
from mlvq import DeviceUnavailable
from mlvq.cli import main
from mlvq.kernels import ReferenceEvaluator
from mlvq.kernels import opencl
from mlvq.testing import random_coords, random_material_set, to_vectors


@pytest.fixture(scope="module")
def material_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "set.mlvq"
    random_material_set(5, color_model="yuv").write(path)
    return path


@pytest.mark.parametrize("backend", ["opencl", "numpy"])
@pytest.mark.parametrize("quality", ["standard", "full"])
def test_eval_writes_what_the_reference_computes(material_file, tmp_path, backend, quality):
    coords = random_coords(500, seed=4, below_horizon=0.1)
    np.save(tmp_path / "in.npy", coords)
    rc = main(["eval", str(material_file), "--material", "second", "--coords",
               str(tmp_path / "in.npy"), "--out", str(tmp_path / "out.npy"),
               "--backend", backend, "--quality", quality])
    assert rc == 0
    out = np.load(tmp_path / "out.npy")
    assert out.dtype == np.float32 and out.shape == (500, 3)
    from mlvq.materialset import MaterialSet
    want = ReferenceEvaluator(MaterialSet.read(material_file)).evaluate("second", coords, quality)
    assert_matches_reference(out, want, f"eval/{backend}/{quality}")


def test_eval_vectors_layout(material_file, tmp_path):
    coords = random_coords(100, seed=6)
    np.save(tmp_path / "in.npy", to_vectors(coords))
    assert main(["eval", str(material_file), "--material", "first", "--coords",
                 str(tmp_path / "in.npy"), "--out", str(tmp_path / "v.npy"), "--layout", "vectors"]) == 0
    np.save(tmp_path / "in.npy", coords)
    assert main(["eval", str(material_file), "--material", "first", "--coords",
                 str(tmp_path / "in.npy"), "--out", str(tmp_path / "a.npy")]) == 0
    assert_matches_reference(np.load(tmp_path / "v.npy"), np.load(tmp_path / "a.npy").astype(np.float64))


@pytest.mark.parametrize("problem, args, message", [
    ("unknown material", ["--material", "nope"], "unknown material 'nope'"),
    ("wrong width", ["--material", "first", "--layout", "vectors"], "expected a float array [N, 8]"),
])
def test_eval_errors_are_one_clear_line(material_file, tmp_path, capsys, problem, args, message):
    np.save(tmp_path / "in.npy", random_coords(3))
    rc = main(["eval", str(material_file), "--coords", str(tmp_path / "in.npy"),
               "--out", str(tmp_path / "out.npy"), *args])
    assert rc == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "out.npy").exists()


def test_eval_rejects_a_broken_file(tmp_path, capsys):
    bad = tmp_path / "bad.mlvq"
    bad.write_bytes(b"not a zip")
    np.save(tmp_path / "in.npy", random_coords(3))
    rc = main(["eval", str(bad), "--material", "x", "--coords", str(tmp_path / "in.npy"),
               "--out", str(tmp_path / "out.npy")])
    assert rc == 1 and "not a readable ZIP archive" in capsys.readouterr().err


def test_info_text_and_json(material_file, capsys):
    assert main(["info", str(material_file)]) == 0
    text = capsys.readouterr().out
    assert "colour model yuv" in text and "material second: 7 x 9 texels" in text and "1:" in text
    assert main(["info", "--json", str(material_file)]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["bytes"] == sum(data["bytes_per_level"].values())
    assert data["reads_per_evaluation"]["standard"] == {"index": 47, "float": 63}
    assert data["rows"]["p4_index"] == 20


def test_console_script_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "mlvq", "--help"], capture_output=True, text=True,
                         check=True).stdout
    for command in ("eval", "info", "devices", "bench"):
        assert command in out


def test_devices_lists_the_cpu_device(capsys):
    assert main(["devices"]) == 0
    assert "0: " in capsys.readouterr().out


def test_device_choice_by_index_and_name():
    name, _ = opencl.list_devices()[0]
    assert opencl.Device(0).name == name
    assert opencl.Device(name.split(": ")[1][:6]).name == name
    with pytest.raises(DeviceUnavailable, match="index 99 out of range"):
        opencl.Device(99)
    with pytest.raises(DeviceUnavailable, match="no OpenCL device matches 'no-such-gpu'"):
        opencl.Device("no-such-gpu")


def test_no_opencl_platform_is_a_clear_error(monkeypatch):
    import pyopencl as cl

    def no_platforms():
        raise cl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")

    monkeypatch.setattr(cl, "get_platforms", no_platforms)
    with pytest.raises(DeviceUnavailable, match="no OpenCL platform found.*pocl"):
        opencl.OpenCLEvaluator(random_material_set(1))


def test_device_from_the_environment(monkeypatch):
    name, _ = opencl.list_devices()[0]
    monkeypatch.setenv("PYOPENCL_CTX", "0")
    assert opencl.Device().name == name
    monkeypatch.delenv("PYOPENCL_CTX")
    monkeypatch.setenv("MLVQ_DEVICE", "no-such-gpu")
    with pytest.raises(DeviceUnavailable, match="no-such-gpu"):
        opencl.Device()


def test_a_subcommand_whose_extra_is_missing_says_which_to_install(monkeypatch, capsys):
    import builtins
    real_import = builtins.__import__

    def no_uvicorn(name, *args, **kwargs):
        if name == "uvicorn" or name.startswith("uvicorn."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_uvicorn)
    monkeypatch.delitem(sys.modules, "mlvq.service.server", raising=False)
    assert main(["serve", "--port", "1"]) == 1
    err = capsys.readouterr().err
    assert "needs the Python package 'uvicorn'" in err and "mlvq[service]" in err

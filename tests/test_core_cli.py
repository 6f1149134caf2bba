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
from mlvq.kernels import opencl
from mlvq.testing import random_coords, random_material_set


VECTORS = Path(__file__).parent / "contract_vectors"
CASES = {(c["file"], c["material"], c["quality"]): c["expected"]
         for c in json.loads((VECTORS / "index.json").read_text())}
BACKENDS = [pytest.param("opencl", marks=pytest.mark.device), "numpy"]


@pytest.fixture(scope="module")
def material_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "set.mlvq"
    random_material_set(5, color_model="yuv").write(path)
    return path


def unit_vectors(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Section 1's direction of (theta, phi), in float64, written out here on purpose."""
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("quality", ["standard", "full"])
def test_eval_writes_the_independent_decode(tmp_path, backend, quality):
    # The contract vectors were decoded by an implementation outside this project.
    file, material = "yuv-sine.mlvq", "second"
    out = tmp_path / "out.npy"
    rc = main(["eval", str(VECTORS / file), "--material", material, "--coords",
               str(VECTORS / "coords.npy"), "--out", str(out), "--backend", backend,
               "--quality", quality])
    assert rc == 0
    got = np.load(out)
    assert got.dtype == np.float32 and got.shape == (4000, 3)
    assert_matches_reference(got, np.load(VECTORS / CASES[file, material, quality]),
                             f"eval/{backend}/{quality}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_eval_vectors_layout_matches_the_independent_decode(tmp_path, backend):
    """The same directions as unit vectors give the independent decode of the angles rows;
    rows whose view is within 1e-3 of the pole are left out (there the vectors layout means
    phi_v = 0, and the angles rows carry other phi_v)."""
    file, material = "ycbcr-angle.mlvq", "first"
    angles = np.load(VECTORS / "coords.npy").astype(np.float64)
    keep = np.sin(angles[:, 4]) > 1e-3
    vectors = np.concatenate([angles[:, :2], unit_vectors(angles[:, 2], angles[:, 3]),
                              unit_vectors(angles[:, 4], angles[:, 5])], 1)[keep]
    np.save(tmp_path / "in.npy", vectors.astype(np.float32))
    assert main(["eval", str(VECTORS / file), "--material", material, "--coords",
                 str(tmp_path / "in.npy"), "--out", str(tmp_path / "v.npy"), "--layout", "vectors",
                 "--backend", backend]) == 0
    want = np.load(VECTORS / CASES[file, material, "standard"])[keep]
    assert_matches_reference(np.load(tmp_path / "v.npy"), want, f"vectors/{backend}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_eval_of_a_constant_material_is_its_hand_computed_colour(tmp_path, backend):
    """Every scale 1, every P1 value Y = 0.25 and every C entry (Cb, Cr) = (0.1, -0.05): the decode
    is the ycbcr colour of section 4 times rgb_scale, for any visible row, 0 below the horizon."""
    mset = random_material_set(3)
    for name in ("p4_scale", "p3_scale", "p2_scale"):
        getattr(mset, name)[:] = 1
    mset.p1[:] = 0.25
    mset.c[:] = (0.1, -0.05)
    mat = mset.materials["first"]
    mat.p6_scale[:] = 1
    mat.rgb_scale = 2.0
    mset.color_model = "ycbcr"
    mset.write(tmp_path / "flat.mlvq")
    coords = random_coords(300, seed=9, below_horizon=0.2)
    np.save(tmp_path / "in.npy", coords)
    assert main(["eval", str(tmp_path / "flat.mlvq"), "--material", "first", "--coords",
                 str(tmp_path / "in.npy"), "--out", str(tmp_path / "out.npy"),
                 "--backend", backend, "--quality", "full"]) == 0
    y, cb, cr = 0.25, 0.1, -0.05
    colour = 2.0 * np.array([y + 1.402 * cr, y - 0.344136 * cb - 0.714136 * cr, y + 1.772 * cb])
    below = (coords[:, [2, 4]] > np.pi / 2 + 1e-6).any(axis=1)
    want = np.where(below[:, None], 0.0, colour)
    np.testing.assert_allclose(np.load(tmp_path / "out.npy"), want, rtol=1e-6, atol=1e-7)


def test_eval_names_a_coords_file_that_is_not_npy(material_file, tmp_path, capsys):
    (tmp_path / "in.csv").write_text("0.5,0.5,0.1,0.2,0.3,0.4\n")
    np.savez(tmp_path / "in.npz", coords=random_coords(3))
    for path, what in ((tmp_path / "in.csv", "no \\x93NUMPY magic"),
                       (tmp_path / "in.npz", "a ZIP archive such as .npz")):
        rc = main(["eval", str(material_file), "--material", "first", "--coords", str(path),
                   "--out", str(tmp_path / "out.npy")])
        err = capsys.readouterr().err
        assert rc == 1 and f"{path}: not a .npy file ({what})" in err, err
        assert "Traceback" not in err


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
    assert rc == 1 and "bad.mlvq: not an .mlvq file (not a ZIP archive" in capsys.readouterr().err


def test_info_text_and_json(material_file, capsys):
    assert main(["info", str(material_file)]) == 0
    text = capsys.readouterr().out
    assert "colour model yuv" in text and "material second: 7 x 9 texels" in text and "1:" in text
    assert main(["info", "--json", str(material_file)]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["bytes"] == sum(data["bytes_per_level"].values())
    assert data["reads_per_evaluation"]["standard"] == {"index": 47, "float": 63}
    assert data["rows"]["p4_index"] == 20


def test_info_without_a_file_describes_the_embedded_default(capsys):
    """What `mlvq serve` serves with no --material, described without finding its path."""
    from mlvq.materialset import default_material_path

    path = default_material_path()
    assert main(["info"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"the embedded default material ({path}): colour model ")
    assert main(["info", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["materials"][0]["name"] == "default"


def test_console_script_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "mlvq", "--help"], capture_output=True, text=True,
                         check=True).stdout
    for command in ("eval", "info", "devices", "bench"):
        assert command in out


@pytest.mark.device
def test_devices_lists_the_cpu_device(capsys):
    assert main(["devices"]) == 0
    assert "0: " in capsys.readouterr().out


@pytest.mark.device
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


@pytest.mark.device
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

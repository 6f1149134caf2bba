"""`mlvq bench scene` (Egert and Havran's sphere frame) and `bench accuracy`'s stability table:
the frame's geometry against the paper's Table 2, the image error, and small end-to-end runs
(their times are not asserted: speed is measured by `mlvq bench`, not in timed tests)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mlvq.bench import accuracy, scene
from mlvq.cli import main
from mlvq.clients.render import trace
from mlvq.clients.scene import DISC_OF_HEIGHT
from mlvq.kernels import PRESETS, ReferenceEvaluator
from mlvq.kernels.calibration import QUALITIES
from mlvq.kernels.opencl import OpenCLEvaluator
from mlvq.testing import hard_coords, random_material_set


@pytest.mark.parametrize("k", range(3))
def test_sphere_counts_match_the_papers_table_2(k):
    (w, h), want = scene.RESOLUTIONS[k], scene.PAPER["evaluations"][k]
    frame = scene.make_frame(w, h, "m", (32, 32))
    assert abs(frame.evaluations / want - 1) < 0.005, (frame.evaluations, want)
    assert abs(frame.coverage - scene.PAPER["coverage"][k]) < 0.005
    # the disc of radius 0.4315 h: the count is its area to within the pixel grid's rounding
    assert abs(frame.evaluations / (math.pi * (DISC_OF_HEIGHT / 2 * h) ** 2) - 1) < 0.002
    # rows are the frame's: unit directions, the viewer above the horizon everywhere
    wv = frame.coords[:, 5:8]
    assert np.allclose(np.linalg.norm(wv, axis=1), 1, atol=1e-6) and (wv[:, 2] > -1e-6).all()
    assert 0.9 * frame.evaluations < frame.lit <= frame.evaluations


@pytest.mark.parametrize("tiling", [512, 4096])
def test_tiling_sets_the_texture_footprint(tiling):
    """Table 5's frames touch tiling^2 texels: the visible uv range times the texel count."""
    texels = (256, 128)
    uv = trace(scene.sphere_scene(400, 300, "m", texels, tiling)).surf.uv
    extent = (uv.max(axis=0) - uv.min(axis=0)) * texels
    # pixel centres stop short of the silhouette, where uv changes fastest: a few % under
    assert ((extent <= tiling * (1 + 1e-9)) & (extent > 0.95 * tiling)).all(), extent


def test_image_errors():
    frame = scene.make_frame(64, 48, "m", (8, 8))
    rng = np.random.default_rng(0)
    exact = rng.uniform(0.1, 0.9, (frame.evaluations, 3))
    same = scene.image_errors(exact.astype(np.float32), exact, frame)
    assert same["delta_e_mean"] < 1e-3 and (same["psnr_db"] is None or same["psnr_db"] > 50)
    off = scene.image_errors((exact * 1.2).astype(np.float32), exact, frame)
    worse = scene.image_errors((exact * 1.5).astype(np.float32), exact, frame)
    assert 10 < worse["psnr_db"] < off["psnr_db"] < 40
    assert 0 < off["delta_e_mean"] < worse["delta_e_mean"] <= worse["delta_e_p99"]


def test_pareto_front():
    def point(name, ms, de):
        return {"preset": name, "ms": {"library": ms}, "delta_e_mean": de}
    pts = [point("a", 1, 5), point("b", 2, 1), point("c", 3, 2), point("d", 4, 0)]
    assert [p["preset"] for p in scene.pareto(pts)] == ["a", "b", "d"]


@pytest.mark.device
@pytest.mark.slow
def test_scene_benchmark_small(tmp_path, capsys):
    out, png = tmp_path / "scene.json", tmp_path / "scene.png"
    assert main(["bench", "scene", "--materials", "default", "--resolutions", "96x72,128x72",
                 "--presets", "standard,full,fast,half,auto", "--tilings", "512,2048",
                 "--repeats", "1", "--json", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    result = json.loads(out.read_text())
    assert {"device", "machine", "material", "frames", "paper"} <= set(result)
    main_frames = [f for f in result["frames"] if f["case"] == "frame"]
    tiled = [f for f in result["frames"] if f["case"] == "tiling"]
    assert {(tuple(f["resolution"]), f["preset"]) for f in main_frames} == {
        (r, q) for r in ((96, 72), (128, 72)) for q in QUALITIES}
    assert [(f["resolution"], f["tiling"]) for f in tiled] == [([128, 72], 512), ([128, 72], 2048)]
    for f in main_frames:
        assert set(f["ms"]) == set(scene.PATHS)
        for path, ms in f["ms"].items():
            why = result["unavailable"].get(path) or f["notes"].get(path)
            if why:
                assert ms is None and why in text  # the reason is printed
            else:
                assert ms > 0, (path, f)
        assert f["evaluations"] > 0 and 0 < f["coverage"] < 1
    by = {(tuple(f["resolution"]), f["preset"]): f for f in main_frames}
    for (res, preset), f in by.items():
        assert f["delta_e_mean"] >= by[res, "full"]["delta_e_mean"]
        # auto decodes with one of the presets: the same image, so the same error
        assert f["decoded_with"] in PRESETS
        assert f["delta_e_mean"] == by[res, f["decoded_with"]]["delta_e_mean"]
    assert all(by[res, "full"]["delta_e_mean"] < 0.01 for res, _ in by)
    assert all(f["ms"]["reference"] is None and f["ms"]["kernel"] > 0 for f in tiled)
    assert "Table 2" in text and "Table 5" in text and "Pareto" in text and "GTX 560 Ti" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_scene_benchmark_rejects_bad_options(capsys):
    assert main(["bench", "scene", "--presets", "best"]) == 1
    assert "unknown quality 'best'" in capsys.readouterr().err
    assert main(["bench", "scene", "--paths", "kernel,carrier-pigeon"]) == 1
    assert "unknown path 'carrier-pigeon'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bench", "scene", "--resolutions", "800by600"])
    assert "expected WIDTHxHEIGHT" in capsys.readouterr().err


@pytest.mark.device
def test_stability_table_covers_every_hard_class(capsys):
    mset = random_material_set(4, materials={"m": (8, 6)})
    rows = accuracy.stability(OpenCLEvaluator(mset), ReferenceEvaluator(mset), 64)
    classes = hard_coords(mset.grid, 8, 6, n=4)
    assert {(r["class"], r["preset"], r["layout"]) for r in rows} == {
        (c, p, l) for c in classes for p in PRESETS for l in ("angles", "vectors")}
    for r in rows:
        assert r["validity_mismatch"] == 0 and r["nonfinite_where_finite"] == 0, r
        # the kernel contract (conftest.assert_matches_reference) holds on every hard class
        assert r["rel_rmse"] <= 1e-5 and r["p99_row_over_max"] <= r["max_row_over_max"] <= 1e-4, r
    lines = capsys.readouterr().out.splitlines()  # printed as measured: a line per class
    assert "half vec" in lines[1] and lines[-1].startswith("worst of any class")
    assert [line[:42].rstrip() for line in lines[3:-1]] == [c[:42] for c in classes]

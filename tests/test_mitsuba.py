"""The Mitsuba 3 plugin `mlvq` (clients/mitsuba.py): registration, the meaning of eval in
Mitsuba's frame, Mitsuba's own chi-square test of its sampling, a Lambertian tree against
Mitsuba's `diffuse`, and one batch per call in the vectorized variant."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")
mm = pytest.importorskip("mlvq.clients.mitsuba")
from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain  # noqa: E402
from test_btfbase import REAL, real_folders, write_folder  # noqa: E402,F401 (a fixture)

from mlvq.cli import main  # noqa: E402
from mlvq.kernels import make_evaluator  # noqa: E402
from mlvq.kernels.reference import ReferenceEvaluator  # noqa: E402
from mlvq.materialset import Grid, MaterialSet, default_material_path  # noqa: E402
from mlvq.service.testing import available_backend  # noqa: E402
from mlvq.testing import analytic_material_set, random_material_set  # noqa: E402

VECTORIZED = "llvm_ad_rgb"
RHO = 0.6


def llvm_works() -> bool:
    try:
        mm.use_variant(VECTORIZED)
        return True
    except mm.MitsubaSetupError:
        return False


needs_llvm = pytest.mark.skipif(not llvm_works(), reason="Mitsuba's llvm_ad_rgb has no LLVM >= 16 "
                                "here (apt-get install libllvm19)")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mitsuba")
    out = {}
    for spacing in ("angle", "sine"):
        out[spacing] = folder / f"random-{spacing}.mlvq"
        random_material_set(4, grid=Grid(4, 5, 9, 9, spacing),
                            materials={"first": (4, 3)}).write(out[spacing])
    out["lambertian"] = folder / "lambertian.mlvq"
    analytic_material_set(lambda tv, a, b: RHO / np.pi * np.cos(a) * np.cos(b),
                          Grid(1, 5, 33, 33)).write(out["lambertian"])
    # sine_nodes, Hermite luminance along beta, sRGB output and azimuth_sign -1 (material "mat")
    out["btfbase"] = write_folder(folder / "coded", code_btf=True, n_beta=9)
    return out


def sphere_scene(bsdf: dict, res: int = 24, spp: int = 16, depth: int = 3) -> dict:
    """A sphere on a diffuse floor under a point light and a constant sky, so both the light
    sampling (eval) and the BSDF sampling (sample) paths carry light."""
    t = mi.ScalarTransform4f()
    return {"type": "scene", "integrator": {"type": "path", "max_depth": depth},
            "sensor": {"type": "perspective", "fov": 40,
                       "to_world": t.look_at(origin=[0, -3, 2], target=[0, 0, 0], up=[0, 0, 1]),
                       "film": {"type": "hdrfilm", "width": res, "height": res,
                                "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent", "sample_count": spp}},
            "sphere": {"type": "sphere", "bsdf": bsdf},
            "floor": {"type": "rectangle", "to_world": t.translate([0, 0, -1]).scale(3),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}},
            "light": {"type": "point", "position": [2, -2, 3],
                      "intensity": {"type": "rgb", "value": 20}},
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.3}}}


def render(bsdf: dict, **kw) -> np.ndarray:
    return np.asarray(mi.render(mi.load_dict(sphere_scene(bsdf, **kw)), seed=3), np.float64)


def local(path, **params) -> dict:
    return {"type": "mlvq", "filename": str(path), **params}


# -- registration and parameters ---------------------------------------------------------------

@needs_llvm
def test_registers_per_variant_and_describes_itself(files):
    mm.use_variant("scalar_rgb")
    bsdf = mi.load_dict(local(files["angle"], quality="full", uv_scale=2))
    assert "material='first'" in str(bsdf) and "quality='full'" in str(bsdf)
    mm.use_variant(VECTORIZED)
    bsdf = mi.load_dict(local(files["angle"], sampling="cosine"))
    assert "sampling='cosine'" in str(bsdf)
    import drjit as dr
    assert not dr.flag(dr.JitFlag.SymbolicLoops) and not dr.flag(dr.JitFlag.SymbolicCalls)


@needs_llvm
@pytest.mark.parametrize("params, message", [
    ({}, "exactly one of 'filename'"),
    ({"several": True}, "has several materials: name one with 'material'"),
    ({"material": "nope"}, "material 'nope' is not in"),
    ({"sampling": "uniform"}, "sampling 'uniform' is not one of"),
    ({"backend": "cuda"}, "backend 'cuda'"),
])
def test_bad_parameters_name_what_is_wrong(files, params, message):
    mm.use_variant(VECTORIZED)
    spec = {"type": "mlvq", **params}
    if params.pop("several", False):
        spec = {"type": "mlvq", "filename": str(default_material_path())}
    elif params:
        spec["filename"] = str(files["angle"])
    with pytest.raises(Exception, match=message):
        mi.load_dict(spec)


def test_a_missing_llvm_is_one_line_naming_the_fix(tmp_path):
    code = ("import mlvq.clients.mitsuba as m\n"
            "try:\n    m.use_variant('llvm_ad_rgb')\n"
            "except m.MitsubaSetupError as e:\n    print('ERROR', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={"DRJIT_LIBLLVM_PATH": str(tmp_path / "libLLVM.so"),
                              "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}, timeout=120)
    lines = [line for line in out.stdout.splitlines() if line.startswith("ERROR")]
    assert len(lines) == 1 and "apt-get install libllvm19" in lines[0], out


# -- the meaning of eval -----------------------------------------------------------------------

@needs_llvm
@pytest.mark.parametrize("variant", ["scalar_rgb", VECTORIZED])
def test_eval_is_the_library_value_in_mitsubas_frame(files, variant):
    mm.use_variant(variant)
    scale = 3.0
    bsdf = mi.load_dict(local(files["angle"], uv_scale=scale))
    ref = make_evaluator(MaterialSet.read(files["angle"]), "numpy")
    rng = np.random.default_rng(0)
    n = 1 if variant == "scalar_rgb" else 64
    wi = rng.normal(size=(n, 3)); wi[:, 2] = np.abs(wi[:, 2]) + 0.05
    wo = rng.normal(size=(n, 3)); wo[:, 2] = np.abs(wo[:, 2]) + 0.05
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    uv = rng.uniform(0, 1, (n, 2))
    wo[-1, 2] *= -1 if n > 1 else 1  # one light below the horizon
    si = mi.SurfaceInteraction3f()
    si.wi = mm.to_drjit(mi.Vector3f, wi)
    si.uv = mm.to_drjit(mi.Point2f, uv)
    ctx = mi.BSDFContext()
    got = mm.rows_of(bsdf.eval(ctx, si, mm.to_drjit(mi.Vector3f, wo)), 3, n)
    want = ref.evaluate("first", np.concatenate([uv * scale, wo, wi], 1), layout="vectors")
    want[wo[:, 2] <= 0] = 0
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-7)
    value, pdf = bsdf.eval_pdf(ctx, si, mm.to_drjit(mi.Vector3f, wo))
    np.testing.assert_allclose(mm.rows_of(value, 3, n), want, rtol=2e-5, atol=1e-7)
    want_pdf = ref.pdf("first", np.concatenate([uv * scale, wo, wi], 1), layout="vectors")
    np.testing.assert_allclose(mm.rows_of(pdf, 1, n)[:, 0], want_pdf, rtol=2e-5, atol=1e-7)
    si.wi = mm.to_drjit(mi.Vector3f, wi * [1, 1, -1])  # the view below the horizon
    assert not mm.rows_of(bsdf.eval(ctx, si, mm.to_drjit(mi.Vector3f, wo)), 3, n).any()


@needs_llvm
@pytest.mark.parametrize("sampling, backend", [("importance", "numpy"), ("cosine", "numpy"),
                                               ("importance", "opencl")])
def test_sample_weight_is_eval_over_pdf_above_the_horizon(files, sampling, backend):
    if backend == "opencl" and available_backend() != "opencl":
        pytest.skip("no OpenCL device answers here")
    mm.use_variant(VECTORIZED)
    bsdf = mi.load_dict(local(files["sine"], sampling=sampling, backend=backend))
    n = 4000
    rng = np.random.default_rng(1)
    si = mi.SurfaceInteraction3f()
    wi = np.tile(np.asarray([0.4, -0.3, 0.866]) / np.linalg.norm([0.4, -0.3, 0.866]), (n, 1))
    si.wi = mm.to_drjit(mi.Vector3f, wi)
    si.uv = mm.to_drjit(mi.Point2f, rng.uniform(0, 1, (n, 2)))
    ctx = mi.BSDFContext()
    bs, weight = bsdf.sample(ctx, si, mi.Float(rng.uniform(0, 1, n).astype(np.float32)),
                             mm.to_drjit(mi.Point2f, rng.uniform(0, 1, (n, 2))))
    wo = mm.rows_of(bs.wo, 3, n)
    assert (wo[:, 2] > 0).all()
    value, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
    np.testing.assert_allclose(mm.rows_of(bs.pdf, 1, n)[:, 0], mm.rows_of(pdf, 1, n)[:, 0],
                               rtol=1e-4)
    np.testing.assert_allclose(mm.rows_of(weight, 3, n),
                               mm.rows_of(value, 3, n) / mm.rows_of(pdf, 1, n), rtol=1e-4,
                               atol=1e-6)


# -- Mitsuba's chi-square test -----------------------------------------------------------------

def chi2_passes(path, wi, quality: str, sampling: str = "importance",
                material: str = "first") -> ChiSquareTest:
    extra = (f'<string name="filename" value="{path}"/><string name="quality" value="{quality}"/>'
             f'<string name="sampling" value="{sampling}"/>'
             f'<string name="material" value="{material}"/>')
    sample, pdf = BSDFAdapter("mlvq", extra, wi=[float(x) for x in wi / np.linalg.norm(wi)],
                               uv=[0.3, 0.7])
    test = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf,
                         sample_dim=3, sample_count=100_000, res=61)
    assert test.run(), test.messages
    return test


@needs_llvm
@pytest.mark.parametrize("quality", ["standard", "half"])
@pytest.mark.parametrize("spacing", ["angle", "sine"])
def test_chi2_on_random_trees(files, spacing, quality):
    mm.use_variant(VECTORIZED)
    chi2_passes(files[spacing], np.array([0.5, 0.2, 0.7]), quality)


@needs_llvm
@pytest.mark.parametrize("quality", ["standard", "half"])
@pytest.mark.parametrize("material", ["default", "tiles"])
def test_chi2_on_encoder_output(quality, material):
    mm.use_variant(VECTORIZED)
    chi2_passes(default_material_path(), np.array([-0.2, 0.6, 0.5]), quality, material=material)


@needs_llvm
@pytest.mark.parametrize("quality", ["standard", "half"])
def test_chi2_on_a_written_btfbase_folder(files, quality):
    mm.use_variant(VECTORIZED)
    chi2_passes(files["btfbase"], np.array([0.3, -0.5, 0.6]), quality, material="mat")


@needs_llvm
@pytest.mark.parametrize("quality", ["standard", "half"])
@pytest.mark.parametrize("name", REAL)
def test_chi2_on_a_real_btfbase_folder(real_folders, name, quality):
    mm.use_variant(VECTORIZED)
    chi2_passes(real_folders / name, np.array([-0.4, 0.3, 0.7]), quality, material=name)


@needs_llvm
def test_chi2_of_cosine_sampling(files):
    mm.use_variant(VECTORIZED)
    chi2_passes(files["angle"], np.array([0.1, 0.1, 1.0]), "standard", "cosine")


# -- rendering ---------------------------------------------------------------------------------

@needs_llvm
def test_a_lambertian_tree_renders_like_mitsubas_diffuse(files):
    mm.use_variant(VECTORIZED)
    ours = render(local(files["lambertian"]))
    diffuse = render({"type": "diffuse", "reflectance": {"type": "rgb", "value": RHO}})
    assert ours.mean() == pytest.approx(diffuse.mean(), rel=0.01)
    # per pixel: Monte Carlo noise of 16 spp on both sides, no bias
    assert np.abs(ours - diffuse).mean() / diffuse.mean() < 0.05
    darker = render({"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.95 * RHO}})
    assert abs(darker.mean() / diffuse.mean() - 1) > 3 * abs(ours.mean() / diffuse.mean() - 1)


@needs_llvm
@pytest.mark.parametrize("spacing", ["sine", "btfbase"])
def test_the_service_renders_the_local_image_with_importance_sampling(files, spacing):
    """url= samples through /sample and takes eval and pdf from /evaluate?pdf=true: the same
    samples give the same image as the local file decoded by the same backend (the service's
    answers are float32 on the wire, hence the tolerance)."""
    from mlvq.service.config import ServiceConfig
    from mlvq.service.server import ServerThread
    mm.use_variant(VECTORIZED)
    path, material = files[spacing], "mat" if spacing == "btfbase" else "first"
    backend = available_backend()
    config = ServiceConfig(materials=[str(path)], port=0, grpc_port=-1, backend=backend)
    with ServerThread(config) as server:
        remote = render({"type": "mlvq", "url": server.url, "material": material}, res=16,
                        spp=8)
    here = render(local(path, material=material, backend=backend), res=16, spp=8)
    assert here.max() > 0
    np.testing.assert_allclose(remote, here, rtol=1e-3, atol=1e-5 * here.max())


def test_scalar_variant_renders(files):
    mm.use_variant("scalar_rgb")
    ours = render(local(files["lambertian"]), res=6, spp=2)
    assert ours.shape == (6, 6, 3) and np.isfinite(ours).all() and ours.max() > 0


@needs_llvm
def test_one_call_is_one_batch(files, monkeypatch):
    """The wavefront reaches the library whole: the number of decode calls per frame does not
    grow with the number of pixels."""
    mm.use_variant(VECTORIZED)
    calls = []
    evaluate = ReferenceEvaluator.evaluate

    def counted(self, material, coords, *args, **kw):
        calls.append(len(coords))
        return evaluate(self, material, coords, *args, **kw)

    monkeypatch.setattr(ReferenceEvaluator, "evaluate", counted)
    counts = []
    for res in (8, 32):
        calls.clear()
        render(local(files["angle"]), res=res, spp=4, depth=3)
        counts.append(len(calls))
    assert counts[0] == counts[1] <= 12, counts
    assert max(calls) > 32 * 32  # a whole wavefront in one call


# -- mlvq mitsuba ------------------------------------------------------------------------------

SCENE = Path(__file__).resolve().parents[1] / "examples" / "mitsuba" / "sphere.xml"


@needs_llvm
def test_mlvq_mitsuba_renders_the_example_in_passes(tmp_path, capsys):
    out = tmp_path / "s.exr"
    argv = ["mitsuba", str(SCENE), "-o", str(out), "--png", str(tmp_path / "s.png"),
            "--spp", "3", "--pass-spp", "2", "-D", "width=16", "-D", "height=9"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "pass 1 of 2 (2 of 3 spp)" in err and "pass 2 of 2 (3 of 3 spp)" in err
    image = np.asarray(mi.Bitmap(str(out)))
    assert image.shape == (9, 16, 3) and np.isfinite(image).all() and image.max() > 0
    assert (tmp_path / "s.png").stat().st_size > 0


@pytest.mark.parametrize("argv, message", [
    (["-o", "x.png"], "-o x.png: the name must end in .exr"),
    (["-o", "x.exr", "-D", "width"], "-D width: expected KEY=VALUE"),
    (["-o", "x.exr", "--spp", "0", "-D", "width=4", "-D", "height=4"],
     "--spp and --pass-spp must be at least 1"),
    (["-o", "x.exr", "-D", "ball=nope", "-D", "width=4", "-D", "height=4"],
     "material 'nope' is not in"),
])
def test_mlvq_mitsuba_errors_are_one_line(tmp_path, capsys, argv, message):
    assert main(["mitsuba", str(SCENE), *[str(tmp_path / a) if a.endswith(".exr") else a
                                          for a in argv]]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("mlvq mitsuba: error:") and message in err and "\n" not in err, err


@needs_llvm
@pytest.mark.slow
def test_bench_scene_renderer_mitsuba_small(tmp_path, capsys):
    out, png = tmp_path / "m.json", tmp_path / "m.png"
    assert main(["bench", "scene", "--renderer", "mitsuba", "--resolutions", "32x18",
                 "--repeats", "1", "--paths", "reference,kernel,http,shm",
                 "--convergence-size", "16x9", "--reference-spp", "8", "--max-spp", "4",
                 "--json", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    result = json.loads(out.read_text())
    paths = {f["path"] for f in result["frames"]}
    assert {"reference", "http", "http+is"} <= paths and "shm" not in paths
    assert "path shm: not measured" in text
    for f in result["frames"]:
        assert f["frame_ms"] > 0 and 0 < f["mlvq_share"] < 1
    assert all(r["evaluate_Mps"] > 0 and r["sample_Mps"] > 0 for r in result["sampling"])
    assert "http" in {r["backend"] for r in result["sampling"]}
    assert len(result["convergence"]) == 4
    for name in ("default, point+sky", "glossy, sky"):
        curves = result["convergence"][name]["curves"]
        assert [p["spp"] for p in curves["cosine"]] == [1, 2, 4]
        assert all(p["rmse"] > 0 for c in curves.values() for p in c)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

"""Resampling and the MLVQ compressor: the tree decodes (through the reference decoder) to
what was encoded, round trips stay under stated error bounds, the output passes the reader."""

from __future__ import annotations

import argparse
import io

import numpy as np
import pytest

from mlvq.encoder import cli
from mlvq.encoder.btf import BTF, product_sampling, ring_directions
from mlvq.encoder.compress import MANTISSA_BITS, Compressor, Settings, Thresholds, \
    compress_btfs, round_mantissa
from mlvq.encoder.metrics import delta_e2000, material_errors
from mlvq.encoder.resample import grid_axes, grid_lights
from mlvq.encoder.synth import synthesize
from mlvq.kernels.reference import ReferenceEvaluator
from mlvq.materialset import Grid, MaterialSet

LOSSLESS = Thresholds(0, 0, 0, 0, 0)
GRID = Grid(n_phi=12, n_theta=7, n_alpha=11, n_beta=11)


def grid_coords(grid: Grid, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Angles-layout rows at every texel centre x grid point, and a mask of the rows whose
    (alpha, beta) is well defined (|beta| < pi/2)."""
    ax, lights = grid_axes(grid), grid_lights(grid)
    t, p, q, a, b = np.meshgrid(np.arange(w * h), np.arange(grid.n_phi), np.arange(grid.n_theta),
                                np.arange(grid.n_alpha), np.arange(grid.n_beta), indexing="ij")
    u, v = (t % w + 0.5) / w, (t // w + 0.5) / h
    li = lights[p, a, b]
    coords = np.stack([u, v, li[..., 0], li[..., 1], ax["theta"][q], ax["phi"][p]], -1)
    ok = np.abs(ax["beta"][b]) < np.pi / 2 - 1e-6
    return coords.reshape(-1, 6).astype(np.float32), ok.reshape(-1)


# (mantissa bits, rtol): float32 kept, or the default rounding of the stored scales and P1 values
# to 10 bits (2^-11 each; a decoded value is the product of P6, P4, P3, P2 scales and a P1 value)
@pytest.mark.parametrize("bits,rtol", [(23, 2e-4), (MANTISSA_BITS, 5 * 2.0 ** -11 + 2e-4)])
@pytest.mark.parametrize("model", ["ycbcr", "yuv"])
def test_lossless_tree_decodes_the_grid_values(model, bits, rtol):
    grid = Grid(n_phi=4, n_theta=3, n_alpha=5, n_beta=5)
    rng = np.random.default_rng(1)
    w, h = 3, 2
    values = rng.uniform(0.05, 1.0, (w * h, 4, 3, 5, 5, 3)).astype(np.float32)
    values[0, 1] = 0  # a black phi slice: scale 0
    comp = Compressor(Settings(grid=grid, color_model=model, thresholds=LOSSLESS,
                               mantissa_bits=bits))
    comp.add("m", values, w, h)
    mset = MaterialSet.read(_bytes(comp.build()))
    coords, ok = grid_coords(grid, w, h)
    got, want = ReferenceEvaluator(mset).evaluate("m", coords)[ok], values.reshape(-1, 3)[ok]
    # relative to the brightest channel: the rounded factors scale luminance and chroma together
    bound = rtol * want.max(axis=1, keepdims=True) + 1e-6
    assert np.all(np.abs(got - want) <= bound), float(np.max(np.abs(got - want) / bound))


def test_round_mantissa_keeps_the_bits_asked_for():
    x = np.array([1.0, -1.0, 0.0, -0.0, 1 + 2.0 ** -11, 1 + 3 * 2.0 ** -12, 3.14159265, -2.5e-30,
                  6.1e-5, 65504.0, 1e30], np.float32)
    got = round_mantissa(x, 10)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(np.signbit(got), np.signbit(x))
    # to nearest: 1 + 2^-11 is half a unit (up, away from zero); 1 + 3*2^-12 rounds up to 1 + 2^-10
    assert got[4] == np.float32(1 + 2.0 ** -10) and got[5] == np.float32(1 + 2.0 ** -10)
    assert np.all(np.abs(got - x) <= np.abs(x) * 2.0 ** -11)
    assert np.all((got.view(np.uint32) & np.uint32((1 << 13) - 1)) == 0)   # low 13 bits zero
    # float16 holds 10 bits too: in its normal range the half preset's copy is exact
    normal = np.abs(x) >= 2.0 ** -14
    normal &= np.abs(x) <= 65504
    np.testing.assert_array_equal(got[normal].astype(np.float16).astype(np.float32), got[normal])
    np.testing.assert_array_equal(round_mantissa(x, 23), x)


def test_rounding_shrinks_the_file_and_costs_no_error(weave):
    sizes, errs = {}, {}
    for bits in (23, MANTISSA_BITS):
        s = Settings(grid=GRID, color_model="ycbcr", mantissa_bits=bits, resample="sample",
                     thresholds=Thresholds.from_quality(0.5, "ycbcr"))
        mset = compress_btfs({"w": weave}, s)
        sizes[bits], errs[bits] = len(_bytes(mset)), material_errors(mset, "w", weave)["psnr_db"]
        assert mset.info["encoder"]["mantissa_bits"] == bits
    assert sizes[MANTISSA_BITS] < 0.85 * sizes[23], sizes
    assert abs(errs[MANTISSA_BITS] - errs[23]) < 0.05, errs


def _bytes(mset: MaterialSet) -> bytes:
    buf = io.BytesIO()
    mset.write(buf)
    return buf.getvalue()


def smooth_btf(size: int = 4) -> BTF:
    """A BTF smooth in every direction: diffuse texels, a broad lobe around the mirror."""
    light, view = product_sampling(ring_directions(), ring_directions())
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.2, 0.8, (size, size, 3))
    wi = np.stack([np.sin(light[:, 0]) * np.cos(light[:, 1]), np.sin(light[:, 0]) * np.sin(light[:, 1]),
                   np.cos(light[:, 0])], 1)
    wv = np.stack([np.sin(view[:, 0]) * np.cos(view[:, 1]), np.sin(view[:, 0]) * np.sin(view[:, 1]),
                   np.cos(view[:, 0])], 1)
    mirror = wi * [-1, -1, 1]
    lobe = np.clip((mirror * wv).sum(1), 0, 1) ** 2
    shade = (wi[:, 2] * (0.7 + 0.3 * wv[:, 2]))[:, None, None, None]
    images = shade * albedo[None] + 0.2 * lobe[:, None, None, None]
    return BTF(images.astype(np.float32), light, view, hdr=True, name="smooth")


def test_resample_round_trip_reproduces_a_smooth_btf():
    btf = smooth_btf()
    mset = compress_btfs({"s": btf}, Settings(grid=Grid(24, 7, 13, 13), color_model="yuv",
                                              thresholds=LOSSLESS, resample="sample"))
    err = material_errors(mset, "s", btf, max_samples=None)
    assert err["rel_rmse"] < 0.04, err   # measured 0.031 (Bonn set, 24x7x13x13 grid)


# bound on the relative RMSE against the source, per quality: the resampling floor of this
# material (~0.11 on 8x8 weave, sampled onto the grid) plus what the thresholds allow
BOUNDS = {0.0: 0.40, 0.5: 0.17, 1.0: 0.13}


@pytest.fixture(scope="module")
def weave() -> BTF:
    return synthesize("weave", 8, 5)


@pytest.mark.parametrize("quality", sorted(BOUNDS))
def test_round_trip_error_per_quality(weave, quality):
    th = Thresholds.from_quality(quality, "ycbcr")
    mset = compress_btfs({"w": weave}, Settings(grid=GRID, color_model="ycbcr", thresholds=th, resample="sample"))
    back = MaterialSet.read(_bytes(mset))       # passes the reader's validation
    err = material_errors(back, "w", weave, max_samples=100_000)
    assert err["rel_rmse"] < BOUNDS[quality], err


def test_quality_trades_size_for_error(weave):
    sizes, errs = [], []
    for q in (0.0, 0.5, 1.0):
        mset = compress_btfs({"w": weave}, Settings(grid=GRID, color_model="ycbcr",
                                                    thresholds=Thresholds.from_quality(q, "ycbcr"),
                                                    resample="sample"))
        sizes.append(mset.nbytes)
        errs.append(material_errors(mset, "w", weave, max_samples=50_000)["rmse"])
    assert sizes[0] < sizes[1] < sizes[2]
    assert errs[0] > errs[2]


def test_hdr_yuv_round_trip():
    btf = synthesize("bumps", 8, 2, hdr=True, exposure=4.0)
    mset = compress_btfs({"b": btf}, Settings(grid=GRID, color_model="yuv", resample="sample",
                                              thresholds=Thresholds.from_quality(0.5, "yuv")))
    assert mset.color_model == "yuv" and mset.materials["b"].rgb_scale > 1
    err = material_errors(mset, "b", btf, max_samples=100_000)
    # the lossless-tree floor here is 0.31 (sharp HDR highlights between the 15-degree samples)
    assert err["rel_rmse"] < 0.36 and err["delta_e2000_mean"] < 3, err


def test_shared_codebooks_for_several_materials(weave):
    other = synthesize("weave", 8, 6)
    th = Thresholds.from_quality(0.3, "ycbcr")
    settings = Settings(grid=GRID, color_model="ycbcr", thresholds=th, resample="sample")
    both = compress_btfs({"a": weave, "b": other}, settings)
    alone = [compress_btfs({"a": weave}, settings), compress_btfs({"b": other}, settings)]
    assert set(both.materials) == {"a", "b"}
    assert both.p1.shape[0] < sum(m.p1.shape[0] for m in alone)
    for name, btf in (("a", weave), ("b", other)):
        assert material_errors(both, name, btf, 50_000)["rel_rmse"] < 0.25


def test_compression_is_deterministic(weave):
    """The same source and settings give the same file, byte for byte (it holds no timing)."""
    s = Settings(grid=GRID, color_model="ycbcr", thresholds=Thresholds.from_quality(0.5, "ycbcr"),
                 resample="sample")
    files = []
    for _ in range(2):
        out = io.BytesIO()
        compress_btfs({"w": weave}, s).write(out)
        files.append(out.getvalue())
    assert files[0] == files[1]


def test_delta_e2000_reference_pairs():
    # pairs from Sharma, Wu and Dalal's table of CIEDE2000 test data
    lab1 = np.array([[50, 2.6772, -79.7751], [50, 3.1571, -77.2803], [50, 2.5, 0], [60.2574, -34.0099, 36.2677]])
    lab2 = np.array([[50, 0, -82.7485], [50, 0, -82.7485], [73, 25, -18], [60.4626, -34.1751, 39.4387]])
    np.testing.assert_allclose(delta_e2000(lab1, lab2), [2.0425, 2.8615, 27.1492, 1.2644], atol=1e-4)


def test_cli_synth_then_compress(tmp_path):
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    src = tmp_path / "w.npz"
    args = parser.parse_args(["synth", str(src), "--kind", "tiles", "--size", "6", "--seed", "2"])
    assert args.func(args) == 0
    folder = tmp_path / "folder"
    args = parser.parse_args(["synth", str(folder), "--size", "4", "--per-view"])
    assert args.func(args) == 0
    out = tmp_path / "o.mlvq"
    args = parser.parse_args(["compress", str(src), "-o", str(out), "-m", f"f={folder}",
                              "--quality", "0.3", "--eps-p1", "0.02", "--grid", "8,5,9,9",
                              "--mantissa-bits", "12", "--metrics", "--no-progress"])
    assert args.func(args) == 0
    mset = MaterialSet.read(out)
    assert set(mset.materials) == {"w", "f"} and mset.grid == Grid(8, 5, 9, 9)
    assert mset.info["encoder"]["thresholds"]["p1"] == 0.02
    assert mset.info["encoder"]["mantissa_bits"] == 12
    for stored in (mset.p1, mset.p2_scale, mset.p3_scale, mset.p4_scale, mset.materials["w"].p6_scale):
        assert not np.any(stored.view(np.uint32) & np.uint32((1 << 11) - 1))   # 23 - 12 bits zero
    assert mset.info["errors"]["w"]["measured"]["psnr_db"] > 15
    # two methods, two names: a synthetic source (the .npz) at unseen pairs (shaded afresh),
    # the folder (read as measured data) at held-out directions; the old key stays an alias
    w, f = mset.info["errors"]["w"], mset.info["errors"]["f"]
    assert w["unseen"]["psnr_db"] > 15 and w["unseen"]["what"] == "2000 unseen direction pairs"
    assert w["heldout"] == w["unseen"]   # deprecated name of the same figures
    assert set(f) == {"measured", "heldout"} and f["heldout"]["what"] == "656 held-out directions"
    args = parser.parse_args(["metrics", str(out), "-m", f"w={src}", "--samples", "1000"])
    assert args.func(args) == 0


def test_default_material_ships_and_decodes():
    from importlib.resources import files

    mset = MaterialSet.read(files("mlvq").joinpath("data/default.mlvq").read_bytes())
    assert "default" in mset.materials
    rgb = ReferenceEvaluator(mset, np.float32).evaluate(
        "default", np.array([[0.3, 0.6, 0.4, 1.0, 0.2, 2.0]], np.float32))
    assert np.isfinite(rgb).all() and rgb.max() > 0


def _grid_check(btf: BTF, grid: Grid, model: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(decoded, resampled, well-defined mask) at every texel x grid point, lossless tree
    (float32 kept)."""
    from mlvq.encoder.resample import resample

    mset = compress_btfs({"m": btf}, Settings(grid=grid, color_model=model, thresholds=LOSSLESS,
                                              resample="sample", mantissa_bits=23))
    mset = MaterialSet.read(_bytes(mset))
    coords, ok = grid_coords(grid, btf.width, btf.height)
    got = ReferenceEvaluator(mset).evaluate("m", coords)
    return got, resample(btf, grid).reshape(-1, 3), ok


SMALL_DIRS = product_sampling(ring_directions(((0, 1), (30, 6), (60, 8))),
                              ring_directions(((0, 1), (30, 4), (60, 6))))


@pytest.mark.parametrize("model", ["ycbcr", "yuv"])
@pytest.mark.parametrize("spacing", ["angle", "sine"])
def test_compress_btfs_decodes_the_resampled_grid(model, spacing):
    btf = synthesize("bumps", 3, 1, hdr=True, light=SMALL_DIRS[0], view=SMALL_DIRS[1], exposure=3)
    got, want, ok = _grid_check(btf, Grid(4, 3, 5, 7, beta_spacing=spacing), model)
    np.testing.assert_allclose(got[ok], want[ok], rtol=2e-5, atol=1e-6)


@pytest.mark.parametrize("model", ["ycbcr", "yuv"])
@pytest.mark.parametrize("quality", [None, 0.5])
def test_black_texture_and_single_bright_texel(model, quality):
    th = LOSSLESS if quality is None else Thresholds.from_quality(quality, model)
    settings = Settings(grid=Grid(4, 3, 5, 5), color_model=model, thresholds=th, mantissa_bits=23)
    black = np.zeros((len(SMALL_DIRS[0]), 3, 2, 3), np.float32)
    bright = black.copy()
    bright[:, 1, 0] = [5.0, 0.2, 0.0]
    btfs = {"black": BTF(black, *SMALL_DIRS, hdr=True), "bright": BTF(bright, *SMALL_DIRS, hdr=True)}
    mset = MaterialSet.read(_bytes(compress_btfs(btfs, settings)))
    coords, _ = grid_coords(settings.grid, 2, 3)
    ev = ReferenceEvaluator(mset)
    np.testing.assert_array_equal(ev.evaluate("black", coords), 0)
    got = ev.evaluate("bright", coords).reshape(6, -1, 3)
    assert np.isfinite(got).all()
    np.testing.assert_array_equal(np.delete(got, 2, axis=0), 0)       # texel (u 0, v 1)
    np.testing.assert_allclose(got[2], np.broadcast_to([5.0, 0.2, 0.0], got[2].shape), atol=2e-5)
    alone = compress_btfs({"black": btfs["black"]}, settings)        # nothing but black
    np.testing.assert_array_equal(ReferenceEvaluator(alone).evaluate("black", coords), 0)


@pytest.mark.parametrize("model", ["ycbcr", "yuv"])
def test_negative_values_decode_clamped_not_black(model):
    # measured HDR data holds small negative values; the decode clamps at 0, and for yuv a
    # slightly negative luminance must not turn a texel with a positive channel black
    rng = np.random.default_rng(0)
    images = rng.uniform(-0.1, 1.0, (len(SMALL_DIRS[0]), 3, 3, 3)).astype(np.float32)
    got, want, ok = _grid_check(BTF(images, *SMALL_DIRS, hdr=True), Grid(4, 3, 5, 5), model)
    assert (want < 0).any()
    np.testing.assert_allclose(got[ok], np.maximum(want, 0)[ok], atol=2e-6)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    return parser


def test_cli_compress_bad_options_are_clear_errors(tmp_path):
    from mlvq.errors import InvalidInput

    parser = _parser()
    src = tmp_path / "w.npz"
    args = parser.parse_args(["synth", str(src), "--size", "3", "--directions",
                              str(_dirs_file(tmp_path))])
    args.func(args)
    base = ["compress", str(src), "-o", str(tmp_path / "o.mlvq"), "--grid", "4,3,5,5"]
    for extra, message in ((["--crop", "0x2"], "--crop"), (["--crop=-2x2"], "--crop"),
                           (["--eps-p1", "-0.1"], "--eps-p1"), (["--quality", "1.5"], "--quality"),
                           (["--mantissa-bits", "0"], "--mantissa-bits"),
                           (["--mantissa-bits", "24"], "--mantissa-bits"),
                           (["-o", str(tmp_path)], "cannot write")):
        args = parser.parse_args(base + extra)
        with pytest.raises(InvalidInput, match=message):
            args.func(args)
    assert not (tmp_path / "o.mlvq").exists()


def _dirs_file(tmp_path):
    path = tmp_path / "dirs.txt"
    path.write_text("0 0\n30 0\n30 120\n30 240\n")
    return path


def test_cli_compress_names_a_dot_folder_after_it(tmp_path, monkeypatch):
    parser = _parser()
    folder = tmp_path / "velvet"
    args = parser.parse_args(["synth", str(folder), "--size", "3", "--directions",
                              str(_dirs_file(tmp_path))])
    args.func(args)
    monkeypatch.chdir(folder)
    args = parser.parse_args(["compress", ".", "-o", str(tmp_path / "o.mlvq"), "--grid", "4,3,5,5",
                              "--crop", "9x2"])   # larger than 3 wide: all 3 columns
    assert args.func(args) == 0
    mset = MaterialSet.read(tmp_path / "o.mlvq")
    assert list(mset.materials) == ["velvet"]
    assert (mset.materials["velvet"].width, mset.materials["velvet"].height) == (3, 2)


def test_metrics_refuse_a_source_of_another_size():
    from mlvq.errors import InvalidInput

    btf = BTF(np.full((len(SMALL_DIRS[0]), 4, 4, 3), 0.5, np.float32), *SMALL_DIRS, hdr=False)
    mset = compress_btfs({"m": btf.crop(2, 2)}, Settings(grid=Grid(4, 3, 5, 5)))
    with pytest.raises(InvalidInput, match="2x2 texels .* 4x4"):
        material_errors(mset, "m", btf)


def test_compress_and_info_print_one_ratio(tmp_path, capsys):
    from mlvq.kernels.cli import info

    parser = _parser()
    src = tmp_path / "w.npz"
    args = parser.parse_args(["synth", str(src), "--size", "3", "--directions",
                              str(_dirs_file(tmp_path))])
    args.func(args)
    out = tmp_path / "o.mlvq"
    capsys.readouterr()
    args = parser.parse_args(["compress", str(src), "-o", str(out), "--grid", "4,3,5,5"])
    assert args.func(args) == 0
    printed = float(capsys.readouterr().out.split("ratio 1:")[1].split()[0])
    figures = info(MaterialSet.read(out))["compression_ratio"]
    assert figures["source"] == pytest.approx(printed, rel=5e-3)   # printed to 3 digits
    assert figures["source"] == pytest.approx(3 * 16 * 9 / out.stat().st_size)

"""What lets a 256^2-texel BTF compress in bounded memory: 8-bit sources stay 8-bit until a
block of texels is converted, the long codebook levels are searched by sketches that never
accept beyond the tolerance, and the clamp correction takes only the directions it needs; and
the rate-distortion bench's verdict on the default quality.
(Peak memory and time are measured by `mlvq bench rd --sizes`, not asserted here.)"""

from __future__ import annotations

import numpy as np
import pytest

from mlvq.encoder import compress
from mlvq.encoder.btf import BTF, load_npz, product_sampling, ring_directions, save_npz
from mlvq.encoder.colourspace import srgb8_to_linear
from mlvq.encoder.fit import GridFit, decode_weights, grid_size, holdout_mask
from mlvq.encoder.folders import read_folder, write_folder
from mlvq.encoder.synth import synthesize
from mlvq.materialset import Grid

SMALL = product_sampling(ring_directions(((0, 1), (30, 6), (60, 8))),
                         ring_directions(((0, 1), (30, 4), (60, 6))))     # 165 pairs
GRID = Grid(4, 3, 5, 5)


def test_8bit_sources_stay_8bit_and_convert_per_block(tmp_path):
    btf = synthesize("bumps", 6, 1, light=SMALL[0], view=SMALL[1])
    assert btf.raw.dtype == np.uint8 and btf.source_bytes() == btf.raw.nbytes
    linear = srgb8_to_linear(btf.raw)
    np.testing.assert_array_equal(btf.images, linear)
    rows = np.array([0, 7, 35])
    np.testing.assert_array_equal(btf.texels(rows), linear.reshape(len(SMALL[0]), -1, 3)[:, rows])
    d, t = np.array([3, 100]), np.array([5, 0])
    np.testing.assert_array_equal(btf.samples(d, t), linear.reshape(len(SMALL[0]), -1, 3)[d, t])
    assert btf.peak() == float(linear.max())
    save_npz(btf, tmp_path / "b.npz")
    back = load_npz(tmp_path / "b.npz", progress=False)
    assert back.raw.dtype == np.uint8
    np.testing.assert_array_equal(back.raw, btf.raw)
    write_folder(btf, tmp_path / "f")
    assert read_folder(tmp_path / "f").raw.dtype == np.uint8


def test_hdr_sources_stay_half_and_8bit_codes_cannot_be_hdr():
    hdr = synthesize("weave", 4, 2, hdr=True, light=SMALL[0], view=SMALL[1])
    assert hdr.raw.dtype == np.float16 and hdr.images.dtype == np.float32
    with pytest.raises(Exception, match="8-bit codes"):
        BTF(np.zeros((len(SMALL[0]), 2, 2, 3), np.uint8), *SMALL, hdr=True)


def _clustered(n_per: int = 30, seed: int = 0) -> np.ndarray:
    """Texels near three prototypes (well apart), shuffled: [T, 4, 3, 5, 5, 3]."""
    rng = np.random.default_rng(seed)
    shape = (GRID.n_phi, GRID.n_theta, GRID.n_alpha, GRID.n_beta, 3)
    protos = rng.uniform(0.1, 1.0, (3, *shape))
    texels = np.repeat(protos, n_per, axis=0) * rng.uniform(0.5, 2, (3 * n_per, 1, 1, 1, 1, 1))
    texels += rng.normal(0, 0.003, texels.shape)
    return texels[rng.permutation(len(texels))].astype(np.float32)


def _compress(values: np.ndarray, tolerance: float) -> compress.Compressor:
    th = compress.Thresholds(tolerance, tolerance, 0.01, 0.01, 0.02)
    comp = compress.Compressor(compress.Settings(grid=GRID, thresholds=th, chunk=16))
    comp.add("m", [values[i:i + 32] for i in range(0, len(values), 32)], len(values), 1)
    return comp


def test_sketched_search_finds_what_the_exact_search_finds(monkeypatch):
    values = _clustered()
    sketched = _compress(values, 1e-3)
    assert sketched.p4.sketched and sketched.p3.sketched
    monkeypatch.setattr(compress, "SKETCH", 0)
    exact = _compress(values, 1e-3)
    assert not exact.p4.sketched
    assert sketched.stats["m"]["new_entries"] == exact.stats["m"]["new_entries"]
    assert sketched.stats["m"]["new_entries"]["P4"] == 3      # one entry per cluster
    for key in sketched.rows:                                     # the same tree
        np.testing.assert_allclose(sketched.rows[key].data, exact.rows[key].data, rtol=1e-5,
                                   atol=1e-6, err_msg=key)
    np.testing.assert_array_equal(sketched.materials["m"].p6_index, exact.materials["m"].p6_index)


def test_sketched_search_never_accepts_beyond_the_tolerance():
    values = _clustered(seed=4)
    tolerance = 1e-4   # some texels of a cluster match each other, some do not
    comp = compress.Compressor(compress.Settings(grid=GRID, chunk=16, thresholds=compress.Thresholds(
        tolerance, tolerance, 0, 0, 0)))                           # lossless below P3
    comp.add("m", [values[i:i + 32] for i in range(0, len(values), 32)], len(values), 1)
    assert 3 < comp.stats["m"]["new_entries"]["P4"] < len(values)
    unit, _ = comp.p4.normalize(values.reshape(len(values), -1))
    entry = comp.materials["m"].p6_index.reshape(-1).astype(np.int64)
    decoded, _ = comp.p4.normalize(comp.p4.gather(entry))
    score = comp.p4._score(unit, decoded, np.einsum("ij,ij->i", unit, decoded))
    assert (1 - score <= tolerance + 1e-6).all()    # accepting the best sketch alone breaks it


def test_clamp_correction_through_k_equals_the_solve():
    rng = np.random.default_rng(7)
    w = decode_weights(*SMALL, GRID)
    images = rng.uniform(0, 1, (len(SMALL[0]), 12)) ** 4      # dark, spiky: the fit undershoots
    images[rng.uniform(size=images.shape) < 0.3] = 0
    held = holdout_mask(len(SMALL[0]))
    solved = GridFit(w, GRID, 0.01, held, columns=0)
    through_k = GridFit(w, GRID, 0.01, held, columns=grid_size(GRID) + 1)
    assert solved.k is None and through_k.k is not None
    plain = GridFit(w, GRID, 0.01, held, columns=0, correct_clamp=False).fit(images)
    assert (w.clamp_excess(plain) > 1e-4).any()                     # the case it is for
    np.testing.assert_allclose(through_k.fit(images), solved.fit(images), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(w.clamp_excess(plain), w.decode(plain) - w.operator @ plain,
                               atol=1e-6)


def test_rd_bench_judges_the_default_quality_against_its_target():
    from mlvq.bench.rate_distortion import TARGET, default_target

    def row(setting, db, held, ratio=None):
        return {"resample": "fit", "setting": setting, "ratio": ratio,
                "mlvq": {"psnr_db": db}, "unseen": {"psnr_db": held}}

    floor = row("floor", 39.6, 39.3)
    db, held, ratio = TARGET
    assert default_target([floor, row("q=0.5", db, held, ratio)])["met"]
    for miss in (row("q=0.5", db - 0.01, held, ratio), row("q=0.5", db, held - 0.01, ratio),
                 row("q=0.5", db, held, ratio - 0.5)):
        verdict = default_target([floor, miss])
        assert not verdict["met"] and verdict["floor_db"] == 39.6
    assert default_target([floor, row("q=0.25", 40, 40, 100)]) is None   # no default point
    sampled = dict(row("q=0.5", 40, 40, 100), resample="sample")
    assert default_target([floor, sampled]) is None


def test_rd_bench_peak_memory_is_the_childs_own():
    import multiprocessing

    from mlvq.bench.memory import peak_rss_mb

    ballast = np.ones(200 * 2 ** 20 // 8)          # the parent holds 200 MB more than a child
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        child = pool.apply(peak_rss_mb)
    assert child < peak_rss_mb() - 150, (child, peak_rss_mb())
    del ballast

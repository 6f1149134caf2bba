"""Resampling by fitting (mlvq.encoder.fit): the decode of the fitted grid reproduces what the
grid can represent, beats barycentric sampling, and its penalty is chosen on held-out
directions; quality 1.0 never writes more bytes than the source."""

from __future__ import annotations

import io

import numpy as np
import pytest

from mlvq.encoder.btf import BTF, product_sampling, ring_directions
from mlvq.encoder.compress import Settings, Thresholds, compress_btfs
from mlvq.encoder.fit import GridFit, choose_penalty, decode_weights, holdout_mask
from mlvq.encoder.metrics import coords_for
from mlvq.encoder.resample import Resampler
from mlvq.kernels.reference import ReferenceEvaluator
from mlvq.materialset import Grid, MaterialSet
from mlvq.ratio import file_bytes

RINGS = ((0, 1), (20, 6), (40, 10), (60, 14), (75, 16))     # 47 directions, Bonn-like rings
DIRS = product_sampling(ring_directions(RINGS), ring_directions(RINGS))   # 2209 pairs
SMALL = product_sampling(ring_directions(((0, 1), (30, 6), (60, 8))),
                         ring_directions(((0, 1), (30, 4), (60, 6))))     # 165 pairs


def _units(dirs: np.ndarray) -> np.ndarray:
    t, p = dirs[:, 0], dirs[:, 1]
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], 1)


def smooth_images(light: np.ndarray, view: np.ndarray, size: int = 3) -> np.ndarray:
    """Diffuse texels under a broad lobe around the mirror direction: smooth everywhere."""
    albedo = np.random.default_rng(0).uniform(0.2, 0.8, (size, size, 3))
    wi, wv = _units(light), _units(view)
    lobe = np.clip((wi * [-1, -1, 1] * wv).sum(1), 0, 1) ** 2
    shade = (wi[:, 2] * (0.7 + 0.3 * wv[:, 2]))[:, None, None, None]
    return (shade * albedo[None] + 0.2 * lobe[:, None, None, None]).astype(np.float32)


@pytest.mark.parametrize("dirs, grid", [(DIRS, Grid(4, 3, 5, 5)),       # primal: D > G
                                         (SMALL, Grid(4, 3, 5, 5))])    # dual: D < G
def test_fit_reproduces_a_btf_the_grid_represents(dirs, grid):
    rng = np.random.default_rng(3)
    n = grid.n_phi * grid.n_theta * grid.n_alpha * grid.n_beta
    truth = rng.uniform(0.1, 1.0, (n, 4 * 3)).astype(np.float32)     # 4 texels x RGB
    w = decode_weights(*dirs, grid)
    measured = w.decode(truth)                                        # [D, 12]
    images = measured.reshape(len(dirs[0]), 2, 2, 3)
    btf = BTF(images, *dirs, hdr=True)
    mset = compress_btfs({"m": btf}, Settings(grid=grid, color_model="ycbcr", penalty=1e-9,
                                              thresholds=Thresholds(0, 0, 0, 0, 0),
                                              mantissa_bits=23))
    mset = MaterialSet.read(io.BytesIO(_bytes(mset)))
    d, t = np.divmod(np.arange(len(dirs[0]) * 4), 4)
    got = ReferenceEvaluator(mset).evaluate("m", coords_for(btf, d, t))
    want = images.reshape(len(dirs[0]), 4, 3)[d, t]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def _bytes(mset: MaterialSet) -> bytes:
    buf = io.BytesIO()
    mset.write(buf)
    return buf.getvalue()


def _decode_error(btf: BTF, grid: Grid, mode: str, light: np.ndarray, view: np.ndarray,
                  truth: np.ndarray) -> float:
    """RMS error of the grid values (no quantization) decoded at (light, view)."""
    values = Resampler(btf, grid, mode).block(btf.texels(np.arange(btf.width * btf.height)))
    flat = values.reshape(len(values), -1, 3).transpose(1, 0, 2).reshape(-1, len(values) * 3)
    dec = decode_weights(light, view, grid).decode(flat)
    return float(np.sqrt(np.mean((dec - truth.reshape(len(light), -1)) ** 2)))


def test_fitting_beats_sampling_on_a_smooth_btf():
    grid = Grid(8, 4, 7, 7)
    btf = BTF(smooth_images(*DIRS), *DIRS, hdr=True)
    rng = np.random.default_rng(5)
    theta = lambda n: np.arccos(rng.uniform(np.cos(np.radians(75)), 1, n))  # noqa: E731
    light = np.stack([theta(500), rng.uniform(0, 2 * np.pi, 500)], 1)
    view = np.stack([theta(500), rng.uniform(0, 2 * np.pi, 500)], 1)
    unseen = smooth_images(light, view)
    for where, (li, vi, truth) in {"measured": (*DIRS, btf.images),
                                   "unseen": (light, view, unseen)}.items():
        fit = _decode_error(btf, grid, "fit", li, vi, truth)
        sample = _decode_error(btf, grid, "sample", li, vi, truth)
        assert fit < 0.8 * sample, (where, fit, sample)


def test_penalty_is_chosen_on_held_out_directions():
    grid = Grid(8, 4, 7, 7)
    rng = np.random.default_rng(2)
    clean = smooth_images(*DIRS).reshape(len(DIRS[0]), -1)
    noisy = clean + rng.normal(0, 0.05, clean.shape).astype(np.float32)  # overfitting hurts
    w = decode_weights(*DIRS, grid)
    held = holdout_mask(len(DIRS[0]))
    candidates = (1e-6, 1e-2, 1.0)
    best, scores = choose_penalty(w, grid, noisy, held, candidates)
    assert best == min(scores, key=scores.get)
    # each score is the error at the held-out directions of a fit that never saw them
    for lam in candidates:
        x = GridFit(w, grid, lam, held, subset=True).fit(noisy[~held])
        err = np.sqrt(np.mean((w.rows(np.flatnonzero(held)).decode(x) - noisy[held]) ** 2))
        assert scores[lam] == pytest.approx(float(err), rel=1e-5)
    assert best != 1e-6     # the noise is not fitted: the held-out error says so


def test_quality_one_never_exceeds_the_source():
    rng = np.random.default_rng(0)   # noise: no codebook sharing, lossless is far larger
    images = rng.uniform(0, 1, (len(SMALL[0]), 4, 4, 3)).astype(np.float32)
    btf = BTF(np.round(images * 255) / 255, *SMALL, hdr=False)
    settings = Settings(grid=Grid(4, 3, 5, 5), thresholds=Thresholds.from_quality(1.0, "ycbcr"))
    unbounded = compress_btfs({"n": btf}, settings)
    assert file_bytes(unbounded) > btf.source_bytes()       # the case the bound is for
    bounded = compress_btfs({"n": btf}, Settings(**{**settings.__dict__,
                                                    "max_bytes": btf.source_bytes()}))
    assert file_bytes(bounded) <= btf.source_bytes()

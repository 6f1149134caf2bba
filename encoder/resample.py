"""From the measured directions to the MLVQ grid (phi_v, theta_v, alpha, beta), by fitting
(`mlvq.encoder.fit`, the default) or by sampling.

`Resampler` turns blocks of texels into grid values either way. Sampling: each grid point is a view direction and a light direction; both are interpolated on the
hemisphere, separately: barycentric weights on a Delaunay triangulation of the measured
directions projected to the disc (radius proportional to theta, so the Bonn rings stay evenly
spaced). A query outside the measured cap (grazing angles above the last ring) moves radially
inwards onto it, so the outermost ring is held constant to the horizon. All texels share the
weights, so resampling is one sparse matrix [grid points, measured directions] applied to the
whole image stack.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from scipy.spatial import Delaunay, QhullError

from mlvq.encoder import fit
from mlvq.encoder.btf import BTF
from mlvq.encoder.compress import RESAMPLE_MODES
from mlvq.encoder.progress import bar
from mlvq.errors import InvalidInput
from mlvq.kernels.parametrization import beta_samples
from mlvq.materialset import Grid

log = logging.getLogger(__name__)


def grid_axes(grid: Grid) -> dict[str, np.ndarray]:
    """Sample positions of the four axes (docs/specification.md section 3), radians."""
    return {"phi": np.arange(grid.n_phi) * 2 * np.pi / grid.n_phi,
            "theta": np.arange(grid.n_theta) * (np.pi / 2) / (grid.n_theta - 1),
            "alpha": -np.pi / 2 + np.arange(grid.n_alpha) * np.pi / (grid.n_alpha - 1),
            "beta": beta_samples(grid.n_beta, grid.beta_spacing)}


def grid_lights(grid: Grid) -> np.ndarray:
    """Light (theta, phi) of every (phi_v, alpha, beta) grid point, [n_phi, n_alpha, n_beta, 2]:
    section 2 inverted, a = -cos(beta) sin(alpha), b = sin(beta), c = cos(beta) cos(alpha) in
    the frame whose first axis is the view azimuth."""
    ax = grid_axes(grid)
    pv = ax["phi"][:, None, None]
    al, be = ax["alpha"][None, :, None], ax["beta"][None, None, :]
    a, b, c = -np.cos(be) * np.sin(al), np.sin(be), np.cos(be) * np.cos(al)
    x = a * np.cos(pv) - b * np.sin(pv)
    y = a * np.sin(pv) + b * np.cos(pv)
    theta = np.arctan2(np.hypot(x, y), c)
    theta, phi = np.broadcast_arrays(theta, np.arctan2(y, x) % (2 * np.pi))
    return np.stack([theta, phi], axis=-1)


def _disc(dirs: np.ndarray) -> np.ndarray:
    r = dirs[:, 0] / (np.pi / 2)
    return np.stack([r * np.cos(dirs[:, 1]), r * np.sin(dirs[:, 1])], axis=1)


class HemisphereInterpolator:
    """Barycentric weights of query directions among measured directions (theta, phi)."""

    def __init__(self, dirs: np.ndarray, what: str = "directions"):
        self.points = _disc(np.asarray(dirs, np.float64))
        self.tri: Delaunay | None = None
        if len(np.unique(np.round(self.points, 9), axis=0)) != len(self.points):
            raise InvalidInput(f"the measured {what} hold the same direction twice")
        if len(self.points) >= 3:
            try:
                self.tri = Delaunay(self.points)
            except QhullError:
                log.warning("measured %s are collinear: nearest-direction resampling", what)
        elif len(self.points) > 1:
            log.warning("only %d measured %s: nearest-direction resampling", len(self.points), what)

    def weights(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(index [M, 3], weight [M, 3]) into the measured directions."""
        q = _disc(np.asarray(queries, np.float64).reshape(-1, 2))
        if self.tri is None:
            d = ((q[:, None] - self.points[None]) ** 2).sum(-1)
            idx = np.repeat(np.argmin(d, axis=1)[:, None], 3, axis=1)
            return idx, np.tile([1.0, 0.0, 0.0], (len(q), 1))
        simplex = self.tri.find_simplex(q)
        outside = np.flatnonzero(simplex < 0)
        shrink = 1.0
        while outside.size:  # outside the measured cap: step radially inwards until inside
            shrink *= 0.99
            if shrink < 1e-3:
                raise InvalidInput("cannot place a query direction inside the measured ones")
            simplex[outside] = self.tri.find_simplex(q[outside] * shrink)
            q[outside[simplex[outside] >= 0]] *= shrink
            outside = outside[simplex[outside] < 0]
        t = self.tri.transform[simplex]
        bary = np.einsum("mij,mj->mi", t[:, :2], q - t[:, 2])
        w = np.concatenate([bary, 1 - bary.sum(axis=1, keepdims=True)], axis=1)
        w = np.clip(w, 0, None)
        return self.tri.simplices[simplex], w / w.sum(axis=1, keepdims=True)


def resample_matrix(light: np.ndarray, view: np.ndarray, grid: Grid) -> sp.csr_matrix:
    """Sparse [n_phi*n_theta*n_alpha*n_beta, D] weights, rows in (phi, theta, alpha, beta) order."""
    views, view_of = np.unique(np.round(view, 9), axis=0, return_inverse=True)
    view_of = view_of.reshape(-1)
    ax = grid_axes(grid)
    n_p, n_q, n_a, n_b = grid.n_phi, grid.n_theta, grid.n_alpha, grid.n_beta
    view_q = np.stack(np.broadcast_arrays(ax["theta"][None, :], ax["phi"][:, None]), -1)
    v_idx, v_w = HemisphereInterpolator(views, "view directions").weights(view_q)
    v_idx, v_w = v_idx.reshape(n_p, n_q, 3), v_w.reshape(n_p, n_q, 3)
    lights_q = grid_lights(grid).reshape(n_p, n_a * n_b, 2)
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
    per_view: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for g in range(len(views)):
        samples = np.flatnonzero(view_of == g)
        key = np.round(light[samples], 9).tobytes()
        if key not in cache:
            interp = HemisphereInterpolator(light[samples], "light directions")
            idx, w = interp.weights(lights_q.reshape(-1, 2))
            cache[key] = (idx.reshape(n_p, n_a * n_b, 3), w.reshape(n_p, n_a * n_b, 3))
        per_view.append((samples, *cache[key]))
    rows, cols, vals = [], [], []
    ab = np.arange(n_a * n_b)
    for p in range(n_p):
        for q in range(n_q):
            base = (p * n_q + q) * n_a * n_b
            for j in range(3):
                if v_w[p, q, j] == 0:
                    continue
                samples, l_idx, l_w = per_view[v_idx[p, q, j]]
                rows.append(np.repeat(base + ab, 3))
                cols.append(samples[l_idx[p]].reshape(-1))
                vals.append((v_w[p, q, j] * l_w[p]).reshape(-1))
    shape = (n_p * n_q * n_a * n_b, len(light))
    m = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=shape)
    return m.tocsr().astype(np.float32)


BLOCK_TEXELS = 512   # texels resampled (and compressed) at a time: bounded memory at any size


class Resampler:
    """Grid values of blocks of texels of one BTF, by `mode` "fit" (least squares through the
    decode, penalty chosen on held-out directions unless given) or "sample" (barycentric)."""

    def __init__(self, btf: BTF, grid: Grid, mode: str = "fit", penalty: float | None = None,
                 progress: bool | str = False):
        if mode not in RESAMPLE_MODES:
            raise InvalidInput(f"unknown resampling {mode!r} (one of: {', '.join(RESAMPLE_MODES)})")
        self.grid, self.mode = grid, mode
        self.info: dict = {"resample": mode}
        if mode == "sample":
            self._w = resample_matrix(btf.light, btf.view, grid)
            return
        weights = fit.decode_weights(btf.light, btf.view, grid)
        held = fit.holdout_mask(btf.n_directions)
        texels = btf.height * btf.width
        with bar("setup", 3, progress, unit="step") as setup:
            fit.system_for(weights, grid, held)           # the factorisations, cached
            setup.update()
            if penalty is None:
                pick = np.random.default_rng(0).choice(texels, min(texels, fit.HOLDOUT_TEXELS),
                                                       replace=False)
                samples = btf.texels(np.sort(pick)).reshape(btf.n_directions, -1)
                penalty, scores = fit.choose_penalty(weights, grid, samples, held)
                self.info["holdout_rmse"] = {f"{k:g}": v for k, v in scores.items()}
            setup.update()
            self._fit = fit.GridFit(weights, grid, penalty, held, columns=3 * texels)
            setup.update()
        self.info["penalty"] = penalty

    def block(self, images: np.ndarray) -> np.ndarray:
        """Measurements [D, T, 3] of T texels -> float32 [T, n_phi, n_theta, n_alpha, n_beta, 3]."""
        d, t = images.shape[:2]
        flat = images.reshape(d, t * 3)
        out = self._fit.fit(flat) if self.mode == "fit" else np.asarray(self._w @ flat, np.float32)
        g = self.grid
        out = out.reshape(g.n_phi, g.n_theta, g.n_alpha, g.n_beta, t, 3)
        return np.ascontiguousarray(out.transpose(4, 0, 1, 2, 3, 5))

    def blocks(self, btf: BTF, scale: float = 1.0, size: int = BLOCK_TEXELS,
               progress: bool | str = False):
        """Grid values of every texel divided by `scale`, `size` texels at a time."""
        texels = btf.height * btf.width
        with bar("resample", texels, progress) as meter:
            for start in range(0, texels, size):
                rows = np.arange(start, min(start + size, texels))
                yield self.block(btf.texels(rows) / np.float32(scale))
                meter.update(len(rows))


def resample(btf: BTF, grid: Grid, mode: str = "sample") -> np.ndarray:
    """The whole BTF on the MLVQ grid: float32 [H*W, n_phi, n_theta, n_alpha, n_beta, 3] linear
    RGB, texels in row-major (v, u) order."""
    r = Resampler(btf, grid, mode)
    return np.concatenate(list(r.blocks(btf)))

"""Importance sampling of light directions from the codebooks (docs/specification.md section 8).

The sampling density is the decoded luminance itself, with the decode's own piecewise-linear
interpolation, so a grey material's sample weight value / pdf is constant. On the onion slices
(section 2) a light direction is w = (-cos b sin a, sin b, cos b cos a) in the frame (e, e_perp,
n) of the view azimuth, so a solid angle is dw = cos(beta) d alpha d beta (= d alpha d sin(beta)).
Tables built once per set and shared by every texel:

- per P1 row r, the mass of each beta cell, integral of max(0, p1_r) cos(beta) d beta
  (piecewise linear in sin(beta) for the `sine` spacing, so the mass is a trapezoid there), and
  the row's integral I_r;
- per P2 row l, the marginal over alpha at the alpha samples, M_l[a] = max(0, s2[l, a]) * I of
  its P1 row, which the decode interpolates linearly in alpha, and its integral Z_l.

For a view the decode mixes K = taps of (texel, phi_v, theta_v) with weights W_k (weights
times scales); the sampler picks tap k with probability W_k Z_k / sum W Z, alpha from the
piecewise-linear marginal of its P2 row, one of the two P1 rows around alpha by their share of
the conditional, and beta from that row. The pdf of the whole mixture per solid angle is then
sum_k W_k Y+_k(alpha, beta) / sum_k W_k Z_k, Y+ the luminance decoded from the clamped tables.
A share DEFENSIVE of samples is cosine-weighted, so the pdf is positive wherever a value can be
(chrominance can colour a direction whose luminance is 0).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mlvq.kernels import parametrization as pm
from mlvq.kernels.presets import Preset
from mlvq.materialset import MaterialSet

DEFENSIVE = 0.05  # share of cosine-weighted samples
NEWTON_STEPS = 60  # at most, safeguarded Newton steps for beta in a cell of the `angle` spacing
NEWTON_TOLERANCE = 1e-12  # they stop at this error relative to the cell's mass

# Rows a sampler takes, by layout: the texel, the view and two uniform numbers in [0, 1).
SAMPLE_COLUMNS = {pm.ANGLES: ("u", "v", "theta_v", "phi_v", "xi1", "xi2"),
                  pm.VECTORS: ("u", "v", "wv.x", "wv.y", "wv.z", "xi1", "xi2")}
SAMPLE_WIDTH = {name: len(columns) for name, columns in SAMPLE_COLUMNS.items()}


class Sample(NamedTuple):
    """What `sample` returns per row: the light direction (angles layout: theta_i, phi_i [N, 2];
    vectors layout: a unit vector [N, 3]), the decoded value [N, 3] there and the pdf per solid
    angle [N]. Invalid rows are NaN in all three."""

    direction: np.ndarray
    value: np.ndarray
    pdf: np.ndarray


class Tables(NamedTuple):
    """The precomputed tables of one set (float64)."""

    p1: np.ndarray         # [N1, n_beta] max(0, p1)
    beta_cdf: np.ndarray   # [N1, n_beta] cumulative cell masses from 0; the last is I_r
    p2_scale: np.ndarray   # [N2, n_alpha] max(0, s2)
    marginal: np.ndarray   # [N2, n_alpha] M_l at the alpha samples
    alpha_cdf: np.ndarray  # [N2, n_alpha] cumulative cell masses from 0; the last is Z_l
    beta_axis: np.ndarray  # [n_beta] beta (angle) or sin(beta) (sine) of the samples
    alpha_axis: np.ndarray  # [n_alpha] alpha of the samples


def cumulative(mass: np.ndarray) -> np.ndarray:
    """Cell masses [R, n - 1] to a CDF [R, n] starting at 0."""
    return np.concatenate([np.zeros((len(mass), 1)), np.cumsum(mass, axis=1)], axis=1)


def sin_cos_cell(b0: np.ndarray, h: np.ndarray, f0: np.ndarray, f1: np.ndarray,
                 delta: np.ndarray) -> np.ndarray:
    """Integral over [b0, b0 + delta] of (f0 + (f1 - f0) (beta - b0) / h) cos(beta) d beta, in
    forms without the cancellation of sin(b) - sin(b0) and cos(b) - cos(b0)."""
    half = 0.5 * delta
    d_sin = 2.0 * np.cos(b0 + half) * np.sin(half)        # sin(b0 + delta) - sin(b0)
    d_cos = -2.0 * np.sin(b0 + half) * np.sin(half)       # cos(b0 + delta) - cos(b0)
    slope = (f1 - f0) / h
    return f0 * d_sin + slope * (delta * np.sin(b0 + delta) + d_cos)


def build_tables(s: MaterialSet) -> Tables:
    g = s.grid
    beta_axis = (np.sin(pm.beta_samples(g.n_beta, g.beta_spacing)) if g.beta_spacing == "sine"
                 else pm.beta_samples(g.n_beta, g.beta_spacing))
    alpha_axis = -pm.HALF_PI + np.arange(g.n_alpha) * (np.pi / (g.n_alpha - 1))
    p1 = np.maximum(s.p1.astype(np.float64), 0)
    f0, f1 = p1[:, :-1], p1[:, 1:]
    h = np.diff(beta_axis)
    if g.beta_spacing == "sine":  # cos(beta) d beta = d sin(beta): linear in the axis itself
        beta_mass = 0.5 * (f0 + f1) * h
    else:
        beta_mass = sin_cos_cell(beta_axis[:-1], h, f0, f1, h)
    beta_cdf = cumulative(beta_mass)
    p2_scale = np.maximum(s.p2_scale.astype(np.float64), 0)
    marginal = p2_scale * beta_cdf[s.p2_index, -1]
    alpha_cdf = cumulative(0.5 * (marginal[:, :-1] + marginal[:, 1:]) * np.diff(alpha_axis))
    return Tables(p1, beta_cdf, p2_scale, marginal, alpha_cdf, beta_axis, alpha_axis)


def find_cell(cdf: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per row, the cell j of cdf [N, n] with cdf[j] <= target < cdf[j + 1] (the last cell for
    target at the total); cells of no mass are never chosen below the total."""
    j = (cdf <= target[:, None]).sum(axis=1) - 1
    return np.clip(j, 0, cdf.shape[1] - 2)


def invert_linear(f0: np.ndarray, f1: np.ndarray, target: np.ndarray) -> np.ndarray:
    """t in [0, 1] with integral_0^t (f0 + (f1 - f0) x) dx = target: the root of the quadratic
    in the form without cancellation."""
    root = np.sqrt(np.maximum(f0 * f0 + 2.0 * (f1 - f0) * target, 0))
    den = f0 + root
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(den > 0, 2.0 * target / den, 0.5)
    return np.clip(t, 0.0, 1.0)


def invert_sin_cos(b0, h, f0, f1, target) -> np.ndarray:
    """delta in [0, h] with sin_cos_cell(..., delta) = target: Newton's steps kept inside a
    shrinking bracket (bisection where a step would leave it), on the rows not yet converged."""
    delta = h * invert_linear(f0, f1, target / np.where(h > 0, h, 1))  # cos taken as constant
    lo, hi = np.zeros_like(b0), h.copy()
    tolerance = NEWTON_TOLERANCE * sin_cos_cell(b0, h, f0, f1, h)
    rows = np.arange(len(b0))
    for _ in range(NEWTON_STEPS):
        b, w, g0, g1, x = b0[rows], h[rows], f0[rows], f1[rows], delta[rows]
        err = sin_cos_cell(b, w, g0, g1, x) - target[rows]
        open_ = np.abs(err) > tolerance[rows]
        rows, b, w, g0, g1, x, err = (a[open_] for a in (rows, b, w, g0, g1, x, err))
        if rows.size == 0:
            break
        lo[rows] = np.where(err <= 0, x, lo[rows])
        hi[rows] = np.where(err > 0, x, hi[rows])
        slope = (g0 + (g1 - g0) * x / w) * np.cos(b + x)
        with np.errstate(invalid="ignore", divide="ignore"):
            step = x - err / slope
        inside = np.isfinite(step) & (step >= lo[rows]) & (step <= hi[rows])
        delta[rows] = np.where(inside, step, 0.5 * (lo[rows] + hi[rows]))
    return delta


def cosine_direction(xi1: np.ndarray, xi2: np.ndarray) -> np.ndarray:
    """Unit vectors [N, 3] with pdf cos(theta) / pi: a uniform disc projected up (Malley)."""
    radius = np.sqrt(xi1)
    phi = 2 * np.pi * xi2
    return np.stack([radius * np.cos(phi), radius * np.sin(phi),
                     np.sqrt(np.maximum(1 - xi1, 0))], 1)


def check_preset(preset: Preset) -> None:
    if preset.nearest_light:
        raise ValueError(f"quality {preset.name!r} takes the nearest alpha and beta sample: "
                         "sampling follows linear interpolation of the light axes")


class Sampler:
    """Sampling and pdf for one material set; tables are built on first use per codebook copy
    (the set itself, or the float16-rounded one of a compact preset)."""

    def __init__(self):
        self._tables: dict[int, tuple[MaterialSet, Tables]] = {}

    def tables(self, s: MaterialSet) -> Tables:
        held = self._tables.get(id(s))
        if held is None or held[0] is not s:
            held = self._tables[id(s)] = (s, build_tables(s))
        return held[1]

    def forget(self) -> None:
        self._tables.clear()

    # -- the mixture of view taps -------------------------------------------------------------
    def _mixture(self, s: MaterialSet, mat, q: pm.Onion, preset: Preset):
        """Per row the tap weights W [N, K] (clamped at 0), their P2 rows [N, K] and the
        normaliser sum_k W_k Z_k [N]."""
        from mlvq.kernels.reference import view_rows  # here: the reference imports this module
        mrow, weight = view_rows(s, mat, q, preset, np.dtype(np.float64))
        n = len(q.u)
        weight = np.maximum(weight.reshape(n, -1), 0)
        lum = s.m[mrow.reshape(n, -1), 0]
        total = (weight * self.tables(s).alpha_cdf[lum, -1]).sum(axis=1)
        return weight, lum, total

    def onion_pdf(self, s: MaterialSet, q: pm.Onion, mixture) -> np.ndarray:
        """The pdf per solid angle at the (alpha, beta) of visible rows q, given their view
        mixture (`_mixture`): the luminance part and the cosine share, or the cosine alone
        where the view's total luminance is 0."""
        t = self.tables(s)
        g = s.grid
        weight, lum, total = mixture
        alpha = pm.taps_linear(pm.axis_position(q.alpha, -pm.HALF_PI, pm.HALF_PI, g.n_alpha),
                               g.n_alpha)
        beta = pm.taps_linear(pm.beta_position(q, g.n_beta, g.beta_spacing), g.n_beta)
        ia, wa = alpha.index[:, None, :], alpha.weight[:, None, :]
        p1_row = s.p2_index[lum[..., None], ia]                                   # [N, K, A]
        y_b = (t.p1[p1_row[..., None], beta.index[:, None, None, :]]
               * beta.weight[:, None, None, :]).sum(-1)
        y = (y_b * t.p2_scale[lum[..., None], ia] * wa).sum(-1)                  # [N, K]
        cosine = np.cos(q.alpha) * np.cos(q.beta) / np.pi   # cos(theta_i) / pi
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(total > 0, (1 - DEFENSIVE) * (weight * y).sum(1) / total
                            + DEFENSIVE * cosine, cosine)

    def pdf(self, s: MaterialSet, mat, coords: np.ndarray, preset: Preset,
            layout: str = pm.ANGLES) -> np.ndarray:
        """[N] pdf per solid angle of light directions in rows of the evaluate layouts: 0 below
        either horizon, NaN for invalid rows."""
        check_preset(preset)
        q = pm.onion_from_coords(pm.decode_frame(coords, layout, s.azimuth_sign), layout,
                                 np.float64)
        out = np.where(q.valid, 0.0, np.nan)
        rows = np.flatnonzero(q.visible)
        if rows.size:
            q = pm.Onion(*(f[rows] for f in q))
            out[rows] = self.onion_pdf(s, q, self._mixture(s, mat, q, preset))
        return out

    def directions(self, s: MaterialSet, mat, rows: np.ndarray, preset: Preset,
                   layout: str = pm.ANGLES) -> tuple[np.ndarray, np.ndarray]:
        """Sampled light directions for sample rows: the evaluate rows [N, 6 or 8] of
        (texel, light, view) in `layout`, and their pdf [N] (NaN where the row is invalid: NaN,
        a view below the horizon, xi outside [0, 1)). The pdf is the one `pdf` gives for
        those rows, taken at the drawn (alpha, beta) without decoding the view again."""
        check_preset(preset)
        rows = np.asarray(rows, np.float64)
        width = SAMPLE_WIDTH[layout]
        if rows.ndim != 2 or rows.shape[1] != width:
            raise ValueError(f"sample rows must have shape [N, {width}] for the {layout} layout "
                             f"({', '.join(SAMPLE_COLUMNS[layout])}), got {list(rows.shape)}")
        n = len(rows)
        xi = rows[:, -2:]
        view = rows[:, :-2]
        # the view and texel in evaluate terms, with the light at the pole as a placeholder
        light = np.zeros((n, 2)) if layout == pm.ANGLES else np.tile([0.0, 0.0, 1.0], (n, 1))
        # drawn in the decode's frame (azimuths negated for azimuth_sign -1) and mapped back
        probe = pm.decode_frame(np.concatenate([view[:, :2], light, view[:, 2:]], axis=1),
                                layout, s.azimuth_sign)
        q = pm.onion_from_coords(probe, layout, np.float64)
        valid = q.visible & np.isfinite(xi).all(1) & (xi >= 0).all(1) & (xi < 1).all(1)
        alpha = np.zeros(n)
        beta = np.zeros(n)
        pdf = np.full(n, np.nan)
        live = np.flatnonzero(valid)
        if live.size:
            ql = pm.Onion(*(f[live] for f in q))
            mixture = self._mixture(s, mat, ql, preset)
            a, b = self._sample_onion(s, ql, mixture, xi[live, 0], xi[live, 1])
            alpha[live], beta[live] = a, b
            pdf[live] = self.onion_pdf(s, ql._replace(alpha=a, beta=b, sin_beta=np.sin(b)),
                                       mixture)
        # (alpha, beta) to the light direction around the view azimuth (section 2)
        a = -np.cos(beta) * np.sin(alpha)
        b = np.sin(beta)
        c = np.maximum(np.cos(beta) * np.cos(alpha), 0)
        if layout == pm.ANGLES:
            light = np.stack([np.arctan2(np.hypot(a, b), c), q.phi_v + np.arctan2(b, a)], 1)
        else:
            e = np.stack([np.cos(q.phi_v), np.sin(q.phi_v)], 1)
            light = np.stack([a * e[:, 0] - b * e[:, 1], a * e[:, 1] + b * e[:, 0], c], 1)
        first_view = 4 if layout == pm.ANGLES else 5
        coords = pm.decode_frame(np.concatenate([probe[:, :2], light, probe[:, first_view:]],
                                                axis=1), layout, s.azimuth_sign)
        coords[~valid] = np.nan
        return coords, pdf

    def _sample_onion(self, s: MaterialSet, q: pm.Onion, mixture, xi1: np.ndarray,
                      xi2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = self.tables(s)
        weight, lum, total = mixture
        n = len(xi1)
        # the cosine-weighted share, and every row of a view with no luminance
        cosine = (xi1 < DEFENSIVE) | ~(total > 0)
        xi1 = np.where(total > 0, np.where(cosine, xi1 / DEFENSIVE,
                                           (xi1 - DEFENSIVE) / (1 - DEFENSIVE)), xi1)
        xi1 = np.minimum(xi1, np.nextafter(1.0, 0))
        # the tap of the view mixture, then xi1 rescaled within it
        mix = cumulative(weight * t.alpha_cdf[lum, -1])
        target = xi1 * mix[:, -1]
        k = find_cell(mix, target)
        r = np.arange(n)
        share = mix[r, k + 1] - mix[r, k]
        with np.errstate(invalid="ignore", divide="ignore"):
            xi1_k = np.clip(np.where(share > 0, (target - mix[r, k]) / share, 0.5), 0, 1)
        l = lum[r, k]
        # alpha from the P2 row's piecewise-linear marginal
        cdf = t.alpha_cdf[l]
        target = xi1_k * cdf[:, -1]
        j = find_cell(cdf, target)
        m0, m1 = t.marginal[l, j], t.marginal[l, j + 1]
        h = t.alpha_axis[1] - t.alpha_axis[0]
        w = invert_linear(m0, m1, (target - cdf[r, j]) / h)
        alpha = t.alpha_axis[j] + w * h
        # the P1 row: the two around alpha by their share of the conditional over beta
        near, far = (1 - w) * m0, w * m1
        split = xi2 * (near + far)
        upper = split >= near
        with np.errstate(invalid="ignore", divide="ignore"):
            xi2_r = np.where(upper, (split - near) / far, split / near)
        xi2_r = np.clip(np.nan_to_num(xi2_r, nan=0.5), 0, 1)
        row = s.p2_index[l, j + upper]
        # beta from the P1 row
        bcdf = t.beta_cdf[row]
        target = xi2_r * bcdf[:, -1]
        jb = find_cell(bcdf, target)
        x0, x1 = t.beta_axis[jb], t.beta_axis[jb + 1]
        f0, f1 = t.p1[row, jb], t.p1[row, jb + 1]
        rest = target - bcdf[r, jb]
        if s.grid.beta_spacing == "sine":
            sin_beta = x0 + invert_linear(f0, f1, rest / (x1 - x0)) * (x1 - x0)
            beta = np.arcsin(np.clip(sin_beta, -1, 1))
        else:
            beta = x0 + invert_sin_cos(x0, x1 - x0, f0, f1, rest)
        d = cosine_direction(xi1, xi2)  # in the frame of the view azimuth: any frame will do
        alpha_c, beta_c, _ = pm.alpha_beta(d[:, 0], d[:, 1], d[:, 2])
        return np.where(cosine, alpha_c, alpha), np.where(cosine, beta_c, beta)

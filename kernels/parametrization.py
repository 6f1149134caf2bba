"""Coordinates to grid positions (docs/specification.md sections 1-3), vectorized in NumPy.

These are the formulas of the decode, written once in their numerically stable form, in float64
or float32: every function takes arrays of one dtype and returns that dtype. The OpenCL header
`cl/parametrization.h` computes the same function in float32, with the same stable forms but
not statement by statement: it works on VW rows at a time and replaces some steps by exact
float32 ones (float-pair squares for the horizon and pole rules, fma residuals for positions,
the azimuth difference reduced by whole turns of 2pi as a float pair, sincos only for
|phi| > 1e8), where float64 here is exact already.

Stable forms used here and in the kernel (never a division by cos(beta), never acos of a ratio):
- d = phi_i - phi_v is kept exact as d_hi + d_lo (two-difference), and cos d, sin d formed by
  angle addition from d_hi and d_lo, so they stay accurate relative to themselves near their
  zeros (where alpha's sign decides between -pi/2 and +pi/2 at grazing light) and for huge phi;
- `alpha = atan2(-a, c)` with `c = max(cos theta_i, 0)` (theta clamped to [0, pi/2]);
- `beta = atan2(b, hypot(a, c))`, equal to `asin(clamp(b))` for a unit vector but well
  conditioned at beta = +-pi/2, where asin's derivative is infinite; and independent of |w|,
  so the vectors layout needs no normalization of w_i.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

TWO_PI = 2.0 * np.pi
HALF_PI = 0.5 * np.pi
HORIZON_EPS = 1e-6  # theta up to pi/2 + 1e-6 (z down to -1e-6) still counts as grazing
# theta above pi is no direction (most often degrees sent for radians): the row is invalid. The
# limit is pi rounded to float32 (3.14159274, just above pi), so float32(pi) is valid, and the
# float32 kernel and the float64 reference draw the line at the same number.
THETA_MAX = float(np.float32(np.pi))
POLE_EPS = 1e-7  # |projection of w_v on the xy plane| below this: view at the pole, phi_v = 0

ANGLES = "angles"
VECTORS = "vectors"
# The coordinate layouts, the one table of them: each row's columns by name; the width is their
# count.
LAYOUT_COLUMNS = {ANGLES: ("u", "v", "theta_i", "phi_i", "theta_v", "phi_v"),
                  VECTORS: ("u", "v", "wi.x", "wi.y", "wi.z", "wv.x", "wv.y", "wv.z")}
LAYOUT_WIDTH = {name: len(columns) for name, columns in LAYOUT_COLUMNS.items()}


class Onion(NamedTuple):
    """Per-row query in grid terms; `valid` False marks rows that are NaN (bad input),
    `visible` False rows below the horizon (value 0, no codebook read)."""

    u: np.ndarray          # as given (taps_texels reduces them modulo 1)
    v: np.ndarray
    phi_v: np.ndarray      # reduced to [0, 2 pi)
    theta_v: np.ndarray    # clamped to [0, pi/2]
    alpha: np.ndarray      # [-pi/2, pi/2]
    beta: np.ndarray       # [-pi/2, pi/2]
    sin_beta: np.ndarray   # sin(beta); the "sine" spacing's axis
    valid: np.ndarray
    visible: np.ndarray


def wrap_unit(x: np.ndarray) -> np.ndarray:
    """x modulo 1 into [0, 1). If rounding lands on 1 (x a tiny negative number), the largest
    value below 1 stands in, which selects the last texel as exact arithmetic would."""
    f = x - np.floor(x)
    below_one = np.nextafter(np.ones((), x.dtype), np.zeros((), x.dtype))
    return np.where(f >= 1, below_one, f)


def reduce_angle(s: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The angle with sine s and cosine c, in [0, 2 pi)."""
    a = np.arctan2(s, c)
    two_pi = np.asarray(TWO_PI, a.dtype)
    a = np.where(a < 0, a + two_pi, a)
    return np.where(a >= two_pi, np.zeros((), a.dtype), a)


def horizon_limit(dtype: np.dtype) -> float:
    """Largest theta of `dtype` that is not below the horizon (theta <= pi/2 + 1e-6)."""
    limit = np.asarray(HALF_PI + HORIZON_EPS, np.float64)
    t = limit.astype(dtype)
    if t > limit:
        t = np.nextafter(t, np.zeros((), dtype))
    return t


def two_difference(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x - y as hi + lo exactly (Knuth's TwoSum on x and -y)."""
    hi = x - y
    back = hi - x
    return hi, (x - (hi - back)) - (y + back)


def onion_abc(theta_i: np.ndarray, phi_i: np.ndarray, phi_v: np.ndarray):
    """(a, b, c) of section 2 for the angles layout, theta_i already clamped to [0, pi/2]."""
    d_hi, d_lo = two_difference(phi_i, phi_v)
    cos_dh, sin_dh = np.cos(d_hi), np.sin(d_hi)
    cos_dl, sin_dl = np.cos(d_lo), np.sin(d_lo)
    sin_ti = np.sin(theta_i)
    return (sin_ti * (cos_dh * cos_dl - sin_dh * sin_dl),
            sin_ti * (sin_dh * cos_dl + cos_dh * sin_dl),
            np.maximum(np.cos(theta_i), np.zeros((), theta_i.dtype)))


def alpha_beta(a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """alpha, beta and sin(beta) from (a, b, c), which need not be unit length."""
    h = np.hypot(a, c)
    alpha = np.arctan2(-a, c)
    beta = np.arctan2(b, h)
    norm = np.hypot(h, b)
    with np.errstate(invalid="ignore", divide="ignore"):
        sin_beta = np.where(norm > 0, b / norm, np.zeros((), b.dtype))
    return alpha, beta, sin_beta


def scale_exactly(w: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Rows of w scaled by the power of two that brings their norm n near 1 (exact, unlike w / n;
    keeps the products below from overflowing or underflowing)."""
    _, e = np.frexp(np.where(np.isfinite(n) & (n > 0), n, 1))
    return np.ldexp(w, -e[:, None])


def norm3(w: np.ndarray) -> np.ndarray:
    """|w| of rows [N, 3] without overflow or underflow for huge or tiny vectors."""
    return np.hypot(np.hypot(w[:, 0], w[:, 1]), w[:, 2])


def onion_from_coords(coords: np.ndarray, layout: str = ANGLES, dtype=np.float64) -> Onion:
    """Rows of the angles layout (u, v, theta_i, phi_i, theta_v, phi_v) or the vectors layout
    (u, v, wi.xyz, wv.xyz) to grid terms, computed in `dtype`."""
    x = np.asarray(coords).astype(dtype, copy=False)
    width = LAYOUT_WIDTH[layout]
    if x.ndim != 2 or x.shape[1] != width:
        raise ValueError(f"coords must have shape [N, {width}] for the {layout} layout, "
                         f"got {list(x.shape)}")
    zero = np.zeros((), dtype)
    half_pi = np.asarray(HALF_PI, dtype)
    valid = np.isfinite(x).all(axis=1)
    x = np.where(valid[:, None], x, zero)  # keep NaN out of the arithmetic; rows are masked
    u, v = x[:, 0], x[:, 1]
    if layout == ANGLES:
        ti, pi_, tv, pv = x[:, 2], x[:, 3], x[:, 4], x[:, 5]
        theta_max = np.asarray(THETA_MAX, dtype)
        valid &= (ti >= 0) & (tv >= 0) & (ti <= theta_max) & (tv <= theta_max)
        limit = horizon_limit(dtype)
        visible = valid & (ti <= limit) & (tv <= limit)
        ti = np.minimum(ti, half_pi)
        tv = np.minimum(tv, half_pi)
        a, b, c = onion_abc(ti, pi_, pv)
        phi_v = reduce_angle(np.sin(pv), np.cos(pv))
    else:
        wi, wv = x[:, 2:5], x[:, 5:8]
        ni, nv = norm3(wi), norm3(wv)
        valid &= (ni > 0) & (nv > 0)
        eps = np.asarray(HORIZON_EPS, dtype)
        visible = valid & (wi[:, 2] >= -eps * ni) & (wv[:, 2] >= -eps * nv)
        wi, wv = scale_exactly(wi, ni), scale_exactly(wv, nv)
        nv = norm3(wv)
        # rho * a and rho * b (rho = |wv.xy|): products of float32 values are exact in float64,
        # so alpha's sign next to the onion's pole is the exact one (the kernel uses fma for it)
        rho = np.hypot(wv[:, 0], wv[:, 1])
        pole = rho <= np.asarray(POLE_EPS, dtype) * nv
        one = np.ones((), dtype)
        tv = np.minimum(np.arctan2(rho, np.maximum(wv[:, 2], zero)), half_pi)
        a = np.where(pole, wi[:, 0], wi[:, 0] * wv[:, 0] + wi[:, 1] * wv[:, 1])
        b = np.where(pole, wi[:, 1], wi[:, 1] * wv[:, 0] - wi[:, 0] * wv[:, 1])
        c = np.maximum(wi[:, 2], zero) * np.where(pole, one, rho)
        phi_v = np.where(pole, zero, reduce_angle(wv[:, 1], wv[:, 0]))
    alpha, beta, sin_beta = alpha_beta(a, b, c)
    return Onion(u, v, phi_v, tv, alpha, beta, sin_beta, valid, visible)


# -- positions on the grids -------------------------------------------------------------------

class Taps(NamedTuple):
    """Sample indices and weights on one axis, shape [N, K] (K = 2 linear, 1 nearest)."""

    index: np.ndarray
    weight: np.ndarray


def linear_position(t: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Clamped position t on an axis of n >= 2 samples -> (i0, w) with i0 in [0, n - 2]."""
    t = np.clip(t, 0, n - 1)
    i0 = np.minimum(np.floor(t), n - 2)
    return i0.astype(np.int64), t - i0


def taps_linear(t: np.ndarray, n: int, nearest: bool = False) -> Taps:
    i0, w = linear_position(t, n)
    if nearest:
        i = np.where(w > 0.5, i0 + 1, i0)  # ties go to the lower sample
        return Taps(i[:, None], np.ones_like(w)[:, None])
    return Taps(np.stack([i0, i0 + 1], axis=1), np.stack([1 - w, w], axis=1))


def taps_cyclic(phi: np.ndarray, n: int, nearest: bool = False) -> Taps:
    """phi in [0, 2 pi) on the cyclic grid k * 2pi / n."""
    t = phi * np.asarray(n / TWO_PI, phi.dtype)
    i0 = np.floor(t)
    w = t - i0
    i0 = i0.astype(np.int64)
    i0 = np.where(i0 >= n, 0, i0)
    if nearest:
        i = np.where(w > 0.5, i0 + 1, i0) % n
        return Taps(i[:, None], np.ones_like(w)[:, None])
    return Taps(np.stack([i0, (i0 + 1) % n], axis=1), np.stack([1 - w, w], axis=1))


def axis_position(x: np.ndarray, lo: float, hi: float, n: int) -> np.ndarray:
    """Position of x on n samples spread evenly over [lo, hi]."""
    return (x - np.asarray(lo, x.dtype)) * np.asarray((n - 1) / (hi - lo), x.dtype)


class BetaSpacing(NamedTuple):
    """How the beta axis's samples are spread: evenly over `field` of the Onion, from lo to
    hi; `to_beta` maps that axis's values back to beta (radians)."""

    field: str
    lo: float
    hi: float
    to_beta: Callable[[np.ndarray], np.ndarray]


# the grid's beta_spacing values (docs/specification.md section 3); the kernel's BETA_SINE
# selects the sine form, BETA_SINE_NODES the sine_nodes form. sine_nodes has the samples of
# sine (evenly spread in sin beta) but BTFbase's weights: linear in the angle between them.
BETA_SPACINGS: dict[str, BetaSpacing] = {
    "angle": BetaSpacing("beta", -HALF_PI, HALF_PI, lambda t: t),
    "sine": BetaSpacing("sin_beta", -1.0, 1.0, lambda t: np.arcsin(np.clip(t, -1.0, 1.0))),
    "sine_nodes": BetaSpacing("sin_beta", -1.0, 1.0, lambda t: np.arcsin(np.clip(t, -1.0, 1.0))),
}
# how luminance P1 rows are interpolated along beta (chroma I1 rows always linearly)
BETA_INTERPOLATIONS = ("linear", "hermite")


def beta_position(q: Onion, n_beta: int, spacing: str) -> np.ndarray:
    s = BETA_SPACINGS[spacing]
    t = axis_position(getattr(q, s.field), s.lo, s.hi, n_beta)
    if spacing != "sine_nodes":
        return t
    # the interval from sin beta, the weight from the angle: i + (beta - b_i) / (b_i+1 - b_i)
    i = np.minimum(np.floor(np.clip(t, 0, n_beta - 1)), n_beta - 2)
    nodes = beta_samples(n_beta, spacing).astype(t.dtype)
    k = i.astype(np.int64)
    return i + (q.beta - nodes[k]) / (nodes[k + 1] - nodes[k])


def taps_hermite(t: np.ndarray, n: int) -> Taps:
    """BTFbase's cubic Hermite on an axis of n >= 2 samples, as three taps (i0 - 1, i0, i0 + 1)
    with the original's tangents: m0 = (p1 - p_-1) / 2 (p1 - p0 at the first interval) and
    m1 = (p1 - p0) / 2 (p1 - p0 at the last interval)."""
    i0, w = linear_position(t, n)
    one, half = np.ones((), w.dtype), np.asarray(0.5, w.dtype)
    t2 = w * w
    t3 = t2 * w
    h01 = -2 * t3 + 3 * t2
    h00 = one - h01
    h11 = t3 - t2
    h10 = h11 - t2 + w
    first, last = i0 == 0, i0 == n - 2
    m0_of_p1 = np.where(first, h10, half * h10)   # m0's share of p1 ...
    m1 = np.where(last, h11, half * h11)          # m1 = c (p1 - p0)
    w_prev = np.where(first, 0, -half * h10)
    w0 = h00 - np.where(first, h10, 0) - m1
    w1 = h01 + m0_of_p1 + m1
    index = np.stack([np.maximum(i0 - 1, 0), i0, i0 + 1], axis=1)
    return Taps(index, np.stack([w_prev, w0, w1], axis=1))


def mirror_azimuths(coords: np.ndarray, layout: str) -> np.ndarray:
    """The rows with both azimuths negated (phi_i, phi_v; the y components of w_i and w_v)."""
    out = np.array(coords, copy=True)
    for column in ("phi_i", "phi_v") if layout == ANGLES else ("wi.y", "wv.y"):
        k = LAYOUT_COLUMNS[layout].index(column)
        out[:, k] = -out[:, k]
    return out


def decode_frame(coords: np.ndarray, layout: str, azimuth_sign: int) -> np.ndarray:
    """The rows as a set's decode reads them: both azimuths negated where its azimuth_sign is
    -1 (section 4). The map is its own inverse and keeps solid angle, so a sampler that draws in
    this frame maps its directions back with it and keeps its pdf."""
    return mirror_azimuths(coords, layout) if azimuth_sign < 0 else coords


def beta_samples(n_beta: int, spacing: str) -> np.ndarray:
    """beta (radians, float64) of the n_beta samples of the axis."""
    s = BETA_SPACINGS[spacing]
    return s.to_beta(s.lo + np.arange(n_beta) * (s.hi - s.lo) / (n_beta - 1))


def texel_floor(x: np.ndarray, size: int) -> np.ndarray:
    """floor(x * size) exactly, for float32 or float64 x in [0, 1): the product of a float32 and
    an integer below 2**29 is exact in float64."""
    return np.minimum(np.floor(x.astype(np.float64) * size).astype(np.int64), size - 1)


def texel_index(u: np.ndarray, size: int) -> np.ndarray:
    """The texel under u (any real, period 1) on an axis of `size` texels: computed in float64,
    where u mod 1 is exact for float32 u (the kernel reaches the same index with fma tests)."""
    return texel_floor(wrap_unit(u.astype(np.float64)), size)


def taps_texels(u: np.ndarray, v: np.ndarray, width: int, height: int, bilinear: bool):
    """Flat texel indices (row j = v, column i = u) and weights, shape [N, 1] or [N, 4], for u, v
    as given (any real, period 1)."""
    if not bilinear:
        i, j = texel_index(u, width), texel_index(v, height)
        return (j * width + i)[:, None], np.ones_like(u)[:, None]
    u, v = wrap_unit(u), wrap_unit(v)
    half = np.asarray(0.5, u.dtype)
    s = u * np.asarray(width, u.dtype) - half
    t = v * np.asarray(height, v.dtype) - half
    s0, t0 = np.floor(s), np.floor(t)
    ws, wt = s - s0, t - t0
    i0 = s0.astype(np.int64) % width
    j0 = t0.astype(np.int64) % height
    i1, j1 = (i0 + 1) % width, (j0 + 1) % height
    index = np.stack([j0 * width + i0, j0 * width + i1, j1 * width + i0, j1 * width + i1], axis=1)
    weight = np.stack([(1 - ws) * (1 - wt), ws * (1 - wt), (1 - ws) * wt, ws * wt], axis=1)
    return index, weight

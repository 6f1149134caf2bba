"""Coordinates to grid positions (docs/specification.md sections 1-3) and the colour models (section 4).

Property tests run in float64 and float32. The float64 expectations are written here from the
contract's formulas (a "textbook" implementation) or from exact rational arithmetic
(`fractions.Fraction`), never from the code under test.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from mlvq.kernels import parametrization as pm
from mlvq.kernels.colour import from_rgb, to_rgb
from mlvq.testing import direction, random_coords, to_vectors

F32_HALF_PI = float(np.float32(np.pi / 2))  # slightly above pi/2
DTYPES = [np.float64, np.float32]
DT_IDS = ["float64", "float32"]
SETTINGS = settings(max_examples=150, deadline=None)

# -- strategies ------------------------------------------------------------------------------

theta_edges = st.sampled_from([0.0, -0.0, 1e-30, 1e-8, math.pi / 2, F32_HALF_PI,
                               math.pi / 2 + 5e-7, math.pi / 2 + 1e-6])
theta64 = st.one_of(theta_edges, st.floats(0.0, math.pi / 2))
phi64 = st.one_of(st.sampled_from([0.0, -0.0, math.pi, -math.pi, 2 * math.pi, 1e4, -1e4,
                                   float(np.float32(2 * np.pi))]),
                  st.floats(-1e4, 1e4))
unit64 = st.floats(-10.0, 10.0)


def f32(x: float) -> float:
    return float(np.float32(x))


def angle_row(u, v, ti, pi_, tv, pv):
    return [u, v, ti, pi_, tv, pv]


rows = st.builds(angle_row, unit64, unit64, theta64, phi64, theta64, phi64)


def onion(rows_, dtype=np.float64, layout=pm.ANGLES):
    return pm.onion_from_coords(np.asarray(rows_, dtype).reshape(-1, pm.LAYOUT_WIDTH[layout]),
                                layout, dtype)


def textbook(theta_i, phi_i, phi_v):
    """docs/specification.md section 2, literally, in float64 (scalars)."""
    d = phi_i - phi_v
    a = math.sin(theta_i) * math.cos(d)
    b = math.sin(theta_i) * math.sin(d)
    c = math.cos(theta_i)
    return math.atan2(-a, c), math.asin(min(max(b, -1.0), 1.0))


def reconstruct(alpha, beta, phi_v):
    """The light direction from (alpha, beta) in the view-azimuth frame, float64 [N, 3]."""
    alpha, beta, phi_v = (np.asarray(x, np.float64) for x in (alpha, beta, phi_v))
    e = np.stack([np.cos(phi_v), np.sin(phi_v), np.zeros_like(phi_v)], axis=1)
    e_perp = np.stack([-np.sin(phi_v), np.cos(phi_v), np.zeros_like(phi_v)], axis=1)
    z = np.array([0.0, 0.0, 1.0])
    return ((np.cos(beta) * -np.sin(alpha))[:, None] * e + np.sin(beta)[:, None] * e_perp
            + (np.cos(beta) * np.cos(alpha))[:, None] * z)


def circ_dist(x, y):
    d = np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)) % (2 * np.pi)
    return np.minimum(d, 2 * np.pi - d)


def round_to(fr: Fraction, dtype) -> np.floating:
    """Correctly rounded (ties to even) conversion of an exact rational to `dtype`."""
    f = np.asarray(float(fr), dtype)
    best = None
    for c in (np.nextafter(f, dtype(-np.inf)), f, np.nextafter(f, dtype(np.inf))):
        err = abs(Fraction(float(c)) - fr)
        key = (err, int(np.asarray(c).view(np.uint64 if dtype == np.float64 else np.uint32)) & 1)
        if best is None or key < best[0]:
            best = (key, c)
    return best[1]


# -- alpha, beta ranges ----------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@SETTINGS
@given(r=rows)
@example(r=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
@example(r=[0.0, 0.0, F32_HALF_PI, 1e4, F32_HALF_PI, -1e4])
@example(r=[0.0, 0.0, F32_HALF_PI, math.pi / 2, 0.3, 0.0])
@example(r=[0.0, 0.0, F32_HALF_PI, -math.pi / 2, 0.3, 0.0])
@example(r=[-1e-30, 1.0, math.pi / 2 + 1e-6, -9999.5, 1e-30, 9999.7])
def test_ranges(dtype, r):
    q = onion(r, dtype)
    assert q.valid.all() and q.visible.all()
    half_pi = dtype(np.pi / 2)  # the dtype's pi/2 (float32(pi/2) > pi/2)
    for name in ("alpha", "beta"):
        x = getattr(q, name)
        assert x.dtype == dtype
        assert np.isfinite(x).all() and (np.abs(x) <= half_pi).all(), (name, x)
    assert (q.theta_v >= 0).all() and (q.theta_v <= half_pi).all()
    assert (q.phi_v >= 0).all() and (q.phi_v < dtype(2 * np.pi)).all()
    for name in ("u", "v"):  # kept as given; wrap_unit reduces them into [0, 1)
        x = pm.wrap_unit(getattr(q, name))
        assert (x >= 0).all() and (x < 1).all()
    assert (np.abs(q.sin_beta) <= 1).all()
    np.testing.assert_allclose(q.sin_beta, np.sin(q.beta.astype(np.float64)),
                               atol=1e-12 if dtype == np.float64 else 2e-6)


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
def test_ranges_on_an_edge_grid(dtype):
    thetas = [0.0, 1e-30, 1e-7, 0.5, math.pi / 2, F32_HALF_PI, math.pi / 2 + 1e-6]
    phis = [0.0, 1e-30, -1e-30, math.pi / 2, math.pi, -math.pi, 2 * math.pi,
            f32(2 * np.pi), 1e4, -1e4, 12345.678, -3.5e3]
    grid = np.array([[0.5, 0.5, ti, pi_, tv, pv] for ti in thetas for pi_ in phis
                     for tv in thetas[:3] for pv in phis])
    q = onion(grid, dtype)
    half_pi = dtype(np.pi / 2)
    assert q.valid.all() and q.visible.all()
    assert (np.abs(q.alpha) <= half_pi).all() and (np.abs(q.beta) <= half_pi).all()
    assert np.isfinite(q.alpha).all() and np.isfinite(q.beta).all()
    assert (q.phi_v >= 0).all() and (q.phi_v < dtype(2 * np.pi)).all()


# -- textbook formulas (float64) -------------------------------------------------------------

@SETTINGS
@given(ti=theta64, pi_=phi64, pv=phi64)
@example(ti=0.0, pi_=1e4, pv=-1e4)
@example(ti=math.pi / 2, pi_=1.0, pv=1.0 + math.pi)
@example(ti=1.2, pi_=-9876.5, pv=3.25)
def test_matches_textbook_float64(ti, pi_, pv):
    q = onion([[0.3, 0.7, ti, pi_, 0.4, pv]])
    ti_c = min(ti, math.pi / 2)
    alpha_t, beta_t = textbook(ti_c, pi_, pv)
    d = pi_ - pv
    d_err = abs(float(Fraction(pi_) - Fraction(pv) - Fraction(d)))  # rounding of d in textbook
    db = d_err + 1e-15
    cos_beta = math.cos(beta_t)
    tol_beta = 1e-14 + 2 * min(db / max(cos_beta, 1e-300), math.sqrt(2 * db))
    tol_alpha = 1e-14 + 2 * db / max(cos_beta, 1e-300)
    assert abs(float(q.beta[0]) - beta_t) <= tol_beta
    assert abs(float(q.alpha[0]) - alpha_t) <= tol_alpha
    if abs(d) < 10:  # d exact enough: the two agree to a few ulps away from the poles
        assume(cos_beta > 1e-3)
        assert abs(float(q.alpha[0]) - alpha_t) <= 1e-12
        assert abs(float(q.beta[0]) - beta_t) <= 1e-12


def test_textbook_reference_values():
    """Hand-worked values of section 2, checking both the textbook and the code."""
    t = 0.7
    cases = [  # (phi_i - phi_v, alpha, beta)
        (math.pi, t, 0.0), (0.0, -t, 0.0), (math.pi / 2, 0.0, t), (-math.pi / 2, 0.0, -t)]
    for d, alpha, beta in cases:
        a_t, b_t = textbook(t, 1.0 + d, 1.0)
        assert a_t == pytest.approx(alpha, abs=1e-12) and b_t == pytest.approx(beta, abs=1e-12)
        q = onion([[0, 0, t, 1.0 + d, 0.5, 1.0]])
        assert float(q.alpha[0]) == pytest.approx(alpha, abs=1e-12)
        assert float(q.beta[0]) == pytest.approx(beta, abs=1e-12)


# -- mirror and retro ------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@SETTINGS
@given(ti=st.floats(0.0, math.pi / 2), pv=st.floats(-1e3, 1e3))
def test_mirror_and_retro(dtype, ti, pv):
    tol = 1e-12 if dtype == np.float64 else 3e-6 * (1 + abs(pv) / 100)
    pv_ = float(dtype(pv))
    ti_ = float(dtype(ti))
    # retro: phi_i == phi_v exactly, so d = 0 exactly
    q = onion([[0, 0, ti_, pv_, 0.5, pv_]], dtype)
    assert float(q.alpha[0]) == pytest.approx(-min(ti_, math.pi / 2), abs=tol)
    assert float(q.beta[0]) == 0.0
    # mirror: d = pi (as close as the dtype gets)
    pm_ = float(dtype(pv_ + math.pi))
    q = onion([[0, 0, ti_, pm_, 0.5, pv_]], dtype)
    d_err = abs(float(Fraction(pm_) - Fraction(pv_) - Fraction(math.pi)))  # how far from pi
    assert float(q.alpha[0]) == pytest.approx(min(ti_, math.pi / 2), abs=tol + 2 * d_err)
    assert abs(float(q.beta[0])) <= tol + 2 * d_err


def test_mirror_and_retro_at_grazing_float32():
    h = np.float32(np.pi / 2)
    q = onion([[0, 0, h, np.pi, 0.2, 0.0], [0, 0, h, 0.0, 0.2, 0.0]], np.float32)
    assert q.visible.all()
    np.testing.assert_allclose(q.alpha, [np.pi / 2, -np.pi / 2], atol=2e-7)
    np.testing.assert_allclose(q.beta, [0, 0], atol=2e-7)


# -- continuity across the phi wrap ----------------------------------------------------------

@SETTINGS
@given(ti=theta64, pi_=st.floats(-1e3, 1e3), pv=st.floats(-1e3, 1e3), k=st.sampled_from([-1, 1]))
def test_phi_wrap_invariance_float64(ti, pi_, pv, k):
    base = onion([[0.1, 0.2, ti, pi_, 0.6, pv]])
    shifted_view = onion([[0.1, 0.2, ti, pi_ + k * 2 * math.pi, 0.6, pv + k * 2 * math.pi]])
    shifted_light = onion([[0.1, 0.2, ti, pi_ + k * 2 * math.pi, 0.6, pv]])
    shifted_both_ways = onion([[0.1, 0.2, ti, pi_, 0.6, pv - k * 2 * math.pi]])
    for other in (shifted_view, shifted_light, shifted_both_ways):
        # alpha is undefined at the onion's poles (beta = +-pi/2, cos beta ~ 0), where every
        # alpha names the same direction; the reconstruction below covers those rows
        if math.cos(float(base.beta[0])) > 1e-3:
            assert abs(float(other.alpha[0] - base.alpha[0])) <= 1e-9
        assert abs(float(other.beta[0] - base.beta[0])) <= 1e-9
        assert circ_dist(other.phi_v, base.phi_v)[0] <= 1e-9
    # light directions agree exactly (frame independent)
    for other in (shifted_view, shifted_light, shifted_both_ways):
        np.testing.assert_allclose(reconstruct(other.alpha, other.beta, other.phi_v),
                                   reconstruct(base.alpha, base.beta, base.phi_v), atol=1e-9)


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
def test_phi_v_near_0_and_2pi_are_neighbours(dtype):
    """phi_v just below 0 (which reduces next to 2pi), at 0, at 2pi and just above give close
    positions on the cyclic axis: the interpolated value of a smooth periodic function is
    continuous across the wrap."""
    n = 8
    grid = np.arange(n) * 2 * np.pi / n
    f = np.cos(grid) + 0.5 * np.sin(2 * grid + 1.0)
    lip = np.abs(np.diff(np.append(f, f[0]))).max() * n / (2 * np.pi)  # slope of the interpolant
    tiny = [0.0, 1e-30, 1e-12, 1e-7, 1e-4, 1e-2]
    pv = np.array([s * t for t in tiny for s in (1, -1)]
                  + [2 * np.pi + s * t for t in tiny for s in (1, -1)]
                  + [float(np.float32(2 * np.pi)), float(np.nextafter(np.float32(2 * np.pi), 0))])
    coords = np.zeros((len(pv), 6))
    coords[:, 2:5] = 0.5
    coords[:, 5] = pv
    q = onion(coords, dtype)
    taps = pm.taps_cyclic(q.phi_v, n)
    assert ((taps.index >= 0) & (taps.index < n)).all()
    g = (taps.weight.astype(np.float64) * f[taps.index]).sum(axis=1)
    g0 = f[0]
    dist = circ_dist(pv.astype(dtype), 0.0)
    slack = 1e-12 if dtype == np.float64 else 2e-6
    assert (np.abs(g - g0) <= lip * dist + slack).all(), np.c_[pv, q.phi_v, g - g0]


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@SETTINGS
@given(phi1=st.floats(0, 2 * math.pi, exclude_max=True), dphi=st.floats(-0.05, 0.05),
       n=st.integers(1, 30))
def test_cyclic_interpolation_lipschitz(dtype, phi1, dphi, n):
    grid = np.arange(n) * 2 * np.pi / n
    f = np.cos(grid + 0.3) + 0.25 * np.cos(3 * grid)
    lip = np.abs(np.diff(np.append(f, f[0]))).max() * n / (2 * np.pi)
    phis = np.array([phi1, phi1 + dphi])
    q = onion(np.c_[np.zeros((2, 2)), np.full((2, 3), 0.5), phis], dtype)
    taps = pm.taps_cyclic(q.phi_v, n)
    g = (taps.weight.astype(np.float64) * f[taps.index]).sum(axis=1)
    slack = 1e-12 if dtype == np.float64 else 3e-6 * (1 + lip)
    assert abs(g[1] - g[0]) <= lip * circ_dist(q.phi_v[0], q.phi_v[1]) + slack


# -- the inverse direction -------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@SETTINGS
@given(r=rows)
@example(r=[0, 0, 0.0, 5.0, 0.0, 1.0])
@example(r=[0, 0, math.pi / 2, 1e4, math.pi / 2, -1e4])
@example(r=[0, 0, F32_HALF_PI, math.pi / 2 + 1.0, 0.2, 1.0])
def test_inverse_direction(dtype, r):
    r = [float(dtype(x)) for x in r]
    q = onion(r, dtype)
    got = reconstruct(q.alpha, q.beta, q.phi_v)
    want = direction(np.array([min(r[2], math.pi / 2)]), np.array([r[3]]))
    tol = 1e-12 if dtype == np.float64 else 2e-6
    np.testing.assert_allclose(got, want, atol=tol)
    # and phi_v is the view azimuth, theta_v the view polar angle
    np.testing.assert_allclose(direction(q.theta_v.astype(np.float64), q.phi_v.astype(np.float64)),
                               direction(np.array([min(r[4], math.pi / 2)]), np.array([r[5]])),
                               atol=tol)


def test_inverse_direction_sign_convention():
    """a = wi.e > 0 (light on the view side) gives alpha < 0; b = wi.e_perp > 0 gives beta > 0."""
    q = onion([[0, 0, 0.5, 0.3, 0.5, 0.3],            # light azimuth = view azimuth
               [0, 0, 0.5, 0.3 + math.pi / 2, 0.5, 0.3]])  # light 90 deg counter-clockwise
    assert q.alpha[0] < -0.4 and abs(q.beta[0]) < 1e-12
    assert abs(q.alpha[1]) < 1e-12 and q.beta[1] > 0.4


# -- the vectors layout ----------------------------------------------------------------------

def vectors64(r):
    r = np.asarray(r, np.float64).reshape(-1, 6)
    return np.concatenate([r[:, :2], direction(r[:, 2], r[:, 3]), direction(r[:, 4], r[:, 5])], 1)


def light_dir(q):
    return reconstruct(q.alpha, q.beta, q.phi_v)


@SETTINGS
@given(r=rows)
@example(r=[0, 0, 0.3, 1.0, 0.0, 2.0])  # view at the pole
@example(r=[0, 0, 0.0, 1.0, 0.5, 2.0])  # light at the pole
def test_layouts_agree_float64(r):
    r = np.asarray(r, np.float64)
    r[[2, 4]] = np.minimum(r[[2, 4]], np.pi / 2)  # vectors of grazing directions
    qa = onion(r)
    qv = onion(vectors64(r), layout=pm.VECTORS)
    assert qv.valid.all() and qv.visible.all()
    np.testing.assert_allclose(light_dir(qv), light_dir(qa), atol=1e-12)
    np.testing.assert_allclose(qv.theta_v, qa.theta_v, atol=1e-12)
    np.testing.assert_allclose(qv.u, qa.u, atol=0)
    if math.sin(r[4]) > 1e-3:  # away from the view pole the frames are the same
        assert circ_dist(qv.phi_v, qa.phi_v)[0] <= 1e-12 / math.sin(r[4]) + 1e-14
        if math.cos(float(qa.beta[0])) > 1e-3:
            assert abs(float(qv.alpha[0] - qa.alpha[0])) <= 1e-9
        assert abs(float(qv.beta[0] - qa.beta[0])) <= 1e-7


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
def test_layouts_agree_with_to_vectors(dtype):
    coords = random_coords(3000, seed=5)
    qa = onion(coords, dtype)
    qv = onion(to_vectors(coords), dtype, pm.VECTORS)
    assert qv.valid.all() and qv.visible.all() and qa.visible.all()
    tol = 2e-6  # to_vectors rounds the vectors to float32
    np.testing.assert_allclose(light_dir(qv), light_dir(qa), atol=tol)
    np.testing.assert_allclose(qv.theta_v, qa.theta_v, atol=tol)
    np.testing.assert_array_equal(qv.u, qa.u)
    np.testing.assert_array_equal(qv.v, qa.v)
    ok = (np.sin(coords[:, 4]) > 0.05) & (np.cos(qa.beta) > 0.05)
    assert ok.mean() > 0.8
    np.testing.assert_allclose(qv.alpha[ok], qa.alpha[ok], atol=1e-4)
    np.testing.assert_allclose(qv.beta[ok], qa.beta[ok], atol=1e-4)
    assert (circ_dist(qv.phi_v[ok], qa.phi_v[ok]) <= 1e-4).all()


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@SETTINGS
@given(r=rows, si=st.floats(1e-3, 1e3), sv=st.floats(1e-3, 1e3))
@example(r=[0.1, 0.2, 0.4, 1.0, 0.7, 2.0], si=0.5, sv=2.0 ** 40)
@example(r=[0.1, 0.2, 0.4, 1.0, 0.7, 2.0], si=2.0 ** -40, sv=1.0)
def test_vectors_scale_invariant(dtype, r, si, sv):
    r = list(r)
    r[2], r[4] = min(r[2], math.pi / 2), min(r[4], math.pi / 2)  # not exactly on the horizon
    vec = vectors64(r)
    scaled = vec.copy()
    scaled[:, 2:5] *= si
    scaled[:, 5:8] *= sv
    q1 = onion(vec, dtype, pm.VECTORS)
    q2 = onion(scaled, dtype, pm.VECTORS)
    assert (q1.valid == q2.valid).all() and (q1.visible == q2.visible).all()
    tol = 1e-12 if dtype == np.float64 else 2e-6
    np.testing.assert_allclose(light_dir(q2), light_dir(q1), atol=tol)
    np.testing.assert_allclose(direction(q2.theta_v.astype(float), q2.phi_v.astype(float)),
                               direction(q1.theta_v.astype(float), q1.phi_v.astype(float)),
                               atol=tol)


@pytest.mark.parametrize("dtype,scale", [(np.float32, 1e20), (np.float32, 1e-23),
                                         (np.float64, 1e200), (np.float64, 1e-170)],
                         ids=["float32-1e20", "float32-1e-23", "float64-1e200", "float64-1e-170"])
def test_vectors_scale_invariant_extreme(dtype, scale):
    base = np.array([[0.1, 0.2, 0.5, 0.5, -0.5, 0.1, 0.2, 0.9],   # light below the horizon
                     [0.1, 0.2, 0.5, 0.5, 0.5, 0.1, 0.2, 0.9]])
    scaled = base.copy()
    scaled[:, 2:] *= scale
    q1 = onion(base, dtype, pm.VECTORS)
    with np.errstate(over="ignore", under="ignore"):
        q2 = onion(scaled, dtype, pm.VECTORS)
    np.testing.assert_array_equal(q2.valid, q1.valid)
    np.testing.assert_array_equal(q2.visible, q1.visible)
    np.testing.assert_allclose(q2.phi_v, q1.phi_v, rtol=1e-5)
    np.testing.assert_allclose(q2.alpha, q1.alpha, atol=1e-5)


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
def test_view_at_pole_in_vectors_layout(dtype):
    wi = direction(np.array([0.6]), np.array([2.5]))[0]
    rows_ = [[0.2, 0.3, *wi, 0.0, 0.0, 1.0],
             [0.2, 0.3, *(wi * 7), 0.0, 0.0, 0.25],
             [0.2, 0.3, *wi, 1e-9, -1e-9, 1.0],      # projection below 1e-7: still the pole
             [0.2, 0.3, *wi, -3e-8, 2e-8, 1.0]]
    q = onion(rows_, dtype, pm.VECTORS)
    assert q.visible.all()
    np.testing.assert_array_equal(q.phi_v, 0)
    np.testing.assert_allclose(q.theta_v, 0, atol=1e-7)
    # the frame is e = (1, 0): same as the angles layout with phi_v = 0
    qa = onion([[0.2, 0.3, 0.6, 2.5, 0.0, 0.0]], dtype)
    tol = 1e-12 if dtype == np.float64 else 1e-6
    np.testing.assert_allclose(q.alpha, np.full(4, qa.alpha[0]), atol=tol)
    np.testing.assert_allclose(q.beta, np.full(4, qa.beta[0]), atol=tol)
    # a view clearly off the pole has its own azimuth
    off = onion([[0.2, 0.3, *wi, 0.0, 1e-3, 1.0]], dtype, pm.VECTORS)
    assert float(off.phi_v[0]) == pytest.approx(np.pi / 2, abs=1e-6)


# -- horizon, clamping and invalid rows ------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@pytest.mark.parametrize("column", [2, 4], ids=["theta_i", "theta_v"])
def test_horizon_rule_angles(dtype, column):
    limit = math.pi / 2 + 1e-6
    if dtype == np.float32:
        t = [np.float32(np.pi / 2)]
        for _ in range(20):
            t.append(np.nextafter(t[-1], np.float32(4)))
        thetas = np.array(t, np.float32).astype(np.float64)
    else:
        thetas = np.array([np.pi / 2, np.nextafter(np.pi / 2, 4), np.pi / 2 + 5e-7,
                           limit - 1e-15, limit, limit + 1e-15, limit + 1e-9, np.pi / 2 + 2e-6,
                           2.0, 3.0, np.pi])  # up to pi: valid
    coords = np.tile([0.4, 0.6, 0.7, 1.0, 0.8, 2.5], (len(thetas), 1))
    coords[:, column] = thetas
    q = onion(coords, dtype)
    expect = thetas.astype(dtype).astype(np.float64) <= limit
    assert expect.any() and (~expect).any()
    assert q.valid.all(), "below the horizon is not invalid"
    np.testing.assert_array_equal(q.visible, expect)
    # visible grazing rows are clamped: identical to theta = pi/2 exactly
    ref = coords[:1].copy()
    ref[0, column] = np.pi / 2
    qr = onion(ref, dtype)
    vis = np.flatnonzero(expect)
    np.testing.assert_array_equal(q.alpha[vis], np.repeat(qr.alpha, len(vis)))
    np.testing.assert_array_equal(q.beta[vis], np.repeat(qr.beta, len(vis)))
    np.testing.assert_array_equal(q.theta_v[vis], np.repeat(qr.theta_v, len(vis)))
    assert (q.theta_v <= dtype(np.pi / 2)).all()


def test_horizon_limit_values():
    for dtype in DTYPES:
        lim = pm.horizon_limit(dtype)
        assert float(lim) <= math.pi / 2 + 1e-6
        assert float(np.nextafter(dtype(lim), dtype(4))) > math.pi / 2 + 1e-6


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
def test_horizon_rule_vectors(dtype):
    rows_ = []
    for z, s in [(0.0, 1.0), (-0.5e-6, 1.0), (-0.9e-6, 1000.0), (-2e-6, 1.0), (-2e-6, 1e-3),
                 (-0.1, 1.0)]:
        w = np.array([math.sqrt(1 - z * z), 0.0, z]) * s
        rows_.append([0, 0, *w, 0.1, 0.2, 0.9])
        rows_.append([0, 0, 0.1, 0.2, 0.9, *w])
    q = onion(rows_, dtype, pm.VECTORS)
    expect = np.repeat([True, True, True, False, False, False], 2)
    assert q.valid.all()
    np.testing.assert_array_equal(q.visible, expect)
    # visible grazing light: z clamped to 0, so alpha is exactly +-pi/2 or beta is, never beyond
    assert (np.abs(q.alpha) <= dtype(np.pi / 2)).all()


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@pytest.mark.parametrize("layout", [pm.ANGLES, pm.VECTORS])
def test_invalid_rows_masked_and_isolated(dtype, layout):
    good = random_coords(40, seed=9, layout=layout, dtype=np.float64)
    width = pm.LAYOUT_WIDTH[layout]
    bad_rows = []
    for col in range(width):
        for value in (np.nan, np.inf, -np.inf):
            r = good[0].copy()
            r[col] = value
            bad_rows.append(r)
    if layout == pm.ANGLES:
        for col in (2, 4):
            for value in (-1e-30, -1e-7, -0.5, -np.pi):
                r = good[1].copy()
                r[col] = value
                bad_rows.append(r)
    else:
        for cols in (slice(2, 5), slice(5, 8)):
            r = good[1].copy()
            r[cols] = 0.0
            bad_rows.append(r)
    bad = np.array(bad_rows)
    perm = np.random.default_rng(0).permutation(len(good) + len(bad))
    mixed = np.concatenate([bad, good])[perm]
    bad_pos = np.flatnonzero(perm < len(bad))
    good_pos = np.flatnonzero(perm >= len(bad))
    good_pos = good_pos[np.argsort(perm[good_pos])]
    with np.errstate(all="ignore"):
        q = onion(mixed, dtype, layout)
    qg = onion(good, dtype, layout)
    assert not q.valid[bad_pos].any()
    assert not q.visible[bad_pos].any()
    assert q.valid[good_pos].all()
    for name in pm.Onion._fields:
        np.testing.assert_array_equal(getattr(q, name)[good_pos], getattr(qg, name), err_msg=name)


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
def test_negative_zero_theta_is_valid(dtype):
    q = onion([[0, 0, -0.0, 1.0, -0.0, 2.0]], dtype)
    assert q.valid.all() and q.visible.all()
    assert float(q.alpha[0]) == 0.0 and float(q.beta[0]) == 0.0


def test_wrong_width_rejected():
    with pytest.raises(ValueError):
        pm.onion_from_coords(np.zeros((3, 7)), pm.ANGLES)
    with pytest.raises(ValueError):
        pm.onion_from_coords(np.zeros(6), pm.ANGLES)
    with pytest.raises(ValueError):
        pm.onion_from_coords(np.zeros((3, 6)), pm.VECTORS)


# -- wrap_unit -------------------------------------------------------------------------------

finite32 = st.floats(-1e6, 1e6, width=32)
finite64 = st.floats(-1e6, 1e6)
tiny_neg32 = st.floats(f32(-1e-6), 0.0, width=32, exclude_max=True)


def expected_wrap(x: float, dtype):
    fr = Fraction(x) % 1
    r = round_to(fr, dtype)
    if r >= 1:
        r = np.nextafter(dtype(1), dtype(0))
    return r


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@settings(max_examples=300, deadline=None)
@given(data=st.data())
@example(data=None)
def test_wrap_unit(dtype, data):
    if data is None:
        xs = [0.0, -0.0, 1.0, -1.0, 1e6, -1e6, 1e6 + 0.5, 3e38 if dtype == np.float32 else 1e300,
              -1e-45 if dtype == np.float32 else -5e-324, -1e-30, -1e-8, 0.9999999, -0.9999999,
              float(np.nextafter(dtype(1), dtype(0))), float(-np.nextafter(dtype(0), dtype(1)))]
    else:
        xs = [data.draw(st.one_of(finite32, tiny_neg32) if dtype == np.float32
                        else st.one_of(finite64, st.floats(-1e-9, 0.0, exclude_max=True)))]
    x = np.array(xs, dtype)
    w = pm.wrap_unit(x)
    assert w.dtype == dtype
    assert ((w >= 0) & (w < 1)).all(), (x, w)
    for xi, wi in zip(x, w):
        assert wi == expected_wrap(float(xi), dtype), (xi, wi)


def test_wrap_unit_huge_float32():
    x = np.array([1e6, -1e6, 1e6 + 0.25, -(1e6 + 0.25), 1.5e7, -(2.0 ** 22 + 0.5), 1e30], np.float32)
    w = pm.wrap_unit(x)
    np.testing.assert_array_equal(w, np.array([0, 0, 0.25, 0.75, 0, 0.5, 0], np.float32))


# -- texel_floor -----------------------------------------------------------------------------

def near_edges32(width: int) -> np.ndarray:
    vals = []
    for k in range(width + 1):
        e = np.float32(k / width)
        for step in range(-3, 4):
            x = e
            for _ in range(abs(step)):
                x = np.nextafter(x, np.float32(np.sign(step) * 2))
            if 0 <= x < 1:
                vals.append(x)
    vals += [np.float32(0), np.nextafter(np.float32(1), np.float32(0))]
    return np.array(vals, np.float32)


@pytest.mark.parametrize("width", [1, 2, 3, 7, 9, 10, 256, 1000, 4097])
def test_texel_floor_exact_at_edges(width):
    x = near_edges32(width)
    got = pm.texel_floor(x, width)
    want = np.array([min(math.floor(Fraction(float(xi)) * width), width - 1) for xi in x])
    np.testing.assert_array_equal(got, want)
    # the float32 product alone is not exact: make sure the edges probed are the hard ones
    if width in (10, 1000):
        naive = np.floor(x * np.float32(width)).astype(np.int64)
        assert (naive != want).any()
    # float64 copies of the same float32 values give the same answer
    np.testing.assert_array_equal(pm.texel_floor(x.astype(np.float64), width), want)


@settings(max_examples=200, deadline=None)
@given(u=st.floats(-50, 50, width=32), width=st.sampled_from([7, 9, 10, 256, 1000, 333]))
@example(u=float(np.float32(-9586981 * 2.0 ** -25)), width=7)
@example(u=float(-np.nextafter(np.float32(0), np.float32(1))), width=10)
def test_texel_from_float32_u_exact_in_both_dtypes(u, width):
    """End to end, float32 and float64 evaluation alike: texel_index equals
    floor((u mod 1) * W) exactly, also for u in (-0.5, 0) where 1 + u rounds in float32."""
    want = min(math.floor((Fraction(u) % 1) * width), width - 1)
    for dtype in (np.float64, np.float32):
        q = onion([[u, u, 0.5, 0.0, 0.5, 0.0]], dtype)
        assert int(pm.texel_index(q.u, width)[0]) == want


# -- taps ------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@settings(max_examples=200, deadline=None)
@given(t=st.floats(-5, 60), n=st.integers(2, 50), p=st.floats(-3, 3), s=st.floats(-2, 2))
def test_taps_linear(dtype, t, n, p, s):
    ts = np.array([t, 0.0, n - 1.0, float(min(max(round(t), 0), n - 1))], dtype)
    taps = pm.taps_linear(ts, n)
    idx, w = taps.index, taps.weight
    assert idx.shape == (4, 2) and w.shape == (4, 2)
    assert ((idx >= 0) & (idx <= n - 1)).all() and (idx[:, 1] == idx[:, 0] + 1).all()
    assert ((w >= 0) & (w <= 1)).all()
    np.testing.assert_allclose(w.sum(axis=1), 1, atol=1e-15)
    # linear functions are reproduced, with t clamped to [0, n - 1]
    f = p + s * np.arange(n)
    val = (w.astype(np.float64) * f[idx]).sum(axis=1)
    tc = np.clip(ts.astype(np.float64), 0, n - 1)
    tol = 1e-12 if dtype == np.float64 else 1e-5 * (abs(p) + abs(s) * n + 1)
    np.testing.assert_allclose(val, p + s * tc, atol=tol)
    # grid points (the last three entries) give the sample exactly
    g = np.random.default_rng(n).normal(size=n)
    exact = (w[1:].astype(np.float64) * g[idx[1:]]).sum(axis=1)
    k = ts[1:].astype(np.int64)
    np.testing.assert_array_equal(exact, g[k])


def test_taps_linear_nearest():
    t = np.array([-1.0, 0.0, 0.4, 0.5, 0.6, 2.5, 3.49, 3.51, 4.0, 9.0])
    taps = pm.taps_linear(t, 5, nearest=True)
    np.testing.assert_array_equal(taps.index[:, 0], [0, 0, 0, 0, 1, 2, 3, 4, 4, 4])
    np.testing.assert_array_equal(taps.weight, 1)


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@settings(max_examples=200, deadline=None)
@given(phi=st.floats(0, 2 * math.pi, exclude_max=True), n=st.integers(1, 40))
def test_taps_cyclic(dtype, phi, n):
    p = np.array([phi], dtype)
    p = np.where(p >= dtype(2 * np.pi), np.nextafter(dtype(2 * np.pi), dtype(0)), p)
    taps = pm.taps_cyclic(p, n)
    i0, i1 = taps.index[0]
    assert 0 <= i0 < n and i1 == (i0 + 1) % n
    w = taps.weight[0]
    assert (w >= 0).all() and (w <= 1).all() and abs(w.sum() - 1) <= 1e-6
    # the position phi / (2pi/n) lies between the two samples (cyclically)
    t = float(p[0]) * n / (2 * math.pi)
    assert circ_dist(2 * math.pi / n * (i0 + float(w[1])), 2 * math.pi / n * t) <= 1e-5


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@pytest.mark.parametrize("n", [1, 2, 7, 8, 24])
def test_taps_cyclic_wraps_last_to_first(dtype, n):
    step = 2 * np.pi / n
    phis = np.array([(n - 1 + 1e-3) * step, (n - 0.5) * step, (n - 1e-3) * step,
                     float(np.nextafter(dtype(2 * np.pi), dtype(0)))], dtype)
    taps = pm.taps_cyclic(phis, n)
    last_pair = (taps.index[:, 0] == n - 1) & (taps.index[:, 1] == 0 % n)
    # the largest value below 2pi may round to t = n, which must act as sample 0 (w = 0)
    at_zero = (taps.index[:, 0] == 0) & (taps.weight[:, 1] == 0)
    assert (last_pair | at_zero).all(), taps
    assert last_pair[1] and last_pair[2]
    np.testing.assert_allclose(taps.weight[1], [0.5, 0.5], atol=1e-5)
    # nearest: just below 2pi picks sample 0
    near = pm.taps_cyclic(phis[2:], n, nearest=True)
    np.testing.assert_array_equal(near.index[:, 0], 0)
    # grid points give the sample itself
    g = np.arange(n) * step
    gt = pm.taps_cyclic(g.astype(dtype), n)
    f = np.random.default_rng(1).normal(size=n)
    val = (gt.weight.astype(np.float64) * f[gt.index]).sum(axis=1)
    np.testing.assert_allclose(val, f, atol=1e-12 if dtype == np.float64 else 1e-5)


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@settings(max_examples=200, deadline=None)
@given(u=st.floats(0, 1, exclude_max=True), v=st.floats(0, 1, exclude_max=True),
       width=st.integers(1, 300), height=st.integers(1, 300))
@example(u=0.0, v=0.0, width=5, height=3)
@example(u=0.999999, v=0.0, width=1, height=1)
def test_taps_texels(dtype, u, v, width, height):
    # coordinates are float32 (docs/specification.md section 1); texel_floor is exact for those values
    uu = np.array([f32(u)], dtype)
    vv = np.array([f32(v)], dtype)
    uu = np.where(uu >= 1, np.nextafter(dtype(1), dtype(0)), uu)
    vv = np.where(vv >= 1, np.nextafter(dtype(1), dtype(0)), vv)
    idx, w = pm.taps_texels(uu, vv, width, height, bilinear=True)
    assert idx.shape == (1, 4) and w.shape == (1, 4)
    assert ((idx >= 0) & (idx < width * height)).all()
    assert (w >= 0).all() and (w <= 1).all()
    assert abs(float(w.sum()) - 1) <= (1e-12 if dtype == np.float64 else 1e-6)
    # the bilinear weights reproduce the (wrapped) texel-centre coordinate
    cols, rows_ = idx[0] % width, idx[0] // width
    assert cols[1] == (cols[0] + 1) % width and rows_[2] == (rows_[0] + 1) % height
    assert cols[2] == cols[0] and cols[3] == cols[1] and rows_[1] == rows_[0]
    s = float(uu[0]) * width - 0.5  # exact in float64 for float32 u
    t = float(vv[0]) * height - 0.5
    if dtype == np.float64:
        assert cols[0] == math.floor(s) % width and rows_[0] == math.floor(t) % height
    # the weights put the sample at (s, t), modulo the texture size
    ws, wt = float(w[0, 1] + w[0, 3]), float(w[0, 2] + w[0, 3])
    tol = 1e-9 if dtype == np.float64 else 1e-4
    for got, want, n in ((cols[0] + ws, s, width), (rows_[0] + wt, t, height)):
        d = (got - want) % n
        assert min(d, n - d) <= tol
    # nearest: one texel, the floor
    nidx, nw = pm.taps_texels(uu, vv, width, height, bilinear=False)
    assert nidx.shape == (1, 1) and nw[0, 0] == 1
    assert nidx[0, 0] == (min(math.floor(Fraction(float(vv[0])) * height), height - 1) * width
                          + min(math.floor(Fraction(float(uu[0])) * width), width - 1))


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
def test_taps_texels_wrap_at_edges(dtype):
    W, H = 5, 4
    u = np.array([0.0, 0.5 / W, float(np.nextafter(dtype(1), dtype(0))), 0.95], dtype)
    v = np.array([0.0, 0.5 / H, 0.5, float(np.nextafter(dtype(1), dtype(0)))], dtype)
    idx, w = pm.taps_texels(u, v, W, H, bilinear=True)
    cols, rows_ = idx % W, idx // W
    # u = 0: halfway between the last column and the first
    assert set(cols[0]) == {W - 1, 0} and set(rows_[0]) == {H - 1, 0}
    np.testing.assert_allclose(w[0], 0.25, atol=1e-6)
    # at a texel centre the whole weight is on that texel
    assert float(w[1].max()) == pytest.approx(1, abs=1e-6)
    assert idx[1][np.argmax(w[1])] == 0
    # u just below 1 pairs the last column with column 0
    assert set(cols[2]) == {W - 1, 0}
    assert set(rows_[3]) == {H - 1, 0}
    np.testing.assert_allclose(w.sum(axis=1), 1, atol=1e-6)


# -- two_difference --------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
@settings(max_examples=300, deadline=None)
@given(data=st.data())
@example(data=None)
def test_two_difference_exact(dtype, data):
    big = f32(1e37) if dtype == np.float32 else 1e300
    if data is None:
        pairs = [(1e4, -1e4), (1e4, np.pi), (float(np.float32(2 * np.pi)), 2 * np.pi),
                 (1.0, 1e-30), (0.1, 0.1), (-0.0, 0.0), (1e-40, -1e-40), (big, -big / 3)]
    else:
        fl = st.floats(-big, big, width=32 if dtype == np.float32 else 64)
        pairs = [(data.draw(fl), data.draw(fl))]
    x = np.array([p[0] for p in pairs], dtype)
    y = np.array([p[1] for p in pairs], dtype)
    with np.errstate(over="raise"):
        hi, lo = pm.two_difference(x, y)
    assert hi.dtype == dtype and lo.dtype == dtype
    np.testing.assert_array_equal(hi, x - y)
    for xi, yi, h, l in zip(x, y, hi, lo):
        assert Fraction(float(h)) + Fraction(float(l)) == Fraction(float(xi)) - Fraction(float(yi))
        assert abs(float(l)) <= abs(float(np.spacing(h))) / 2 or h == 0


# -- colour models ---------------------------------------------------------------------------

def textbook_ycbcr(y, cb, cr):
    return np.stack([y + 1.402 * cr, y - 0.344136 * cb - 0.714136 * cr, y + 1.772 * cb], -1)


def textbook_yuv(Y, up, vp):
    M = np.array([[3.2404542, -1.5371385, -0.4985314], [-0.9692660, 1.8760108, 0.0415560],
                  [0.0556434, -0.2040259, 1.0572252]])
    X = Y * 9 * up / (4 * vp)
    Z = Y * (12 - 3 * up - 20 * vp) / (4 * vp)
    return np.stack([X, Y, Z], -1) @ M.T


colours = st.lists(st.tuples(st.floats(1e-3, 50), st.floats(1e-3, 50), st.floats(1e-3, 50)),
                   min_size=1, max_size=20)


@pytest.mark.parametrize("model", ["ycbcr", "yuv"])
@settings(max_examples=150, deadline=None)
@given(rgb=colours)
def test_colour_round_trip(model, rgb):
    rgb = np.array(rgb)
    ycc = from_rgb(model, rgb)
    assert ycc.shape == rgb.shape
    back = to_rgb(model, ycc[..., 0], ycc[..., 1], ycc[..., 2])
    np.testing.assert_allclose(back, rgb, rtol=1e-9, atol=1e-12)
    # float32 decode of the same components is close too
    y32 = ycc.astype(np.float32)
    back32 = to_rgb(model, y32[..., 0], y32[..., 1], y32[..., 2])
    assert back32.dtype == np.float32
    np.testing.assert_allclose(back32, rgb, rtol=2e-4, atol=2e-4 * rgb.max())


@pytest.mark.parametrize("model", ["ycbcr", "yuv"])
@settings(max_examples=100, deadline=None)
@given(rgb=colours)
def test_to_rgb_matches_textbook(model, rgb):
    ycc = from_rgb(model, np.array(rgb))
    y, c1, c2 = ycc[..., 0], ycc[..., 1], ycc[..., 2]
    want = textbook_ycbcr(y, c1, c2) if model == "ycbcr" else textbook_yuv(y, c1, c2)
    np.testing.assert_allclose(to_rgb(model, y, c1, c2), want, rtol=1e-12, atol=1e-12)


def test_ycbcr_grey_and_yuv_white():
    y = np.array([0.0, 0.3, 1.0, 7.5])
    np.testing.assert_array_equal(to_rgb("ycbcr", y, 0 * y, 0 * y), np.stack([y, y, y], -1))
    # D65 white: u' = 0.19784, v' = 0.46832 -> equal R, G, B
    rgb = to_rgb("yuv", np.array([1.0]), np.array([0.19784]), np.array([0.46832]))
    np.testing.assert_allclose(rgb, 1.0, atol=2e-3)
    np.testing.assert_allclose(from_rgb("yuv", np.array([1.0, 1.0, 1.0])),
                               [1.0, 0.19784, 0.46832], atol=1e-4)


@pytest.mark.parametrize("dtype", DTYPES, ids=DT_IDS)
def test_yuv_black_rule(dtype):
    Y = np.array([1.0, 1.0, 1.0, 1.0, 0.0, -0.5, -1e-30, 1.0, 2.0], dtype)
    vp = np.array([1e-6, 0.0, -0.3, 1e-7, 0.47, 0.47, 0.47, 2e-6, 0.47], dtype)
    up = np.full_like(Y, 0.2)
    rgb = to_rgb("yuv", Y, up, vp)
    assert rgb.dtype == dtype and np.isfinite(rgb).all()
    v_lim = dtype(1e-6)
    black = (vp <= v_lim) | (Y <= 0)
    np.testing.assert_array_equal(rgb[black], 0)
    assert (np.abs(rgb[~black]) > 0).any(axis=1).all()
    assert black.sum() == 7


def test_unknown_colour_model():
    with pytest.raises(ValueError):
        to_rgb("rgb", np.ones(1), np.ones(1), np.ones(1))
    with pytest.raises(ValueError):
        from_rgb("lab", np.ones((1, 3)))

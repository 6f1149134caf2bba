"""Importance sampling from the codebooks (kernels/sampling.py, docs/specification.md section 8),
in the float64 reference: the pdf is normalised and is the density the samples follow, weights
are value / pdf, no sample lies below the horizon, and the sampler follows the decode's own
interpolation (a Lambertian tree gives nearly constant weights, a glossy lobe a small variance)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from test_btfbase import write_folder

from mlvq.kernels import make_evaluator
from mlvq.kernels import parametrization as pm
from mlvq.kernels.sampling import SAMPLE_COLUMNS, SAMPLE_WIDTH
from mlvq.materialset import Grid, MaterialSet
from mlvq.testing import analytic_material_set, random_material_set, to_vectors

SPACINGS = ("angle", "sine")
VIEW = (0.3, 0.6, 0.7, 1.0)  # u, v, theta_v, phi_v


def sample_rows(n: int, view=VIEW, seed: int = 0) -> np.ndarray:
    rows = np.tile(np.asarray(view + (0.0, 0.0)), (n, 1))
    rows[:, 4:] = np.random.default_rng(seed).uniform(0, 1, (n, 2))
    return rows


def light_grid(view, n_cos: int = 60, n_phi: int = 120):
    """Angles-layout rows on a midpoint grid of (cos theta_i, phi_i) and each cell's solid angle."""
    c = (np.arange(n_cos) + 0.5) / n_cos
    p = (np.arange(n_phi) + 0.5) / n_phi * 2 * np.pi
    cc, pp = np.meshgrid(c, p, indexing="ij")
    rows = np.tile(np.asarray([view[0], view[1], 0, 0, view[2], view[3]]), (cc.size, 1))
    rows[:, 2], rows[:, 3] = np.arccos(cc.ravel()), pp.ravel()
    return rows, (1 / n_cos) * (2 * np.pi / n_phi)


def lambertian(rho: float = 0.6, spacing: str = "angle"):
    return analytic_material_set(lambda tv, a, b: rho / np.pi * np.cos(a) * np.cos(b),
                                 Grid(1, 5, 33, 33, spacing))


def glossy(spacing: str = "angle"):
    """A lobe around the mirror direction (alpha = +theta_v, beta = 0), times cos(theta_i)."""
    def lobe(tv, a, b):
        return np.cos(a) * np.cos(b) * (0.02 + 8 * np.exp(-((a - tv) ** 2 + b ** 2) / 0.02))
    return analytic_material_set(lobe, Grid(1, 5, 65, 65, spacing))


@pytest.mark.parametrize("spacing", SPACINGS)
@pytest.mark.parametrize("quality", ["standard", "full", "fast", "half"])
def test_pdf_integrates_to_one(spacing, quality):
    mset = random_material_set(3, grid=Grid(4, 5, 9, 9, spacing))
    ev = make_evaluator(mset, "numpy")
    rows, cell = light_grid(VIEW, 200, 400)
    assert ev.pdf("first", rows, quality).sum() * cell == pytest.approx(1, abs=2e-3)


@pytest.mark.parametrize("spacing, quality, colour", [
    ("angle", "standard", "ycbcr"), ("sine", "standard", "ycbcr"), ("angle", "full", "yuv"),
    ("sine", "fast", "yuv"), ("angle", "half", "ycbcr")])
def test_samples_follow_the_pdf(spacing, quality, colour):
    """A chi-square test of the samples against the pdf on (cos theta_i, phi_i) bins."""
    mset = random_material_set(1, grid=Grid(4, 5, 9, 9, spacing), color_model=colour)
    ev = make_evaluator(mset, "numpy")
    n = 100_000
    s = ev.sample("first", sample_rows(n), quality)
    bins = (8, 16)
    hist, _, _ = np.histogram2d(np.cos(s.direction[:, 0]), np.mod(s.direction[:, 1], 2 * np.pi),
                                bins=bins, range=[[0, 1], [0, 2 * np.pi]])
    rows, cell = light_grid(VIEW, 8 * 12, 16 * 12)
    expected = (ev.pdf("first", rows, quality).reshape(8, 12, 16, 12).sum((1, 3)) * cell * n)
    chi2 = ((hist - expected) ** 2 / expected).sum()
    assert expected.min() > 20
    assert chi2 < 128 + 5 * np.sqrt(2 * 128)  # dof 127: far beyond the 99.99th percentile


@pytest.mark.parametrize("layout", ["angles", "vectors"])
def test_weight_is_value_over_pdf_and_above_the_horizon(layout):
    mset = random_material_set(2)
    ev = make_evaluator(mset, "numpy")
    n = 5000
    rows = sample_rows(n)
    rng = np.random.default_rng(1)
    rows[:, :2] = rng.uniform(-2, 3, (n, 2))
    rows[:, 2], rows[:, 3] = np.arccos(rng.uniform(0, 1, n)), rng.uniform(0, 2 * np.pi, n)
    if layout == "vectors":
        rows = np.concatenate([rows[:, :2], to_vectors(np.concatenate(
            [rows[:, :2], rows[:, 2:4], rows[:, 2:4]], 1))[:, 5:], rows[:, 4:]], 1)
    assert rows.shape[1] == SAMPLE_WIDTH[layout]
    s = ev.sample("first", rows, layout=layout)
    assert np.isfinite(s.pdf).all() and (s.pdf > 0).all()
    if layout == "angles":
        assert (s.direction[:, 0] <= np.pi / 2).all()
        coords = np.concatenate([rows[:, :2], s.direction, rows[:, 2:4]], 1)
    else:
        assert (s.direction[:, 2] >= 0).all()
        np.testing.assert_allclose(np.linalg.norm(s.direction, axis=1), 1, atol=1e-12)
        coords = np.concatenate([rows[:, :2], s.direction, rows[:, 2:5]], 1)
    value, pdf = ev.evaluate_pdf("first", coords, layout=layout)
    np.testing.assert_allclose(s.value, value, rtol=1e-12)
    np.testing.assert_allclose(s.pdf, pdf, rtol=1e-12)


def test_invalid_rows_are_nan_and_lose_nothing_else():
    ev = make_evaluator(random_material_set(2), "numpy")
    rows = sample_rows(6)
    rows[1, 4] = 1.0             # xi1 outside [0, 1)
    rows[2, 5] = -0.1            # xi2 outside
    rows[3, 2] = 2.0             # view below the horizon
    rows[4, 3] = np.nan
    s = ev.sample("first", rows)
    bad = np.array([False, True, True, True, True, False])
    assert np.isnan(s.pdf[bad]).all() and np.isnan(s.value[bad]).all()
    assert np.isnan(s.direction[bad]).all()
    good = ev.sample("first", rows[~bad])
    np.testing.assert_array_equal(s.direction[~bad], good.direction)


def test_pdf_is_zero_below_either_horizon():
    ev = make_evaluator(random_material_set(2), "numpy")
    rows = np.array([[0.2, 0.2, 2.0, 0.0, 0.5, 0.0], [0.2, 0.2, 0.5, 0.0, 2.0, 0.0],
                     [0.2, 0.2, 0.5, 0.0, 0.5, 0.0]])
    pdf = ev.pdf("first", rows)
    assert pdf[0] == 0 and pdf[1] == 0 and pdf[2] > 0


def test_bad_sample_rows_are_an_error_naming_the_columns():
    ev = make_evaluator(random_material_set(2), "numpy")
    with pytest.raises(ValueError, match="xi1, xi2"):
        ev.sample("first", np.zeros((3, 5)))


@pytest.mark.parametrize("spacing", SPACINGS)
def test_lambertian_weights_are_constant_and_the_albedo_exact(spacing):
    rho = 0.6
    ev = make_evaluator(lambertian(rho, spacing), "numpy")
    s = ev.sample("analytic", sample_rows(20_000, (0.5, 0.5, 0.9, 0.3)))
    weight = s.value[:, 1] / s.pdf
    assert weight.var() / weight.mean() ** 2 <= 0.01
    rows, cell = light_grid((0.5, 0.5, 0.9, 0.3), 400, 16)
    albedo = ev.evaluate("analytic", rows)[:, 1].sum() * cell
    assert weight.mean() == pytest.approx(albedo, rel=0.01)
    assert albedo == pytest.approx(rho, rel=0.01)


@pytest.mark.parametrize("spacing", SPACINGS)
def test_glossy_lobe_variance_is_a_tenth_of_cosine_sampling(spacing):
    ev = make_evaluator(glossy(spacing), "numpy")
    view = (0.5, 0.5, 0.6, 0.0)
    n = 20_000
    s = ev.sample("analytic", sample_rows(n, view))
    importance = s.value[:, 1] / s.pdf
    xi = np.random.default_rng(5).uniform(0, 1, (n, 2))
    cos_t = np.sqrt(1 - xi[:, 0])
    rows = np.tile(np.asarray([view[0], view[1], 0, 0, view[2], view[3]]), (n, 1))
    rows[:, 2], rows[:, 3] = np.arccos(cos_t), 2 * np.pi * xi[:, 1]
    cosine = ev.evaluate("analytic", rows)[:, 1] / (cos_t / np.pi)
    assert importance.mean() == pytest.approx(cosine.mean(), rel=0.05)
    assert importance.var() <= cosine.var() / 10


def test_a_black_view_samples_by_cosine():
    ev = make_evaluator(analytic_material_set(lambda tv, a, b: 0 * a), "numpy")
    s = ev.sample("analytic", sample_rows(2000))
    np.testing.assert_allclose(s.pdf, np.cos(s.direction[:, 0]) / np.pi, rtol=1e-9)
    assert (s.value == 0).all()


@pytest.mark.parametrize("theta_v", [0.0, np.float32(np.pi / 2), np.pi / 2 + 5e-7])
def test_views_at_the_pole_and_grazing(theta_v):
    ev = make_evaluator(random_material_set(2), "numpy")
    s = ev.sample("first", sample_rows(2000, (0.1, 0.9, float(theta_v), 2.0)))
    assert np.isfinite(s.pdf).all() and (s.pdf > 0).all()
    assert (s.direction[:, 0] <= np.pi / 2).all() and np.isfinite(s.value).all()


def test_auto_quality_samples_with_the_preset_it_picks():
    ev = make_evaluator(random_material_set(2), "numpy")
    rows = sample_rows(500)
    s = ev.sample("first", rows, "auto", max_error=1.0)
    coords = np.concatenate([rows[:, :2], s.direction, rows[:, 2:4]], 1)
    picked = [q for q in ("standard", "full", "fast", "half")
              if np.array_equal(ev.sample("first", rows, q).direction, s.direction)
              and np.allclose(ev.evaluate("first", coords, q), s.value)]
    assert picked


# -- BTFbase imports (mlvq/btfbase.py): sine_nodes, Hermite along beta, sRGB, azimuth_sign -1 ---

@pytest.mark.parametrize("layout", ["angles", "vectors"])
def test_negated_azimuths_are_sampled_in_the_decodes_frame(layout):
    """A set with azimuth_sign -1 decodes the mirrored rows of the same set with +1; its pdf and
    its directions must be those of the mirrored rows, mirrored back."""
    plain = random_material_set(2, grid=Grid(4, 5, 9, 9, "sine_nodes"))
    mirrored = dataclasses.replace(plain, azimuth_sign=-1)
    ev_plain, ev_mirrored = make_evaluator(plain, "numpy"), make_evaluator(mirrored, "numpy")
    rows = sample_rows(2000, view=(0.3, 0.6, 0.9, 0.8))
    coords = np.concatenate([rows[:, :2], rows[:, 2:4], rows[:, 2:4]], 1)
    coords[:, 2] = 0.6
    coords[:, 3] = np.random.default_rng(2).uniform(0, 2 * np.pi, len(coords))
    if layout == "vectors":
        coords = to_vectors(coords)
        rows = np.concatenate([rows[:, :2], coords[:, 5:], rows[:, 4:]], 1)
    flipped = rows.copy()
    flipped[:, SAMPLE_COLUMNS[layout].index("phi_v" if layout == "angles" else "wv.y")] *= -1
    np.testing.assert_allclose(ev_mirrored.pdf("first", coords, layout=layout),
                               ev_plain.pdf("first", pm.mirror_azimuths(coords, layout),
                                            layout=layout), rtol=1e-12)
    got = ev_mirrored.sample("first", rows, layout=layout)
    want = ev_plain.sample("first", flipped, layout=layout)
    want.direction[:, 1] *= -1  # phi_i, or wi.y
    np.testing.assert_allclose(got.direction, want.direction, atol=1e-12)
    np.testing.assert_allclose(got.pdf, want.pdf, rtol=1e-12)
    np.testing.assert_allclose(got.value, want.value, rtol=1e-12)


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """A written BTFbase folder with every feature of the import: sine_nodes, Hermite luminance
    along beta, the sRGB output transfer and azimuth_sign -1 (code_btf)."""
    folder = write_folder(tmp_path_factory.mktemp("btfbase") / "coded", code_btf=True, n_beta=9)
    mset = MaterialSet.read(folder)
    assert (mset.grid.beta_spacing, mset.grid.beta_interpolation, mset.output_transfer,
            mset.azimuth_sign) == ("sine_nodes", "hermite", "srgb", -1)
    return make_evaluator(mset, "numpy")


@pytest.mark.parametrize("quality", ["standard", "half"])
def test_an_import_samples_its_own_pdf(imported, quality):
    """On the import the pdf is normalised, the samples follow it, and weight = value / pdf."""
    view = (0.4, 0.3, 0.8, 2.0)
    rows, cell = light_grid(view, 8 * 12, 16 * 12)
    pdf = imported.pdf("mat", rows, quality)
    assert pdf.sum() * cell == pytest.approx(1, abs=2e-3)
    n = 100_000
    s = imported.sample("mat", sample_rows(n, view=view), quality)
    hist, _, _ = np.histogram2d(np.cos(s.direction[:, 0]), np.mod(s.direction[:, 1], 2 * np.pi),
                                bins=(8, 16), range=[[0, 1], [0, 2 * np.pi]])
    expected = pdf.reshape(8, 12, 16, 12).sum((1, 3)) * cell * n
    assert expected.min() > 20
    assert ((hist - expected) ** 2 / expected).sum() < 128 + 5 * np.sqrt(2 * 128)
    coords = np.concatenate([np.tile(view[:2], (n, 1)), s.direction,
                             np.tile(view[2:], (n, 1))], 1)
    value, pdf = imported.evaluate_pdf("mat", coords, quality)
    np.testing.assert_allclose(s.value, value, rtol=1e-12)
    np.testing.assert_allclose(s.pdf, pdf, rtol=1e-12)

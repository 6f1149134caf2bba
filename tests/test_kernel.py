"""The OpenCL kernel against the float64 NumPy reference on every input class."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import assert_matches_reference
from mlvq.kernels import PRESETS, ReferenceEvaluator
from mlvq.kernels.opencl import OpenCLEvaluator
from mlvq.materialset import Grid
from mlvq.testing import hard_coords, random_coords, random_material_set, to_vectors

def agrees(kernel, ref, material: str, coords: np.ndarray, quality: str, what: str,
           layout: str = "angles") -> None:
    """The kernel's answer for `coords` matches the reference's, within the contract."""
    assert_matches_reference(kernel.evaluate(material, coords, quality, layout),
                             ref.evaluate(material, coords, quality, layout), what)


# (colour model, grid): both colour models, both beta spacings, odd and even sizes, n_phi 1.
MATERIAL_KINDS = {
    "ycbcr-angle": ("ycbcr", Grid(n_phi=7, n_theta=4, n_alpha=9, n_beta=11, beta_spacing="angle")),
    "ycbcr-sine": ("ycbcr", Grid(n_phi=12, n_theta=6, n_alpha=13, n_beta=13, beta_spacing="sine")),
    "yuv-angle": ("yuv", Grid(n_phi=8, n_theta=7, n_alpha=7, n_beta=5, beta_spacing="angle")),
    "yuv-sine": ("yuv", Grid(n_phi=5, n_theta=2, n_alpha=2, n_beta=2, beta_spacing="sine")),
    "ycbcr-one-phi": ("ycbcr", Grid(n_phi=1, n_theta=3, n_alpha=5, n_beta=3, beta_spacing="angle")),
}
MATERIALS = {"first": (9, 7), "second": (16, 16), "one-texel": (1, 1)}


@pytest.fixture(scope="module", params=sorted(MATERIAL_KINDS))
def material_kind(request, device):
    model, grid = MATERIAL_KINDS[request.param]
    mset = random_material_set(sorted(MATERIAL_KINDS).index(request.param), color_model=model,
                               grid=grid, materials=MATERIALS)
    kernels = {vw: OpenCLEvaluator(mset, device, rows_per_item=vw) for vw in (1, 8)}
    yield request.param, mset, kernels, ReferenceEvaluator(mset)
    for kernel in kernels.values():
        kernel.release()


# VW = 1 is the GPU form (one row per work-item), 8 the CPU form (rows as OpenCL vectors).
@pytest.fixture(params=[1, 8], ids=["vw1", "vw8"])
def case(request, material_kind):
    name, mset, kernels, ref = material_kind
    return f"{name}/vw{request.param}", mset, kernels[request.param], ref


@pytest.mark.parametrize("quality", sorted(PRESETS))
def test_random_rows(case, quality):
    name, mset, kernel, ref = case
    coords = random_coords(3000, seed=11, below_horizon=0.1)
    for material in mset.materials:
        agrees(kernel, ref, material, coords, quality, f"{name}/{material}/{quality}")


@pytest.mark.parametrize("quality", sorted(PRESETS))
def test_hard_classes(case, quality):
    name, mset, kernel, ref = case
    for material, mat in mset.materials.items():
        for label, coords in hard_coords(mset.grid, mat.width, mat.height, n=200).items():
            agrees(kernel, ref, material, coords, quality, f"{name}/{material}/{quality}/{label}")


@pytest.mark.parametrize("quality", sorted(PRESETS))
def test_vectors_layout_matches_reference_and_angles(case, quality):
    name, mset, kernel, ref = case
    angles = random_coords(2000, seed=5)
    vectors = to_vectors(angles)
    # vectors need not be unit length
    vectors[:, 2:5] *= np.random.default_rng(1).uniform(0.01, 100, (len(vectors), 1))
    vectors[:, 5:8] *= np.random.default_rng(2).uniform(0.01, 100, (len(vectors), 1))
    got = kernel.evaluate("first", vectors, quality, "vectors")
    assert_matches_reference(got, ref.evaluate("first", vectors, quality, "vectors"),
                             f"{name}/{quality}/vectors")
    assert_matches_reference(got, ref.evaluate("first", angles, quality, "angles"),
                             f"{name}/{quality}/vectors vs angles")


def test_vectors_layout_hard_classes(case):
    name, mset, kernel, ref = case
    mat = mset.materials["first"]
    for label, coords in hard_coords(mset.grid, mat.width, mat.height, n=100).items():
        vectors = to_vectors(coords)
        agrees(kernel, ref, "first", vectors, "standard", f"{name}/vectors/{label}", "vectors")


def test_view_pole_in_vectors_layout_means_phi_v_zero(case):
    name, mset, kernel, ref = case
    coords = random_coords(500, seed=8)
    coords[:, 4] = 0
    vectors = to_vectors(coords)
    vectors[:, 5:7] = np.float32(1e-9)  # projection far below 1e-7: the pole
    coords[:, 5] = 0
    assert_matches_reference(kernel.evaluate("first", vectors, "standard", "vectors"),
                             ref.evaluate("first", coords, "standard", "angles"),
                             f"{name}/pole")


def test_below_horizon_rows_are_zero_and_invalid_rows_nan(case):
    _, _, kernel, _ = case
    c = random_coords(8, seed=2)
    c[0, 2] = np.pi / 2 + 1e-3
    c[1, 4] = 3.0
    c[2, 0] = np.nan
    c[3, 5] = np.inf
    c[4, 2] = -0.1
    c[5, 4] = -1e-30
    out = kernel.evaluate("first", c)
    assert (out[:2] == 0).all()
    assert np.isnan(out[2:6]).all()
    assert np.isfinite(out[6:]).all() and (out[6:] >= 0).all()
    v = to_vectors(random_coords(4, seed=3))
    v[0, 4] = -0.5          # light under the surface
    v[1, 5:8] = 0           # zero-length view
    v[2, 3] = np.nan
    out = kernel.evaluate("first", v, "standard", "vectors")
    assert (out[0] == 0).all() and np.isnan(out[1:3]).all() and np.isfinite(out[3]).all()


def test_theta_beyond_pi_is_invalid_and_pi_is_below_the_horizon(case):
    """Degrees sent for radians (theta = 30) are invalid rows, NaN in the kernel and the
    reference alike, not a black (0) answer; theta up to float32(pi) stays a valid row below
    the horizon."""
    _, _, kernel, ref = case
    pi32 = np.float32(np.pi)
    above = np.nextafter(pi32, np.float32(np.inf))
    c = random_coords(8, seed=4)
    c[0, 2] = 30.0
    c[1, 4] = 45.0
    c[2, 2] = above
    c[3, 4] = above
    c[4, 2] = pi32
    c[5, 4] = np.pi  # the float64 value, rounded to float32(pi) in the float32 array
    for got in (kernel.evaluate("first", c), ref.evaluate("first", c)):
        assert np.isnan(got[:4]).all()
        assert (got[4:6] == 0).all()
        assert np.isfinite(got[6:]).all()


@pytest.mark.parametrize("rows", [0, 1, 7, 1_000_000])
def test_batch_sizes(device, rows):
    mset = random_material_set(42, materials={"m": (64, 48)})
    kernel = OpenCLEvaluator(mset, device)
    ref = ReferenceEvaluator(mset)
    coords = random_coords(rows, seed=rows, below_horizon=0.05)
    qualities = ["standard", "full"] if rows < 1_000_000 else ["standard"]
    for quality in qualities:
        got = kernel.evaluate("m", coords, quality)
        assert got.shape == (rows, 3)
        if rows:
            assert_matches_reference(got, ref.evaluate("m", coords, quality), f"{rows}/{quality}")
    kernel.release()


def test_buffers_are_resident_and_reused(device):
    mset = random_material_set(7)
    kernel = OpenCLEvaluator(mset, device)
    assert kernel.resident_bytes > mset.nbytes // 2
    before = device.allocated_bytes
    kernel.evaluate("first", random_coords(100, seed=1))
    grown = device.allocated_bytes
    kernel.evaluate("first", random_coords(100, seed=2))
    assert device.allocated_bytes == grown >= before
    kernel.release()
    assert kernel.resident_bytes == 0
    with pytest.raises(RuntimeError, match="released"):
        kernel.evaluate("first", random_coords(1))


@pytest.mark.parametrize("compaction", [True, False])
def test_out_receives_the_answer_in_place(device, compaction):
    """`out` is where the answer goes (a render node's shared-memory region): the same values
    as without it, masked rows zeroed over whatever `out` held, on both backends."""
    mset = random_material_set(3)
    coords = random_coords(1000, seed=4)
    coords[7, 2] = -1.0  # an invalid row: NaN
    mask = np.random.default_rng(1).uniform(0, 1, 1000) < 0.6
    backends = (OpenCLEvaluator(mset, device, compaction=compaction), ReferenceEvaluator(mset))
    for ev in backends:
        dtype = np.float32 if isinstance(ev, OpenCLEvaluator) else np.float64
        for m in (None, mask):
            want = ev.evaluate("first", coords, mask=m)
            out = np.full((1000, 3), 7.0, dtype)
            got = ev.evaluate("first", coords, mask=m, out=out)
            assert got is out
            np.testing.assert_array_equal(out, want)
        for bad, words in ((np.empty((999, 3), dtype), r"\[1000, 3\], got .* \[999, 3\]"),
                           (np.empty((1000, 3), np.float16), "got float16"),
                           (np.empty((3, 1000), dtype).T, "C-contiguous")):
            with pytest.raises(ValueError, match=words):
                ev.evaluate("first", coords, out=bad)
    backends[0].release()


def test_unknown_material_quality_layout_and_shape(device):
    kernel = OpenCLEvaluator(random_material_set(1), device)
    coords = random_coords(4)
    with pytest.raises(KeyError, match="unknown material 'nope'.*first, second"):
        kernel.evaluate("nope", coords)
    with pytest.raises(ValueError, match="unknown quality 'best'"):
        kernel.evaluate("first", coords, "best")
    with pytest.raises(ValueError, match="unknown layout 'polar'"):
        kernel.evaluate("first", coords, "standard", "polar")
    with pytest.raises(ValueError, match=r"shape \[N, 8\]"):
        kernel.evaluate("first", coords, "standard", "vectors")


def test_programs_are_built_once_per_specialization(device):
    # a grid no other test uses, so the session's device has built nothing for it yet
    grid = Grid(n_phi=11, n_theta=3, n_alpha=4, n_beta=6, beta_spacing="sine")
    kernel = OpenCLEvaluator(random_material_set(9, grid=grid), device)
    coords = random_coords(10)
    before = len(device._programs)
    kernel.evaluate("first", coords)
    count = len(device._programs)
    assert count == before + 1
    kernel.evaluate("second", coords)
    kernel.evaluate("first", coords)
    assert len(device._programs) == count  # materials share the set's program
    kernel.evaluate("first", coords, "full")
    assert len(device._programs) == count + 1


@pytest.mark.parametrize("rows_per_item", [1, 4, 8, 16])
def test_every_vector_width_on_large_full_quality_batches(device, rows_per_item):
    # Regression: left to choose its own work-group size, PoCL overflowed its worker stacks on
    # full-quality batches of ~20000 rows and more at 8 or 16 rows per work-item (a segfault).
    mset = random_material_set(13, materials={"m": (32, 32)})
    kernel = OpenCLEvaluator(mset, device, rows_per_item=rows_per_item)
    coords = random_coords(50_001, seed=rows_per_item, below_horizon=0.05)
    agrees(kernel, ReferenceEvaluator(mset), "m", coords, "full", f"vw{rows_per_item}/full")
    kernel.release()


def test_half_preset_is_the_float16_rounded_decode(device):
    from mlvq.materialset import MaterialSet
    from importlib import resources
    mset = MaterialSet.read(resources.files("mlvq") / "data" / "default.mlvq")
    kernel = OpenCLEvaluator(mset, device)
    float_bytes = kernel.resident_bytes
    coords = random_coords(20_000, seed=21, below_horizon=0.05)
    ref = ReferenceEvaluator(mset)
    half = kernel.evaluate("default", coords, "half")
    assert kernel.resident_bytes > float_bytes  # its compact layout came with the first request
    assert_matches_reference(half, ref.evaluate("default", coords, "half"), "half")
    # what float16 storage costs against the float32 codebooks: below 0.2 %
    standard = ref.evaluate("default", coords, "standard")
    rel = np.linalg.norm(half - standard) / np.linalg.norm(standard)
    assert 0 < rel < 2e-3
    kernel.release()


def test_half_preset_refuses_what_float16_cannot_hold(device):
    from mlvq import InvalidInput
    big_rows = random_material_set(3, sizes={"N1": 70_000})
    kernel = OpenCLEvaluator(big_rows, device)
    with pytest.raises(InvalidInput, match="rows below 65536: p2_index.npy points to row"):
        kernel.evaluate("first", random_coords(10), "half")
    with pytest.raises(InvalidInput, match="rows below 65536"):
        ReferenceEvaluator(big_rows).evaluate("first", random_coords(10), "half")
    assert kernel.evaluate("first", random_coords(10), "standard").shape == (10, 3)
    loud = random_material_set(4)
    loud.p4_scale[0, 0] = 1e5
    with pytest.raises(InvalidInput, match="p4_scale.npy: 100000 is beyond float16"):
        OpenCLEvaluator(loud, device).evaluate("first", random_coords(10), "half")


def test_huge_batches_do_not_pin_their_buffers(device):
    from mlvq.kernels.opencl import IO_KEEP_BYTES
    kernel = OpenCLEvaluator(random_material_set(8), device)
    rows = IO_KEEP_BYTES // 24 + 1000
    before = device.allocated_bytes
    kernel.evaluate("first", random_coords(rows, seed=4))
    assert device.allocated_bytes - before < IO_KEEP_BYTES  # the coordinate buffer went back
    kernel.evaluate("first", random_coords(10, seed=4))
    assert kernel.evaluate("first", random_coords(10, seed=4)).shape == (10, 3)
    kernel.release()


def test_vectors_layout_thresholds_are_decided_exactly(case):
    """The horizon (z >= -1e-6 |w|) and pole (|w_xy| <= 1e-7 |w|) rules on vectors just either
    side of them: float32 eps, or a rounded norm, would decide some of these the other way."""
    name, mset, kernel, ref = case
    rng = np.random.default_rng(5)
    base = to_vectors(random_coords(400, seed=6))
    # light z a few ulps either side of -1e-6 |w| for unit-ish horizontal parts
    phi = rng.uniform(0, 2 * np.pi, 400)
    z = np.float32(-1e-6) * (1 + rng.integers(-8, 9, 400) * np.float32(2 ** -23))
    light = base.copy()
    light[:, 2], light[:, 3], light[:, 4] = np.cos(phi), np.sin(phi), z
    # view xy projection next to 1e-7 |w|
    view = base.copy()
    view[:, 5], view[:, 6], view[:, 7] = 0, np.float32(1e-7) * (1 + rng.integers(-8, 9, 400) * np.float32(2 ** -23)), 1
    for label, rows in (("horizon", light), ("pole", view)):
        agrees(kernel, ref, "first", rows, "standard", f"{name}/{label}", "vectors")


@pytest.mark.parametrize("width, height", [(50_000, 1), (1, 65_536)])
def test_bilinear_weights_on_wide_textures(device, width, height):
    mset = random_material_set(12, materials={"wide": (width, height)})
    kernel = OpenCLEvaluator(mset, device)
    coords = random_coords(20_000, seed=9)
    coords[:, :2] = np.random.default_rng(3).uniform(-0.5, 1, (20_000, 2)).astype(np.float32)
    agrees(kernel, ReferenceEvaluator(mset), "wide", coords, "full", f"{width}x{height}")
    kernel.release()

"""Shared fixtures: one OpenCL device per available device, evaluators cached per material set.

Without an OpenCL platform (no ICD, no driver) the suite still collects and runs: every test that
needs a device (the `device` fixture, or the `device` marker) is skipped with the reason, and the
rest runs on the NumPy reference.
"""

from __future__ import annotations

import gc
import os

import numpy as np
import pytest

from mlvq.errors import DeviceUnavailable
from mlvq.kernels.opencl import Device, list_devices


def _device_specs() -> tuple[list[str], str | None]:
    """(device specs to test, None) or ([], why there is none)."""
    # MLVQ_TEST_DEVICES="0,2" limits the run; by default every OpenCL device is tested.
    chosen = os.environ.get("MLVQ_TEST_DEVICES")
    if chosen:
        return chosen.split(","), None
    try:
        return [str(k) for k in range(len(list_devices()))], None
    except DeviceUnavailable as exc:
        return [], str(exc)


DEVICE_SPECS, NO_DEVICE = _device_specs()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """A test that takes the `device` fixture is a device test; without a platform, skip them."""
    for item in items:
        if "device" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.device)
        if NO_DEVICE and item.get_closest_marker("device"):
            item.add_marker(pytest.mark.skip(reason=f"needs an OpenCL device: {NO_DEVICE}"))


@pytest.fixture(scope="session", params=DEVICE_SPECS or [None])
def device(request) -> Device:
    if request.param is None:  # no platform: the collection hook has skipped every user
        pytest.skip(f"needs an OpenCL device: {NO_DEVICE}")
    return Device(request.param)


@pytest.fixture
def collect_garbage_here():
    """tritonclient.http's client joins its gevent pool in __del__, which raises when the cyclic
    GC happens to collect it in another thread (a server's); a client kept in a cycle (an
    exception's traceback) is collected after its test, in the test's thread."""
    yield
    gc.collect()


def assert_matches_reference(got: np.ndarray, ref: np.ndarray, what: str = "",
                             rel_l2: float = 1e-5, row_tol: float = 1e-4) -> None:
    """The kernel contract: relative L2 error of the batch <= 1e-5 and every row within 1e-4 of
    the batch's largest value; NaN exactly where the reference has NaN."""
    assert got.shape == ref.shape, f"{what}: shape {got.shape} != {ref.shape}"
    assert got.dtype == np.float32, f"{what}: dtype {got.dtype}"
    nan_ref, nan_got = np.isnan(ref), np.isnan(got)
    assert (nan_ref == nan_got).all(), (
        f"{what}: NaN rows differ, first at {np.argwhere(nan_ref != nan_got)[0].tolist()}")
    ok = ~nan_ref.any(axis=1)
    g, r = got[ok].astype(np.float64), ref[ok]
    if r.size == 0:
        return
    scale = np.abs(r).max()
    err = np.abs(g - r)
    norm = np.linalg.norm(r)
    rel = np.linalg.norm(g - r) / norm if norm > 0 else np.linalg.norm(g - r)
    assert rel <= rel_l2, f"{what}: relative L2 error {rel:.3g} > {rel_l2}"
    worst = int(np.argmax(err.max(axis=1)))
    assert err.max() <= row_tol * max(scale, 1e-30), (
        f"{what}: row {worst} off by {err.max():.3g} (> {row_tol} x max {scale:.3g}): "
        f"got {g[worst].tolist()}, want {r[worst].tolist()}")

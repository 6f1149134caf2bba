"""Helpers for the service's tests and benchmarks: small material files, the backend to test
on this machine, the reference answer, free loopback ports."""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any

import numpy as np

from mlvq.errors import DeviceUnavailable
from mlvq.kernels import make_evaluator
from mlvq.materialset import MaterialSet
from mlvq.service.probe import ATOL, RTOL  # float32 device results against the float64 reference
from mlvq.testing import random_material_set


def write_material_set(folder: Path, name: str = "set_a", seed: int = 0,
                       materials: dict[str, tuple[int, int]] | None = None,
                       color_model: str = "ycbcr") -> tuple[Path, MaterialSet]:
    mset = random_material_set(seed, color_model=color_model,
                               materials=materials or {"first": (16, 12), "second": (7, 9)})
    path = Path(folder) / f"{name}.mlvq"
    mset.write(path)
    return path, mset


def available_backend() -> str:
    """$MLVQ_TEST_BACKEND if set; else opencl where a device answers (PoCL counts), numpy
    otherwise."""
    if os.environ.get("MLVQ_TEST_BACKEND"):
        return os.environ["MLVQ_TEST_BACKEND"]
    try:
        from mlvq.kernels.opencl import Device
        Device()
        return "opencl"
    except (DeviceUnavailable, ImportError, RuntimeError):
        return "numpy"


class Reference:
    """float64 NumPy answers for several material sets by material name."""

    def __init__(self, *sets: MaterialSet):
        self._by_material = {}
        for mset in sets:
            ev = make_evaluator(mset, "numpy")
            for name in mset.materials:
                self._by_material[name] = ev

    def __call__(self, material: str, coords: np.ndarray, quality: str = "standard",
                 layout: str = "angles") -> np.ndarray:
        return self._by_material[material].evaluate(material, coords, quality, layout)

    def check(self, got: np.ndarray, material: str, coords: np.ndarray, **kw) -> None:
        want = self(material, coords, **kw)
        assert got.shape == want.shape, (got.shape, want.shape)
        assert got.dtype == np.float32, got.dtype
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)


class Intercepted:
    """An evaluator whose `evaluate` calls go through `through(inner, *args, **kw)` (a test's
    way to record or alter them); everything else is the inner evaluator's."""

    def __init__(self, inner, through):
        self.inner, self.through = inner, through

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def evaluate(self, *args, **kw):
        return self.through(self.inner, *args, **kw)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def grpc_method(channel: Any, name: str) -> Any:
    """The callable of `inference.GRPCInferenceService/<name>` on a grpc channel, with its
    messages (grpc_server's table)."""
    from mlvq.service.grpc_server import METHODS, SERVICE
    request, response = METHODS[name]
    return channel.unary_unary(f"/{SERVICE}/{name}", request_serializer=request.SerializeToString,
                               response_deserializer=response.FromString)

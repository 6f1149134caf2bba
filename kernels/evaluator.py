"""The one evaluator interface: what every backend (the OpenCL kernel, the NumPy reference)
offers, and all that the service, the renderer and the benchmarks may call on one. The NumPy
reference also samples light directions (`sample`, `pdf`, `evaluate_pdf`, `sample_coords`:
kernels/sampling.py); the kernel has no sampler yet."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from mlvq.kernels import parametrization as pm


@runtime_checkable
class Evaluator(Protocol):
    """Decodes rows of one material set. Not thread-safe: one thread makes the calls."""

    backend: str

    def evaluate(self, material: str, coords: np.ndarray, quality: str = "standard",
                 layout: str = pm.ANGLES, *, mask: np.ndarray | None = None,
                 max_error: float | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """[N, width] coordinates of `layout` to [N, 3] linear RGB: NaN rows for invalid input,
        0 below the horizon and where `mask` (bool [N]) is False. `quality` is a preset or
        "auto", which picks one on the set's calibration within `max_error`. `out` (C-contiguous
        [N, 3] of the evaluator's dtype) receives the answer, which is then `out` itself: a
        caller's shared-memory region, say, with no copy."""
        ...

    def prepare(self, quality: str = "standard", layout: str = pm.ANGLES) -> None:
        """Do ahead of the first request what (quality, layout) needs: build a kernel, derive
        and hold a compact copy of the codebooks."""
        ...

    def forget(self, quality: str) -> None:
        """Give back what `prepare(quality)` derived (the compact copy of a float16 preset);
        the next request of that quality derives it again."""
        ...

    def release(self) -> None:
        """Give back what the evaluator holds (device buffers, derived copies); it cannot
        evaluate afterwards."""
        ...

    @property
    def resident_bytes(self) -> int:
        """Bytes this evaluator holds for its material set now (device or host memory)."""
        ...

    def max_rows_per_dispatch(self, layout: str = pm.ANGLES) -> int:
        """Most rows one evaluate call sends to the hardware at once (larger batches are split
        by the evaluator itself)."""
        ...

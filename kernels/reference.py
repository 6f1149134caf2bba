"""The NumPy reference decoder: docs/specification.md section 4 written as directly as vectorization allows.

It is the specification the OpenCL kernel is tested against, in float64 (the accuracy reference)
or float32 (the speed baseline of the benchmarks). Rows are decoded in chunks so a batch of
millions of rows needs bounded memory.
"""

from __future__ import annotations

import numpy as np

from mlvq.kernels import parametrization as pm
from mlvq.kernels.calibration import choose_quality
from mlvq.kernels.colour import to_rgb
from mlvq.kernels.presets import float16_codebooks, get_preset
from mlvq.materialset import MaterialSet

CHUNK_ROWS = 1 << 15


def check_mask(mask: np.ndarray | None, n: int) -> np.ndarray | None:
    """An evaluator's `mask` argument: None, or bool [n] (False rows are skipped, value 0)."""
    if mask is None:
        return None
    mask = np.asarray(mask)
    if mask.shape != (n,) or mask.dtype != np.bool_:
        raise ValueError(f"mask must be bool [{n}] (one per row), got {mask.dtype} "
                         f"{list(mask.shape)}")
    return mask


def check_out(out: np.ndarray | None, n: int, dtype: np.dtype) -> np.ndarray | None:
    """An evaluator's `out` argument: None, or a writeable C-contiguous [n, 3] array of `dtype`."""
    if out is None:
        return None
    if not isinstance(out, np.ndarray) or out.shape != (n, 3) or out.dtype != dtype \
            or not out.flags.c_contiguous or not out.flags.writeable:
        what = (f"{out.dtype} {list(out.shape)}" if isinstance(out, np.ndarray)
                else type(out).__name__)
        raise ValueError(f"out must be a writeable C-contiguous {np.dtype(dtype)} [{n}, 3], "
                         f"got {what}")
    return out


class ReferenceEvaluator:
    """A `kernels.evaluator.Evaluator`, as the OpenCL one is. Invalid rows (NaN/Inf,
    theta outside [0, pi]) come back as NaN."""

    backend = "numpy"

    def __init__(self, materials: MaterialSet, dtype=np.float64):
        self.materials = materials
        self.dtype = np.dtype(dtype)
        self._compact: MaterialSet | None = None  # the float16-rounded set of compact presets
        self._released = False

    # -- the rest of kernels.evaluator.Evaluator --------------------------------------------------
    def prepare(self, quality: str = "standard", layout: str = pm.ANGLES) -> None:
        """Round the codebooks for a compact preset now rather than on its first request."""
        if get_preset(quality).compact and self._compact is None:
            self._compact = float16_codebooks(self.materials, quality)

    def forget(self, quality: str) -> None:
        if get_preset(quality).compact:
            self._compact = None

    def release(self) -> None:
        self._compact = None
        self._released = True

    @property
    def resident_bytes(self) -> int:
        if self._released:
            return 0
        return self.materials.nbytes + (self._compact.nbytes if self._compact is not None else 0)

    def max_rows_per_dispatch(self, layout: str = pm.ANGLES) -> int:
        return CHUNK_ROWS  # evaluate decodes bigger batches chunk by chunk

    def evaluate(self, material: str, coords: np.ndarray, quality: str = "standard",
                 layout: str = pm.ANGLES, *, mask: np.ndarray | None = None,
                 max_error: float | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """[N, 3]: NaN for invalid rows, 0 below the horizon and where `mask` (bool [N],
        optional) is False. `quality="auto"` (with an optional `max_error`) picks the preset by
        this evaluator's calibration (kernels/calibration.py); `out`, if given, receives the
        answer (see kernels.evaluator)."""
        if self._released:
            raise RuntimeError("this evaluator has been released")
        self.materials.material(material)  # raises the KeyError naming what exists
        preset = get_preset(choose_quality(self, quality, max_error))
        mset = self.materials
        if preset.compact:
            self.prepare(preset.name, layout)
            mset = self._compact
        mat = mset.materials[material]
        coords = np.asarray(coords)
        width = pm.LAYOUT_WIDTH[layout]
        if coords.ndim != 2 or coords.shape[1] != width:
            raise ValueError(f"coords must have shape [N, {width}], got {list(coords.shape)}")
        kept = check_mask(mask, coords.shape[0])
        full = check_out(out, coords.shape[0], np.dtype(self.dtype))
        if kept is not None:
            coords = coords[kept]
        rgb = np.empty((coords.shape[0], 3), self.dtype) if full is None or kept is not None \
            else full
        for start in range(0, coords.shape[0], CHUNK_ROWS):
            rows = coords[start:start + CHUNK_ROWS]
            rgb[start:start + len(rows)] = self._decode(mset, mat, rows, preset, layout)
        if kept is None:
            return rgb
        if full is None:
            full = np.zeros((len(kept), 3), self.dtype)
        else:
            full[~kept] = 0
        full[kept] = rgb
        return full

    def _decode(self, s: MaterialSet, mat, coords, preset, layout) -> np.ndarray:
        g, dt = s.grid, self.dtype
        q = pm.onion_from_coords(coords, layout, dt)
        rgb = np.zeros((coords.shape[0], 3), dt)
        rgb[~q.valid] = np.nan
        rows = np.flatnonzero(q.visible)  # below the horizon: 0, and no codebook is read
        if rows.size == 0:
            return rgb
        q = pm.Onion(*(f[rows] for f in q))

        texel, w6 = pm.taps_texels(q.u, q.v, mat.width, mat.height, preset.bilinear_texel)
        phi = pm.taps_cyclic(q.phi_v, g.n_phi, preset.nearest_view)
        theta = pm.taps_linear(pm.axis_position(q.theta_v, 0.0, pm.HALF_PI, g.n_theta),
                               g.n_theta, preset.nearest_view)
        alpha = pm.taps_linear(pm.axis_position(q.alpha, -pm.HALF_PI, pm.HALF_PI, g.n_alpha),
                               g.n_alpha, preset.nearest_light)
        beta = pm.taps_linear(pm.beta_position(q, g.n_beta, g.beta_spacing), g.n_beta,
                              preset.nearest_light)

        # Axes of the gathered arrays: [row, texel, phi_v, theta_v, alpha, beta].
        k4 = mat.p6_index.reshape(-1)[texel]                                   # [N, T]
        s6 = mat.p6_scale.reshape(-1)[texel].astype(dt)
        ip = phi.index[:, None, :]
        k3 = s.p4_index[k4[:, :, None], ip]                                    # [N, T, P]
        s4 = s.p4_scale[k4[:, :, None], ip].astype(dt)
        iq = theta.index[:, None, None, :]
        mrow = s.p3_index[k3[..., None], iq]                                   # [N, T, P, Q]
        s3 = s.p3_scale[k3[..., None], iq].astype(dt)
        lum, chroma = s.m[mrow, 0], s.m[mrow, 1]

        ia = alpha.index[:, None, None, None, :]
        ib = beta.index[:, None, None, None, None, :]
        wa = alpha.weight[:, None, None, None, :].astype(dt)
        wb = beta.weight[:, None, None, None, None, :].astype(dt)
        p1_row = s.p2_index[lum[..., None], ia]                                # [N, T, P, Q, A]
        s2 = s.p2_scale[lum[..., None], ia].astype(dt)
        y_ab = s.p1[p1_row[..., None], ib].astype(dt)                          # [..., A, B]
        y = ((y_ab * wb).sum(-1) * s2 * wa).sum(-1)                            # [N, T, P, Q]
        i1_row = s.i2[chroma[..., None], ia]
        c_ab = s.c[s.i1[i1_row[..., None], ib]].astype(dt)                     # [..., A, B, 2]
        c12 = ((c_ab * wb[..., None]).sum(-2) * wa[..., None]).sum(-2)        # [N, T, P, Q, 2]

        colour = np.maximum(to_rgb(s.color_model, y, c12[..., 0], c12[..., 1]), 0)  # [..., 3]
        weight = (w6.astype(dt) * s6)[:, :, None, None] \
            * (phi.weight.astype(dt)[:, None, :] * s4)[..., None] \
            * (theta.weight.astype(dt)[:, None, None, :] * s3)
        value = (colour * weight[..., None]).reshape(len(rows), -1, 3).sum(1)
        rgb[rows] = value * dt.type(mat.rgb_scale)
        return rgb

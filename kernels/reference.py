"""The NumPy reference decoder: docs/specification.md section 4 written as directly as vectorization allows.

It is the specification the OpenCL kernel is tested against, in float64 (the accuracy reference)
or float32 (the speed baseline of the benchmarks). Rows are decoded in chunks so a batch of
millions of rows needs bounded memory.
"""

from __future__ import annotations

import numpy as np

from mlvq.kernels import parametrization as pm
from mlvq.kernels.calibration import choose_quality
from mlvq.kernels.colour import OUTPUT_TRANSFERS, to_rgb
from mlvq.kernels.presets import float16_codebooks, get_preset
from mlvq.kernels.sampling import Sample, Sampler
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
        self._sampler = Sampler()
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
        self._sampler.forget()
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
        preset, mset = self._codebooks(material, quality, max_error)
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

    # -- importance sampling (kernels/sampling.py, docs/specification.md section 8) -----------
    def _codebooks(self, material: str, quality: str, max_error: float | None):
        """The preset a request decodes with, and the codebooks (or their float16 copy) it reads."""
        if self._released:
            raise RuntimeError("this evaluator has been released")
        self.materials.material(material)  # raises the KeyError naming what exists
        preset = get_preset(choose_quality(self, quality, max_error))
        if preset.compact:
            self.prepare(preset.name)
            return preset, self._compact
        return preset, self.materials

    def pdf(self, material: str, coords: np.ndarray, quality: str = "standard",
            layout: str = pm.ANGLES, *, max_error: float | None = None) -> np.ndarray:
        """[N] float64: the pdf per solid angle with which `sample` picks each row's light
        direction; 0 below either horizon, NaN for invalid rows."""
        preset, mset = self._codebooks(material, quality, max_error)
        return self._sampler.pdf(mset, mset.materials[material], coords, preset, layout)

    def evaluate_pdf(self, material: str, coords: np.ndarray, quality: str = "standard",
                     layout: str = pm.ANGLES, *, max_error: float | None = None):
        """(evaluate, pdf) of the same rows with the same preset."""
        preset, _ = self._codebooks(material, quality, max_error)
        return (self.evaluate(material, coords, preset.name, layout),
                self.pdf(material, coords, preset.name, layout))

    def sample(self, material: str, rows: np.ndarray, quality: str = "standard",
               layout: str = pm.ANGLES, *, max_error: float | None = None) -> Sample:
        """Light directions drawn by importance from the codebooks for rows of
        `kernels.sampling.SAMPLE_COLUMNS[layout]` (the texel, the view, xi1, xi2 in [0, 1)),
        with the value decoded there and the pdf per solid angle. Rows with NaN, a view below
        the horizon or xi outside [0, 1) are NaN."""
        preset, coords, pdf = self.sample_coords(material, rows, quality, layout,
                                                 max_error=max_error)
        value = self.evaluate(material, coords, preset, layout)
        light = coords[:, 2:4] if layout == pm.ANGLES else coords[:, 2:5]
        return Sample(light, value, pdf)

    def sample_coords(self, material: str, rows: np.ndarray, quality: str = "standard",
                      layout: str = pm.ANGLES, *, max_error: float | None = None):
        """`sample` without the value: (the preset used, the evaluate rows [N, 6 or 8] of the
        drawn light directions, their pdf [N]), for a caller that decodes the values on
        another evaluator (the kernel)."""
        preset, mset = self._codebooks(material, quality, max_error)
        coords, pdf = self._sampler.directions(mset, mset.materials[material], rows, preset,
                                               layout)
        return preset.name, coords, pdf

    def _decode(self, s: MaterialSet, mat, coords, preset, layout) -> np.ndarray:
        g, dt = s.grid, self.dtype
        q = pm.onion_from_coords(pm.decode_frame(coords, layout, s.azimuth_sign), layout, dt)
        rgb = np.zeros((coords.shape[0], 3), dt)
        rgb[~q.valid] = np.nan
        rows = np.flatnonzero(q.visible)  # below the horizon: 0, and no codebook is read
        if rows.size == 0:
            return rgb
        q = pm.Onion(*(f[rows] for f in q))

        alpha = pm.taps_linear(pm.axis_position(q.alpha, -pm.HALF_PI, pm.HALF_PI, g.n_alpha),
                               g.n_alpha, preset.nearest_light)
        beta_t = pm.beta_position(q, g.n_beta, g.beta_spacing)
        beta = pm.taps_linear(beta_t, g.n_beta, preset.nearest_light)
        # luminance along beta: the Hermite's three taps, or the chroma's linear ones
        lum_beta = pm.taps_hermite(beta_t, g.n_beta) \
            if g.beta_interpolation == "hermite" and not preset.nearest_light else beta

        # Axes of the gathered arrays: [row, texel, phi_v, theta_v, alpha, beta].
        mrow, weight = view_rows(s, mat, q, preset, dt)                        # [N, T, P, Q]
        lum, chroma = s.m[mrow, 0], s.m[mrow, 1]

        ia = alpha.index[:, None, None, None, :]
        ib = beta.index[:, None, None, None, None, :]
        wa = alpha.weight[:, None, None, None, :].astype(dt)
        wb = beta.weight[:, None, None, None, None, :].astype(dt)
        p1_row = s.p2_index[lum[..., None], ia]                                # [N, T, P, Q, A]
        s2 = s.p2_scale[lum[..., None], ia].astype(dt)
        y_ab = s.p1[p1_row[..., None], lum_beta.index[:, None, None, None, None, :]].astype(dt)
        wl = lum_beta.weight[:, None, None, None, None, :].astype(dt)
        y = ((y_ab * wl).sum(-1) * s2 * wa).sum(-1)                            # [N, T, P, Q]
        i1_row = s.i2[chroma[..., None], ia]
        c_ab = s.c[s.i1[i1_row[..., None], ib]].astype(dt)                     # [..., A, B, 2]
        c12 = ((c_ab * wb[..., None]).sum(-2) * wa[..., None]).sum(-2)        # [N, T, P, Q, 2]

        colour = np.maximum(to_rgb(s.color_model, y, c12[..., 0], c12[..., 1]), 0)  # [..., 3]
        value = (colour * weight[..., None]).reshape(len(rows), -1, 3).sum(1)
        rgb[rows] = OUTPUT_TRANSFERS[s.output_transfer](value * dt.type(mat.rgb_scale))
        return rgb


def view_rows(s: MaterialSet, mat, q: pm.Onion, preset, dt: np.dtype):
    """The levels above the light: the m rows [N, T, P, Q] of each (texel, phi_v, theta_v) tap
    and their weights, the interpolation weights times the scales s6 * s4 * s3."""
    g = s.grid
    texel, w6 = pm.taps_texels(q.u, q.v, mat.width, mat.height, preset.bilinear_texel)
    phi = pm.taps_cyclic(q.phi_v, g.n_phi, preset.nearest_view)
    theta = pm.taps_linear(pm.axis_position(q.theta_v, 0.0, pm.HALF_PI, g.n_theta),
                           g.n_theta, preset.nearest_view)
    k4 = mat.p6_index.reshape(-1)[texel]                                       # [N, T]
    s6 = mat.p6_scale.reshape(-1)[texel].astype(dt)
    ip = phi.index[:, None, :]
    k3 = s.p4_index[k4[:, :, None], ip]                                        # [N, T, P]
    s4 = s.p4_scale[k4[:, :, None], ip].astype(dt)
    iq = theta.index[:, None, None, :]
    mrow = s.p3_index[k3[..., None], iq]                                       # [N, T, P, Q]
    s3 = s.p3_scale[k3[..., None], iq].astype(dt)
    weight = (w6.astype(dt) * s6)[:, :, None, None] \
        * (phi.weight.astype(dt)[:, None, :] * s4)[..., None] \
        * (theta.weight.astype(dt)[:, None, None, :] * s3)
    return mrow, weight

"""The Mitsuba 3 BSDF `mlvq`: MLVQ materials in a real path tracer.

    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")            # or scalar_rgb
    import mlvq.clients.mitsuba              # registers the plugin "mlvq" for this variant
    bsdf = mi.load_dict({"type": "mlvq", "filename": "wool.mlvq", "material": "wool"})
    mlvq.clients.mitsuba.register()          # again after a change of variant

Parameters: `filename` (a .mlvq file or a BTFbase folder) or `url` (mlvq servers,
comma-separated, as `Client` takes them: values, pdf and samples through /evaluate and
/sample); `material` (default: the set's only material); `quality` (a preset or `auto`) and
`max_error`; `uv_scale` (default 1); `sampling`: `importance` (default, from the codebooks:
kernels/sampling.py) or `cosine`; `backend` (local files: `numpy`, the float64 reference, or
`opencl` for eval and the values at sampled directions).

Meaning, in Mitsuba's local shading frame: `si.wi` is the view direction and `wo` the light
direction, phi is measured from `sh_frame.s` (the +u tangent), and `eval(ctx, si, wo)` is the
library's evaluate at (u*s, v*s, wo, wi) in the vectors layout. The BTF already holds the cosine
of the light direction (docs/specification.md section 4), as Mitsuba's `eval` must, so the value
passes through unchanged. Below either horizon `eval` and `pdf` are 0. Only the front side
reflects.

Wavefront mode: every method hands its whole wavefront to NumPy, so one call is one batch (one
`evaluate`, or one pipelined `Client` call split into chunks). For that, `register()` turns off
`dr.JitFlag.SymbolicLoops` and `dr.JitFlag.SymbolicCalls` in the LLVM variants: loops and
virtual calls then run as evaluated wavefronts, which a Python BSDF needs. On import the module
sets DRJIT_LIBLLVM_PATH to Debian's libLLVM-19 when it is unset and that file exists (Dr.Jit
needs LLVM >= 16; Debian's default 14 and 15 fail with "Cannot select fmaximum").
"""

from __future__ import annotations

import os

LLVM_PATH = "/usr/lib/x86_64-linux-gnu/libLLVM-19.so"
LLVM_FIX = ("install LLVM 16 or newer (Debian: apt-get install libllvm19, which scripts/setup.sh "
            f"does) and set DRJIT_LIBLLVM_PATH to it (default here: {LLVM_PATH})")
if "DRJIT_LIBLLVM_PATH" not in os.environ and os.path.exists(LLVM_PATH):
    os.environ["DRJIT_LIBLLVM_PATH"] = LLVM_PATH

import drjit as dr  # noqa: E402  (after DRJIT_LIBLLVM_PATH, which the LLVM backend reads)
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from mlvq.errors import MLVQError  # noqa: E402
from mlvq.kernels.parametrization import VECTORS  # noqa: E402
from mlvq.kernels.sampling import Sample, cosine_direction  # noqa: E402

PLUGIN = "mlvq"
MIN_LLVM = (16,)  # older LLVM loads but cannot compile what Mitsuba's llvm variants emit
SAMPLINGS = ("importance", "cosine")


class MitsubaSetupError(MLVQError):
    """The running Mitsuba cannot host the plugin (no LLVM, a variant it does not support)."""


# -- Dr.Jit <-> NumPy --------------------------------------------------------------------------

def rows_of(x, width: int, n: int) -> np.ndarray:
    """A Dr.Jit value (scalar or wavefront, `width` components) as float64 [n, width]."""
    a = np.asarray(x, np.float64).reshape(width, -1) if width > 1 else \
        np.asarray(x, np.float64).reshape(1, -1)
    return np.broadcast_to(a, (width, n)).T.copy()


def mask_of(x, n: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(x, bool).reshape(-1), (n,)).copy()


def wavefront_size(*values) -> int:
    """The width of a call: its widest argument (the others broadcast)."""
    if mi.variant().startswith("scalar"):
        return 1
    return max(dr.width(v) for v in values)


def to_drjit(kind, a: np.ndarray):
    """float64 [n, k] (or [n]) to a Dr.Jit type of the variant: a scalar for n == 1 there."""
    a = np.asarray(a, np.float32)
    if mi.variant().startswith("scalar"):
        return kind(*a[0]) if a.ndim == 2 else kind(float(a[0]))
    return kind(a.T.copy()) if a.ndim == 2 else kind(a)


# -- where the values come from ----------------------------------------------------------------

class LocalSource:
    """A .mlvq file in this process: the float64 reference samples and gives the pdf; values
    come from `backend` (numpy: the reference itself, opencl: the kernel)."""

    def __init__(self, path: str, backend: str):
        from mlvq.kernels import make_evaluator
        from mlvq.materialset import MaterialSet
        self.mset = MaterialSet.read(path)
        self.reference = make_evaluator(self.mset, "numpy")
        self.values = self.reference if backend == "numpy" else make_evaluator(self.mset, backend)
        self.where = path
        self.description = f"{path} ({backend})"

    def materials(self) -> list[str]:
        return list(self.mset.materials)

    def evaluate(self, material, coords, quality, max_error, mask):
        return self.values.evaluate(material, coords, quality, VECTORS, mask=mask,
                                    max_error=max_error)

    def pdf(self, material, coords, quality, max_error):
        return self.reference.pdf(material, coords, quality, VECTORS, max_error=max_error)

    def evaluate_pdf(self, material, coords, quality, max_error, mask):
        return (self.evaluate(material, coords, quality, max_error, mask),
                self.pdf(material, coords, quality, max_error))

    def sample(self, material, rows, quality, max_error):
        if self.values is self.reference:
            return self.reference.sample(material, rows, quality, VECTORS, max_error=max_error)
        preset, coords, pdf = self.reference.sample_coords(material, rows, quality, VECTORS,
                                                           max_error=max_error)
        value = self.values.evaluate(material, coords, preset, VECTORS, mask=np.isfinite(pdf))
        return Sample(coords[:, 2:5], value, pdf)


class ServiceSource:
    """mlvq servers through the pipelined `Client`: values from /evaluate, the pdf beside them
    from /evaluate?pdf=true, and directions from /sample, which draws them as the local
    reference does (for the same float32 rows, the same directions)."""

    def __init__(self, urls: list[str]):
        from mlvq.clients.client import Client
        self.client = Client(urls)
        self.where = self.description = ",".join(urls)

    def materials(self) -> list[str]:
        return [m["name"] for m in self.client.materials()]

    def evaluate(self, material, coords, quality, max_error, mask):
        return self.client.evaluate(material, coords.astype(np.float32), quality=quality,
                                    layout=VECTORS, mask=mask, max_error=max_error)

    def evaluate_pdf(self, material, coords, quality, max_error, mask):
        return self.client.evaluate_pdf(material, coords.astype(np.float32), quality=quality,
                                        layout=VECTORS, mask=mask, max_error=max_error)

    def pdf(self, material, coords, quality, max_error):
        return self.evaluate_pdf(material, coords, quality, max_error, None)[1]

    def sample(self, material, rows, quality, max_error):
        """Only the rows to sample are sent (the plugin marks the others NaN, which the
        service refuses); the others come back NaN, as the local sampler answers them."""
        live = np.isfinite(rows).all(axis=1)
        out = Sample(np.full((len(rows), 3), np.nan), np.full((len(rows), 3), np.nan),
                     np.full(len(rows), np.nan))
        if live.any():
            got = self.client.sample(material, rows[live].astype(np.float32), quality=quality,
                                     layout=VECTORS, max_error=max_error)
            for mine, theirs in zip(out, got):
                mine[live] = theirs
        return out


def open_source(props, urls: list[str] | None) -> LocalSource | ServiceSource:
    """The plugin's `filename` or `url`; `urls` (register's) override both."""
    if urls:
        for key in ("filename", "url", "backend"):
            if key in props:
                props.mark_queried(key)  # overridden, not forgotten: Mitsuba warns of unread ones
        return ServiceSource(urls)
    if ("url" in props) == ("filename" in props):
        raise ValueError("mlvq BSDF: give exactly one of 'filename' (a .mlvq file) and 'url' "
                         "(mlvq servers, comma-separated)")
    if "url" in props:
        return ServiceSource([u.strip() for u in str(props["url"]).split(",") if u.strip()])
    backend = str(props.get("backend", "numpy"))
    if backend not in ("numpy", "opencl"):
        raise ValueError(f"mlvq BSDF: backend {backend!r} is not one of numpy, opencl")
    # relative to the scene file, as Mitsuba's own plugins resolve theirs
    path = mi.file_resolver().resolve(str(props["filename"]))
    return LocalSource(str(path), backend)


# -- the plugin --------------------------------------------------------------------------------

def make_bsdf_class(urls: list[str] | None = None):
    """The plugin's class for the current variant (mi.BSDF differs per variant); `urls`, if
    given, send every instance's decode to those servers."""

    class MLVQBSDF(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.source = open_source(props, urls)
            names = self.source.materials()
            if "material" not in props and len(names) != 1:
                raise ValueError(f"mlvq BSDF: {self.source.where} has several materials: name "
                                 f"one with 'material' ({', '.join(names)})")
            self.material = str(props.get("material", names[0]))
            if self.material not in names:
                raise ValueError(f"mlvq BSDF: material {self.material!r} is not in "
                                 f"{self.source.where} (it has: {', '.join(names)})")
            self.quality = str(props.get("quality", "standard"))
            self.max_error = float(props["max_error"]) if "max_error" in props \
                else None
            self.uv_scale = float(props.get("uv_scale", 1.0))
            self.sampling = str(props.get("sampling", "importance"))
            if self.sampling not in SAMPLINGS:
                raise ValueError(f"mlvq BSDF: sampling {self.sampling!r} is not one of "
                                 f"{', '.join(SAMPLINGS)}")
            flags = (mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
                     | mi.BSDFFlags.SpatiallyVarying | mi.BSDFFlags.Anisotropic)
            self.m_components = [flags]
            self.m_flags = flags

        # one wavefront in NumPy terms
        def _query(self, si, active, other):
            n = wavefront_size(si.wi, si.uv, active, other)
            wi = rows_of(si.wi, 3, n)
            uv = rows_of(si.uv, 2, n) * self.uv_scale
            live = mask_of(active, n) & (wi[:, 2] > 0)
            return n, wi, uv, live

        def _values(self, coords, live, rgb=None):
            if rgb is None:
                rgb = self.source.evaluate(self.material, coords, self.quality, self.max_error,
                                           live)
            return np.where(live[:, None], np.nan_to_num(np.asarray(rgb, np.float64)), 0)

        def _pdf(self, coords, live, pdf=None):
            if self.sampling == "cosine":
                pdf = np.maximum(coords[:, 4], 0) / np.pi
            elif pdf is None:
                pdf = self.source.pdf(self.material, coords, self.quality, self.max_error)
            return np.where(live, np.nan_to_num(np.asarray(pdf, np.float64)), 0)

        def _eval_rows(self, ctx, si, wo, active):
            n, wi, uv, live = self._query(si, active, wo)
            wo = rows_of(wo, 3, n)
            live &= (wo[:, 2] > 0) & ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 0)
            return np.concatenate([uv, wo, wi], axis=1), live

        def eval(self, ctx, si, wo, active=True):
            coords, live = self._eval_rows(ctx, si, wo, active)
            return to_drjit(mi.Color3f, self._values(coords, live))

        def pdf(self, ctx, si, wo, active=True):
            coords, live = self._eval_rows(ctx, si, wo, active)
            return to_drjit(mi.Float, self._pdf(coords, live))

        def eval_pdf(self, ctx, si, wo, active=True):
            coords, live = self._eval_rows(ctx, si, wo, active)
            rgb = pdf = None
            if self.sampling == "importance":  # one call for both (a service: one request)
                rgb, pdf = self.source.evaluate_pdf(self.material, coords, self.quality,
                                                    self.max_error, live)
            return (to_drjit(mi.Color3f, self._values(coords, live, rgb)),
                    to_drjit(mi.Float, self._pdf(coords, live, pdf)))

        def sample(self, ctx, si, sample1, sample2, active=True):
            n, wi, uv, live = self._query(si, active, sample2)
            live &= ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 0)
            # below 1 in float32, which the service's rows are
            xi = np.clip(rows_of(sample2, 2, n), 0, np.nextafter(np.float32(1), np.float32(0)))
            if self.sampling == "importance":
                rows = np.concatenate([uv, wi, xi], axis=1)
                s = self.source.sample(self.material, np.where(live[:, None], rows, np.nan),
                                       self.quality, self.max_error)
                wo, value, pdf = s.direction, s.value, s.pdf
            else:
                wo = cosine_direction(xi[:, 0], xi[:, 1])
                coords = np.concatenate([uv, wo, wi], axis=1)
                value, pdf = self._values(coords, live), wo[:, 2] / np.pi
            ok = live & np.isfinite(pdf) & (pdf > 0) & (wo[:, 2] > 0)
            with np.errstate(invalid="ignore", divide="ignore"):
                weight = np.where(ok[:, None], np.nan_to_num(value) / pdf[:, None], 0)
            bs = mi.BSDFSample3f() if mi.variant().startswith("scalar") \
                else dr.zeros(mi.BSDFSample3f, n)
            bs.wo = to_drjit(mi.Vector3f, np.where(ok[:, None], wo, [0.0, 0.0, 1.0]))
            bs.pdf = to_drjit(mi.Float, np.where(ok, pdf, 0))
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.GlossyReflection)
            bs.sampled_component = mi.UInt32(0)
            return bs, to_drjit(mi.Color3f, weight)

        def traverse(self, callback):
            pass  # no differentiable parameters

        def to_string(self):
            return (f"MLVQBSDF[source={self.source.description!r}, material={self.material!r}, "
                    f"quality={self.quality!r}, uv_scale={self.uv_scale}, "
                    f"sampling={self.sampling!r}]")

    return MLVQBSDF


def register(urls: list[str] | None = None) -> None:
    """Register the plugin `mlvq` for the current variant (and set up wavefront mode); with
    `urls`, every mlvq BSDF decodes on those servers whatever its filename or url says."""
    variant = mi.variant()
    if variant is None:
        raise MitsubaSetupError("mlvq.clients.mitsuba: call mi.set_variant(...) first "
                                "(scalar_rgb or llvm_ad_rgb)")
    if "rgb" not in variant:
        raise MitsubaSetupError(f"mlvq.clients.mitsuba: variant {variant!r} is not an RGB one: "
                                "MLVQ materials decode to linear RGB (use scalar_rgb or "
                                "llvm_ad_rgb)")
    if variant.startswith("llvm"):
        if not dr.has_backend(dr.JitBackend.LLVM):
            raise MitsubaSetupError(f"mlvq.clients.mitsuba: Dr.Jit found no LLVM: {LLVM_FIX}")
        found = dr.detail.llvm_version()
        if found < MIN_LLVM:
            raise MitsubaSetupError(f"mlvq.clients.mitsuba: Dr.Jit loaded LLVM "
                                    f"{'.'.join(map(str, found))}, which fails to compile "
                                    f"Mitsuba's kernels (\"Cannot select fmaximum\"): {LLVM_FIX}")
        dr.set_flag(dr.JitFlag.SymbolicLoops, False)
        dr.set_flag(dr.JitFlag.SymbolicCalls, False)
    cls = make_bsdf_class(urls)
    mi.register_bsdf(PLUGIN, lambda props: cls(props))


def use_variant(variant: str, urls: list[str] | None = None) -> None:
    """mi.set_variant and register(), with one line naming the fix where the variant cannot
    start (no LLVM for llvm_ad_rgb)."""
    try:
        mi.set_variant(variant)
    except ImportError as exc:
        if variant.startswith("llvm"):
            raise MitsubaSetupError(f"Mitsuba's {variant} found no usable LLVM: {LLVM_FIX}") \
                from None
        raise MitsubaSetupError(f"Mitsuba has no variant {variant!r}: {exc}") from None
    except (ValueError, AttributeError) as exc:
        raise MitsubaSetupError(f"Mitsuba has no variant {variant!r} (it has: "
                                f"{', '.join(mi.variants())}): {exc}") from None
    register(urls)


if mi.variant() is not None:
    register()

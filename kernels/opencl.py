"""The OpenCL evaluator: codebooks resident on one device; per batch a first pass that decodes
the work-groups whose rows are all live and lists the live rows of the others, and a second
over the listed rows (cl/decode.cl), so rows below the horizon, invalid or masked off cost
(almost) nothing whatever their pattern.

`Device` owns the context, the queue, the compiled programs and the bytes allocated on the
device. `OpenCLEvaluator` uploads one `MaterialSet` in the kernel's layout (see cl/layout.h)
and evaluates batches of rows with the same interface as `ReferenceEvaluator`.

Environment switches: PYOPENCL_CTX picks the device (as in pyopencl); MLVQ_CL_DEBUG=1 finishes the
queue after every launch so a failure shows up at the launch that caused it;
PYOPENCL_COMPILER_OUTPUT=1 prints the OpenCL compiler's messages.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass
from importlib import resources
from typing import Any, NamedTuple

import numpy as np

from mlvq.errors import DeviceUnavailable
from mlvq.kernels import colour
from mlvq.kernels import parametrization as pm
from mlvq.kernels.calibration import choose_quality
from mlvq.kernels.presets import Preset, float16_codebooks, get_preset
from mlvq.kernels.reference import check_mask, check_out
from mlvq.materialset import MaterialSet
from mlvq.testing import random_coords

logger = logging.getLogger(__name__)

PROGRAM = "decode.cl"  # its kernels: mlvq_decode, mlvq_decode_groups, mlvq_decode_rows
CL_DIR = resources.files("mlvq.kernels") / "cl"


def _cl():
    try:
        import pyopencl as cl
    except ImportError as exc:  # pragma: no cover - pyopencl is a hard dependency
        raise DeviceUnavailable(f"pyopencl is not importable: {exc}") from None
    return cl


def list_devices() -> list[tuple[str, Any]]:
    """Every OpenCL device as ('platform: device', device), in platform order."""
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:  # PLATFORM_NOT_FOUND_KHR when no ICD is installed
        raise DeviceUnavailable(
            f"no OpenCL platform found ({exc}); install an OpenCL driver, e.g. Debian's "
            "pocl-opencl-icd, or `pip install 'mlvq[pocl]'`") from None
    out = []
    for platform in platforms:
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        out.extend((f"{platform.name.strip()}: {d.name.strip()}", d) for d in devices)
    if not out:
        raise DeviceUnavailable("OpenCL platforms exist but none has a device")
    return out


def _pick_device(spec: str | int | None):
    devices = list_devices()
    if spec is None:
        spec = os.environ.get("MLVQ_DEVICE") or None
    if spec is None and os.environ.get("PYOPENCL_CTX"):
        ctx = _cl().create_some_context(interactive=False)
        return ctx.devices[0]
    if spec is None:  # prefer a GPU, else the first device
        cl = _cl()
        gpus = [d for _, d in devices if d.type & cl.device_type.GPU]
        return gpus[0] if gpus else devices[0][1]
    if isinstance(spec, int) or (isinstance(spec, str) and spec.isdigit()):
        k = int(spec)
        if not 0 <= k < len(devices):
            raise DeviceUnavailable(f"OpenCL device index {k} out of range; devices: "
                                    + "; ".join(f"{i}: {n}" for i, (n, _) in enumerate(devices)))
        return devices[k][1]
    matches = [d for name, d in devices if spec.lower() in name.lower()]
    if not matches:
        raise DeviceUnavailable(f"no OpenCL device matches {spec!r}; devices: "
                                + "; ".join(f"{i}: {n}" for i, (n, _) in enumerate(devices)))
    return matches[0]


class Device:
    """One OpenCL device: context, in-order queue, program cache, allocated bytes."""

    def __init__(self, spec: str | int | None = None, debug: bool | None = None,
                 profiling: bool = False):
        cl = _cl()
        self.cl = cl
        self.device = _pick_device(spec)
        self.context = cl.Context([self.device])
        props = cl.command_queue_properties.PROFILING_ENABLE if profiling else 0
        self.queue = cl.CommandQueue(self.context, properties=props)
        self.profiling = profiling
        self.debug = bool(int(os.environ.get("MLVQ_CL_DEBUG", "0"))) if debug is None else debug
        self.name = f"{self.device.platform.name.strip()}: {self.device.name.strip()}"
        # CPUs decode several rows per work-item as OpenCL vectors (SIMD math, overlapped
        # reads); GPUs one row per lane.
        is_gpu = bool(self.device.type & cl.device_type.GPU)
        self.rows_per_item = int(os.environ.get("MLVQ_ROWS_PER_ITEM", 1 if is_gpu else 8))
        # An explicit work-group size: left to itself PoCL picks groups of thousands of
        # work-items for large batches, and its per-group private copies of the vector
        # kernel's arrays then overflow its worker threads' stacks (a segfault at full
        # quality); a GPU left to itself may pick tiny groups for row counts without divisors.
        self.local_size = 128 if is_gpu else 64
        # a CPU device can read and write the host's arrays in place (no batch copies)
        self.shares_host_memory = bool(self.device.host_unified_memory) and not is_gpu
        self.max_alloc = int(self.device.max_mem_alloc_size)
        self.global_mem = int(self.device.global_mem_size)
        self.allocated_bytes = 0
        self._programs: dict[tuple[str, ...], Any] = {}
        self._lock = threading.Lock()
        logger.info("OpenCL device %s (%d MiB, max alloc %d MiB)", self.name,
                    self.global_mem >> 20, self.max_alloc >> 20)

    def buffer(self, host: np.ndarray, what: str):
        """A read-only device copy of `host`, counted in allocated_bytes."""
        if host.nbytes > self.max_alloc:
            raise DeviceUnavailable(f"{what} needs {host.nbytes} bytes, more than the device's "
                                    f"largest allocation ({self.max_alloc} bytes)")
        mf = self.cl.mem_flags
        buf = self.cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                             hostbuf=np.ascontiguousarray(host) if host.nbytes else np.zeros(1, np.uint32))
        self.allocated_bytes += buf.size
        return buf

    def free(self, buf) -> None:
        self.allocated_bytes -= buf.size
        buf.release()

    def kernels(self, defines: dict[str, str]) -> "Kernels":
        """The decode program's kernels built with `defines`; built once per distinct set."""
        options = tuple(f"-D{k}={v}" for k, v in sorted(defines.items()))
        with self._lock:
            kernels = self._programs.get(options)
            if kernels is None:
                source = (CL_DIR / PROGRAM).read_text()
                t0 = time.perf_counter()
                program = self.cl.Program(self.context, source).build(
                    options=list(options) + ["-I", str(CL_DIR)])
                kernels = Kernels(*(self.cl.Kernel(program, name) for name in Kernels._fields))
                self._programs[options] = kernels
                logger.info("built %s in %.2f s", PROGRAM, time.perf_counter() - t0)
                logger.debug("%s defines: %s", PROGRAM, " ".join(options))
            return kernels


class Kernels(NamedTuple):
    """The kernels of one build of decode.cl."""

    mlvq_decode: Any         # every row of a batch
    mlvq_decode_groups: Any  # all-live work-groups decoded, the others' live rows listed
    mlvq_decode_rows: Any    # the listed rows


def _f32_literal(x: float) -> str:
    """A float32 value as an exact OpenCL hex-float literal."""
    return float(np.float32(x)).hex() + "f"


def _common_defines(mset: MaterialSet) -> dict[str, str]:
    g = mset.grid
    d = {"N_PHI": str(g.n_phi), "N_THETA": str(g.n_theta), "N_ALPHA": str(g.n_alpha),
         "N_BETA": str(g.n_beta), "BETA_SINE": str(int(g.beta_spacing in ("sine", "sine_nodes"))),
         "BETA_SINE_NODES": str(int(g.beta_spacing == "sine_nodes")),
         "HERMITE_BETA": str(int(g.beta_interpolation == "hermite")),
         "AZIMUTH_SIGN": _f32_literal(mset.azimuth_sign),
         "OUTPUT_SRGB": str(int(mset.output_transfer == "srgb")),
         "HORIZON_THETA": _f32_literal(pm.horizon_limit(np.float32)),
         "THETA_MAX": _f32_literal(pm.THETA_MAX)}
    if g.beta_spacing == "sine_nodes":
        d["BETA_NODES"] = ",".join(_f32_literal(b) for b in pm.beta_samples(g.n_beta, g.beta_spacing))
    for name, value in colour.colour_model(mset.color_model).defines().items():
        d[name] = value if isinstance(value, str) else _f32_literal(value)
    # float pairs (hi + lo) for the kernel's exact products and comparisons
    for name, value in (("PHI_SCALE", g.n_phi / pm.TWO_PI),
                        ("HORIZON_SLOPE2", pm.HORIZON_EPS ** 2 / (1 - pm.HORIZON_EPS ** 2)),
                        ("POLE_SLOPE2", pm.POLE_EPS ** 2 / (1 - pm.POLE_EPS ** 2))):
        d[f"{name}_HI"] = _f32_literal(value)
        d[f"{name}_LO"] = _f32_literal(value - float(np.float32(value)))
    return d


def _preset_defines(preset: Preset, layout: str) -> dict[str, str]:
    if layout not in pm.LAYOUT_WIDTH:
        raise ValueError(f"unknown layout {layout!r} (one of: {', '.join(pm.LAYOUT_WIDTH)})")
    return {"COMPACT": str(int(preset.compact)),
            "BILINEAR_TEXEL": str(int(preset.bilinear_texel)),
            "NEAREST_VIEW": str(int(preset.nearest_view)),
            "NEAREST_LIGHT": str(int(preset.nearest_light)),
            "LAYOUT_VECTORS": str(int(layout == pm.VECTORS))}


def _offsets(index: np.ndarray, row_length: int, what: str) -> np.ndarray:
    """Row indices to element offsets (row * row_length), checked to fit in uint32."""
    off = index.astype(np.uint64) * np.uint64(row_length)
    if off.size and int(off.max()) + row_length > 0xFFFFFFFF:
        raise DeviceUnavailable(f"{what} addresses more than 2**32 elements")
    return off.astype(np.uint32)


def _pair(a: np.ndarray, b_bits: np.ndarray) -> np.ndarray:
    return np.stack([a.reshape(-1), b_bits.reshape(-1)], axis=1).astype(np.uint32)


@dataclass(frozen=True)
class _Placed:
    """Where a material's P6 sits in the shared P6 buffer."""

    offset: int
    width: int
    height: int
    rgb_scale: float


def device_layout(mset: MaterialSet) -> tuple[dict[str, np.ndarray], dict[str, _Placed]]:
    """The arrays of cl/layout.h's float32 layout, and each material's place in the P6 array."""
    g = mset.grid
    bits = lambda a: np.ascontiguousarray(a, np.float32).view(np.uint32)  # noqa: E731
    p3 = np.zeros((mset.p3_index.size, 4), np.uint32)
    m_rows = mset.m[mset.p3_index.reshape(-1)]
    p3[:, 0] = _offsets(m_rows[:, 0], g.n_alpha, "P2")
    p3[:, 1] = _offsets(m_rows[:, 1], g.n_alpha, "I2")
    p3[:, 2] = bits(mset.p3_scale).reshape(-1)
    placed: dict[str, _Placed] = {}
    p6_parts, offset = [], 0
    for mat in mset.materials.values():
        placed[mat.name] = _Placed(offset, mat.width, mat.height, float(mat.rgb_scale))
        p6_parts.append(_pair(_offsets(mat.p6_index, g.n_phi, "P6"), bits(mat.p6_scale)))
        offset += mat.p6_index.size
    arrays = {
        "p6": np.concatenate(p6_parts),
        "p4": _pair(_offsets(mset.p4_index, g.n_theta, "P4"), bits(mset.p4_scale)),
        "p3": p3,
        "p2": _pair(_offsets(mset.p2_index, g.n_beta, "P2"), bits(mset.p2_scale)),
        "p1": np.ascontiguousarray(mset.p1.reshape(-1), np.float32),
        "i2": _offsets(mset.i2, g.n_beta, "I2").reshape(-1),
        "i1c": np.ascontiguousarray(mset.c[mset.i1.reshape(-1)], np.float32),
    }
    if offset > 0xFFFFFFFF:
        raise DeviceUnavailable("the materials' texels exceed 2**32")
    return arrays, placed


def compact_layout(mset: MaterialSet) -> dict[str, np.ndarray]:
    """cl/layout.h's COMPACT arrays, from a set already rounded by float16_codebooks: float16
    values and 16-bit rows, multiplied by their row lengths in the kernel."""
    def half(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a, np.float32).astype(np.float16).view(np.uint16).astype(np.uint32)

    def packed(index: np.ndarray, scale: np.ndarray) -> np.ndarray:
        return (index.astype(np.uint32) | (half(scale) << 16)).reshape(-1)

    m_rows = mset.m[mset.p3_index.reshape(-1)].astype(np.uint32)
    c = half(mset.c)
    return {
        "p6": np.concatenate([packed(m.p6_index, m.p6_scale) for m in mset.materials.values()]),
        "p4": packed(mset.p4_index, mset.p4_scale),
        "p3": np.stack([m_rows[:, 0] | (m_rows[:, 1] << 16), half(mset.p3_scale).reshape(-1)],
                       axis=1),
        "p2": packed(mset.p2_index, mset.p2_scale),
        "p1": half(mset.p1).reshape(-1).astype(np.uint16),
        "i2": mset.i2.reshape(-1).astype(np.uint16),
        "i1c": (c[:, 0] | (c[:, 1] << 16))[mset.i1.reshape(-1)],
    }


KERNEL_ARRAYS = ("p4", "p3", "p2", "p1", "i2", "i1c")
ROWS_PER_ITEM = (1, 4, 8, 16)  # the kernel's VW (cl/simd.h)
IO_KEEP_BYTES = 128 << 20  # coordinate/result buffers up to this size stay for the next batch


class OpenCLEvaluator:
    """`evaluate(material, coords, quality, layout) -> float32 [N, 3]` on one OpenCL device.

    Not thread-safe: one thread (the service's device worker) makes the calls."""

    backend = "opencl"

    def __init__(self, materials: MaterialSet, device: Device | str | int | None = None,
                 local_size: int | None = None, rows_per_item: int | None = None,
                 compaction: bool = True, zero_copy: bool = True):
        """`compaction` (the default) decodes only the live rows of a batch: rows below the
        horizon, invalid or masked off are answered by a classification pass and cost no
        decode; False decodes every row in place (the same values, bit for bit). `zero_copy`
        lets a device that shares the host's memory work on the caller's arrays in place;
        False copies every batch in and out, as on a GPU."""
        materials.validate()
        self.materials = materials
        self.device = device if isinstance(device, Device) else Device(device)
        self.local_size = local_size or self.device.local_size
        self.rows_per_item = rows_per_item or self.device.rows_per_item
        self.compaction = compaction
        self.zero_copy = zero_copy and self.device.shares_host_memory
        if self.rows_per_item not in ROWS_PER_ITEM:
            raise ValueError(f"rows_per_item must be one of {ROWS_PER_ITEM}")
        self._defines = _common_defines(materials)
        arrays, self._placed = device_layout(materials)
        # resident layouts: float32 at once, the compact one on the first compact request
        self._layouts = {False: self._upload(arrays)}
        self._io: dict[str, Any] = {}  # reusable coordinate/result buffers, grown on demand
        # rows, host seconds of the last dispatch (copies included) and, on a profiling
        # device, the kernel's own seconds
        self.last_dispatch: dict[str, float] = {}

    # -- resources -----------------------------------------------------------------------------
    def _upload(self, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
        return {name: self.device.buffer(arr, name) for name, arr in arrays.items()}

    @property
    def resident_bytes(self) -> int:
        return sum(b.size for layout in self._layouts.values() for b in layout.values())

    def _resident(self, compact: bool) -> dict[str, Any]:
        if compact not in self._layouts:
            self._layouts[compact] = self._upload(compact_layout(float16_codebooks(self.materials)))
        return self._layouts[compact]

    def forget(self, quality: str) -> None:
        compact = get_preset(quality).compact
        if compact:  # the float32 layout is what every other preset reads
            for buf in self._layouts.pop(compact, {}).values():
                self.device.free(buf)

    def release(self) -> None:
        for buf in [b for layout in self._layouts.values() for b in layout.values()] + list(self._io.values()):
            self.device.free(buf)
        self._layouts.clear()
        self._io.clear()

    def _io_buffer(self, name: str, nbytes: int, flags):
        buf = self._io.get(name)
        if buf is None or buf.size < nbytes:
            if buf is not None:
                self.device.free(buf)
            size = max(nbytes, 1 << 16)
            if size > self.device.max_alloc:
                size = nbytes
            buf = self.device.cl.Buffer(self.device.context, flags, size)
            self.device.allocated_bytes += buf.size
            self._io[name] = buf
        return buf

    def max_rows_per_dispatch(self, layout: str = pm.ANGLES) -> int:
        """Rows one dispatch takes: the coordinates fit one allocation, and row indices fit the
        kernel's 32-bit arithmetic."""
        return min(self.device.max_alloc // (4 * pm.LAYOUT_WIDTH[layout]), (1 << 31) // 16)

    def prepare(self, quality: str = "standard", layout: str = pm.ANGLES) -> None:
        """Build the kernel for (quality, layout), upload its layout, and launch it once, on a
        work-group of rows half below the horizon (both passes of the compaction), ahead of
        the first request: a CPU driver (PoCL) compiles a kernel for its work-group size at
        its first launch, 1.5 s on a cold cache, which fell on the first request."""
        preset = get_preset(quality)
        self._kernel(preset, layout)
        self._resident(preset.compact)
        rows = random_coords(self.rows_per_item * self.local_size, layout=layout,
                             below_horizon=0.5)
        self.evaluate(next(iter(self._placed)), rows, preset.name, layout)

    def defines(self, quality: str = "standard", layout: str = pm.ANGLES) -> dict[str, str]:
        """The build-time defines of the kernel for (quality, layout) on this set."""
        return {**self._defines, **_preset_defines(get_preset(quality), layout),
                "VW": str(self.rows_per_item), "GROUP_SIZE": str(self.local_size)}

    def codebook_buffers(self, quality: str = "standard") -> list[Any]:
        """The resident buffers the kernel reads for `quality`, in its argument order after
        P6 (for kernels that walk the same codebooks, such as bench's limits)."""
        b = self._resident(get_preset(quality).compact)
        return [b["p6"], *(b[k] for k in KERNEL_ARRAYS)]

    def _kernel(self, preset: Preset, layout: str) -> Kernels:
        return self.device.kernels(self.defines(preset.name, layout))

    # -- evaluation ----------------------------------------------------------------------------
    def evaluate(self, material: str, coords: np.ndarray, quality: str = "standard",
                 layout: str = pm.ANGLES, *, mask: np.ndarray | None = None,
                 max_error: float | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """float32 [N, 3]: NaN for invalid rows, 0 below the horizon and where `mask` (bool [N],
        optional) is False. `quality="auto"` (with an optional `max_error`) picks the preset by
        this evaluator's calibration (kernels/calibration.py); `out`, if given, receives the
        answer (see kernels.evaluator): on a CPU device the kernel writes there itself."""
        if not self._layouts:
            raise RuntimeError("this evaluator has been released")
        placed = self._placed.get(material)
        if placed is None:
            self.materials.material(material)  # raises the KeyError naming what exists
        preset = get_preset(choose_quality(self, quality, max_error))
        kern = self._kernel(preset, layout)
        buffers = self._resident(preset.compact)
        width = pm.LAYOUT_WIDTH[layout]
        coords = np.ascontiguousarray(coords, dtype=np.float32)
        if coords.ndim != 2 or coords.shape[1] != width:
            raise ValueError(f"coords must have shape [N, {width}] for the {layout} layout, "
                             f"got {list(coords.shape)}")
        n = coords.shape[0]
        mask = check_mask(mask, n)
        if mask is not None:
            mask = np.ascontiguousarray(mask)
        out = check_out(out, n, np.dtype(np.float32))
        if out is None:
            out = np.empty((n, 3), np.float32)
        step = self.max_rows_per_dispatch(layout)
        for start in range(0, n, step):
            part = slice(start, start + step)
            self._dispatch(kern, buffers, placed, coords[part], out[part],
                           None if mask is None else mask[part])
        return out

    def _launch(self, kern, rows: int, *args) -> Any:
        """Enqueue `kern` over `rows` rows (rows_per_item per work-item, whole groups)."""
        cl = self.device.cl
        kern.set_args(*args)
        items = -(-rows // self.rows_per_item)
        event = cl.enqueue_nd_range_kernel(self.device.queue, kern,
                                           (-(-items // self.local_size) * self.local_size,),
                                           (self.local_size,))
        if self.device.debug:
            self.device.queue.finish()
        return event

    def _batch_buffers(self, coords: np.ndarray, out: np.ndarray,
                       mask: np.ndarray | None) -> tuple[Any, Any, Any]:
        """Device buffers for a batch's coordinates, results and mask. A device that shares the
        host's memory (a CPU) works on the batch's own arrays, which saves two copies of the
        whole batch; elsewhere the reusable I/O buffers, filled by copies."""
        cl, queue = self.device.cl, self.device.queue
        mf = cl.mem_flags
        mask_bytes = None if mask is None else mask.view(np.uint8)
        if self.zero_copy:
            wrap = lambda flags, a: cl.Buffer(self.device.context, flags | mf.USE_HOST_PTR,  # noqa: E731
                                             hostbuf=a)
            return (wrap(mf.READ_ONLY, coords), wrap(mf.WRITE_ONLY, out),
                    None if mask is None else wrap(mf.READ_ONLY, mask_bytes))
        cbuf = self._io_buffer("coords", coords.nbytes, mf.READ_ONLY)
        cl.enqueue_copy(queue, cbuf, coords, is_blocking=False)
        mbuf = None
        if mask_bytes is not None:
            mbuf = self._io_buffer("mask", mask_bytes.nbytes, mf.READ_ONLY)
            cl.enqueue_copy(queue, mbuf, mask_bytes, is_blocking=False)
        return cbuf, self._io_buffer("rgb", out.nbytes, mf.WRITE_ONLY), mbuf

    def _read_back(self, obuf, out: np.ndarray) -> None:
        cl, queue = self.device.cl, self.device.queue
        if not self.zero_copy:
            cl.enqueue_copy(queue, out, obuf, is_blocking=True)
            return
        # mapping is what makes the kernels' writes visible in `out` (normally in place)
        mapped, _ = cl.enqueue_map_buffer(queue, obuf, cl.map_flags.READ, 0, out.shape,
                                          out.dtype, is_blocking=True)
        if mapped.ctypes.data != out.ctypes.data:
            out[...] = mapped
        mapped.base.release(queue).wait()

    def _dispatch(self, kernels: Kernels, b: dict[str, Any], placed: _Placed,
                  coords: np.ndarray, out: np.ndarray, mask: np.ndarray | None) -> None:
        cl, queue = self.device.cl, self.device.queue
        n = coords.shape[0]
        if n == 0:
            return
        mf = cl.mem_flags
        t0 = time.perf_counter()
        cbuf, obuf, mbuf = self._batch_buffers(coords, out, mask)
        codebooks = (b["p6"], np.uint32(placed.offset), np.uint32(placed.width),
                     np.uint32(placed.height), np.float32(placed.rgb_scale),
                     *(b[k] for k in KERNEL_ARRAYS))
        events = []
        live = 0  # rows listed for the second pass
        if self.compaction:
            lbuf = self._io_buffer("live", 4 * n, mf.READ_WRITE)
            pbuf = self._io_buffer("packed", coords.nbytes, mf.READ_WRITE)
            counter = self._io_buffer("n_live", 4, mf.READ_WRITE)
            cl.enqueue_fill_buffer(queue, counter, np.uint32(0), 0, 4)
            events.append(self._launch(kernels.mlvq_decode_groups, n, cbuf, obuf, np.uint32(n),
                                       counter if mbuf is None else mbuf,  # unread without a mask
                                       np.uint32(mbuf is not None), lbuf, pbuf, counter,
                                       *codebooks))
            count = np.zeros(1, np.uint32)
            cl.enqueue_copy(queue, count, counter, is_blocking=True)
            live = int(count[0])
            if live:
                events.append(self._launch(kernels.mlvq_decode_rows, live, pbuf, obuf, lbuf,
                                           np.uint32(live), *codebooks))
        else:
            events.append(self._launch(kernels.mlvq_decode, n, cbuf, obuf, np.uint32(n),
                                       *codebooks))
        self._read_back(obuf, out)
        if mask is not None and not self.compaction:
            out[~mask] = 0.0
        t1 = time.perf_counter()
        if self.zero_copy:
            for buf in (cbuf, obuf, mbuf):
                if buf is not None:
                    buf.release()
        for name, buf in list(self._io.items()):  # one huge batch must not pin its buffers
            if buf.size > IO_KEEP_BYTES:
                self.device.free(buf)
                del self._io[name]
        # rows decoded in the second pass (live rows of work-groups with skipped rows)
        timing = {"rows": float(n), "listed_rows": float(live), "seconds": t1 - t0}
        if self.device.profiling:
            timing["kernel_seconds"] = sum((e.profile.end - e.profile.start) * 1e-9 for e in events)
        self.last_dispatch = timing

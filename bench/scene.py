"""`mlvq bench scene`: the BTF shading time of one frame, and the frame's image error, on every
path a renderer can take. Egert and Havran's test (P. Egert, supervised by V. Havran: Efficient
GPU-based Decompression of BTF Data Compressed using Multi-Level Vector Quantization, section
6): a sphere covered with one BTF, a fixed camera and a point light, at 800x600, 1280x720 and
1920x1080.

Geometry: a pinhole camera (mlvq.clients.scene, 40 degree vertical field of view) looks at a unit
sphere from the distance at which the sphere's silhouette, a circle, spans 86.3% of the image
height. One evaluation per pixel centre whose ray hits the sphere (a fragment shader evaluates
every fragment; rows with the light below the local horizon decode to black), so the counts are
pi r^2 with r = 0.4315 h: 43.9% of an 800x600 frame and 32.9% of a 16:9 one, the paper's
Table 2. The point light sits beside the camera; the frame's rows are what `mlvq render` sends
(vectors layout by default), in scanline order, built by the renderer's own tracing code.

For each material, resolution and quality (every preset and `auto`), the frame's BTF time on
each path (the median of repeated runs in this process, the paths taking turns):
- reference: the float32 NumPy reference (the paper's "CPU");
- kernel: the OpenCL kernel alone, from profiling events ("RawCL");
- library: `OpenCLEvaluator.evaluate` with its host copies ("CLCPU");
- http: `POST /evaluate` binary through the mlvq Client to `mlvq serve` over loopback;
- grpc: KServe v2 gRPC through tritonclient;
- shm: v2 gRPC with inputs and outputs in system shared memory (where the server offers it;
  the rows are in their region before the call, as a renderer builds them there, and the
  answer is read in place);
and the frame's image error against the float64 `full` image of the same frame (PSNR on 8-bit
sRGB and CIEDE2000, the image scaled so its 99.9th percentile is display white), with a Pareto
table (and `--plot`) of run time against error. Table 5 of the paper: the frame at the largest
resolution with the texture repeated so that the frame's texture footprint is 512^2 ... 8192^2
texels (on the 12 MiB material, a 256^2 material repeated), device paths only.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import platform
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mlvq.bench import stages
from mlvq.bench.kernel import BONN_GRID
from mlvq.bench.report import Column, Table, write_json
from mlvq.btfbase import is_btfbase_folder
from mlvq.cli import add_command
from mlvq.clients.render import build_coords, to_local, trace
from mlvq.clients.scene import Scene, camera_distance, sample_scene
from mlvq.kernels import ReferenceEvaluator
from mlvq.kernels.calibration import AUTO, QUALITIES, choose_quality
from mlvq.kernels.opencl import Device, OpenCLEvaluator
from mlvq.materialset import MaterialSet, default_material_path
from mlvq.testing import random_material_set, sizes_for_bytes

logger = logging.getLogger(__name__)

RESOLUTIONS = ((800, 600), (1280, 720), (1920, 1080))
DEFAULT_TILING = 512       # texels across the main frames' texture footprint
TILINGS = (512, 1024, 2048, 4096, 8192)
PATHS = ("reference", "kernel", "library", "http", "grpc", "shm")
REMOTE_PATHS = ("http", "grpc", "shm")
# materials by name: the packaged default, and a random set of 12 MiB of codebooks with 256^2
# texels on the Bonn grid (what `bench kernel` measures), standing in for the paper's Wool
BIG_MATERIAL = "12mib"
DISPLAY_PERCENTILE = 99.9

PAPER = {
    "source": "P. Egert (supervised by V. Havran): Efficient GPU-based Decompression of BTF "
              "Data Compressed using Multi-Level Vector Quantization, section 6",
    "device": "NVIDIA GeForce GTX 560 Ti",
    "material": "Wool",
    "resolutions": [list(r) for r in RESOLUTIONS],
    "evaluations": [210_848, 303_636, 683_088],          # Table 2
    "coverage": [0.439, 0.329, 0.329],
    "table3_wool_ms": {"CPU": [295.4, 422.4, 1022.9], "CLCPU": [29.2, 51.4, 112.8],
                       "RawCL": [5.7, 9.1, 15.1], "GLSL": [2.3, 2.5, 4.4]},
    "table4_peak_Meval_per_s": [24.1, 29.6],
}
# our paths beside the paper's columns
PAPER_COLUMN = {"reference": "CPU", "library": "CLCPU", "kernel": "RawCL"}


# -- the frame ---------------------------------------------------------------------------------

def uv_scale(tiling: int, texels: tuple[int, int]) -> np.ndarray:
    """Tiles per sphere (u over the longitude, v pole to pole) for a texture footprint of `tiling`
    texels on each side. The visible cap has half-angle c = acos(1 / distance): it spans c / pi
    of the longitude turn and 2c / pi of the pole-to-pole range."""
    c = math.acos(1.0 / camera_distance())
    return np.array([tiling / (texels[0] * c / math.pi), tiling / (texels[1] * 2 * c / math.pi)])


def sphere_scene(width: int, height: int, material: str, texels: tuple[int, int],
                 tiling: int = DEFAULT_TILING) -> Scene:
    return sample_scene(width, height, material, uv_scale(tiling, texels))


@dataclass
class Frame:
    width: int
    height: int
    tiling: int
    coords: np.ndarray      # float32 rows, one per covered pixel, scanline order
    irradiance: np.ndarray  # [M, 3] at each row's point
    lit: int                # rows with light and viewer above the horizon

    @property
    def evaluations(self) -> int:
        return int(self.coords.shape[0])

    @property
    def coverage(self) -> float:
        return self.evaluations / (self.width * self.height)


def make_frame(width: int, height: int, material: str, texels: tuple[int, int],
               tiling: int = DEFAULT_TILING, layout: str = "vectors") -> Frame:
    scene = sphere_scene(width, height, material, texels, tiling)
    hits = trace(scene)
    wv = to_local(hits.surf, hits.view)
    wi_world, _, irradiance = scene.lights[0].toward(hits.point)
    wi = to_local(hits.surf, wi_world)
    lit = int(((wi[:, 2] > 0) & (wv[:, 2] > 0)).sum())
    return Frame(width, height, tiling, build_coords(hits.surf.uv, wi, wv, layout),
                 np.asarray(irradiance, np.float64), lit)


# -- image error -------------------------------------------------------------------------------

def image_errors(values: np.ndarray, exact: np.ndarray, frame: Frame) -> dict[str, float | None]:
    """PSNR on 8-bit sRGB and CIEDE2000 of the frame's pixels (BTF x irradiance) against the
    exact ones, both scaled so the exact image's 99.9th percentile is display white."""
    from mlvq.encoder.colourspace import linear_to_lab, linear_to_srgb8
    from mlvq.encoder.metrics import delta_e2000
    ref = exact.astype(np.float64) * frame.irradiance
    img = values.astype(np.float64) * frame.irradiance
    peak = float(np.percentile(ref, DISPLAY_PERCENTILE)) or 1.0
    ref, img = ref / peak, img / peak
    diff = linear_to_srgb8(img).astype(np.float64) - linear_to_srgb8(ref)
    rmse = float(np.sqrt(np.mean(diff ** 2)))
    de = delta_e2000(linear_to_lab(ref), linear_to_lab(img))
    return {"psnr_db": 20 * math.log10(255.0 / rmse) if rmse > 0 else None,  # None: identical
            "delta_e_mean": float(de.mean()), "delta_e_p99": float(np.percentile(de, 99))}


# -- timing ------------------------------------------------------------------------------------

def median_ms(calls: dict[Any, Callable[[], Any]], repeats: int) -> dict[Any, float]:
    """Median ms of `repeats` runs of each call. The calls take turns, one run each per round,
    so a load burst on this shared machine hits them all alike. Warm-ups are the caller's."""
    times: dict[Any, list[float]] = {key: [] for key in calls}
    for _ in range(repeats):
        for key, fn in calls.items():
            t0 = time.perf_counter()
            fn()
            times[key].append(time.perf_counter() - t0)
    return {key: 1e3 * float(np.median(t)) for key, t in times.items()}


class Local:
    """The in-process paths: the float32 reference and the OpenCL evaluator."""

    def __init__(self, mset: MaterialSet, device: Device):
        self.reference = ReferenceEvaluator(mset, np.float32)
        self.exact = ReferenceEvaluator(mset, np.float64)
        self.kernel = OpenCLEvaluator(mset, device)

    def reference_ms(self, material: str, frame: Frame, preset: str, layout: str,
                     repeats: int) -> float:
        # nothing to warm up, and each run takes seconds at 1920x1080
        call = {"reference": lambda: self.reference.evaluate(material, frame.coords, preset,
                                                             layout)}
        return median_ms(call, repeats)["reference"]

    def library_call(self, material: str, frame: Frame, preset: str, layout: str,
                     kernel_s: list[float]) -> Callable[[], np.ndarray]:
        """The library call; each run's kernel time (profiling events) goes to `kernel_s`."""
        def call() -> np.ndarray:
            out = self.kernel.evaluate(material, frame.coords, preset, layout)
            kernel_s.append(self.kernel.last_dispatch["kernel_seconds"])
            return out
        return call

    def release(self) -> None:
        self.kernel.release()


class Remote:
    """`mlvq serve` in its own process on loopback, and a client for each remote path; a path
    that cannot run here is None, its reason in `unavailable`."""

    def __init__(self, files: list[Path], device: str | None):
        from mlvq.bench.service import Server
        from mlvq.service.testing import free_port
        self.unavailable: dict[str, str] = {}
        self.grpc_port = free_port()
        extra = [a for f in files[1:] for a in ("--material", str(f))]
        self.server = Server(files[0], "opencl", device,
                             extra + ["--grpc-port", str(self.grpc_port)])  # the last flag wins
        self.url = f"http://127.0.0.1:{self.server.port}"
        self.http = self.grpc = None
        self.last_quality: str | None = None
        self._shm: dict[str, Any] = {}
        try:
            self._connect()
        except BaseException:
            self.close()
            raise

    def _connect(self) -> None:
        from mlvq.clients.client import Client
        self.http = Client(self.url)
        try:
            import tritonclient.grpc as tgrpc
            from tritonclient.utils import InferenceServerException
        except ImportError as exc:
            for path in ("grpc", "shm"):
                self.unavailable[path] = f"needs {exc.name} (pip install 'tritonclient[grpc]')"
            return
        self.grpc = tgrpc.InferenceServerClient(f"127.0.0.1:{self.grpc_port}")
        try:
            extensions = set(self.grpc.get_server_metadata().extensions)
        except InferenceServerException as exc:
            self.unavailable["shm"] = f"the server's v2 metadata failed: {exc}"
            return
        if "system_shared_memory" not in extensions:
            self.unavailable["shm"] = ("the server does not offer the KServe v2 system "
                                       "shared-memory extension (extensions: "
                                       f"{', '.join(sorted(extensions))})")

    def http_call(self, material: str, frame: Frame, preset: str, layout: str) -> np.ndarray:
        return self.http.evaluate(material, frame.coords, quality=preset, layout=layout)

    def grpc_call(self, material: str, frame: Frame, preset: str, layout: str) -> np.ndarray:
        import tritonclient.grpc as tgrpc
        inp = tgrpc.InferInput("COORDS", list(frame.coords.shape), "FP32")
        inp.set_data_from_numpy(frame.coords)
        result = self.grpc.infer(material, [inp], outputs=[tgrpc.InferRequestedOutput("RGB")],
                                 parameters={"quality": preset, "layout": layout})
        self._note_quality(result)
        return result.as_numpy("RGB")

    def _note_quality(self, result: Any) -> None:
        """The preset the server decoded with, from the v2 output parameter (auto calibrates on
        the server's own evaluator, so it may pick another preset than this process)."""
        params = result.get_output("RGB").parameters
        self.last_quality = params["quality"].string_param if "quality" in params else None

    def shm_call(self, material: str, frame: Frame, preset: str, layout: str) -> np.ndarray:
        """The renderer's rows sit in a region it registered once (written when the frame is
        new, as a renderer builds its rows there, as the library call's rows sit in an array);
        the server reads them there and decodes into a second region, which the answer views
        (valid until the next call)."""
        import tritonclient.grpc as tgrpc
        import tritonclient.utils.shared_memory as shm
        n = frame.evaluations
        in_bytes, out_bytes = frame.coords.nbytes, n * 12
        if self._shm.get("rows") != (n, frame.coords.shape[1]):
            self._close_shm()
            tag = f"mlvq_scene_{os.getpid()}"
            for name, size in (("in", in_bytes), ("out", out_bytes)):
                self._shm[name] = shm.create_shared_memory_region(f"{tag}_{name}",
                                                                  f"/{tag}_{name}", size)
                self.grpc.register_system_shared_memory(f"{tag}_{name}", f"/{tag}_{name}", size)
            self._shm["tag"], self._shm["rows"] = tag, (n, frame.coords.shape[1])
        tag = self._shm["tag"]
        if self._shm.get("frame") is not frame.coords:
            shm.set_shared_memory_region(self._shm["in"], [frame.coords])
            self._shm["frame"] = frame.coords
        inp = tgrpc.InferInput("COORDS", list(frame.coords.shape), "FP32")
        inp.set_shared_memory(f"{tag}_in", in_bytes)
        out = tgrpc.InferRequestedOutput("RGB")
        out.set_shared_memory(f"{tag}_out", out_bytes)
        self._note_quality(self.grpc.infer(material, [inp], outputs=[out],
                                           parameters={"quality": preset, "layout": layout}))
        return shm.get_contents_as_numpy(self._shm["out"], np.float32, [n, 3])

    def _close_shm(self) -> None:
        import tritonclient.utils.shared_memory as shm
        if "tag" in self._shm:
            for name in ("in", "out"):
                self.grpc.unregister_system_shared_memory(f"{self._shm['tag']}_{name}")
                shm.destroy_shared_memory_region(self._shm[name])
        self._shm.clear()

    def call(self, path: str) -> Callable[..., np.ndarray] | None:
        if path in self.unavailable:
            return None
        return {"http": self.http_call, "grpc": self.grpc_call, "shm": self.shm_call}[path]

    def close(self) -> None:
        try:
            if self._shm:
                self._close_shm()
            if self.http is not None:
                self.http.close()
            if self.grpc is not None:
                self.grpc.close()
        finally:
            self.server.stop()


# -- materials ---------------------------------------------------------------------------------

def load_material(spec: str, folder: Path) -> tuple[str, MaterialSet, Path, str]:
    """(label, set, file the server loads, material name) for `default`, `12mib`, a .mlvq or a
    BTFbase folder (labelled by its name)."""
    if spec == "default":
        path = default_material_path()
    elif spec == BIG_MATERIAL:
        mset = random_material_set(1, grid=BONN_GRID, sizes=sizes_for_bytes(12 << 20, BONN_GRID),
                                   materials={"bench": (256, 256)})
        path = folder / "bench-12mib.mlvq"
        mset.write(path)
        return spec, mset, path, "bench"
    else:
        path = Path(spec)
        if not path.exists():
            raise FileNotFoundError(f"--materials: {spec}: no such file (give default, "
                                    f"{BIG_MATERIAL}, a .mlvq file or a BTFbase folder)")
    mset = MaterialSet.read(path)
    label = path.name if is_btfbase_folder(path) else spec
    return label, mset, path, next(iter(mset.materials))


def machine_name() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} logical cores, {platform.system()} {platform.release()}"


# -- the run -----------------------------------------------------------------------------------

def _ms(path: str) -> Callable[[dict], str]:
    return lambda r: "-" if r["ms"][path] is None else f"{r['ms'][path]:.1f}"


# the table streamed as frames are measured: one row per frame
COLUMNS = (
    Column("material", "material", "<8"), Column("frame", "frame", "<9"),
    Column("tiling", "tiling", "d"), Column("preset", "preset", "<8"),
    Column("decoded_with", "decodes", "<8"), Column("evaluations", "evaluations", ",d"),
    *(Column(p, f"{p} ms", _ms(p), 9) for p in PATHS),
    Column("kernel_Meval_per_s", "kernel M/s", ".1f"),
    Column("psnr_db", "PSNR dB", lambda r: "inf" if r["case"] == "frame" and r["psnr_db"] is None
           else "-" if r["psnr_db"] is None else f"{r['psnr_db']:.1f}", 7),
    Column("delta_e_mean", "dE mean", ".3f"), Column("delta_e_p99", "dE p99", ".3f"),
)


def _measure(local: Local, remote: Remote | None, label: str, material: str, frame: Frame,
             presets: list[str], layout: str, paths: list[str], repeats: int,
             reference_repeats: int, exact: np.ndarray | None, case: str) -> list[dict]:
    """One frame at every quality: a result per quality. Every (quality, path) takes its turn
    in each round, so a load burst on this shared machine hits all alike and the qualities'
    times compare (the reference, seconds a run, is timed on its own first)."""
    ms = {q: {p: None for p in PATHS} for q in presets}
    notes: dict[str, dict[str, str]] = {q: {} for q in presets}
    kernel_s: dict[str, list[float]] = {q: [] for q in presets}
    values: dict[str, np.ndarray] = {}
    calls: dict[tuple[str, str], Callable[[], Any]] = {}
    decodes_with = {q: choose_quality(local.kernel, q) for q in presets}  # itself, or auto's pick
    server_quality: dict[str, str] = {}  # what the server's own auto picked
    for q in presets:
        if "reference" in paths:  # the float32 reference decodes what the library's auto picked
            ms[q]["reference"] = local.reference_ms(material, frame, decodes_with[q], layout,
                                                    reference_repeats)
        calls[q, "library"] = local.library_call(material, frame, q, layout, kernel_s[q])
        values[q] = calls[q, "library"]()  # the warm-up: builds the kernel, grows its buffers
        for path in ("grpc", "shm", "http"):  # the v2 answers name the preset the server used
            call = remote.call(path) if remote is not None and path in paths else None
            if call is None:
                continue
            try:
                got = call(material, frame, q, layout)  # the warm-up: connections, buffers
            except Exception as exc:  # the server refused this case (a quality it lacks, ...)
                notes[q][path] = f"{type(exc).__name__}: {exc}"
                continue
            served = remote.last_quality if path != "http" else None  # REST says X-Quality
            if served:
                server_quality[q] = served
            want = values[q] if server_quality.get(q, decodes_with[q]) == decodes_with[q] else \
                local.kernel.evaluate(material, frame.coords, server_quality[q], layout)
            if not np.allclose(got, want, rtol=1e-6, atol=1e-7, equal_nan=True):
                logger.warning("%s answers differ from the library's on %s %dx%d %s (max %g)",
                               path, label, frame.width, frame.height, q,
                               float(np.nanmax(np.abs(got - want))))
            calls[q, path] = lambda call=call, q=q: call(material, frame, q, layout)
    for (q, path), path_ms in median_ms(calls, repeats).items():
        ms[q][path] = path_ms
    # one more call per server path, alone in flight, for the server's stage timers
    frame_stages = {q: {path: stages.measure(remote.url, fn) for (q2, path), fn in calls.items()
                        if q2 == q and path in REMOTE_PATHS} for q in presets}
    out = []
    for q in presets:
        ms[q]["kernel"] = 1e3 * float(np.median(kernel_s[q][1:]))  # the warm-up's left out
        errors = image_errors(values[q], exact, frame) if exact is not None else \
            {"psnr_db": None, "delta_e_mean": None, "delta_e_p99": None}
        out.append({"material": label, "case": case, "resolution": [frame.width, frame.height],
                    "frame": f"{frame.width}x{frame.height}", "evaluations": frame.evaluations,
                    "coverage": frame.coverage, "lit": frame.lit, "preset": q,
                    "decoded_with": decodes_with[q],
                    "server_decoded_with": server_quality.get(q), "tiling": frame.tiling,
                    "ms": ms[q],
                    "kernel_Meval_per_s": frame.evaluations / ms[q]["kernel"] / 1e3, **errors,
                    "stages": frame_stages[q], "notes": notes[q]})
    return out


def run(materials: list[str], resolutions: list[tuple[int, int]], presets: list[str],
        tilings: list[int], tiling_presets: list[str], paths: list[str], layout: str = "vectors",
        repeats: int = 5, reference_repeats: int = 1, device_spec: str | None = None,
        table: Table | None = None) -> dict:
    """Every frame of every material; `table` (default: a new one on stdout) prints each frame
    as it is measured."""
    table = table or Table(COLUMNS)
    device = Device(device_spec, profiling=True)
    frames: list[dict] = []
    unavailable: dict[str, str] = {}
    table.note(f"machine: {machine_name()}")
    table.note(f"device: {device.name}; {layout} layout; medians of {repeats} runs "
               f"({reference_repeats} for the reference)")
    rates = stages.copy_rates()
    print_counts(resolutions, table)
    with tempfile.TemporaryDirectory() as tmp:
        loaded = [load_material(spec, Path(tmp)) for spec in materials]
        remote = None
        if any(p in paths for p in ("http", "grpc", "shm")):
            try:
                remote = Remote([path for _, _, path, _ in loaded], device_spec)
                unavailable.update(remote.unavailable)
            except (ImportError, RuntimeError) as exc:  # a missing extra; a server that failed
                why = f"needs {exc.name} (pip install 'mlvq[service,client]')" \
                    if isinstance(exc, ImportError) else str(exc).strip().splitlines()[-1]
                unavailable.update({p: f"no server: {why}" for p in ("http", "grpc", "shm")})
        try:
            unavailable = {p: why for p, why in unavailable.items() if p in paths}
            for path, why in unavailable.items():
                table.note(f"{path}: null: {why}")
            biggest = max(resolutions, key=lambda r: r[0] * r[1])
            for label, mset, _, material in loaded:
                local = Local(mset, device)
                m = mset.material(material)
                # (case, frame, presets, paths): the main frames with their image error, then
                # Table 5's tiled frames on the device paths
                plan = [("frame", (w, h, DEFAULT_TILING), presets, paths) for w, h in resolutions]
                plan += [("tiling", (*biggest, t), tiling_presets, ["kernel", "library"])
                         for t in tilings]
                for k, (case, (w, h, tiling), frame_presets, frame_paths) in enumerate(plan):
                    # progress on stderr, the table's rows come once the frame's rounds are done
                    print(f"[{label} {k + 1}/{len(plan)}] {w}x{h} tiling {tiling}: "
                          f"{', '.join(frame_presets)} on {', '.join(frame_paths)} ...",
                          file=sys.stderr, flush=True)
                    frame = make_frame(w, h, material, (m.width, m.height), tiling, layout)
                    exact = local.exact.evaluate(material, frame.coords, "full", layout) \
                        if case == "frame" else None
                    for result in _measure(local, remote, label, material, frame,
                                           frame_presets, layout, frame_paths, repeats,
                                           reference_repeats, exact, case):
                        frames.append(result)
                        table.add(result)
                        for path, why in result["notes"].items():
                            table.note(f"  {path}: null: {why}")
                        print_transport(result, frame, rates, table)
                local.release()
        finally:  # the server never outlives the run
            if remote is not None:
                remote.close()
    return {"benchmark": "scene", "device": device.name, "machine": machine_name(),
            "copy_rates": rates,
            "material": ", ".join(f"{label} ({name})" for label, _, _, name in loaded),
            "layout": layout, "repeats": repeats, "reference_repeats": reference_repeats,
            "tiling": "texels on a side of the frame's texture footprint",
            "unavailable": unavailable, "frames": frames, "paper": PAPER}


def print_transport(result: dict, frame: Frame, rates: dict, table: Table) -> None:
    """Each server path's rate against the library call's, and its stages."""
    if not result["stages"]:
        return
    library = result["ms"]["library"]
    table.note("  of the library call's rate: " + ", ".join(
        f"{path} {library / result['ms'][path]:.0%}" for path in REMOTE_PATHS
        if result["ms"].get(path)))
    stages.print_stages(result["stages"], frame.coords.nbytes, 12 * frame.evaluations, rates,
                        table.out)


# -- summaries and plot --------------------------------------------------------------------------

def print_counts(resolutions: list[tuple[int, int]], table: Table | None = None) -> None:
    """Table 2 beside the paper's: the frame's evaluations (the geometry alone decides them)."""
    paper = PAPER
    out = Table([Column("frame", "frame", "<9"), Column("evaluations", "evaluations", ",d"),
                 Column("paper", "paper", ",d", 9), Column("diff", "diff", "+.2%", 7),
                 Column("coverage", "coverage", ".1%"), Column("paper_coverage", "paper", ".1%", 6),
                 Column("lit", "lit rows", ",d", 9)], out=table.out if table else None)
    out.note("\nTable 2: BTF evaluations of one frame (pixels of the sphere's disc)")
    for w, h in resolutions:
        f = make_frame(w, h, "m", (1, 1))
        k = paper["resolutions"].index([w, h]) if [w, h] in paper["resolutions"] else None
        out.add({"frame": f"{w}x{h}", "evaluations": f.evaluations, "coverage": f.coverage,
                 "lit": f.lit, "paper": None if k is None else paper["evaluations"][k],
                 "diff": None if k is None else f.evaluations / paper["evaluations"][k] - 1,
                 "paper_coverage": None if k is None else paper["coverage"][k]})
    out.note()


def pareto(points: list[dict]) -> list[dict]:
    """The frames no other frame beats on both library time and mean Delta E (ties kept)."""
    def beats(a: dict, b: dict) -> bool:
        return (a["ms"]["library"] <= b["ms"]["library"] and a["delta_e_mean"] <= b["delta_e_mean"]
                and (a["ms"]["library"], a["delta_e_mean"]) != (b["ms"]["library"], b["delta_e_mean"]))
    return [p for p in points if not any(beats(q, p) for q in points)]


def error_frames(result: dict) -> dict[str, list[dict]]:
    """Per material, the main frames of the largest resolution measured (those with errors)."""
    out: dict[str, list[dict]] = {}
    main = [f for f in result["frames"] if f["case"] == "frame"]
    for material in dict.fromkeys(f["material"] for f in main):
        mine = [f for f in main if f["material"] == material]
        top = max(mine, key=lambda f: f["resolution"][0] * f["resolution"][1])["resolution"]
        out[material] = [f for f in mine if f["resolution"] == top]
    return out


def print_summary(result: dict) -> None:
    """The paper's Tables 3-5 beside ours, and the Pareto tables of run time against error."""
    paper = result["paper"]
    t3 = paper["table3_wool_ms"]
    print(f"\nTable 3: BTF time of one frame, ms, the papers' decode (preset standard); paper: "
          f"{paper['material']} on the {paper['device']}, its CPU, RawCL and CLCPU columns "
          "beside our reference, kernel and library")
    table = Table([Column("material", "material", "<8"), Column("frame", "frame", "<9"),
                   *(Column(p, f"{p} ms", _ms(p), 9) for p in PATHS),
                   Column("glsl", "GLSL ms", ".1f", 7)])
    for k, res in enumerate(paper["resolutions"]):
        ours = [f for f in result["frames"] if f["case"] == "frame" and f["resolution"] == res
                and f["preset"] == "standard"]
        for f in ours:
            table.add(f)
        if ours:
            by_path = {p: t3[c][k] for p, c in PAPER_COLUMN.items()}
            table.add({"material": "paper", "frame": f"{res[0]}x{res[1]}", "glsl": t3["GLSL"][k],
                       "ms": {p: by_path.get(p) for p in PATHS}})
    if not table._started:
        print("(no standard-preset frame at the paper's resolutions was measured)")
    lo, hi = paper["table4_peak_Meval_per_s"]
    best = max(result["frames"], key=lambda f: f["kernel_Meval_per_s"])
    print(f"Table 4 peak: paper {lo}-{hi} M evaluations/s ({paper['device']}); ours "
          f"{best['kernel_Meval_per_s']:.1f} M evaluations/s ({best['material']} "
          f"{best['frame']} {best['preset']}, {result['device']})")

    tiled = [f for f in result["frames"] if f["case"] == "tiling"]
    if tiled:
        print("\nTable 5: the same frame with the texture repeated so that it touches tiling^2 "
              "texels")
        table = Table([Column("material", "material", "<8"), Column("frame", "frame", "<9"),
                       Column("tiling", "tiling", "d"), Column("preset", "preset", "<8"),
                       Column("kernel", "kernel ms", _ms("kernel"), 9),
                       Column("library", "library ms", _ms("library"), 10),
                       Column("kernel_Meval_per_s", "kernel M/s", ".1f")])
        for f in tiled:
            table.add(f)

    for material, points in error_frames(result).items():
        front = pareto(points)
        print(f"\nRun time against error, {material}, {points[0]['frame']}: the image against "
              "the float64 full image (* on the Pareto front of library time and mean dE)")
        table = Table([Column("preset", "preset", "<8"), Column("decoded_with", "decodes", "<8"),
                       Column("library", "library ms", _ms("library"), 10),
                       Column("kernel", "kernel ms", _ms("kernel"), 9), COLUMNS[-3], COLUMNS[-2],
                       COLUMNS[-1], Column("front", "front", "<5")])
        for f in sorted(points, key=lambda f: f["ms"]["library"]):
            table.add({**f, "front": "*" if f in front else ""})


def plot(result: dict, path: Path) -> None:
    """Time on x, mean dE2000 on y, one point per preset, a panel per material."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    groups = error_frames(result)
    fig, axes = plt.subplots(1, len(groups), figsize=(5.5 * len(groups), 4.2), squeeze=False)
    for ax, (material, points) in zip(axes[0], groups.items()):
        res = points[0]["resolution"]
        front = sorted(pareto(points), key=lambda f: f["ms"]["library"])
        ax.plot([f["ms"]["library"] for f in front], [f["delta_e_mean"] for f in front], "-",
                color="0.75", zorder=1, label="Pareto front")
        for f in sorted(points, key=lambda f: f["ms"]["library"]):  # a legend: equal errors crowd
            auto = f["preset"] == AUTO
            ax.scatter([f["ms"]["library"]], [f["delta_e_mean"]], marker="*" if auto else "o",
                       s=140 if auto else 40, zorder=3 if auto else 2,
                       color=f"C{QUALITIES.index(f['preset']) % 10}",  # one colour a quality
                       label=f"auto, decoding {f['decoded_with']}" if auto else f["preset"])
        ax.set_xlabel("BTF time of one frame, library call (ms)")
        ax.set_ylabel("mean CIEDE2000 against the float64 full image")
        ax.set_title(f"{material}, {res[0]}x{res[1]}")
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"run time against error on {result['device']}", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print(f"wrote {path}")


# -- command line ------------------------------------------------------------------------------

def parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution {text!r}: expected WIDTHxHEIGHT") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"resolution {text!r}: width and height must be positive")
    return w, h


def _list(kind: Callable[[str], Any]) -> Callable[[str], list]:
    return lambda text: [kind(x) for x in text.split(",") if x]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--materials", type=_list(str), default=["default", BIG_MATERIAL],
                   help=f"comma-separated: default (the packaged material), {BIG_MATERIAL} (random "
                        "codebooks of 12 MiB, 256^2 texels), .mlvq files or BTFbase folders "
                        "(first material of each)")
    p.add_argument("--resolutions", type=_list(parse_resolution), default=list(RESOLUTIONS),
                   help="comma-separated WIDTHxHEIGHT (default: the paper's three)")
    p.add_argument("--presets", type=_list(str), default=list(QUALITIES),
                   help="qualities of the main frames (default: every preset and auto)")
    p.add_argument("--tilings", type=_list(int), default=list(TILINGS),
                   help="Table 5: texture footprints in texels on a side, at the largest "
                        "resolution (empty string: none)")
    p.add_argument("--tiling-presets", type=_list(str), default=["standard"],
                   help="presets of the Table 5 frames (default: standard, the papers' decode)")
    p.add_argument("--paths", type=_list(str), default=list(PATHS),
                   help=f"paths to time, of: {', '.join(PATHS)} (kernel and library always run)")
    p.add_argument("--layout", choices=("vectors", "angles"), default="vectors",
                   help="coordinate layout of the frame's rows (default: vectors, as mlvq render)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per path (median)")
    p.add_argument("--reference-repeats", type=int, default=1,
                   help="timed runs of the NumPy reference (median); one by default, as each "
                        "takes seconds at 1920x1080 (3 for the full run)")
    p.add_argument("--device", default=None, help="OpenCL device index or name substring")
    p.add_argument("--json", type=Path, default=Path("results/bench_scene.json"),
                   help="write the result here (default: results/bench_scene.json)")
    p.add_argument("--plot", type=Path, default=None, help="PNG of run time against error")
    from mlvq.bench.mitsuba import add_mitsuba_arguments
    add_mitsuba_arguments(p)


def main(args: argparse.Namespace) -> int:
    if args.renderer == "mitsuba":
        from mlvq.bench.mitsuba import main_mitsuba
        return main_mitsuba(args)
    for quality in {*args.presets, *args.tiling_presets} - {AUTO}:
        choose_quality(None, quality)  # the one "unknown quality" error (needs no evaluator)
    for path in args.paths:
        if path not in PATHS:
            raise ValueError(f"unknown path {path!r} (one of: {', '.join(PATHS)})")
    if not args.resolutions:
        raise ValueError("--resolutions: give at least one WIDTHxHEIGHT")
    if args.repeats < 1 or args.reference_repeats < 1:
        raise ValueError("--repeats and --reference-repeats must be at least 1")
    if args.plot:
        try:
            import matplotlib  # noqa: F401 -- before minutes of measuring, not after
        except ImportError:
            raise ValueError("--plot needs matplotlib (pip install 'mlvq[encoder]')") from None
    result = run(args.materials, args.resolutions, args.presets, args.tilings,
                 args.tiling_presets, args.paths, args.layout, args.repeats,
                 args.reference_repeats, args.device)
    print_summary(result)
    write_json(result, args.json)
    if args.plot:
        plot(result, args.plot)
    return 0


def register_bench(sub: argparse._SubParsersAction) -> None:
    add_command(sub, "scene", "one frame's BTF time on every path, and its image error "
                "(Egert and Havran's sphere)", add_arguments, main, __doc__)

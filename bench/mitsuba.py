"""`mlvq bench scene --renderer mitsuba`: the sphere frame in Mitsuba 3 through the `mlvq`
plugin (mlvq.clients.mitsuba), in llvm_ad_rgb.

Three measurements, each a table printed row by row, all in one JSON:
- the frame: bench scene's sphere (a unit sphere filling 86.3% of the image height, the point
  light beside the camera) at each resolution, 1 spp, direct light only (path, max depth 2),
  rendered by `mi.render`; the frame time (median of --repeats) and the share of it spent in the
  plugin's calls to mlvq, for the values decoded by the float64 reference in this process, by
  the OpenCL kernel in this process, and by `mlvq serve` over HTTP (loopback), all with cosine
  sampling, and the kernel and the service with importance sampling ("kernel+is", "http+is":
  /sample and /evaluate?pdf=true). Shared memory is not measured (the plugin has no such path
  yet);
- the sampling rate: rows per second of `sample` against `evaluate`, same material, same run,
  for the reference, for the kernel (whose sample draws directions and pdf with the
  reference and decodes the values on the device) and for the service (/sample against
  /evaluate, through the pipelined Client); the target is >= 50%;
- equal-time convergence: the scene path traced at max depth 4 under the point light and a
  dim sky, and under a sky alone, on the packaged (encoder-made) material and a glossy lobe,
  with importance and with cosine sampling; the RMSE against a high-spp image as spp doubles, against time, and how much
  sooner importance sampling reaches cosine's final RMSE (`--plot` draws it).
"""

from __future__ import annotations

import itertools
import tempfile
import time
from pathlib import Path

import numpy as np

from mlvq.bench.report import Column, Table
from mlvq.clients.scene import FOV_DEG, camera_distance, sample_light
from mlvq.materialset import Grid, MaterialSet, default_material_path
from mlvq.testing import analytic_material_set, random_coords, to_vectors

MITSUBA_PATHS = ("reference", "kernel", "http")
SAMPLE_ROWS = 1 << 17
GLOSSY = "glossy"
# the convergence scenes' light: (the point light beside the camera, the constant sky's radiance)
LIGHTINGS = {"point+sky": (True, 0.3), "sky": (False, 1.0)}


def glossy_set() -> MaterialSet:
    """A lobe around the mirror direction times cos(theta_i), on a fine grid."""
    def lobe(tv, a, b):
        return np.cos(a) * np.cos(b) * (0.05 + 4 * np.exp(-((a - tv) ** 2 + b ** 2) / 0.03))
    return analytic_material_set(lobe, Grid(1, 9, 65, 65), name=GLOSSY)


def scene_dict(mi, width: int, height: int, spp: int, bsdf: dict, depth: int,
               sky: float = 0.0, point: bool = True) -> dict:
    d = camera_distance()
    t = mi.ScalarTransform4f()
    scene = {"type": "scene", "integrator": {"type": "path", "max_depth": depth},
             "sensor": {"type": "perspective", "fov": FOV_DEG, "fov_axis": "y",
                        "to_world": t.look_at(origin=[0, 0, d], target=[0, 0, 0], up=[0, 1, 0]),
                        "film": {"type": "hdrfilm", "width": width, "height": height,
                                 "rfilter": {"type": "box"}},
                        "sampler": {"type": "independent", "sample_count": spp}},
             "ball": {"type": "sphere", "bsdf": bsdf}}
    if point:  # the ray caster's light (the same frame, the same irradiance)
        light = sample_light()
        scene["light"] = {"type": "point", "position": light.position.tolist(),
                          "intensity": {"type": "rgb", "value": float(light.intensity[0])}}
    if sky:
        scene["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": sky}}
    return scene


class TimedSource:
    """A plugin source whose calls add up their wall time."""

    def __init__(self, inner):
        self.inner, self.seconds = inner, 0.0

    def __getattr__(self, name):
        method = getattr(self.inner, name)

        def timed(*args, **kw):
            t0 = time.perf_counter()
            try:
                return method(*args, **kw)
            finally:
                self.seconds += time.perf_counter() - t0
        return timed


def timed_scene(mi, spec: dict) -> tuple[object, TimedSource]:
    scene = mi.load_dict(spec)
    bsdf = scene.shapes()[0].bsdf()
    bsdf.source = TimedSource(bsdf.source)
    return scene, bsdf.source


def frame_rows(mi, resolutions, repeats: int, path_specs: dict[str, dict], table: Table,
               out: list) -> None:
    for width, height in resolutions:
        for path, bsdf in path_specs.items():
            scene, source = timed_scene(mi, scene_dict(mi, width, height, 1, bsdf, 2))
            mi.render(scene, seed=0)  # warm: Dr.Jit's kernels, the device's build
            frames, shares = [], []
            for k in range(repeats):
                source.seconds = 0.0
                t0 = time.perf_counter()
                np.asarray(mi.render(scene, seed=k + 1))
                frames.append(time.perf_counter() - t0)
                shares.append(source.seconds / frames[-1])
            row = {"resolution": f"{width}x{height}", "path": path,
                   "frame_ms": 1e3 * float(np.median(frames)),
                   "mlvq_share": float(np.median(shares))}
            table.add(row)
            out.append(row)


def rate(call, rows: int, repeats: int = 3) -> float:
    call()
    best = min(_timed(call) for _ in range(repeats))
    return rows / best


def _timed(call) -> float:
    t0 = time.perf_counter()
    call()
    return time.perf_counter() - t0


def sampling_rows(path: Path, material: str, table: Table, out: list, device,
                  url: str | None = None) -> None:
    """The plugin's sources: the reference and the kernel in process, and `mlvq serve` at
    `url` (/evaluate against /sample) when given."""
    from mlvq.clients.mitsuba import LocalSource, ServiceSource
    coords = to_vectors(random_coords(SAMPLE_ROWS, 7)).astype(np.float64)
    xi = np.random.default_rng(8).uniform(0, 1, (SAMPLE_ROWS, 2))
    rows = np.concatenate([coords[:, :2], coords[:, 5:8], xi], axis=1)
    sources = {"reference": lambda: LocalSource(str(path), "numpy")}
    if device:
        sources["kernel"] = lambda: LocalSource(str(path), "opencl")
    if url:
        sources["http"] = lambda: ServiceSource([url])
    for name, make in sources.items():
        source = make()
        evaluate = rate(lambda: source.evaluate(material, coords, "standard", None, None),
                        SAMPLE_ROWS)
        sample = rate(lambda: source.sample(material, rows, "standard", None), SAMPLE_ROWS)
        row = {"backend": name, "evaluate_Mps": evaluate / 1e6, "sample_Mps": sample / 1e6,
               "ratio": sample / evaluate}
        table.add(row)
        out.append(row)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def convergence(mi, files: dict[str, tuple[Path, str]], size: tuple[int, int],
                reference_spp: int, max_spp: int, table: Table, out: dict) -> None:
    width, height = size
    for (name, (path, material)), (lighting, (point, sky)) in itertools.product(
            files.items(), LIGHTINGS.items()):
        def scene(sampling: str, spp: int):
            bsdf = {"type": "mlvq", "filename": str(path), "material": material,
                    "sampling": sampling, "uv_scale": 4.0}
            return mi.load_dict(scene_dict(mi, width, height, spp, bsdf, 4, sky, point))
        reference = np.asarray(mi.render(scene("importance", reference_spp), seed=10_000),
                               np.float64)
        curves = {}
        for sampling in ("importance", "cosine"):
            s = scene(sampling, 1)
            mi.render(s, spp=1, seed=99_999)  # warm: Dr.Jit's kernels, untimed
            total, spp, spent, curve = None, 0, 0.0, []
            passes = 0
            while spp < max_spp:
                n = max(1, spp)  # doubling: 1, 1, 2, 4, ... samples per pass
                t0 = time.perf_counter()
                image = np.asarray(mi.render(s, spp=n, seed=passes), np.float64)
                spent += time.perf_counter() - t0
                passes += 1
                total = image * n if total is None else total + image * n
                spp += n
                step = {"spp": spp, "seconds": spent, "rmse": rmse(total / spp, reference)}
                curve.append(step)
                table.add({"material": name, "lighting": lighting, "sampling": sampling,
                           **step})
            curves[sampling] = curve
        target = curves["cosine"][-1]
        reach = next((p for p in curves["importance"] if p["rmse"] <= target["rmse"]), None)
        out[f"{name}, {lighting}"] = {"curves": curves, "reference_spp": reference_spp,
                     "cosine_final": target,
                     "importance_reaches_it": reach,
                     "speedup": (target["seconds"] / reach["seconds"]) if reach else None}


def plot(result: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(result["convergence"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 4), squeeze=False)
    for ax, name in zip(axes[0], names):
        for sampling, curve in result["convergence"][name]["curves"].items():
            ax.loglog([p["seconds"] for p in curve], [p["rmse"] for p in curve], "o-",
                      label=sampling)
        ax.set(title=f"{name}: path traced, depth 4", xlabel="seconds", ylabel="RMSE")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")


def run_mitsuba(resolutions, repeats: int, paths: list[str], device: str | None,
                convergence_size=(96, 54), reference_spp: int = 256, max_spp: int = 64) -> dict:
    from mlvq.clients import mitsuba as plugin
    from mlvq.bench.scene import machine_name
    mi = plugin.mi
    plugin.use_variant("llvm_ad_rgb")
    default = default_material_path()
    result = {"machine": machine_name(), "variant": "llvm_ad_rgb",
              "mitsuba": mi.__version__, "frames": [], "sampling": [], "convergence": {}}
    print(f"machine: {result['machine']} (shared with other work: timings are not quiet)")
    with tempfile.TemporaryDirectory() as tmp:
        glossy = Path(tmp) / "glossy.mlvq"
        glossy_set().write(glossy)

        table = Table([Column("resolution", "frame", "<10"), Column("path", "path", "<9"),
                       Column("frame_ms", "frame ms", ".0f"),
                       Column("mlvq_share", "in mlvq", ".0%")])
        table.note("\nthe sphere frame, 1 spp, direct light (path, max depth 2), default material")
        # cosine sampling on every path, as the service offers only that: the rows then differ
        # by transport alone; "kernel+is" adds importance sampling's cost on the kernel path
        specs = {}
        bsdf = {"type": "mlvq", "filename": str(default), "material": "default",
                "uv_scale": 4.0, "sampling": "cosine"}
        if "reference" in paths:
            specs["reference"] = {**bsdf, "backend": "numpy"}
        if "kernel" in paths and device is not None:
            specs["kernel"] = {**bsdf, "backend": "opencl"}
            specs["kernel+is"] = {**bsdf, "backend": "opencl", "sampling": "importance"}
        server = None
        if "http" in paths:
            from mlvq.service.config import ServiceConfig
            from mlvq.service.server import ServerThread
            server = ServerThread(ServiceConfig(port=0, grpc_port=-1,
                                                backend="opencl" if device else "numpy"))
            server.__enter__()
            specs["http"] = {"type": "mlvq", "url": server.url, "material": "default",
                             "uv_scale": 4.0, "sampling": "cosine"}
            specs["http+is"] = {**specs["http"], "sampling": "importance"}
        try:
            frame_rows(mi, resolutions, repeats, specs, table, result["frames"])

            table = Table([Column("backend", "values by", "<9"),
                           Column("evaluate_Mps", "evaluate M/s", ".3f"),
                           Column("sample_Mps", "sample M/s", ".3f"),
                           Column("ratio", "sample/evaluate", ".0%")])
            table.note(f"\nsampling rate, {SAMPLE_ROWS:,} random rows, default material, "
                       "vectors layout (target: sample >= 50% of evaluate)")
            sampling_rows(default, "default", table, result["sampling"], device,
                          server.url if server is not None else None)
        finally:
            if server is not None:
                server.__exit__()

        table = Table([Column("material", "material", "<8"), Column("lighting", "light", "<9"),
                       Column("sampling", "sampling", "<10"),
                       Column("spp", "spp", "d"), Column("seconds", "seconds", ".1f"),
                       Column("rmse", "RMSE", ".5f")])
        w, h = convergence_size
        table.note(f"\nequal-time convergence, {w}x{h}, path max depth 4, under the point light "
                   f"and a sky, or the sky alone; RMSE against {reference_spp} spp of importance "
                   "sampling")
        convergence(mi, {"default": (default, "default"), GLOSSY: (glossy, GLOSSY)},
                    convergence_size, reference_spp, max_spp, table, result["convergence"])
    for name, c in result["convergence"].items():
        reach = c["importance_reaches_it"]
        print(f"{name}: cosine's RMSE at {c['cosine_final']['spp']} spp "
              f"({c['cosine_final']['rmse']:.5f}, {c['cosine_final']['seconds']:.1f} s) "
              + (f"is reached by importance sampling at {reach['spp']} spp in "
                 f"{reach['seconds']:.1f} s: {c['speedup']:.1f}x sooner" if reach else
                 "is not reached by importance sampling in the run"))
    return result


def add_mitsuba_arguments(p) -> None:
    p.add_argument("--renderer", choices=("mlvq", "mitsuba"), default="mlvq",
                   help="mitsuba: the sphere in Mitsuba 3 through the mlvq plugin (frame time "
                        "and share in mlvq, sampling rate, equal-time convergence)")
    p.add_argument("--convergence-size", default="96x54",
                   help="--renderer mitsuba: WIDTHxHEIGHT of the convergence frames")
    p.add_argument("--reference-spp", type=int, default=256,
                   help="--renderer mitsuba: spp of the convergence reference")
    p.add_argument("--max-spp", type=int, default=64,
                   help="--renderer mitsuba: spp the convergence curves reach")


def main_mitsuba(args) -> int:
    """`bench scene --renderer mitsuba` with bench scene's --resolutions, --repeats, --paths
    (of reference, kernel, http), --device, --json and --plot."""
    from mlvq.bench.report import write_json
    from mlvq.bench.scene import parse_resolution
    paths = [p for p in args.paths if p in MITSUBA_PATHS]
    for p in args.paths:
        if p not in MITSUBA_PATHS:
            print(f"path {p}: not measured in Mitsuba (the plugin decodes in process or over "
                  f"HTTP: {', '.join(MITSUBA_PATHS)})")
    device = None
    if "kernel" in paths or "http" in paths:
        from mlvq.errors import DeviceUnavailable
        from mlvq.kernels.opencl import Device
        try:
            device = Device(args.device)
        except DeviceUnavailable as exc:
            print(f"no OpenCL device ({exc}): the kernel path is left out")
    result = run_mitsuba(args.resolutions, args.repeats, paths, device,
                         parse_resolution(args.convergence_size), args.reference_spp, args.max_spp)
    write_json(result, args.json)
    if args.plot:
        plot(result, args.plot)
    return 0

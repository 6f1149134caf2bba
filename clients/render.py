"""`mlvq render`: ray-cast a scene of BTF-textured analytic shapes and write OpenEXR (and PNG).

    mlvq render --local wool.mlvq -o ball.exr --png ball.png      # the default scene
    mlvq render scene.json --url http://10.0.0.5:8000 --url http://10.0.0.6:8000 -o frame.png

One primary ray per pixel centre finds the nearest shape; at each hit the light and view
directions go into the shape's tangent frame (N = +z, T = +u = +x, B = +v = +y) and the BTF is
evaluated in the vectors layout (u, v, wi, wv) (or the angles layout with --layout angles).
Pixel radiance = sum over lights of BTF * irradiance, where irradiance is intensity / r^2 for a
point light and the given irradiance for a directional one; the BTF is taken to include
cos(theta_i), as measured BTFs do (the scene's `"cosine": true` multiplies it in otherwise).
Only rows that can contribute are sent: pixels with no surface, lights or viewer below the local
horizon, shadowed points and black lights are skipped before any coordinates are built, and the
remaining rows go in one batch per material (all lights together), through the mlvq service
(--url, repeatable) or a local evaluator (--local FILE.mlvq, --backend opencl|numpy). With
neither, the packaged default material is rendered locally. Without a scene file, a local
BTFbase folder is shown as its papers show a measured material (one sphere, the light beside the
camera, a texel about a pixel), anything else in the default scene. Scene format:
mlvq.clients.scene.
The output's suffix picks its format: .exr (linear, with AOVs) or .png (sRGB preview).
Frames of more than PROGRESS_ROWS rows report their progress on stderr.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, Sequence

import numpy as np

from mlvq.clients.scene import (Scene, Surface, default_scene_json, dot, load_scene,
                                parse_scene, sample_scene, texel_per_pixel_uv_scale)
from mlvq.clients.cli import add_connection_arguments, urls_from
from mlvq.cli import add_command
from mlvq.kernels.colour import linear_to_srgb
from mlvq.kernels.parametrization import LAYOUT_WIDTH
from mlvq.kernels.presets import PRESETS
from mlvq.materialset import default_material_path

logger = logging.getLogger(__name__)

LAYOUTS = tuple(LAYOUT_WIDTH)
AOVS = ("hit", "uv", "object")
SHADOW_OFFSET = 1e-6  # shadow-ray origins move this far (times 1 + |p|) off the surface
PROGRESS_ROWS = 1 << 20  # evaluation goes in batches of this many rows when progress is reported
OUTPUTS = (".exr", ".png")


# -- backends ----------------------------------------------------------------------------------

class Backend(Protocol):
    """What the renderer needs from an evaluator: names and `[N, 3]` float32 linear RGB."""

    def materials(self) -> list[str]: ...

    def prepare(self, quality: str, layout: str) -> None: ...

    def evaluate(self, material: str, coords: np.ndarray, quality: str, layout: str) -> np.ndarray: ...

    def close(self) -> None: ...


class LocalBackend:
    """A `.mlvq` file decoded in this process by `make_evaluator` (opencl or numpy)."""

    def __init__(self, path: str | Path, backend: str = "opencl"):
        from mlvq.kernels import make_evaluator
        from mlvq.materialset import MaterialSet
        self.mset = MaterialSet.read(path)
        self.evaluator = make_evaluator(self.mset, backend)
        self.description = f"{backend} evaluator on {path}"

    def materials(self) -> list[str]:
        return list(self.mset.materials)

    def prepare(self, quality: str, layout: str) -> None:
        self.evaluator.prepare(quality, layout)  # OpenCL: build the kernel now

    def evaluate(self, material: str, coords: np.ndarray, quality: str, layout: str) -> np.ndarray:
        return np.asarray(self.evaluator.evaluate(material, coords, quality, layout), np.float32)

    def close(self) -> None:
        self.evaluator.release()


class ServiceBackend:
    """One or more mlvq servers through the Python client (chunked, pipelined, retried)."""

    def __init__(self, urls: Sequence[str], **client_options):
        from mlvq.clients.client import Client
        self.client = Client(list(urls), **client_options)
        self.description = "service at " + ", ".join(self.client.urls)

    def materials(self) -> list[str]:
        return [m["name"] for m in self.client.materials()]

    def prepare(self, quality: str, layout: str) -> None:
        """Nothing to do: a server is ready only once its kernels are built."""

    def evaluate(self, material: str, coords: np.ndarray, quality: str, layout: str) -> np.ndarray:
        return self.client.evaluate(material, coords, quality=quality, layout=layout)

    def close(self) -> None:
        self.client.close()


# -- geometry ----------------------------------------------------------------------------------

@dataclass
class Hits:
    """Primary-ray hits, one entry per covered pixel."""

    pixel: np.ndarray   # flat pixel index [M]
    obj: np.ndarray     # object index [M]
    point: np.ndarray   # [M, 3]
    view: np.ndarray    # unit direction to the camera [M, 3]
    surf: Surface       # frame already flipped towards the viewer on two-sided shapes


def nearest(scene: Scene, origin: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t [N], object index [N], -1 on a miss) of the nearest hit along each ray."""
    best = np.full(d.shape[0], np.inf)
    obj = np.full(d.shape[0], -1, np.int32)
    for k, shape in enumerate(scene.objects):
        t = shape.intersect(origin, d)
        closer = t < best
        best = np.where(closer, t, best)
        obj[closer] = k
    return best, obj


def occluded(scene: Scene, origin: np.ndarray, d: np.ndarray, tmax: np.ndarray) -> np.ndarray:
    """Whether anything lies between each origin and distance tmax along d."""
    blocked = np.zeros(d.shape[0], bool)
    for shape in scene.objects:
        blocked |= shape.intersect(origin, d) < tmax
    return blocked


def trace(scene: Scene) -> Hits:
    origin, d = scene.camera.rays()
    t, obj = nearest(scene, origin, d)
    pixel = np.flatnonzero(obj >= 0)
    obj, d = obj[pixel], d[pixel]
    point = origin + t[pixel, None] * d
    m = pixel.size
    surf = Surface(np.empty((m, 2)), np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3)))
    for k, shape in enumerate(scene.objects):
        sel = obj == k
        if not sel.any():
            continue
        s = shape.surface(point[sel])
        if shape.two_sided:
            back = dot(s.normal, -d[sel]) < 0  # seen from behind: the viewer's side is +z
            s.normal[back] *= -1
            s.bitangent[back] *= -1
        surf.uv[sel], surf.tangent[sel], surf.bitangent[sel], surf.normal[sel] = \
            s.uv, s.tangent, s.bitangent, s.normal
    return Hits(pixel, obj, point, -d, surf)


def to_local(surf: Surface, w: np.ndarray) -> np.ndarray:
    """World directions [M, 3] in the tangent frame: (w . T, w . B, w . N)."""
    return np.stack([dot(w, surf.tangent), dot(w, surf.bitangent), dot(w, surf.normal)], axis=1)


def build_coords(uv: np.ndarray, wi: np.ndarray, wv: np.ndarray, layout: str) -> np.ndarray:
    """float32 rows for the evaluator from float64 uv [M, 2] and local unit directions [M, 3]."""
    uv = uv - np.floor(uv)  # wrap in float64 so large tiling scales keep float32 precision
    if layout == "vectors":
        return np.concatenate([uv, wi, wv], axis=1).astype(np.float32)
    if layout != "angles":
        raise ValueError(f"unknown layout {layout!r} (one of: {', '.join(LAYOUTS)})")

    def polar(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # atan2 forms are exact at the pole (phi = 0 there, as docs/specification.md section 1 wants)
        return np.arctan2(np.hypot(w[:, 0], w[:, 1]), w[:, 2]), np.arctan2(w[:, 1], w[:, 0]) % (2 * np.pi)
    ti, pi_ = polar(wi)
    tv, pv = polar(wv)
    return np.stack([uv[:, 0], uv[:, 1], ti, pi_, tv, pv], axis=1).astype(np.float32)


# -- shading -----------------------------------------------------------------------------------

@dataclass
class RenderStats:
    width: int
    height: int
    lights: int
    candidate_rows: int = 0   # pixels x lights: what a renderer sending everything would send
    no_surface: int = 0       # rows skipped: the pixel's ray hit nothing
    below_horizon: int = 0    # rows skipped: light or viewer under the local horizon
    dark: int = 0             # rows skipped: the light delivers no irradiance there
    shadowed: int = 0         # rows skipped: a shadow ray was blocked
    evaluated: int = 0        # rows sent to the evaluator
    requests: int = 0         # evaluate calls (one per material)
    setup_s: float = 0.0      # evaluator preparation (kernel build), outside eval_s
    trace_s: float = 0.0
    eval_s: float = 0.0
    total_s: float = 0.0

    @property
    def skipped(self) -> int:
        return self.candidate_rows - self.evaluated

    def summary(self) -> str:
        rate = self.evaluated / self.eval_s if self.eval_s > 0 else 0.0
        return (f"{self.width}x{self.height}, {self.lights} light(s): {self.evaluated:,} rows "
                f"evaluated, {self.skipped:,} of {self.candidate_rows:,} skipped (no surface "
                f"{self.no_surface:,}, below horizon {self.below_horizon:,}, shadowed "
                f"{self.shadowed:,}, dark {self.dark:,}); evaluation {self.eval_s:.3f} s in "
                f"{self.requests} request(s) ({rate:,.0f} rows/s); set-up {self.setup_s:.3f} s; "
                f"tracing {self.trace_s:.3f} s; "
                f"total {self.total_s:.3f} s")


@dataclass
class Image:
    rgb: np.ndarray        # float32 [H, W, 3], linear
    hit: np.ndarray        # bool [H, W]
    uv: np.ndarray         # float32 [H, W, 2], scaled (not wrapped); 0 where nothing was hit
    object_id: np.ndarray  # uint32 [H, W]: 0 for no surface, k + 1 for scene.objects[k]
    stats: RenderStats


def render(scene: Scene, backend: Backend, *, quality: str = "standard",
           layout: str = "vectors",
           progress: Callable[[int, int], None] | None = None) -> Image:
    """Render `scene`, evaluating only the rows that can contribute. `progress(done, total)`
    is called after each batch of at most PROGRESS_ROWS evaluated rows."""
    t_start = time.perf_counter()
    cam = scene.camera
    npix = cam.width * cam.height
    stats = RenderStats(cam.width, cam.height, len(scene.lights),
                        candidate_rows=npix * len(scene.lights))
    backend.prepare(quality, layout)
    stats.setup_s = time.perf_counter() - t_start
    hits = trace(scene)
    stats.no_surface = (npix - hits.pixel.size) * len(scene.lights)
    wv = to_local(hits.surf, hits.view)

    # Per light: the hit rows it lights and the irradiance there.
    lit: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (rows into hits, wi local, E)
    for light in scene.lights:
        wi_world, dist, irradiance = light.toward(hits.point)
        wi = to_local(hits.surf, wi_world)
        above = (wi[:, 2] > 0) & (wv[:, 2] > 0)
        bright = above & (irradiance.max(axis=1) > 0)
        stats.below_horizon += int((~above).sum())
        stats.dark += int((above & ~bright).sum())
        rows = np.flatnonzero(bright)
        if scene.shadows and rows.size:
            p = hits.point[rows]
            offset = SHADOW_OFFSET * (1 + np.abs(p).max(axis=1, keepdims=True))
            blocked = occluded(scene, p + offset * hits.surf.normal[rows], wi_world[rows],
                               dist[rows])
            stats.shadowed += int(blocked.sum())
            rows = rows[~blocked]
        e = irradiance[rows] * (wi[rows, 2:3] if scene.cosine else 1.0)
        lit.append((rows, wi[rows], e))
    stats.trace_s = time.perf_counter() - t_start - stats.setup_s

    rgb = np.zeros((npix, 3))  # float64 sums, float32 image
    materials = np.array([o.material for o in scene.objects])
    total = sum(rows.size for rows, _, _ in lit)
    step = PROGRESS_ROWS if progress else max(total, 1)
    if progress:
        progress(0, total)
    for material in scene.materials:
        mine = np.isin(hits.obj, np.flatnonzero(materials == material))
        parts = [(rows[mine[rows]], wi[mine[rows]], e[mine[rows]]) for rows, wi, e in lit]
        rows = np.concatenate([p[0] for p in parts])
        if rows.size == 0:
            continue
        coords = build_coords(hits.surf.uv[rows], np.concatenate([p[1] for p in parts]),
                              wv[rows], layout)
        values = np.empty((rows.size, 3), np.float32)
        for start in range(0, rows.size, step):
            t0 = time.perf_counter()
            values[start:start + step] = backend.evaluate(material, coords[start:start + step],
                                                          quality, layout)
            stats.eval_s += time.perf_counter() - t0
            stats.requests += 1
            stats.evaluated += min(step, rows.size - start)
            if progress:
                progress(stats.evaluated, total)
        # Several lights may add to one pixel: sum by pixel (bincount is a fast np.add.at).
        contrib = values * np.concatenate([p[2] for p in parts])
        for c in range(3):
            rgb[:, c] += np.bincount(hits.pixel[rows], contrib[:, c], minlength=npix)
        logger.info("material %s: %d rows", material, rows.size)

    hit = np.zeros(npix, bool)
    hit[hits.pixel] = True
    uv = np.zeros((npix, 2), np.float32)
    uv[hits.pixel] = hits.surf.uv
    object_id = np.zeros(npix, np.uint32)
    object_id[hits.pixel] = hits.obj + 1
    shape = (cam.height, cam.width)
    stats.total_s = time.perf_counter() - t_start
    return Image(rgb.astype(np.float32).reshape(*shape, 3), hit.reshape(shape), uv.reshape(*shape, 2),
                 object_id.reshape(shape), stats)


# -- output ------------------------------------------------------------------------------------

def write_exr(path: str | Path, image: Image, *, half: bool = True,
              aovs: Sequence[str] = ()) -> None:
    """Linear RGB (half or float) plus optional AOV channels: `hit` (float 0/1), `uv.u`/`uv.v`
    (float), `object` (uint, 0 = no surface, k + 1 = object k)."""
    import OpenEXR
    channels: dict[str, np.ndarray] = {
        "RGB": np.ascontiguousarray(image.rgb, np.float16 if half else np.float32)}
    for aov in aovs:
        if aov == "hit":
            channels["hit"] = image.hit.astype(np.float32)
        elif aov == "uv":
            channels["uv.u"] = np.ascontiguousarray(image.uv[..., 0])
            channels["uv.v"] = np.ascontiguousarray(image.uv[..., 1])
        elif aov == "object":
            channels["object"] = image.object_id
        else:
            raise ValueError(f"unknown AOV {aov!r} (one of: {', '.join(AOVS)})")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as exr:
        exr.write(str(path))


def srgb_preview(rgb: np.ndarray, exposure: float = 0.0) -> np.ndarray:
    """uint8 sRGB-encoded [H, W, 3] of linear rgb scaled by 2^exposure and clipped to [0, 1]."""
    x = np.clip(np.nan_to_num(rgb.astype(np.float64) * 2.0 ** exposure, nan=0.0), 0.0, 1.0)
    return np.round(linear_to_srgb(x) * 255).astype(np.uint8)


def write_png(path: str | Path, image: Image, exposure: float = 0.0) -> None:
    from PIL import Image as PILImage
    PILImage.fromarray(srgb_preview(image.rgb, exposure), "RGB").save(path)


# -- command line ------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", nargs="?", help="scene JSON (default: a sphere on a textured "
                        "floor under a point light)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--url", action="append", help="mlvq server URL (repeat to spread over "
                       "several; env MLVQ_URL, comma-separated)")
    where.add_argument("--local", metavar="FILE.mlvq", help="evaluate this .mlvq file or "
                       "BTFbase folder in this process (default: the packaged default material, "
                       "when neither is given)")
    parser.add_argument("--backend", choices=("opencl", "numpy"), default="opencl",
                        help="local evaluator (with --local)")
    parser.add_argument("--quality", choices=list(PRESETS), default="standard",
                        help="quality preset")
    parser.add_argument("--layout", choices=LAYOUTS, default="vectors",
                        help="coordinate layout sent to the evaluator")
    parser.add_argument("--material", action="append", default=[], metavar="[OBJECT=]NAME",
                        help="material for every object, or for the named object (repeatable)")
    parser.add_argument("--width", type=int, help="image width (overrides the scene's)")
    parser.add_argument("--height", type=int, help="image height (overrides the scene's)")
    parser.add_argument("--no-shadows", action="store_true", help="skip shadow rays")
    parser.add_argument("-o", "--out", default="render.exr",
                        help="output image: .exr (linear OpenEXR) or .png (sRGB preview)")
    parser.add_argument("--float", dest="half", action="store_false",
                        help="32-bit float EXR channels (default: half)")
    parser.add_argument("--png", help="also write an sRGB PNG preview here")
    parser.add_argument("--exposure", type=float, default=0.0, help="PNG exposure in stops")
    parser.add_argument("--aov", action="append", default=[], choices=AOVS,
                        help="extra EXR channels: hit mask, uv, object id (repeatable)")
    add_connection_arguments(parser)


def register(subparsers: argparse._SubParsersAction) -> None:
    add_command(subparsers, "render", "render a scene of BTF materials to OpenEXR or PNG",
                add_arguments, run,
                __doc__.replace("PROGRESS_ROWS", f"{PROGRESS_ROWS:,}"))


def open_backend(args: argparse.Namespace) -> Backend:
    urls = urls_from(args)
    if urls and not args.local:
        return ServiceBackend(urls, token=args.token, chunk_rows=args.chunk_rows,
                              concurrency=args.concurrency, retries=args.retries)
    return LocalBackend(args.local or default_material_path(), args.backend)


def material_mapping(specs: Sequence[str]) -> dict[str | None, str]:
    out: dict[str | None, str] = {}
    for spec in specs:
        obj, _, name = spec.rpartition("=")
        out[obj or None] = name
    return out


def build_scene(args: argparse.Namespace, available: list[str],
                texels: dict[str, tuple[int, int]] | None = None) -> Scene:
    """The scene JSON given; else, for a measured material (`texels`: the sizes of a local
    BTFbase import), the papers' sphere of it; else the default scene."""
    mapping = material_mapping(args.material)
    if args.scene:
        scene = load_scene(args.scene)
    elif texels:
        name = mapping.get(None, available[0])
        width, height = args.width or 640, args.height or 480
        size = texels.get(name, next(iter(texels.values())))
        scene = sample_scene(width, height, name, texel_per_pixel_uv_scale(width, height, size))
    else:
        first = [mapping[None]] if None in mapping else available
        scene = parse_scene(default_scene_json(first))
    scene.assign(mapping)
    if args.width:
        scene.camera.width = args.width
    if args.height:
        scene.camera.height = args.height
    if args.no_shadows:
        scene.shadows = False
    scene.check_materials(available)
    return scene


def measured_texels(backend: Backend) -> dict[str, tuple[int, int]] | None:
    """Each material's (width, height) where the backend decodes a local BTFbase import."""
    mset = getattr(backend, "mset", None)
    if mset is None or "btfbase" not in mset.info:
        return None
    return {m.name: (m.width, m.height) for m in mset.materials.values()}


def check_outputs(args: argparse.Namespace) -> None:
    """Refuse, before any work, an output whose name promises a format we do not write."""
    for option, path, allowed in (("-o", args.out, OUTPUTS), ("--png", args.png, (".png",))):
        if path is not None and Path(path).suffix.lower() not in allowed:
            raise ValueError(f"{option} {path}: the name must end in {' or '.join(allowed)}, "
                             "the format it is written in")
    if args.aov and Path(args.out).suffix.lower() != ".exr":
        raise ValueError(f"--aov needs an .exr output; {args.out} is a PNG")


def write_image(path: str, image: Image, args: argparse.Namespace) -> None:
    if Path(path).suffix.lower() == ".png":
        write_png(path, image, args.exposure)
    else:
        write_exr(path, image, half=args.half, aovs=args.aov)


class Progress:
    """`render: 1,048,576 of 3,145,728 rows (33 %), 1.2 s, about 2.4 s left` on stderr: one
    line rewritten in place on a terminal, one line per batch elsewhere. The clock starts
    when the evaluation does (done == 0), so the estimate leaves set-up and tracing out."""

    def __init__(self, stream=None):
        # stderr as it is now, not as it was at import (a test may have swapped it since)
        self.stream, self.t0 = stream or sys.stderr, time.perf_counter()
        self.tty = self.stream.isatty()

    def __call__(self, done: int, total: int) -> None:
        if total <= PROGRESS_ROWS:
            return  # a small frame: the summary line is enough
        if done == 0:
            self.t0 = time.perf_counter()
            print(f"render: evaluating {total:,} rows", file=self.stream, flush=True)
            return
        spent = time.perf_counter() - self.t0
        left = spent * (total - done) / done if done else 0.0
        line = (f"render: {done:,} of {total:,} rows ({100 * done // total} %), {spent:.1f} s, "
                f"about {left:.1f} s left")
        end = "\n" if done >= total or not self.tty else ""
        print(("\r" if self.tty else "") + line, end=end, file=self.stream, flush=True)


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    check_outputs(args)
    backend = open_backend(args)
    try:
        scene = build_scene(args, backend.materials(), measured_texels(backend))
        logger.info("rendering with the %s", backend.description)
        cam = scene.camera
        if cam.width * cam.height * len(scene.lights) > PROGRESS_ROWS:
            print(f"render: tracing {cam.width} x {cam.height} pixels, {len(scene.lights)} "
                  "light(s)", file=sys.stderr, flush=True)
        image = render(scene, backend, quality=args.quality, layout=args.layout,
                       progress=Progress())
    finally:
        backend.close()
    write_image(args.out, image, args)
    if args.png:
        write_png(args.png, image, args.exposure)
    print(image.stats.summary(), file=sys.stderr)
    print(f"wall {time.perf_counter() - t0:.3f} s (with set-up and output) -> {args.out}"
          + (f", {args.png}" if args.png else ""), file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m mlvq.clients.render ...` is `mlvq render ...`."""
    from mlvq.cli import main as mlvq_main
    return mlvq_main(["render", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())

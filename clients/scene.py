"""Scenes for `mlvq render`: a pinhole camera, point and directional lights, and analytic shapes
(plane, sphere, open cylinder) carrying BTF materials, each with a UV parametrization and a
tangent frame. Everything here is float64 NumPy over whole arrays of rays.

The scene file is JSON:

    {"camera": {"position": [0, 1.6, 4.2], "look_at": [0, 0.55, 0], "up": [0, 1, 0],
                "fov": 38, "width": 640, "height": 480},
     "lights": [{"type": "point", "position": [2.5, 4, 3], "intensity": 24},
                {"type": "directional", "direction": [-1, -2, -1], "irradiance": [0.2, 0.2, 0.25]}],
     "objects": [{"type": "plane", "name": "floor", "material": "wool", "point": [0, 0, 0],
                  "normal": [0, 1, 0], "tangent": [1, 0, 0], "size": [6, 6], "uv_scale": 1.5},
                 {"type": "sphere", "material": "leather", "center": [0, 0.55, 0], "radius": 0.55,
                  "pole": [0, 1, 0], "uv_scale": [4, 2]},
                 {"type": "cylinder", "material": "wool", "base": [1.2, 0, -0.6],
                  "axis": [0, 1, 0], "radius": 0.3, "height": 0.9, "uv_scale": [3, 1]}],
     "shadows": true, "cosine": false}

Frames (docs/specification.md section 1): +z of the BTF is the surface normal N, +x the tangent T (the +u
direction) and +y the bitangent B = N x T (the +v direction); every shape orients its
parametrization so that dP/du x dP/dv points along N, so (T, B, N) is right-handed.

- plane: `point` is the origin of (u, v), `tangent` is +u (made orthogonal to `normal`);
  `size` [along u, along v] centred on `point` makes it finite (omit it for an infinite plane);
  uv_scale is in texture tiles per scene unit.
- sphere: u = longitude / 2pi counter-clockwise about `pole` from `meridian` (default: any
  direction orthogonal to the pole), v = 0 at the south pole to 1 at the north pole; T is the
  east direction pole x N, defined everywhere including the poles (there u is arbitrary, as on any
  globe); uv_scale is in tiles over the whole sphere.
- cylinder: an open tube from `base` along `axis` for `height`; u = longitude / 2pi as on the
  sphere, v = height fraction; uv_scale in tiles over the tube.
- two_sided (default: true for planes and cylinders, false for spheres): seen from behind, N and B
  flip so the viewer is always on the +z side (the texture appears mirrored, as on a thin sheet);
  a one-sided surface seen from behind is black and never evaluated.

Lights: `point` has `position` and `intensity` (W/sr-like units per RGB channel, a number or
[r, g, b]); the irradiance it delivers at normal incidence is intensity / r^2. `directional` has
`direction` (the way the light travels, from the light into the scene) and `irradiance`.
`shadows` (default true) casts a shadow ray per lit surface point against every shape.
`cosine` (default false) multiplies by cos(theta_i): measured BTFs (Bonn, UTIA) already include
the cosine of incidence, so the default renders pixel = sum BTF * irradiance; set it for BTFs
that store reflectance without it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from mlvq.errors import MLVQError

T_MIN = 1e-7  # ray parameter below which a hit counts as the ray's own origin
INF = np.inf


class SceneError(MLVQError, ValueError):
    """A scene description that cannot be rendered; the message names the key (`objects[1].radius`)."""


def normalize(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...k,...k->...", a, b)


# -- camera ------------------------------------------------------------------------------------

@dataclass
class Camera:
    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov: float          # vertical field of view, degrees
    width: int
    height: int

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """(origin [3], unit directions [height * width, 3]) through pixel centres, row 0 at the
        top of the image."""
        forward = normalize(self.look_at - self.position)
        right = normalize(np.cross(forward, self.up))
        up = np.cross(right, forward)
        half_h = math.tan(math.radians(self.fov) / 2)
        half_w = half_h * self.width / self.height
        x = ((np.arange(self.width) + 0.5) / self.width * 2 - 1) * half_w
        y = (1 - (np.arange(self.height) + 0.5) / self.height * 2) * half_h
        d = forward + x[None, :, None] * right + y[:, None, None] * up
        return self.position, normalize(d.reshape(-1, 3))


# -- lights ------------------------------------------------------------------------------------

@dataclass
class PointLight:
    position: np.ndarray
    intensity: np.ndarray  # [3]

    def toward(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(unit direction to the light [N, 3], distance [N], irradiance at normal incidence [N, 3])."""
        d = self.position - p
        r = np.linalg.norm(d, axis=1)
        return d / r[:, None], r, self.intensity[None, :] / (r * r)[:, None]


@dataclass
class DirectionalLight:
    direction: np.ndarray  # unit, the way the light travels
    irradiance: np.ndarray  # [3]

    def toward(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = p.shape[0]
        return (np.broadcast_to(-self.direction, (n, 3)), np.full(n, INF),
                np.broadcast_to(self.irradiance, (n, 3)))


Light = PointLight | DirectionalLight


# -- shapes ------------------------------------------------------------------------------------

@dataclass
class Surface:
    """Shading data at hit points: scaled uv [N, 2] and the frame T, B, N [N, 3] each."""

    uv: np.ndarray
    tangent: np.ndarray
    bitangent: np.ndarray
    normal: np.ndarray


@dataclass
class Shape:
    name: str
    material: str
    uv_scale: np.ndarray  # [2]
    two_sided: bool

    def intersect(self, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Nearest ray parameter t > T_MIN for unit directions d [N, 3] (origin [3] or [N, 3]);
        inf where the ray misses."""
        raise NotImplementedError

    def surface(self, p: np.ndarray) -> Surface:
        """uv and frame at points p [N, 3] on the surface."""
        raise NotImplementedError


def _orthonormal(a: np.ndarray) -> np.ndarray:
    """Some unit vector orthogonal to unit a (Frisvad-style pick of the least aligned axis)."""
    axis = np.eye(3)[int(np.argmin(np.abs(a)))]
    return normalize(np.cross(a, axis))


def _roots(b: np.ndarray, disc: np.ndarray, a: np.ndarray | float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Both roots (near, far) of a t^2 + 2 b t + c given disc = b^2 - a c; inf where disc < 0
    (and inf or NaN where a = 0, which callers reject with isfinite)."""
    ok = disc >= 0
    s = np.sqrt(np.where(ok, disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.where(ok, (-b - s) / a, INF)
        t1 = np.where(ok, (-b + s) / a, INF)
    return t0, t1


@dataclass
class Plane(Shape):
    point: np.ndarray = field(default_factory=lambda: np.zeros(3))
    normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    tangent: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    size: np.ndarray | None = None  # [along u, along v]; None: infinite

    def __post_init__(self) -> None:
        self.normal = normalize(self.normal)
        self.tangent = normalize(self.tangent - dot(self.tangent, self.normal) * self.normal)
        self.bitangent = np.cross(self.normal, self.tangent)

    def intersect(self, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
        denom = d @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = dot(self.point - origin, self.normal) / denom
        t = np.where(np.isfinite(t) & (t > T_MIN), t, INF)
        if self.size is not None:
            with np.errstate(invalid="ignore"):  # inf * 0 on rays that miss
                local = origin + np.where(np.isfinite(t), t, 0.0)[:, None] * d - self.point
            inside = (np.abs(local @ self.tangent) <= self.size[0] / 2) & \
                (np.abs(local @ self.bitangent) <= self.size[1] / 2)
            t = np.where(inside, t, INF)
        return t

    def surface(self, p: np.ndarray) -> Surface:
        local = p - self.point
        uv = np.stack([local @ self.tangent, local @ self.bitangent], axis=1) * self.uv_scale
        n = p.shape[0]
        return Surface(uv, np.broadcast_to(self.tangent, (n, 3)).copy(),
                       np.broadcast_to(self.bitangent, (n, 3)).copy(),
                       np.broadcast_to(self.normal, (n, 3)).copy())


@dataclass
class Sphere(Shape):
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 1.0
    pole: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    meridian: np.ndarray | None = None  # longitude 0; default: any direction orthogonal to pole

    def __post_init__(self) -> None:
        self.pole = normalize(self.pole)
        m = _orthonormal(self.pole) if self.meridian is None else self.meridian
        self.meridian = normalize(m - dot(m, self.pole) * self.pole)
        self.east = np.cross(self.pole, self.meridian)

    def intersect(self, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
        oc = origin - self.center
        b = dot(np.broadcast_to(oc, d.shape), d)
        c = dot(oc, oc) - self.radius ** 2
        t0, t1 = _roots(b, b * b - c)
        return np.where(t0 > T_MIN, t0, np.where(t1 > T_MIN, t1, INF))

    def surface(self, p: np.ndarray) -> Surface:
        n = normalize(p - self.center)
        x, y, z = n @ self.meridian, n @ self.east, n @ self.pole
        lon = np.arctan2(y, x)  # 0 at the poles, where any tangent of the pole plane is valid
        polar = np.arctan2(np.hypot(x, y), z)  # stable at both poles, unlike acos(z)
        uv = np.stack([lon / (2 * np.pi) % 1.0, 1.0 - polar / np.pi], axis=1) * self.uv_scale
        # East = d n / d lon normalized: orthogonal to the pole axis, so it stays a unit vector at
        # the poles; the projection only removes rounding.
        t = -np.sin(lon)[:, None] * self.meridian + np.cos(lon)[:, None] * self.east
        t = normalize(t - dot(t, n)[:, None] * n)
        return Surface(uv, t, np.cross(n, t), n)


@dataclass
class Cylinder(Shape):
    base: np.ndarray = field(default_factory=lambda: np.zeros(3))
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    radius: float = 1.0
    height: float = 1.0
    meridian: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.axis = normalize(self.axis)
        m = _orthonormal(self.axis) if self.meridian is None else self.meridian
        self.meridian = normalize(m - dot(m, self.axis) * self.axis)
        self.east = np.cross(self.axis, self.meridian)

    def _perp(self, x: np.ndarray) -> np.ndarray:
        return x - dot(x, self.axis)[..., None] * self.axis

    def intersect(self, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
        oc = np.broadcast_to(origin - self.base, d.shape)
        dp, op = self._perp(d), self._perp(oc)
        a = dot(dp, dp)
        b = dot(op, dp)
        t0, t1 = _roots(b, b * b - a * (dot(op, op) - self.radius ** 2), a)
        out = np.full(d.shape[0], INF)
        for t in (t1, t0):  # t0 last: the nearer valid root wins
            with np.errstate(invalid="ignore"):
                h = dot(oc, self.axis) + np.where(np.isfinite(t), t, 0.0) * (d @ self.axis)
            ok = np.isfinite(t) & (t > T_MIN) & (h >= 0) & (h <= self.height)
            out = np.where(ok, t, out)
        return out

    def surface(self, p: np.ndarray) -> Surface:
        rel = p - self.base
        n = normalize(self._perp(rel))
        lon = np.arctan2(n @ self.east, n @ self.meridian)
        uv = np.stack([lon / (2 * np.pi) % 1.0, (rel @ self.axis) / self.height], axis=1) \
            * self.uv_scale
        t = np.cross(self.axis, n)
        return Surface(uv, t, np.broadcast_to(self.axis, p.shape).copy(), n)


@dataclass
class Scene:
    camera: Camera
    lights: list[Light]
    objects: list[Shape]
    shadows: bool = True
    cosine: bool = False

    @property
    def materials(self) -> list[str]:
        return sorted({o.material for o in self.objects})

    def check_materials(self, known: Iterable[str]) -> None:
        known = set(known)
        for k, obj in enumerate(self.objects):
            if obj.material not in known:
                raise SceneError(f"objects[{k}] ({obj.name!r}).material: unknown material "
                                 f"{obj.material!r} (available: {', '.join(sorted(known)) or 'none'})")

    def assign(self, mapping: dict[str | None, str]) -> None:
        """Set materials: key None for every object, else an object name."""
        names = {o.name for o in self.objects}
        for key in mapping:
            if key is not None and key not in names:
                raise SceneError(f"--material {key}=...: no object named {key!r} "
                                 f"(objects: {', '.join(sorted(names))})")
        for obj in self.objects:
            obj.material = mapping.get(obj.name, mapping.get(None, obj.material))


# -- parsing and validation ------------------------------------------------------------------

_REQUIRED = object()


class _Reader:
    """Typed access to one JSON object with errors that name the key path."""

    def __init__(self, data: Any, where: str):
        if not isinstance(data, dict):
            raise SceneError(f"{where}: expected an object, got {type(data).__name__}")
        self.data, self.where = data, where
        self.used: set[str] = set()

    def get(self, key: str, default: Any = _REQUIRED) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is _REQUIRED:
                raise SceneError(f"{self.where}.{key}: missing")
            return default
        return self.data[key]

    def number(self, key: str, default: Any = _REQUIRED, *, lo: float | None = None,
               hi: float | None = None) -> float:
        """A finite number in the open interval (lo, hi)."""
        x = self.get(key, default)
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise SceneError(f"{self.where}.{key}: expected a finite number, got {x!r}")
        if lo is not None and x <= lo:
            raise SceneError(f"{self.where}.{key}: must be > {lo}, got {x!r}")
        if hi is not None and x >= hi:
            raise SceneError(f"{self.where}.{key}: must be < {hi}, got {x!r}")
        return float(x)

    def integer(self, key: str, default: Any = _REQUIRED) -> int:
        x = self.get(key, default)
        if isinstance(x, bool) or not isinstance(x, int) or x <= 0:
            raise SceneError(f"{self.where}.{key}: expected a positive integer, got {x!r}")
        return x

    def vector(self, key: str, default: Any = _REQUIRED, *, n: int = 3, nonzero: bool = False,
               scalar_ok: bool = False, positive: bool = False,
               nonneg: bool = False) -> np.ndarray | None:
        """n finite numbers (or one, repeated, where scalar_ok); None if absent with default None."""
        x = self.get(key, default)
        if x is None:
            return None
        if scalar_ok and isinstance(x, (int, float)) and not isinstance(x, bool):
            x = [x] * n
        if not (isinstance(x, list) and len(x) == n and all(
                isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c)
                for c in x)):
            raise SceneError(f"{self.where}.{key}: expected {n} finite numbers"
                             f"{' or one number' if scalar_ok else ''}, got {x!r}")
        out = np.array(x, np.float64)
        if nonzero and np.linalg.norm(out) < 1e-12:
            raise SceneError(f"{self.where}.{key}: must not be the zero vector")
        if positive and (out <= 0).any():
            raise SceneError(f"{self.where}.{key}: must be > 0, got {x!r}")
        if nonneg and (out < 0).any():
            raise SceneError(f"{self.where}.{key}: must not be negative, got {x!r}")
        return out

    def boolean(self, key: str, default: bool) -> bool:
        x = self.get(key, default)
        if not isinstance(x, bool):
            raise SceneError(f"{self.where}.{key}: expected true or false, got {x!r}")
        return x

    def string(self, key: str, default: Any = _REQUIRED) -> str:
        x = self.get(key, default)
        if not isinstance(x, str) or not x:
            raise SceneError(f"{self.where}.{key}: expected a non-empty string, got {x!r}")
        return x

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise SceneError(f"{self.where}: unknown key {extra[0]!r}")


def _not_parallel(where: str, a: np.ndarray | None, b: np.ndarray | None, what: str) -> None:
    if a is not None and b is not None and np.linalg.norm(np.cross(normalize(a), normalize(b))) < 1e-9:
        raise SceneError(f"{where}: parallel to the {what}")


def _camera(data: Any) -> Camera:
    r = _Reader(data, "camera")
    cam = Camera(position=r.vector("position"), look_at=r.vector("look_at"),
                 up=r.vector("up", [0, 1, 0], nonzero=True), fov=r.number("fov", 40.0, lo=0, hi=180),
                 width=r.integer("width", 640), height=r.integer("height", 480))
    r.done()
    forward = cam.look_at - cam.position
    if np.linalg.norm(forward) < 1e-12:
        raise SceneError("camera: position and look_at are the same point")
    _not_parallel("camera.up", cam.up, forward, "viewing direction (look_at - position)")
    return cam


def _light(data: Any, k: int) -> Light:
    r = _Reader(data, f"lights[{k}]")
    kind = r.string("type")
    if kind == "point":
        light: Light = PointLight(r.vector("position"),
                                  r.vector("intensity", 1.0, scalar_ok=True, nonneg=True))
    elif kind == "directional":
        light = DirectionalLight(normalize(r.vector("direction", nonzero=True)),
                                 r.vector("irradiance", 1.0, scalar_ok=True, nonneg=True))
    else:
        raise SceneError(f"lights[{k}].type: unknown light type {kind!r} (point, directional)")
    r.done()
    return light


def _object(data: Any, k: int) -> Shape:
    where = f"objects[{k}]"
    r = _Reader(data, where)
    kind = r.string("type")
    common = {"name": r.string("name", f"{kind}{k}"), "material": r.string("material"),
              "uv_scale": r.vector("uv_scale", 1.0, n=2, scalar_ok=True)}
    if kind == "plane":
        normal = r.vector("normal", [0, 1, 0], nonzero=True)
        tangent = r.vector("tangent", [1, 0, 0], nonzero=True)
        _not_parallel(f"{where}.tangent", tangent, normal, "normal")
        obj: Shape = Plane(**common, two_sided=r.boolean("two_sided", True),
                           point=r.vector("point", [0, 0, 0]), normal=normal, tangent=tangent,
                           size=r.vector("size", None, n=2, positive=True))
    elif kind in ("sphere", "cylinder"):
        axis_key = "pole" if kind == "sphere" else "axis"
        axis = r.vector(axis_key, [0, 1, 0], nonzero=True)
        meridian = r.vector("meridian", None, nonzero=True)
        _not_parallel(f"{where}.meridian", meridian, axis, axis_key)
        if kind == "sphere":
            obj = Sphere(**common, two_sided=r.boolean("two_sided", False),
                         center=r.vector("center", [0, 0, 0]), radius=r.number("radius", 1.0, lo=0),
                         pole=axis, meridian=meridian)
        else:
            obj = Cylinder(**common, two_sided=r.boolean("two_sided", True),
                           base=r.vector("base", [0, 0, 0]), axis=axis,
                           radius=r.number("radius", 1.0, lo=0), height=r.number("height", 1.0, lo=0),
                           meridian=meridian)
    else:
        raise SceneError(f"{where}.type: unknown object type {kind!r} (plane, sphere, cylinder)")
    r.done()
    return obj


def parse_scene(data: Any) -> Scene:
    """A Scene from parsed JSON, or SceneError naming the first bad key."""
    r = _Reader(data, "scene")
    camera = _camera(r.get("camera"))
    lights, objects = r.get("lights"), r.get("objects")
    for key, items in (("lights", lights), ("objects", objects)):
        if not isinstance(items, list) or not items:
            raise SceneError(f"scene.{key}: expected a non-empty list, got {items!r}")
    scene = Scene(camera, [_light(x, k) for k, x in enumerate(lights)],
                  [_object(x, k) for k, x in enumerate(objects)],
                  shadows=r.boolean("shadows", True), cosine=r.boolean("cosine", False))
    r.done()
    names = [o.name for o in scene.objects]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SceneError(f"objects: the name {dup[0]!r} is used twice")
    return scene


def load_scene(path: str | Path) -> Scene:
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise SceneError(f"{path}: not valid JSON: {exc}") from None
    return parse_scene(data)


# the papers' frame of one measured material (Egert and Havran, section 6): a unit sphere whose
# silhouette spans DISC_OF_HEIGHT of the image height, seen through a FOV_DEG vertical field of view
DISC_OF_HEIGHT = 0.863
FOV_DEG = 40.0


def camera_distance(fov_deg: float = FOV_DEG, disc: float = DISC_OF_HEIGHT) -> float:
    """Distance from a unit sphere at which its silhouette spans `disc` of the image height: the
    silhouette cone's half-angle a has tan a = disc * tan(fov / 2), and sin a = 1 / distance."""
    return 1.0 / math.sin(math.atan(disc * math.tan(math.radians(fov_deg) / 2)))


def sample_light() -> PointLight:
    """The papers' frame's point light, beside the camera, its intensity set for unit
    irradiance at the sphere's nearest point."""
    at = np.array([0.6, 0.8, camera_distance()])
    return PointLight(at, np.full(3, (np.linalg.norm(at) - 1.0) ** 2))


def sample_scene(width: int, height: int, material: str, uv_scale: np.ndarray) -> Scene:
    """One material as its papers show it: the unit sphere of the papers' frame with the point
    light beside the camera, intensity set for unit irradiance at the sphere's nearest point."""
    d = camera_distance()
    camera = Camera(position=np.array([0.0, 0.0, d]), look_at=np.zeros(3),
                    up=np.array([0.0, 1.0, 0.0]), fov=FOV_DEG, width=width, height=height)
    # the meridian points away from the camera: the u seam lies on the hidden side
    ball = Sphere(name="ball", material=material, uv_scale=np.asarray(uv_scale, np.float64),
                  two_sided=False, center=np.zeros(3), radius=1.0,
                  pole=np.array([0.0, 1.0, 0.0]), meridian=np.array([0.0, 0.0, -1.0]))
    return Scene(camera, [sample_light()], [ball], shadows=False)


def texel_per_pixel_uv_scale(width: int, height: int, texels: tuple[int, int]) -> np.ndarray:
    """uv_scale of `sample_scene` at which a texel is about a pixel at the sphere's centre: its
    image radius r = DISC_OF_HEIGHT * height / 2 pixels spans about a radian there, and u runs
    over 2 pi of longitude, v over pi from pole to pole."""
    r = DISC_OF_HEIGHT * height / 2
    return np.array([2 * math.pi * r / texels[0], math.pi * r / texels[1]])


def default_scene_json(materials: list[str], width: int = 640, height: int = 480) -> dict[str, Any]:
    """A sphere on a textured floor under one point light and a dim sky-like directional fill;
    the sphere gets the first material, the floor the second (or the first again)."""
    if not materials:
        raise SceneError("the default scene needs at least one material")
    ball, floor = materials[0], materials[1 % len(materials)]
    return {
        "camera": {"position": [0.0, 1.5, 4.0], "look_at": [0.0, 0.5, 0.0], "up": [0, 1, 0],
                   "fov": 40, "width": width, "height": height},
        "lights": [{"type": "point", "position": [2.5, 4.0, 3.0], "intensity": 30.0},
                   {"type": "directional", "direction": [1.0, -2.0, -0.5],
                    "irradiance": [0.15, 0.16, 0.2]}],
        "objects": [{"type": "plane", "name": "floor", "material": floor, "point": [0, 0, 0],
                     "normal": [0, 1, 0], "tangent": [1, 0, 0], "size": [8, 8], "uv_scale": 1.0},
                    {"type": "sphere", "name": "ball", "material": ball, "center": [0, 0.6, 0],
                     "radius": 0.6, "pole": [0, 1, 0], "meridian": [0, 0, 1],
                     "uv_scale": [4, 2]}],
        "shadows": True,
    }

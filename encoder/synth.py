"""Synthetic BTFs with real mesostructure, deterministic from a seed.

A tileable height field (bumps, noise, woven threads or tiles with grout) carries albedo and
roughness maps that follow the height. Each texel reflects by a GGX microfacet BRDF; the view
ray is marched into the height field (parallax and masking: a texel shows the point the ray
hits first) and the hit point is shadowed by marching toward the light. Values are the radiance
under unit irradiance from the light, cosine included, like a measured image.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mlvq.encoder.btf import BTF, product_sampling, ring_directions
from mlvq.errors import InvalidInput

log = logging.getLogger(__name__)

KINDS = ("bumps", "noise", "weave", "tiles")
DEFAULT_SEED = 0  # `mlvq synth`'s and `mlvq bench rd`'s: the README's figures are for this seed
AMBIENT = 0.04      # light-independent fill (stands in for interreflection), times albedo
MIN_COS = 0.02      # directions lower than this above the horizon march as if at this height


@dataclass(frozen=True)
class Surface:
    """Per-texel fields on an N x N periodic grid, row j = v, column i = u; height in [0, 1]."""

    height: np.ndarray     # [N, N]
    albedo: np.ndarray     # [N, N, 3] linear
    roughness: np.ndarray  # [N, N] GGX roughness (alpha = roughness^2)
    f0: float              # specular reflectance at normal incidence (dielectric)


# -- periodic fields ----------------------------------------------------------------------------

def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    c = (np.arange(n) + 0.5) / n
    return np.meshgrid(c, c)  # u varies along columns, v along rows


def _noise(rng: np.random.Generator, n: int, cutoff: float, slope: float = 1.5) -> np.ndarray:
    """Band-limited periodic noise in [0, 1]: white noise shaped in the Fourier domain."""
    f = np.fft.fftfreq(n) * n
    radius = np.hypot(*np.meshgrid(f, f))
    spectrum = np.fft.fft2(rng.standard_normal((n, n)))
    shape = (1 + radius) ** -slope * (radius <= min(cutoff, n / 4))
    shape[0, 0] = 0
    field = np.real(np.fft.ifft2(spectrum * shape))
    return _unit(field)


def _unit(x: np.ndarray) -> np.ndarray:
    lo, hi = x.min(), x.max()
    return (x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)


def _colour(rng: np.random.Generator, lo: float = 0.08, hi: float = 0.75) -> np.ndarray:
    return rng.uniform(lo, hi, 3)


def _smoothstep(a: float, b: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - a) / (b - a), 0, 1)
    return t * t * (3 - 2 * t)


def _height_graded(rng: np.random.Generator, h: np.ndarray, n: int, r_lo: float, r_hi: float,
                   f0: float) -> Surface:
    """Albedo and roughness that follow the height: valleys dark and rough, peaks light."""
    low, high = _colour(rng, 0.05, 0.35), _colour(rng, 0.35, 0.8)
    grain = 1 + 0.15 * (_noise(rng, n, n / 4, 0.5) - 0.5)
    albedo = (low + (high - low) * h[..., None]) * grain[..., None]
    roughness = r_lo + (r_hi - r_lo) * (1 - h)
    return Surface(h, np.clip(albedo, 0.01, 0.95), roughness, f0)


def surface(kind: str, n: int, seed: int) -> Surface:
    """The mesostructure of one material kind on n x n texels."""
    if kind not in KINDS:
        raise InvalidInput(f"unknown synthetic kind {kind!r} (one of: {', '.join(KINDS)})")
    if n < 2:
        raise InvalidInput(f"texel resolution must be at least 2, got {n}")
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    u, v = _grid(n)
    if kind == "noise":
        h = _noise(rng, n, cutoff=8, slope=1.2)
        return _height_graded(rng, h, n, 0.25, 0.6, 0.04)
    if kind == "bumps":
        h = np.zeros((n, n))
        for _ in range(int(rng.integers(5, 10))):
            cu, cv, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.12, 0.28)
            du = (u - cu + 0.5) % 1 - 0.5
            dv = (v - cv + 0.5) % 1 - 0.5
            d = np.minimum(np.hypot(du, dv) / r, 1)
            h = np.maximum(h, np.cos(0.5 * np.pi * d) ** 2 * rng.uniform(0.6, 1.0))
        h = _unit(h + 0.08 * _noise(rng, n, 12))
        return _height_graded(rng, h, n, 0.15, 0.5, 0.04)
    if kind == "weave":
        threads = int(rng.integers(2, 4))
        x_u, x_v = (u * threads) % 1 - 0.5, (v * threads) % 1 - 0.5
        i, j = np.floor(u * threads), np.floor(v * threads)
        profile = lambda x: np.sqrt(np.clip(1 - (x / 0.46) ** 2, 0, 1))  # noqa: E731
        warp = profile(x_u) * (0.6 + 0.4 * np.cos(np.pi * (v * threads - 0.5 + i)))
        weft = profile(x_v) * (0.6 + 0.4 * np.cos(np.pi * (u * threads - 0.5 + j) + np.pi))
        h = np.maximum(warp, weft)
        on_warp = (warp >= weft)[..., None]
        fibre = 1 + 0.12 * np.sin(2 * np.pi * 6 * np.where(on_warp[..., 0], x_v, x_u))
        albedo = np.where(on_warp, _colour(rng), _colour(rng)) * (0.55 + 0.45 * h)[..., None]
        roughness = np.where(on_warp[..., 0], 0.55, 0.7) * (1.1 - 0.2 * h)
        return Surface(_unit(h), np.clip(albedo * fibre[..., None], 0.01, 0.95), roughness, 0.04)
    # tiles with grout, every other row shifted by half a tile (bricks) or not
    per_tile = int(rng.integers(2, 4))
    shift = 0.5 * (rng.uniform() < 0.5)
    row = np.floor(v * per_tile)
    x = (u * per_tile + shift * (row % 2)) % 1
    y = (v * per_tile) % 1
    edge = np.minimum.reduce([x, 1 - x, y, 1 - y])
    grout = 0.06
    tile_id = (np.floor(u * per_tile + shift * (row % 2)) % per_tile) + per_tile * row
    tilt = rng.uniform(-0.08, 0.08, (per_tile * per_tile, 2))[tile_id.astype(int)]
    body = _smoothstep(grout / 2, grout / 2 + 0.08, edge)
    h = body * (0.85 + tilt[..., 0] * (x - 0.5) + tilt[..., 1] * (y - 0.5)) \
        + 0.05 * _noise(rng, n, 16)
    tint = 1 + rng.uniform(-0.15, 0.15, (per_tile * per_tile, 3))[tile_id.astype(int)]
    albedo = np.where(body[..., None] > 0.5, _colour(rng, 0.3, 0.8) * tint, _colour(rng, 0.1, 0.3))
    roughness = np.where(body > 0.5, 0.18, 0.85)
    return Surface(_unit(h), np.clip(albedo, 0.01, 0.95), roughness, 0.05)


# -- rendering ----------------------------------------------------------------------------------

def _bilinear(field: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Periodic bilinear lookup of an [N, N, ...] field at tile coordinates (any real u, v)."""
    n = field.shape[0]
    s, t = u * n - 0.5, v * n - 0.5
    s0, t0 = np.floor(s), np.floor(t)
    ws, wt = s - s0, t - t0
    i0, j0 = s0.astype(np.int64) % n, t0.astype(np.int64) % n
    i1, j1 = (i0 + 1) % n, (j0 + 1) % n
    if field.ndim == 3:
        ws, wt = ws[..., None], wt[..., None]
    return ((field[j0, i0] * (1 - ws) + field[j0, i1] * ws) * (1 - wt)
            + (field[j1, i0] * (1 - ws) + field[j1, i1] * ws) * wt)


def _unit_vectors(dirs: np.ndarray) -> np.ndarray:
    t, p = dirs[:, 0], dirs[:, 1]
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=1)


def _steps(depth: float, w: np.ndarray, n: int) -> int:
    """March steps so that one step moves at most half a texel sideways."""
    slope = np.hypot(w[0], w[1]) / max(w[2], MIN_COS)
    return int(min(512, np.ceil(depth * slope * n * 2) + 2))


def _march_view(surf_z: np.ndarray, depth: float, wv: np.ndarray):
    """Where the view ray through each texel centre first meets the surface: (u, v) [N*N]."""
    n = surf_z.shape[0]
    u0, v0 = (c.reshape(-1) for c in _grid(n))
    tx, ty = wv[0] / max(wv[2], MIN_COS), wv[1] / max(wv[2], MIN_COS)
    k = _steps(depth, wv, n)
    z = -depth * np.arange(k + 1) / k                                   # top (0) to bottom
    pu, pv = u0[None] + z[:, None] * tx, v0[None] + z[:, None] * ty     # [K+1, N*N]
    below = _bilinear(surf_z, pu, pv) - z[:, None]                      # >= 0: under the surface
    first = np.argmax(below >= 0, axis=0)                               # exists: z = -depth is
    prev = np.maximum(first - 1, 0)
    cols = np.arange(u0.size)
    b0, b1 = below[prev, cols], below[first, cols]
    frac = np.where(first > 0, b0 / np.where(b0 - b1 != 0, b0 - b1, 1), 0.0)
    z_hit = z[prev] + frac * (z[first] - z[prev])
    return u0 + z_hit * tx, v0 + z_hit * ty


def _shadow_map(surf_z: np.ndarray, depth: float, wl: np.ndarray) -> np.ndarray:
    """Visibility of the light from each surface sample, [N, N], softened over a small depth."""
    n = surf_z.shape[0]
    u0, v0 = _grid(n)
    tx, ty = wl[0] / max(wl[2], MIN_COS), wl[1] / max(wl[2], MIN_COS)
    k = _steps(depth, wl, n)
    occlusion = np.full((n, n), -np.inf)
    for step in range(1, k + 1):
        z = surf_z * (1 - step / k)                    # from the surface up to the top plane
        rise = z - surf_z
        occlusion = np.maximum(occlusion, _bilinear(surf_z, u0 + rise * tx, v0 + rise * ty) - z)
    return np.clip(1 - (occlusion - 0.02 * depth) / (0.05 * depth), 0, 1)  # bias: no acne


def _normals(surf_z: np.ndarray) -> np.ndarray:
    n = surf_z.shape[0]
    du = (np.roll(surf_z, -1, axis=1) - np.roll(surf_z, 1, axis=1)) * (n / 2)
    dv = (np.roll(surf_z, -1, axis=0) - np.roll(surf_z, 1, axis=0)) * (n / 2)
    nrm = np.stack([-du, -dv, np.ones_like(du)], axis=-1)
    return nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)


def _ggx(nrm: np.ndarray, wl: np.ndarray, wv: np.ndarray, albedo: np.ndarray,
         roughness: np.ndarray, f0: float) -> np.ndarray:
    """pi * BRDF * cos(light, normal) for lights wl [L, 3] at texels [T]: [L, T, 3]."""
    a2 = (roughness ** 2) ** 2                                     # [T]
    nl = wl @ nrm.T                                                # [L, T]
    nv = np.maximum(nrm @ wv, 0.05)                                # [T]
    half = wl + wv
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    nh = np.clip(half @ nrm.T, 0, 1)                               # [L, T]
    vh = np.clip(half @ wv, 0, 1)[:, None]                         # [L, 1]
    d = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
    g1 = lambda c: 2 * c / (c + np.sqrt(a2 + (1 - a2) * c * c))   # noqa: E731
    cl = np.maximum(nl, 1e-4)
    spec = d * g1(cl) * g1(nv) * (f0 + (1 - f0) * (1 - vh) ** 5) / (4 * cl * nv)
    lit = np.maximum(nl, 0)
    return np.pi * (albedo[None] / np.pi + spec[..., None]) * lit[..., None]


def render(surf: Surface, depth: float, light: np.ndarray, view: np.ndarray,
           exposure: float = 1.0, hdr: bool = True) -> np.ndarray:
    """Images [D, N, N, 3] for direction pairs light[d], view[d] ((theta, phi), radians): half
    floats (hdr) or 8-bit sRGB codes, encoded view by view so that no float32 stack of the
    whole BTF is ever held (5 GB at 256^2 texels and 81 x 81 directions)."""
    from mlvq.encoder.colourspace import linear_to_srgb8

    n = surf.height.shape[0]
    surf_z = (surf.height - 1) * depth                 # top plane z = 0, valleys down to -depth
    nrm = _normals(surf_z)
    lights, light_of = np.unique(np.round(light, 9), axis=0, return_inverse=True)
    views, view_of = np.unique(np.round(view, 9), axis=0, return_inverse=True)
    wl_all, wv_all = _unit_vectors(lights), _unit_vectors(views)
    shadows = np.stack([_shadow_map(surf_z, depth, w) for w in wl_all])   # [Lu, N, N]
    out = np.empty((len(light), n, n, 3), np.float16 if hdr else np.uint8)
    for k, wv in enumerate(wv_all):
        rows = np.flatnonzero(view_of.reshape(-1) == k)
        lidx = light_of.reshape(-1)[rows]
        hu, hv = _march_view(surf_z, depth, wv)
        hit_n = _bilinear(nrm, hu, hv)
        hit_n /= np.linalg.norm(hit_n, axis=1, keepdims=True)
        albedo = _bilinear(surf.albedo, hu, hv)
        rough = np.clip(_bilinear(surf.roughness, hu, hv), 0.05, 1)
        vis = np.stack([_bilinear(shadows[i], hu, hv) for i in lidx])        # [L, T]
        wl = wl_all[lidx]
        value = _ggx(hit_n, wl, wv, albedo, rough, surf.f0) * vis[..., None]
        value += AMBIENT * albedo[None] * np.maximum(wl[:, 2], 0)[:, None, None]
        linear = (exposure * value).astype(np.float32).reshape(len(rows), n, n, 3)
        out[rows] = linear if hdr else linear_to_srgb8(linear)
    return out


def synthesize(kind: str = "bumps", size: int = 32, seed: int = DEFAULT_SEED, *, hdr: bool = False,
               light: np.ndarray | None = None, view: np.ndarray | None = None,
               depth: float = 0.04, exposure: float = 1.0, name: str | None = None) -> BTF:
    """A synthetic BTF on `size` x `size` texels; directions default to the Bonn 81 x 81 set.

    LDR sets are quantized to 8-bit sRGB here and HDR sets to half floats, so what is compressed
    and measured against is exactly what an image folder of this BTF holds.
    """
    if light is None or view is None:
        light, view = product_sampling(ring_directions(), ring_directions())
    surf = surface(kind, size, seed)
    images = render(surf, depth, light, view, exposure, hdr)
    log.info("synthesized %s (%dx%d texels, %d directions, seed %d)", kind, size, size,
             len(light), seed)
    return BTF(images, light, view, hdr, name or kind,
               {"source": "mlvq synth", "kind": kind, "size": size, "seed": seed, "depth": depth,
                "exposure": exposure})


def shade(btf: BTF, light: np.ndarray, view: np.ndarray) -> BTF:
    """A synthetic BTF made by `synthesize` shaded afresh at other direction pairs (its
    parameters are in its info; a cropped one is cropped the same way)."""
    info = btf.info
    if info.get("source") != "mlvq synth":
        raise InvalidInput(f"{btf.name}: not a synthetic BTF, so it cannot be shaded anew")
    fresh = synthesize(info["kind"], int(info.get("size", btf.width)), int(info["seed"]),
                       hdr=btf.hdr, light=light, view=view, depth=float(info["depth"]),
                       exposure=float(info["exposure"]), name=btf.name)
    return fresh.crop(btf.width, btf.height)

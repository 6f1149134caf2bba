"""A measured (or synthetic) BTF in memory: one image per (light, view) direction pair.

This is the common currency of the encoder: readers produce it, `synth` produces it, `resample`
and `compress` consume it. Angles are radians in the tangent frame of docs/specification.md section 1.

The images are held as the source stores them, so that a 256^2-texel, 81 x 81-direction BTF
fits in memory: 8-bit sRGB codes (uint8, 1.3 GB at that size instead of 5.2 GB as float32), half
floats, or float32. Linear float32 values are made per block of texels (`texels`, `samples`);
`images` converts everything at once and is meant for small sets.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from mlvq.errors import InvalidInput

log = logging.getLogger(__name__)

# The Bonn (UBO2003) hemisphere sampling: rings of polar angle with this many azimuths each.
BONN_RINGS: tuple[tuple[float, int], ...] = ((0, 1), (15, 6), (30, 12), (45, 18), (60, 20), (75, 24))
STORED = (np.uint8, np.float16, np.float32)   # the dtypes images are held in


def to_linear(raw: np.ndarray) -> np.ndarray:
    """Stored values to linear float32 RGB: uint8 is sRGB-encoded, floats are linear."""
    from mlvq.encoder.colourspace import srgb8_to_linear

    return srgb8_to_linear(raw) if raw.dtype == np.uint8 else raw.astype(np.float32)


class BTF:
    """`images[d]` is the texture seen from `view[d]` lit from `light[d]` (both (theta, phi)).

    images: [D, H, W, 3], row j is v and column i is u: uint8 sRGB codes (an 8-bit source kept
    as read), or float16/float32 linear RGB (any other dtype becomes float32).
    hdr: True for linear float sources (EXR, half-float files), False for 8-bit sRGB sources;
    it picks the colour model and the byte count the compression ratio is measured against.
    """

    def __init__(self, images: np.ndarray, light: np.ndarray, view: np.ndarray, hdr: bool,
                 name: str = "btf", info: dict[str, Any] | None = None):
        raw = np.asarray(images)
        self.raw = raw if raw.dtype in STORED else raw.astype(np.float32)
        self.light = np.asarray(light, np.float64).reshape(-1, 2)
        self.view = np.asarray(view, np.float64).reshape(-1, 2)
        self.hdr, self.name = bool(hdr), name
        self.info: dict[str, Any] = info if info is not None else {}
        d = self.raw.shape[0]
        if self.raw.ndim != 4 or self.raw.shape[3] != 3:
            raise InvalidInput(f"BTF images must be [D, H, W, 3], got {list(self.raw.shape)}")
        if self.hdr and self.raw.dtype == np.uint8:
            raise InvalidInput("an HDR BTF holds linear floats, not 8-bit codes")
        if self.light.shape[0] != d or self.view.shape[0] != d:
            raise InvalidInput(f"BTF has {d} images but {self.light.shape[0]} light and "
                               f"{self.view.shape[0]} view directions")
        if self.raw.dtype != np.uint8:
            for k in range(d):   # image by image: no whole-stack temporary
                if not np.isfinite(self.raw[k]).all():
                    raise InvalidInput(f"BTF image {k} ({describe(self.light[k], self.view[k])}) "
                                       "holds a non-finite value")

    @property
    def images(self) -> np.ndarray:
        """All images as linear float32 (a copy for 8-bit and half-float sources)."""
        return self.raw if self.raw.dtype == np.float32 else to_linear(self.raw)

    @property
    def height(self) -> int:
        return int(self.raw.shape[1])

    @property
    def width(self) -> int:
        return int(self.raw.shape[2])

    @property
    def n_directions(self) -> int:
        return int(self.raw.shape[0])

    def source_bytes(self) -> int:
        """Size of the raw data as measured: 8-bit per channel for LDR, half floats for HDR."""
        return self.raw.size * (2 if self.hdr else 1)

    def peak(self) -> float:
        """The largest linear value (image by image, no whole-stack copy)."""
        if self.raw.dtype == np.uint8:
            return float(to_linear(np.array([self.raw.max()], np.uint8))[0]) if self.raw.size else 0.0
        return max((float(self.raw[k].max()) for k in range(self.n_directions)), default=0.0)

    def texels(self, rows: np.ndarray) -> np.ndarray:
        """Linear RGB of the texels `rows` (flat, row-major) at every direction: [D, T, 3]."""
        return to_linear(self.raw.reshape(self.n_directions, -1, 3)[:, rows])

    def samples(self, directions: np.ndarray, texels: np.ndarray) -> np.ndarray:
        """Linear RGB [N, 3] of (direction, flat texel) pairs."""
        return to_linear(self.raw.reshape(self.n_directions, -1, 3)[directions, texels])

    def subset(self, directions: np.ndarray) -> "BTF":
        """The images of some direction pairs (a boolean mask or indices)."""
        return BTF(self.raw[directions], self.light[directions], self.view[directions],
                   self.hdr, self.name, dict(self.info))

    def crop(self, width: int, height: int) -> "BTF":
        """The top-left `width` x `height` texels (for quick experiments on big sets)."""
        return BTF(self.raw[:, :height, :width], self.light, self.view, self.hdr, self.name,
                   dict(self.info))


def describe(light: np.ndarray, view: np.ndarray) -> str:
    """A direction pair in the folder-name notation, degrees."""
    tl, pl = np.degrees(light)
    tv, pv = np.degrees(view)
    return f"tl{tl:05.1f} pl{pl:05.1f} tv{tv:05.1f} pv{pv:05.1f}"


def ring_directions(rings: tuple[tuple[float, int], ...] = BONN_RINGS) -> np.ndarray:
    """(theta, phi) [K, 2] radians for rings of (polar angle in degrees, azimuth count)."""
    out = [(np.radians(t), 2 * np.pi * k / n) for t, n in rings for k in range(n)]
    return np.array(out, np.float64)


def product_sampling(lights: np.ndarray, views: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every light for every view, view-major (the order of the Bonn sets): [L*V, 2] each."""
    lights, views = np.asarray(lights, np.float64), np.asarray(views, np.float64)
    return np.tile(lights, (len(views), 1)), np.repeat(views, len(lights), axis=0)


def save_npz(btf: BTF, path: str | Path) -> None:
    """One array file: LDR images as 8-bit sRGB, HDR images as half floats (the source sizes)."""
    from mlvq.encoder.colourspace import linear_to_srgb8

    if btf.hdr:
        images = btf.raw.astype(np.float16)
    else:
        images = btf.raw if btf.raw.dtype == np.uint8 else linear_to_srgb8(btf.raw)
    np.savez_compressed(path, images=images, light=btf.light, view=btf.view,
                        hdr=np.array(btf.hdr), name=np.array(btf.name),
                        info=np.array(json.dumps(btf.info)))


def _read_member(path: str | Path, member: str, progress: bool | str) -> np.ndarray:
    """One array of an .npz, streamed into place with a progress bar (np.load holds no more
    than the array either, but says nothing while it inflates a gigabyte)."""
    import zipfile

    from mlvq.encoder.progress import bar

    with zipfile.ZipFile(path) as z, z.open(member + ".npy") as f:
        version = np.lib.format.read_magic(f)
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read_header(f)
        if dtype.hasobject:
            raise ValueError(f"{member} holds Python objects")
        out = np.empty(shape, dtype, order="F" if fortran else "C")
        view = memoryview(out.reshape(-1, order="A").view(np.uint8))
        with bar("reading", len(view), progress, unit="B") as meter:
            done = 0
            while done < len(view):
                got = f.readinto(view[done:done + (64 << 20)])
                if not got:
                    raise ValueError(f"{member} is truncated")
                done += got
                meter.update(got)
    return out


def load_npz(path: str | Path, progress: bool | str = False) -> BTF:
    try:
        with np.load(path, allow_pickle=False) as z:
            if "images" not in z:
                raise KeyError("images")
            light, view = z["light"], z["view"]
            images = _read_member(path, "images", progress)
            hdr = bool(z["hdr"]) if "hdr" in z else images.dtype != np.uint8
            name = str(z["name"]) if "name" in z else Path(path).stem
            info = json.loads(str(z["info"])) if "info" in z else {}
    except (OSError, ValueError, KeyError) as exc:
        raise InvalidInput(f"{path}: not a BTF array file (.npz with images, light, view): "
                           f"{exc}") from None
    if info.get("source") != "mlvq synth":  # a synthetic source keeps what shades it anew
        info["source"] = str(path)
    return BTF(images, light, view, hdr, name, info)   # 8-bit codes and halves stay as they are

"""BTF image folders (docs/specification.md section 6): one image per direction pair, named by the UTIA /
Bonn UBO2003 tokens `tl<deg>`, `pl<deg>`, `tv<deg>`, `pv<deg>` (3-digit whole degrees, separated
by `_` or spaces; shorter numbers are read too), in one folder or in per-view subfolders that carry some of the tokens."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from mlvq.encoder.btf import BTF, to_linear
from mlvq.encoder.images import HDR_SUFFIXES, SUFFIXES, read_image, write_image
from mlvq.encoder.progress import bar
from mlvq.errors import InvalidInput

log = logging.getLogger(__name__)

KEYS = ("tl", "pl", "tv", "pv")
# 3-digit degrees as in the data sets; 1 or 2 digits (tl15_pl0...) are read as well
TOKEN = re.compile(r"(?<![a-z])(tl|pl|tv|pv)(\d{1,3})(?!\d)", re.IGNORECASE)
LIMIT = {"tl": 90, "tv": 90, "pl": 359, "pv": 359}  # theta from +z, phi in [0, 360)


def parse_name(relative: Path) -> tuple[float, float, float, float] | None:
    """(tl, pl, tv, pv) degrees from a path relative to the folder; None if it has no token."""
    found: dict[str, int] = {}
    for part in relative.with_suffix("").parts:
        for key, deg in TOKEN.findall(part):
            key = key.lower()
            if key in found and found[key] != int(deg):
                raise InvalidInput(f"{relative}: {key} given twice ({found[key]:03d} and {deg})")
            if int(deg) > LIMIT[key]:
                raise InvalidInput(f"{relative}: {key}{deg} is out of range ({key} is in 0 to "
                                   f"{LIMIT[key]} degrees)")
            found[key] = int(deg)
    if not found:
        return None
    missing = [k for k in KEYS if k not in found]
    if missing:
        raise InvalidInput(f"{relative}: the name lacks {', '.join(missing)} "
                           "(need tl, pl, tv and pv, whole degrees)")
    return tuple(float(found[k]) for k in KEYS)  # type: ignore[return-value]


def read_folder(folder: str | Path, crop: tuple[int, int] | None = None,
                name: str | None = None, progress: bool | str = False) -> BTF:
    """Every image below `folder` whose path carries the four tokens; a full light x view
    product is required so that a missing image is an error, not a silent hole."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InvalidInput(f"{folder}: not a folder")
    entries: dict[tuple[float, ...], Path] = {}
    for path in sorted(p for p in folder.rglob("*") if p.suffix.lower() in SUFFIXES):
        angles = parse_name(path.relative_to(folder))
        if angles is None:
            log.warning("skipping %s: no tl/pl/tv/pv tokens in its name", path)
            continue
        if angles in entries:
            raise InvalidInput(f"{path}: same directions as {entries[angles]}")
        entries[angles] = path
    if not entries:
        raise InvalidInput(f"{folder}: no images named with tl/pl/tv/pv tokens "
                           f"({', '.join(SUFFIXES)})")
    kinds = {p.suffix.lower() in HDR_SUFFIXES for p in entries.values()}
    if len(kinds) > 1:
        raise InvalidInput(f"{folder}: mixes EXR (linear) with PNG/JPEG (sRGB) images")
    lights = sorted({a[:2] for a in entries})
    views = sorted({a[2:] for a in entries})
    for tv, pv in views:
        for tl, pl in lights:
            if (tl, pl, tv, pv) not in entries:
                raise InvalidInput(f"{folder}: missing direction tl{tl:03.0f} pl{pl:03.0f} "
                                   f"tv{tv:03.0f} pv{pv:03.0f} (lights must be the same for "
                                   "every view)")
    keys = [(tl, pl, tv, pv) for tv, pv in views for tl, pl in lights]  # view-major
    images = None
    first: Path | None = None
    meter = bar("reading", len(keys), progress, unit="image")
    for d, key in enumerate(keys):
        meter.update()
        path = entries[key]
        img = read_image(path)
        if images is None:
            first = path
            h, w = img.shape[:2]
            if crop:
                w, h = min(w, crop[0]), min(h, crop[1])
            images = np.empty((len(keys), h, w, 3), img.dtype)   # 8-bit stays 8-bit
            full_shape = img.shape
        elif img.shape != full_shape:
            raise InvalidInput(f"{path}: image size {img.shape[1]}x{img.shape[0]} differs from "
                               f"{first} ({full_shape[1]}x{full_shape[0]})")
        if img.dtype != images.dtype:   # 8-bit and 16-bit PNGs mixed: all linear float32
            images, img = to_linear(images), to_linear(img)
        images[d] = img[:images.shape[1], :images.shape[2]]
    meter.close()
    angles = np.radians(np.array(keys, np.float64))
    log.info("read %d images of %dx%d from %s", len(keys), images.shape[2], images.shape[1],
             folder)
    return BTF(images, angles[:, :2], angles[:, 2:], kinds == {True}, name or folder.name,
               {"source": str(folder)})


def whole_degrees(angles: np.ndarray, what: str) -> np.ndarray:
    deg = np.degrees(angles) % 360
    rounded = np.round(deg)
    if np.abs(deg - rounded).max() > 1e-6:
        bad = int(np.argmax(np.abs(deg - rounded).max(axis=1)))
        raise InvalidInput(f"{what} direction {deg[bad]} is not in whole degrees; image folder "
                           "names hold 3-digit whole degrees (write an array file instead)")
    return (rounded % 360).astype(int)


def write_folder(btf: BTF, folder: str | Path, suffix: str = ".png",
                 per_view: bool = False) -> list[Path]:
    """Write one image per direction pair; `per_view` puts each view in a `tvXXX_pvXXX` folder."""
    folder = Path(folder)
    light = whole_degrees(btf.light, "light")
    view = whole_degrees(btf.view, "view")
    paths: list[Path] = []
    first: dict[Path, int] = {}
    for d in range(btf.n_directions):  # all names first: a clash writes nothing
        (tl, pl), (tv, pv) = light[d], view[d]
        if per_view:
            path = folder / f"tv{tv:03d}_pv{pv:03d}" / f"tl{tl:03d}_pl{pl:03d}{suffix}"
        else:
            path = folder / f"tl{tl:03d}_pl{pl:03d}_tv{tv:03d}_pv{pv:03d}{suffix}"
        if path in first:
            raise InvalidInput(f"{path.relative_to(folder)}: direction pairs {first[path]} and "
                               f"{d} are the same in whole degrees (one image per pair)")
        first[path] = d
        paths.append(path)
    folder.mkdir(parents=True, exist_ok=True)
    for d, path in enumerate(paths):
        path.parent.mkdir(exist_ok=True)
        write_image(path, btf.raw[d])
    log.info("wrote %d images to %s", len(paths), folder)
    return paths

"""The `.mlvq` file (docs/specification.md section 5): shared MLVQ codebooks plus one P6 texture per material.

`MaterialSet.read` validates every member before anything is returned, so a caller either gets a
complete, consistent set or one `MLVQFormatError` naming the first member that is wrong. An
archive is untrusted input: before a byte is inflated, the sizes its directory declares are held
to `ArchiveLimits` (a zip bomb is refused, not inflated), and `.npy` members are read straight
into arrays of their declared size.
"""

from __future__ import annotations

import ast
import io
import json
import math
import re
import zipfile
import zlib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np

from mlvq import btfbase
from mlvq.errors import MLVQFormatError
from mlvq.kernels import colour, parametrization

FORMAT = "mlvq"
VERSION = 1
COLOR_MODELS = colour.COLOR_MODELS  # the registries' names
BETA_SPACINGS = tuple(parametrization.BETA_SPACINGS)
BETA_INTERPOLATIONS = parametrization.BETA_INTERPOLATIONS
OUTPUT_TRANSFERS = tuple(colour.OUTPUT_TRANSFERS)
AZIMUTH_SIGNS = (1, -1)
MATERIAL_NAME = re.compile(r"[A-Za-z0-9._-]{1,64}")
# docs/specification.md's pattern admits "." and "..", which as `materials/<name>/` members would step
# out of the folder when the archive is unpacked: they are refused.
_DOT_NAMES = (".", "..")


def valid_material_name(name: object) -> bool:
    return isinstance(name, str) and bool(MATERIAL_NAME.fullmatch(name)) and name not in _DOT_NAMES
# What zipfile and zlib raise for a damaged archive: besides BadZipFile, a corrupt central
# directory gives ValueError (negative seek), unknown compression or encryption flags give
# NotImplementedError or RuntimeError.
_ARCHIVE_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, zlib.error,
                   NotImplementedError, RuntimeError, ValueError)
# What a parser raises for absurd input besides its own error: nesting past the recursion
# limit, or an integer literal past int_max_str_digits (a plain ValueError).
_PARSE_ERRORS = (ValueError, RecursionError, MemoryError)
_MAX_HEADER_DEPTH = 64  # header.json nests 3 levels; informative keys may add a few
NPY_MAX_HEADER = 4096  # a .npy header of a plain 2-D array is under 128 bytes
FLOAT32_MAX = float(np.finfo(np.float32).max)
CHAIN_HEADROOM = 64.0  # a decode's sums over taps (weights adding to 1) and its colour matrix
_READ_CHUNK = 1 << 20


class ArchiveLimitError(MLVQFormatError):
    """The archive declares more than `ArchiveLimits` allows: refused before anything is
    inflated. `limit` names the field of ArchiveLimits it is over."""

    def __init__(self, member: str, message: str, limit: str):
        super().__init__(member, message)
        self.limit = limit


@dataclass(frozen=True)
class ArchiveLimits:
    """What `MaterialSet.read` is willing to inflate, checked against each member's declared
    sizes before reading it. zipfile never inflates a member past its declared size (it stops
    there and the CRC check fails), so the declared sizes bound the memory a read takes."""

    max_bytes: int | None = None      # all members read, inflated; None: no total limit
    max_ratio: float = 100.0          # inflated / compressed bytes of one member ...
    ratio_floor: int = 1 << 20        # ... once it inflates past this (small ones compress freely)
    max_header_bytes: int = 16 << 20  # header.json
    max_members: int = 1 << 16        # directory entries (each costs a ZipInfo before any check)


@dataclass(frozen=True)
class Grid:
    """Sample counts of the four angular axes (docs/specification.md section 3)."""

    n_phi: int
    n_theta: int
    n_alpha: int
    n_beta: int
    beta_spacing: str = "angle"
    beta_interpolation: str = "linear"  # of luminance P1 rows; chroma is always linear

    def to_json(self) -> dict[str, Any]:
        out = {"n_phi": self.n_phi, "n_theta": self.n_theta, "n_alpha": self.n_alpha,
               "n_beta": self.n_beta, "beta_spacing": self.beta_spacing}
        if self.beta_interpolation != "linear":  # files without it keep their bytes
            out["beta_interpolation"] = self.beta_interpolation
        return out


@dataclass
class Material:
    """One material's spatial level P6: a codebook-P4 row and a scale per texel, [height, width]."""

    name: str
    p6_index: np.ndarray
    p6_scale: np.ndarray
    rgb_scale: float = 1.0

    @property
    def width(self) -> int:
        return int(self.p6_index.shape[1])

    @property
    def height(self) -> int:
        return int(self.p6_index.shape[0])


# (member, dtype, shape as header/array names); the order is the order of the chain of indices.
_CODEBOOKS: tuple[tuple[str, str, tuple[str, str]], ...] = (
    ("p4_index", "uint32", ("N4", "n_phi")),
    ("p4_scale", "float32", ("N4", "n_phi")),
    ("p3_index", "uint32", ("N3", "n_theta")),
    ("p3_scale", "float32", ("N3", "n_theta")),
    ("m", "uint32", ("NM", "2")),
    ("p2_index", "uint32", ("N2", "n_alpha")),
    ("p2_scale", "float32", ("N2", "n_alpha")),
    ("p1", "float32", ("N1", "n_beta")),
    ("i2", "uint32", ("NI2", "n_alpha")),
    ("i1", "uint32", ("NI1", "n_beta")),
    ("c", "float32", ("NC", "2")),
)
CODEBOOK_NAMES = tuple(name for name, _, _ in _CODEBOOKS)
# each row count (N4, N3, ...) and its first member, in chain order
ROW_MEMBERS = {rows: next(n for n, _, (r, _) in _CODEBOOKS if r == rows)
               for rows in dict.fromkeys(r for _, _, (r, _) in _CODEBOOKS)}


def row_bytes(grid: Grid) -> dict[str, int]:
    """Bytes one row of each row count (N4, ...) takes, over all the members it counts."""
    dims = {**grid.to_json(), "2": 2}
    out = dict.fromkeys(ROW_MEMBERS, 0)
    for _, dtype, (rows, cols) in _CODEBOOKS:
        out[rows] += np.dtype(dtype).itemsize * dims[cols]
    return out


@dataclass
class MaterialSet:
    """Shared codebooks (P4 down to the chrominance table C) and the materials that index them."""

    color_model: str
    grid: Grid
    p4_index: np.ndarray
    p4_scale: np.ndarray
    p3_index: np.ndarray
    p3_scale: np.ndarray
    m: np.ndarray
    p2_index: np.ndarray
    p2_scale: np.ndarray
    p1: np.ndarray
    i2: np.ndarray
    i1: np.ndarray
    c: np.ndarray
    materials: dict[str, Material] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)  # informative header keys, kept verbatim
    output_transfer: str = "linear"  # applied to the final RGB (section 4)
    azimuth_sign: int = 1            # -1: both azimuths are negated before the decode

    # -- sizes -------------------------------------------------------------------------------
    def codebook(self, name: str) -> np.ndarray:
        return getattr(self, name)

    def level_bytes(self) -> dict[str, int]:
        """Bytes of each level as stored (index and scale arrays of a level added together)."""
        levels = {"P4": ("p4_index", "p4_scale"), "P3": ("p3_index", "p3_scale"), "M": ("m",),
                  "P2": ("p2_index", "p2_scale"), "P1": ("p1",), "I2": ("i2",), "I1": ("i1",),
                  "C": ("c",)}
        out = {lvl: sum(self.codebook(n).nbytes for n in names) for lvl, names in levels.items()}
        out["P6"] = sum(m.p6_index.nbytes + m.p6_scale.nbytes for m in self.materials.values())
        return out

    @property
    def nbytes(self) -> int:
        return sum(self.level_bytes().values())

    def material(self, name: str) -> Material:
        try:
            return self.materials[name]
        except KeyError:
            known = ", ".join(sorted(self.materials)) or "none"
            raise KeyError(f"unknown material {name!r} (this set has: {known})") from None

    # -- validation --------------------------------------------------------------------------
    def _check_scale_chain(self, mat: Material) -> None:
        """The scales one decode multiplies together (rgb, P6, P4, P3, P2, and a P1 value)
        must stay within float32, where the kernel computes: each finite though it is, 3e38
        twice is Inf in every answer. In float64 here; CHAIN_HEADROOM covers the sums over
        taps and the colour matrix."""
        chain = abs(mat.rgb_scale) * float(np.max(np.abs(self.p1), initial=0.0))
        for arr in (mat.p6_scale, self.p4_scale, self.p3_scale, self.p2_scale):
            chain *= float(np.max(arr, initial=0.0))
        if chain > FLOAT32_MAX / CHAIN_HEADROOM:
            raise MLVQFormatError(f"materials/{mat.name}/p6_scale.npy", (
                f"material {mat.name!r}: rgb_scale times the largest P6, P4, P3 and P2 scales "
                f"and P1 value is {chain:.3g}, past float32's range (the kernel computes in "
                f"float32; at most {FLOAT32_MAX / CHAIN_HEADROOM:.3g})"))

    def validate(self) -> None:
        """Check everything docs/specification.md section 5 requires; raise MLVQFormatError on the first fault."""
        if self.color_model not in COLOR_MODELS:
            raise MLVQFormatError("header.json", f"color_model must be one of {COLOR_MODELS}, "
                                  f"got {self.color_model!r}")
        _validate_decode_keys(self.output_transfer, self.azimuth_sign)
        _validate_grid(self.grid)
        g = self.grid
        dims = {"n_phi": g.n_phi, "n_theta": g.n_theta, "n_alpha": g.n_alpha, "n_beta": g.n_beta,
                "2": 2}
        for name, dtype, (rows, cols) in _CODEBOOKS:
            arr = self.codebook(name)
            member = f"{name}.npy"
            _check_array(member, arr, dtype, None, dims[cols])
            if arr.shape[0] < 1:
                raise MLVQFormatError(member, "has no rows")
            dims[rows] = arr.shape[0]
        if self.p2_scale.shape != self.p2_index.shape:
            raise MLVQFormatError("p2_scale.npy", f"shape {self.p2_scale.shape} differs from "
                                  f"p2_index.npy {self.p2_index.shape}")
        for idx, scale in (("p4_index", "p4_scale"), ("p3_index", "p3_scale")):
            if self.codebook(scale).shape != self.codebook(idx).shape:
                raise MLVQFormatError(f"{scale}.npy", f"shape {self.codebook(scale).shape} differs "
                                      f"from {idx}.npy {self.codebook(idx).shape}")
        if not self.materials:
            raise MLVQFormatError("header.json", "lists no materials")
        for mat in self.materials.values():
            _validate_material(mat, dims["N4"])
        for name in ("p4_scale", "p3_scale", "p2_scale"):
            _check_scale(f"{name}.npy", self.codebook(name))
        for mat in self.materials.values():
            self._check_scale_chain(mat)
        # every index in range of the level it points to
        _check_range("p4_index.npy", self.p4_index, self.p3_index.shape[0], "p3_index.npy")
        _check_range("p3_index.npy", self.p3_index, self.m.shape[0], "m.npy")
        _check_range("m.npy (column 0)", self.m[:, 0], self.p2_index.shape[0], "p2_index.npy")
        _check_range("m.npy (column 1)", self.m[:, 1], self.i2.shape[0], "i2.npy")
        _check_range("p2_index.npy", self.p2_index, self.p1.shape[0], "p1.npy")
        _check_range("i2.npy", self.i2, self.i1.shape[0], "i1.npy")
        _check_range("i1.npy", self.i1, self.c.shape[0], "c.npy")

    # -- file I/O ----------------------------------------------------------------------------
    def header(self) -> dict[str, Any]:
        head: dict[str, Any] = dict(self.info)
        head.update({
            "format": FORMAT, "version": VERSION, "color_model": self.color_model,
            "grid": self.grid.to_json(),
            **({"output_transfer": self.output_transfer} if self.output_transfer != "linear" else {}),
            **({"azimuth_sign": self.azimuth_sign} if self.azimuth_sign != 1 else {}),
            "materials": [{"name": m.name, "width": m.width, "height": m.height,
                           "rgb_scale": float(m.rgb_scale)} for m in self.materials.values()],
        })
        return head

    def write(self, path: str | Path | BinaryIO, compress: bool = True) -> None:
        """Validate, then write the ZIP archive (deflated by default)."""
        self.validate()
        mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
        members = {"header.json": json.dumps(self.header(), indent=1).encode("utf-8")}
        members.update({f"{name}.npy": _npy_bytes(self.codebook(name)) for name in CODEBOOK_NAMES})
        for mat in self.materials.values():
            members[f"materials/{mat.name}/p6_index.npy"] = _npy_bytes(mat.p6_index)
            members[f"materials/{mat.name}/p6_scale.npy"] = _npy_bytes(mat.p6_scale)
        with zipfile.ZipFile(path, "w", compression=mode) as zf:
            for name, data in members.items():
                # a fixed timestamp: the same set always writes the same bytes
                zf.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), data,
                            compress_type=mode)

    @classmethod
    def read(cls, path: str | Path | BinaryIO | bytes, limits: ArchiveLimits | None = None,
             name: str | None = None) -> "MaterialSet":
        """Read and fully validate a `.mlvq` file (path, or a binary file object, or bytes).
        `name` is what errors about the archive as a whole call it (default: the file's name,
        never its folder; "(archive)" for bytes), so messages do not reveal server paths.
        A BTFbase folder (one holding all_materialInfo.txt) is imported (mlvq/btfbase.py)."""
        limits = limits or ArchiveLimits()
        if isinstance(path, (str, Path)):
            name = name or Path(path).name
            if btfbase.is_btfbase_folder(path):
                mset = btfbase.read_folder(path)
                if limits.max_bytes is not None and mset.nbytes > limits.max_bytes:
                    raise ArchiveLimitError(name, f"holds {mset.nbytes} bytes of tables, over the "
                                            f"limit of {limits.max_bytes} bytes", "max_bytes")
                return mset
            if Path(path).is_dir():
                raise MLVQFormatError(name, "is a folder, neither an .mlvq file nor a BTFbase "
                                      f"folder (it has no {btfbase.INFO})")
        elif isinstance(path, (bytes, bytearray, memoryview)):
            path = io.BytesIO(bytes(path))
        name = name or "(archive)"
        try:
            _check_member_count(path, limits, name)
            zf = zipfile.ZipFile(path)
        except (FileNotFoundError, ArchiveLimitError):
            raise
        except zipfile.BadZipFile as exc:
            what = "not a ZIP archive" if str(exc) == "File is not a zip file" \
                else f"a damaged ZIP archive: {exc}"
            raise MLVQFormatError(name, f"not an .mlvq file ({what})") from None
        except PermissionError:  # not the file's fault, and not a format error
            raise MLVQFormatError(name, "cannot be read: permission denied") from None
        except _ARCHIVE_ERRORS as exc:
            raise MLVQFormatError(name, f"not an .mlvq file (a damaged ZIP archive: "
                                  f"{_without_paths(exc)})") from None
        with zf:
            head = _read_header(zf, limits)
            grid = _parse_grid(head)
            entries = _parse_material_entries(head)
            members = [f"{n}.npy" for n in CODEBOOK_NAMES]
            for entry in entries:
                members += [f"materials/{entry['name']}/p6_index.npy",
                            f"materials/{entry['name']}/p6_scale.npy"]
            infos = _checked_members(zf, members, limits)
            arrays = {n: _read_npy(zf, infos[f"{n}.npy"]) for n in CODEBOOK_NAMES}
            materials: dict[str, Material] = {}
            for entry in entries:
                mname = entry["name"]
                base = f"materials/{mname}/"
                mat = Material(name=mname, p6_index=_read_npy(zf, infos[base + "p6_index.npy"]),
                               p6_scale=_read_npy(zf, infos[base + "p6_scale.npy"]),
                               rgb_scale=entry["rgb_scale"])
                for member, arr in ((base + "p6_index.npy", mat.p6_index),
                                    (base + "p6_scale.npy", mat.p6_scale)):
                    if arr.ndim != 2 or arr.shape != (entry["height"], entry["width"]):
                        raise MLVQFormatError(member, f"shape {arr.shape} does not match the header's "
                                              f"height x width {entry['height']} x {entry['width']}")
                materials[mname] = mat
        info = {k: v for k, v in head.items() if k not in _DECODE_KEYS}
        _validate_decode_keys(head.get("output_transfer", "linear"), head.get("azimuth_sign", 1))
        mset = cls(color_model=head.get("color_model"), grid=grid, materials=materials, info=info,
                   output_transfer=head.get("output_transfer", "linear"),
                   azimuth_sign=head.get("azimuth_sign", 1), **arrays)
        mset.validate()
        return mset

# header keys the decode reads (the rest are informative, kept in `info`)
_DECODE_KEYS = ("format", "version", "color_model", "grid", "materials", "output_transfer",
                "azimuth_sign")


def _validate_decode_keys(transfer: Any, sign: Any) -> None:
    if transfer not in OUTPUT_TRANSFERS:
        raise MLVQFormatError("header.json", f"output_transfer must be one of {OUTPUT_TRANSFERS}, "
                              f"got {_short(transfer)}")
    if isinstance(sign, bool) or sign not in AZIMUTH_SIGNS:
        raise MLVQFormatError("header.json", f"azimuth_sign must be 1 or -1, got {_short(sign)}")


def default_material_path() -> Path:
    """The material that ships with the package (mlvq/data/default.mlvq, made by
    `python -m mlvq.encoder.default`); FileNotFoundError naming it where an install lacks it."""
    path = resources.files("mlvq") / "data" / "default.mlvq"
    if not path.is_file():
        raise FileNotFoundError("the packaged default material mlvq/data/default.mlvq is missing "
                                "from this installation; name a .mlvq file instead")
    return Path(str(path))


# -- helpers ---------------------------------------------------------------------------------

def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def _check_member_count(source: Any, limits: ArchiveLimits, name: str) -> None:
    """Refuse a directory of more entries than `limits` allow before zipfile builds one
    ZipInfo per entry. zipfile's own end-record reader finds the count (ZIP64 included)."""
    if isinstance(source, (str, Path)):
        with open(source, "rb") as fp:
            end = zipfile._EndRecData(fp)
    else:
        where = source.tell()
        end = zipfile._EndRecData(source)
        source.seek(where)
    if end is not None and end[zipfile._ECD_ENTRIES_TOTAL] > limits.max_members:
        raise ArchiveLimitError(name, f"lists {end[zipfile._ECD_ENTRIES_TOTAL]} members; an "
                                f".mlvq file has at most {limits.max_members}", "max_members")


def _check_inflation(info: zipfile.ZipInfo, limits: ArchiveLimits) -> None:
    """Refuse a member whose declared inflated size is out of proportion to its compressed
    bytes (the mark of a zip bomb), before inflating it."""
    if info.file_size > limits.ratio_floor and \
            info.file_size > limits.max_ratio * max(info.compress_size, 1):
        ratio = info.file_size / max(info.compress_size, 1)
        raise ArchiveLimitError(info.filename, f"declares {info.file_size} bytes inflated from "
                                f"{info.compress_size} ({ratio:.0f}:1), past the limit of "
                                f"{limits.max_ratio:.0f}:1; refused before inflating it",
                                "max_ratio")


def _checked_members(zf: zipfile.ZipFile, members: list[str],
                     limits: ArchiveLimits) -> dict[str, zipfile.ZipInfo]:
    """The directory entries of `members`, each missing one and each size past `limits`
    refused before any member is inflated."""
    infos, total = {}, 0
    for member in members:
        try:
            info = zf.getinfo(member)
        except KeyError:
            raise MLVQFormatError(member, "missing from the archive") from None
        _check_inflation(info, limits)
        total += info.file_size
        if limits.max_bytes is not None and total > limits.max_bytes:
            raise ArchiveLimitError(member, f"brings the archive's declared inflated size to "
                                    f"{total} bytes, over the limit of {limits.max_bytes} bytes",
                                    "max_bytes")
        infos[member] = info
    return infos


def _without_paths(exc: BaseException) -> str:
    """An OSError's text without the file name it carries (a server path)."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc)


def _read_header(zf: zipfile.ZipFile, limits: ArchiveLimits) -> dict[str, Any]:
    try:
        info = zf.getinfo("header.json")
    except KeyError:
        raise MLVQFormatError("header.json", "missing from the archive") from None
    if info.file_size > limits.max_header_bytes:
        raise ArchiveLimitError("header.json", f"declares {info.file_size} bytes; a header is at "
                                f"most {limits.max_header_bytes}", "max_header_bytes")
    _check_inflation(info, limits)
    try:
        raw = zf.read(info)
    except _ARCHIVE_ERRORS as exc:
        raise MLVQFormatError("header.json", f"cannot be read: {exc}") from None
    try:
        head = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise MLVQFormatError("header.json", f"is not UTF-8 JSON: {exc}") from None
    except RecursionError:
        raise MLVQFormatError("header.json", "is not valid JSON: lists or objects nested too "
                              "deeply") from None
    except _PARSE_ERRORS as exc:  # JSONDecodeError, an over-long integer, ...
        raise MLVQFormatError("header.json", f"is not valid JSON: {exc}") from None
    depth = _depth(head)
    if depth > _MAX_HEADER_DEPTH:
        raise MLVQFormatError("header.json", f"nests {depth} levels deep; at most "
                              f"{_MAX_HEADER_DEPTH} are read")
    if not isinstance(head, dict):
        raise MLVQFormatError("header.json", "must be a JSON object")
    if head.get("format") != FORMAT:
        raise MLVQFormatError("header.json", f"format must be {FORMAT!r}, got {head.get('format')!r}")
    version = head.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version != VERSION:
        raise MLVQFormatError("header.json", f"version {head.get('version')!r} is not supported "
                              f"(this reader reads version {VERSION})")
    if head.get("color_model") not in COLOR_MODELS:
        raise MLVQFormatError("header.json", f"color_model must be one of {COLOR_MODELS}, "
                              f"got {head.get('color_model')!r}")
    return head


def _parse_grid(head: dict[str, Any]) -> Grid:
    g = head.get("grid")
    if not isinstance(g, dict):
        raise MLVQFormatError("header.json", "grid must be an object")
    values = {}
    for key in ("n_phi", "n_theta", "n_alpha", "n_beta"):
        v = g.get(key)
        if not isinstance(v, int) or isinstance(v, bool):
            raise MLVQFormatError("header.json", f"grid.{key} must be an integer, got {v!r}")
        values[key] = v
    grid = Grid(beta_spacing=g.get("beta_spacing", "angle"),
                beta_interpolation=g.get("beta_interpolation", "linear"), **values)
    _validate_grid(grid)
    return grid


def _validate_grid(g: Grid) -> None:
    minimum = {"n_phi": 1, "n_theta": 2, "n_alpha": 2, "n_beta": 2}
    for key, low in minimum.items():
        v = getattr(g, key)
        if not isinstance(v, (int, np.integer)) or not low <= v <= 1 << 16:
            raise MLVQFormatError("header.json", f"grid.{key} must be an integer in [{low}, 65536], "
                                  f"got {v!r}")
    if g.beta_spacing not in BETA_SPACINGS:
        raise MLVQFormatError("header.json", f"grid.beta_spacing must be one of {BETA_SPACINGS}, "
                              f"got {g.beta_spacing!r}")
    if g.beta_interpolation not in BETA_INTERPOLATIONS:
        raise MLVQFormatError("header.json", f"grid.beta_interpolation must be one of "
                              f"{BETA_INTERPOLATIONS}, got {_short(g.beta_interpolation)}")


def _parse_material_entries(head: dict[str, Any]) -> list[dict[str, Any]]:
    entries = head.get("materials")
    if not isinstance(entries, list) or not entries:
        raise MLVQFormatError("header.json", "materials must be a non-empty list")
    seen: set[str] = set()
    out = []
    for k, e in enumerate(entries):
        where = f"materials[{k}]"
        if not isinstance(e, dict):
            raise MLVQFormatError("header.json", f"{where} must be an object")
        name = e.get("name")
        if not valid_material_name(name):
            raise MLVQFormatError("header.json", f"{where}.name {name!r} must match "
                                  "[A-Za-z0-9._-]{1,64} and not be '.' or '..'")
        if name in seen:
            raise MLVQFormatError("header.json", f"material {name!r} is listed twice")
        seen.add(name)
        for key in ("width", "height"):
            v = e.get(key)
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 1 << 16:
                raise MLVQFormatError("header.json", f"{where}.{key} must be an integer in "
                                      f"[1, 65536], got {v!r}")
        scale = e.get("rgb_scale", 1.0)
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not _finite_float(scale):
            raise MLVQFormatError("header.json", f"{where}.rgb_scale must be a finite number, "
                                  f"got {scale!r}")
        out.append({"name": name, "width": e["width"], "height": e["height"],
                    "rgb_scale": float(scale)})
    return out


def _finite_float(x: int | float) -> bool:
    try:
        return math.isfinite(float(x))
    except OverflowError:  # an integer beyond float range
        return False


def _depth(obj: Any) -> int:
    """How deeply lists and objects nest in a parsed JSON value (iteratively: no recursion)."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        value, level = stack.pop()
        if isinstance(value, (list, dict)):
            deepest = max(deepest, level)
            stack.extend((v, level + 1) for v in (value.values() if isinstance(value, dict)
                                                   else value))
    return deepest


def _read_npy(zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> np.ndarray:
    """A .npy member read into an array of the size its header declares: the header is parsed
    (at most 4 KiB of it), its shape checked against the member's size, then the data is
    inflated chunk by chunk into the array, so memory is the array and one chunk."""
    member = info.filename
    try:
        with zf.open(info) as f:
            try:
                shape, fortran, dtype, prefix_len = read_npy_header(f.read)
            except ValueError as exc:  # what zipfile raises is not a ValueError
                raise MLVQFormatError(member, str(exc)) from None
            count = math.prod(shape)
            need = count * dtype.itemsize
            have = info.file_size - prefix_len
            if have != need:
                raise MLVQFormatError(member, f"holds {have} data bytes; its .npy header's shape "
                                      f"{list(shape)} of {dtype} needs {need}")
            arr = np.empty(count, dtype)
            view = memoryview(arr.reshape(-1).view(np.uint8))
            pos = 0
            while pos < need:
                chunk = f.read(min(_READ_CHUNK, need - pos))
                if not chunk:
                    raise MLVQFormatError(member, f"ends after {pos} of {need} data bytes")
                view[pos:pos + len(chunk)] = chunk
                pos += len(chunk)
            if f.read(1):  # also makes zipfile check the CRC-32 at the end
                raise MLVQFormatError(member, "has data past its .npy array")
    except MLVQFormatError:
        raise
    except _ARCHIVE_ERRORS as exc:
        raise MLVQFormatError(member, f"cannot be read (truncated or corrupt archive?): {exc}") from None
    if fortran:
        return arr.reshape(shape[::-1]).transpose()
    return arr.reshape(shape)


def read_npy_header(read: Callable[[int], bytes]) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """The header of a .npy stream, read through `read(n)`: (shape, fortran_order, dtype, bytes
    it took). Untrusted input is bounded: at most NPY_MAX_HEADER bytes of header text are read
    and parsed, it must hold exactly NumPy's three keys, the dtype must be plain numeric and
    the shape non-negative integers. ValueError says what is wrong."""
    magic = read(8)
    if len(magic) < 8 or magic[:6] != b"\x93NUMPY":
        raise ValueError("not a .npy array (no \\x93NUMPY magic)")
    if magic[6] not in (1, 2, 3):
        raise ValueError(f".npy format version {magic[6]} is not supported")
    width = 2 if magic[6] == 1 else 4
    length = read(width)
    hlen = int.from_bytes(length, "little")
    if hlen > NPY_MAX_HEADER:
        raise ValueError(f".npy header of {hlen} bytes is over the limit of {NPY_MAX_HEADER}")
    text = read(hlen)
    if len(length) != width or len(text) != hlen:
        raise ValueError(".npy header is truncated")
    try:  # literal_eval on at most NPY_MAX_HEADER bytes, as NumPy's own reader does
        head = ast.literal_eval(text.decode("utf-8" if magic[6] == 3 else "latin1"))
    except (*_PARSE_ERRORS, SyntaxError, TypeError) as exc:
        raise ValueError(f".npy header cannot be read: {exc}") from None
    if not isinstance(head, dict) or set(head) != {"descr", "fortran_order", "shape"}:
        keys = sorted(map(repr, head)) if isinstance(head, dict) else type(head).__name__
        raise ValueError(f".npy header must hold exactly the keys 'descr', 'fortran_order' "
                         f"and 'shape'; it has {keys}")
    shape, fortran = head["shape"], head["fortran_order"]
    if not isinstance(shape, tuple) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        shown = list(shape) if isinstance(shape, tuple) else repr(shape)
        raise ValueError(f".npy shape {shown} must hold non-negative integers")
    if not isinstance(fortran, bool):
        raise ValueError(f".npy fortran_order must be True or False, got {fortran!r}")
    try:
        dtype = np.lib.format.descr_to_dtype(head["descr"])
    except (TypeError, ValueError, KeyError):
        raise ValueError(f".npy dtype {_short(head['descr'])} is not a NumPy dtype") from None
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None \
            or dtype.kind not in "biufc":
        raise ValueError(f".npy dtype {dtype} is not a plain numeric type (pickled objects are "
                         "never read)")
    return shape, fortran, dtype, 8 + width + hlen


def _short(v: Any) -> str:
    """A value as a short line of text, for error messages."""
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _check_array(member: str, arr: Any, dtype: str, rows: int | None, cols: int) -> None:
    if not isinstance(arr, np.ndarray):
        raise MLVQFormatError(member, f"must be a NumPy array, got {type(arr).__name__}")
    want = np.dtype(dtype).newbyteorder("<")
    if arr.dtype != want and arr.dtype != np.dtype(dtype):
        raise MLVQFormatError(member, f"dtype must be little-endian {dtype}, got {arr.dtype}")
    if arr.dtype.byteorder == ">":
        raise MLVQFormatError(member, f"dtype must be little-endian {dtype}, got big-endian")
    if arr.ndim != 2 or arr.shape[1] != cols or (rows is not None and arr.shape[0] != rows):
        want_shape = f"[{rows if rows is not None else 'N'}, {cols}]"
        raise MLVQFormatError(member, f"shape must be {want_shape}, got {list(arr.shape)}")
    if arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise MLVQFormatError(member, f"holds a non-finite value at {tuple(int(i) for i in bad)}")


def _check_scale(member: str, arr: np.ndarray) -> None:
    """Scales weigh decoded values: a negative one turns radiance into negative RGB."""
    if arr.size and float(arr.min()) < 0:
        bad = np.argwhere(arr < 0)[0]
        raise MLVQFormatError(member, f"holds a negative scale {float(arr[tuple(bad)])!r} at "
                              f"{tuple(int(i) for i in bad)}")


def _check_range(member: str, arr: np.ndarray, n: int, target: str) -> None:
    if arr.size and int(arr.max()) >= n:
        bad = np.argwhere(arr >= n)[0]
        raise MLVQFormatError(member, f"index {int(arr[tuple(bad)])} at {tuple(int(i) for i in bad)} "
                              f"is out of range for {target} ({n} rows)")


def _validate_material(mat: Material, n4: int) -> None:
    base = f"materials/{mat.name}/"
    if not valid_material_name(mat.name):
        raise MLVQFormatError(base, f"material name {mat.name!r} must match [A-Za-z0-9._-]{{1,64}} "
                              "and not be '.' or '..'")
    if not isinstance(mat.p6_index, np.ndarray) or mat.p6_index.ndim != 2:
        raise MLVQFormatError(base + "p6_index.npy", "must be a 2-D array [height, width]")
    h, w = mat.p6_index.shape
    if not (1 <= h <= 1 << 16 and 1 <= w <= 1 << 16):
        raise MLVQFormatError(base + "p6_index.npy", f"shape {list(mat.p6_index.shape)} must be "
                              "at least 1 x 1 and at most 65536 x 65536")
    _check_array(base + "p6_index.npy", mat.p6_index, "uint32", h, w)
    _check_array(base + "p6_scale.npy", mat.p6_scale, "float32", h, w)
    _check_scale(base + "p6_scale.npy", mat.p6_scale)
    if not np.isfinite(mat.rgb_scale) or mat.rgb_scale < 0:
        raise MLVQFormatError("header.json", f"material {mat.name!r} rgb_scale must be finite "
                              f"and not negative, got {mat.rgb_scale!r}")
    _check_range(base + "p6_index.npy", mat.p6_index, n4, "p4_index.npy")

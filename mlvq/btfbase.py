"""BTFbase folders (Havran, Filip, Myszkowski 2010): the text tables of the original MLVQ
encoder, read strictly into a `MaterialSet` (docs/specification.md section 5).

A folder holds `all_materialInfo.txt`, the shared codebooks `all_*.txt` (or, without a shared
database, each material's own `NAME_*.txt`) and, per material, `NAME_materialInfo.txt` and
`NAME_PDF6D*.txt`; optionally `tile_map.txt` and `scale.txt`. Every table is parsed in full and
checked (its header against its rows, every index against the table it points into) before a
set is returned: an error is one `MLVQFormatError` naming the file and the line. Tables are
parsed whole by NumPy; only a table that fails is scanned line by line to name the line.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mlvq.errors import MLVQFormatError

INFO = "all_materialInfo.txt"
PDF2D_SCALE_FLOOR = 1e-12  # the original's PDF2D luminance scale floor at load
PDF3D_SCALE_FLOOR = 1e-6   # ... and its PDF3D scale floor
_INT = re.compile(r"[+-]?\d+\Z")
# the shared tables all_<stem>.txt, by the .mlvq codebook each becomes
_STEMS = {"p1": "PDF1Dslice", "c": "colors", "i1": "indexAB", "p2_index": "PDF2Dslices",
          "p2_scale": "PDF2Dscale", "i2": "PDF2Dcolours", "m": "PDF2Dindices",
          "p3_index": "PDF3Dslices", "p3_scale": "PDF3Dscale", "p4_index": "PDF4Dslices",
          "p4_scale": "PDF4Dscale"}
_FLOAT_TABLES = ("p1", "c", "p2_scale", "p3_scale", "p4_scale")
# each index table (a column of it, or all) and the table its values are rows of
_POINTS_INTO = (("i1", None, "c"), ("p2_index", None, "p1"), ("i2", None, "i1"),
                ("m", 0, "p2_index"), ("m", 1, "i2"), ("p3_index", None, "m"),
                ("p4_index", None, "p3_index"))
# the grid count each table's columns follow ("2": the two chroma, or luminance and colour, columns)
_COLUMNS = {"p1": "n_beta", "c": "2", "i1": "n_beta", "p2_index": "n_alpha", "p2_scale": "n_alpha",
            "i2": "n_alpha", "m": "2", "p3_index": "n_theta", "p3_scale": "n_theta",
            "p4_index": "n_phi", "p4_scale": "n_phi"}


def is_btfbase_folder(path: str | Path) -> bool:
    return Path(path).is_dir() and (Path(path) / INFO).is_file()


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MLVQFormatError(path.name, "missing from the BTFbase folder") from None
    except OSError as exc:
        raise MLVQFormatError(path.name, f"cannot be read: {exc.strerror}") from None
    try:
        return data.decode("ascii")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise MLVQFormatError(f"{path.name} line {line}", "is not ASCII text") from None


def _token(value: str, kind: type, where: str) -> int | float:
    try:
        if kind is int:
            if not _INT.match(value) or abs(int(value)) >= 1 << 62:
                raise ValueError
            return int(value)
        x = float(value)
    except ValueError:
        what = "an integer (below 2^62)" if kind is int else "a number"
        raise MLVQFormatError(where, f"{_clip(value)!r} is not {what}") from None
    if not np.isfinite(x):
        raise MLVQFormatError(where, f"{_clip(value)!r} is not a finite number")
    return x


def _clip(value: str) -> str:
    """A token as errors quote it: at most 24 characters."""
    return value if len(value) <= 24 else value[:21] + "..."


def read_table(path: Path, integer: bool) -> np.ndarray:
    """One table: a header line `rows cols min max`, then `rows` lines of `cols` values. Integer
    tables come back int64, the others float64."""
    text = _read_text(path)
    lines = text.split("\n")
    if lines and lines[-1].strip() == "":
        lines.pop()
    name = path.name
    head = lines[0].split() if lines else []
    if len(head) != 4:
        raise MLVQFormatError(f"{name} line 1", "header must be 'rows cols min max'")
    nr, nc = (_token(t, int, f"{name} line 1") for t in head[:2])
    lo, hi = (_token(t, int if integer else float, f"{name} line 1") for t in head[2:])
    if nr < 1 or nc < 1:
        raise MLVQFormatError(f"{name} line 1", f"declares {nr} x {nc} values; a table has at "
                              "least one row and one column")
    body = lines[1:]
    if len(body) != nr:
        where = f"{name} line {len(lines)}"
        raise MLVQFormatError(where, f"the header declares {nr} rows, the file has {len(body)}"
                              + (" (truncated?)" if len(body) < nr else ""))
    kind = np.int64 if integer else np.float64
    flat = None
    try:
        flat = np.array(" ".join(body).split(), dtype=kind)
    except (ValueError, OverflowError):
        pass
    if flat is None or flat.size != nr * nc or (not integer and not np.isfinite(flat).all()):
        _locate_fault(name, body, nc, int if integer else float)
    table = flat.reshape(nr, nc)
    if integer and table.size and (int(table.min()) != lo or int(table.max()) != hi):
        raise MLVQFormatError(f"{name} line 1", f"header gives min/max {lo} {hi}, the rows hold "
                              f"{int(table.min())} {int(table.max())}")
    if not integer:
        tol = 1e-6 * max(1.0, abs(lo), abs(hi)) + 1e-6
        if abs(table.min() - lo) > tol or abs(table.max() - hi) > tol:
            raise MLVQFormatError(f"{name} line 1", f"header gives min/max {lo:g} {hi:g}, the rows "
                                  f"hold {table.min():g} {table.max():g}")
    return table


def _locate_fault(name: str, body: list[str], nc: int, kind: type) -> None:
    """The slow path: find and name the first line of a table that failed the fast parse."""
    for k, line in enumerate(body):
        where = f"{name} line {k + 2}"
        words = line.split()
        if len(words) != nc:
            raise MLVQFormatError(where, f"holds {len(words)} values, the header declares {nc}")
        for w in words:
            _token(w, kind, where)
    raise MLVQFormatError(name, "cannot be parsed")  # not reached: some line fails above


class _Lines:
    """The whitespace-separated lines of a small info file, each checked for its field count."""

    def __init__(self, path: Path):
        self.name = path.name
        self.lines = _read_text(path).split("\n")
        self.at = 0

    def next(self, count: int, what: str) -> list[str]:
        while self.at < len(self.lines) and not self.lines[self.at].strip():
            self.at += 1
        if self.at >= len(self.lines):
            raise MLVQFormatError(f"{self.name} line {self.at + 1}", f"ends before {what} (truncated?)")
        words = self.lines[self.at].split()
        self.at += 1
        if len(words) != count:
            raise MLVQFormatError(self.where, f"{what}: expected {count} fields, got {len(words)}")
        return words

    @property
    def where(self) -> str:
        return f"{self.name} line {self.at}"

    def ints(self, count: int, what: str) -> list[int]:
        words = self.next(count, what)
        return [_token(w, int, self.where) for w in words]


def _check_index(name: str, table: np.ndarray, n: int, target: str, base: int = 0,
                 first_column: int = 0) -> None:
    bad = (table < base) | (table >= n + base)
    if bad.any():
        r, c = (int(i) for i in np.argwhere(bad)[0])
        raise MLVQFormatError(f"{name} line {r + 2}", f"index {int(table[r, c])} in column "
                              f"{first_column + c + 1} is out of range for {target} ({n} rows)"
                              + (" (0 marks a texel never compressed)" if base == 1 and
                                 table[r, c] == 0 else ""))


def _check_shape(name: str, table: np.ndarray, cols: int, axis: str) -> None:
    if table.shape[1] != cols:
        what = "two columns" if axis == "2" else f"{cols} columns (the grid's {axis})"
        raise MLVQFormatError(f"{name} line 1", f"has {table.shape[1]} columns; it needs {what}")


def _read_info(folder: Path) -> dict:
    lines = _Lines(folder / INFO)
    lines.next(1, "the database path")
    # the compact PDF2 flag is read and, as by the original, ignored (it always decodes separate
    # luminance and colour 2D functions)
    load, most, shared, view34, _ = (lines.ints(1, what)[0] for what in (
        "the number of materials to load", "the number of materials", "the shared-database flag",
        "the 34D view flag", "the compact PDF2 flag"))
    for what in ("ncolour", "nview", "nillu", "tileSize"):
        lines.ints(1, what)
    param = lines.ints(12, "the angle parameterization")
    where = lines.where
    lines.ints(10, "the search starting points")
    lines.ints(10, "the table sizes")
    for word in lines.next(12, "the search settings"):
        _token(word, float, lines.where)
    if view34:
        raise MLVQFormatError(INFO, "uses the 34D view representation (PDF34D), which mlvq does "
                              "not import")
    cos_beta, n_beta, n_alpha, n_theta, n_phi = param[0], param[1], param[3], param[5], param[7]
    for what, n in (("beta", n_beta), ("alpha", n_alpha)):
        if n < 3 or n % 2 == 0:
            raise MLVQFormatError(where, f"the {what} count {n} must be odd and at least 3 (the "
                                  "original asserts an odd count)")
    if n_theta < 2 or n_phi < 1:
        raise MLVQFormatError(where, f"theta count {n_theta} must be >= 2 and phi count {n_phi} >= 1")
    names = []
    for _ in range(min(load, most)):
        words = lines.next(9, "a material line")
        names.append(words[0])
    if not names:
        raise MLVQFormatError(INFO, "lists no materials")
    return {"cos_beta": bool(cos_beta), "n_beta": n_beta, "n_alpha": n_alpha,
            "n_theta": n_theta, "n_phi": n_phi, "code_btf": bool(param[11]), "names": names,
            "shared": bool(shared)}


def _read_material(folder: Path, name: str) -> dict:
    path = folder / f"{name}_materialInfo.txt"
    lines = _Lines(path)
    words = lines.next(9, "the material line")
    if words[0] != name:
        raise MLVQFormatError(lines.where, f"names material {words[0]!r}, {INFO} lists {name!r}")
    ro, co, nr, nc = (_token(w, int, lines.where) for w in words[4:8])
    hdr = _token(words[8], float, lines.where)
    slices = read_table(folder / f"{name}_PDF6Dslices.txt", integer=True)
    scale = read_table(folder / f"{name}_PDF6Dscale.txt", integer=False)
    if slices.shape != (nr, nc):
        raise MLVQFormatError(f"{name}_PDF6Dslices.txt line 1", f"holds {slices.shape[0]} x "
                              f"{slices.shape[1]} texels; {path.name} declares {nr} x {nc}")
    if scale.shape != slices.shape:
        raise MLVQFormatError(f"{name}_PDF6Dscale.txt line 1", f"holds {scale.shape[0]} x "
                              f"{scale.shape[1]} texels, {name}_PDF6Dslices.txt {slices.shape[0]} "
                              f"x {slices.shape[1]}")
    ldr = abs(hdr - 1) < 1e-6 or abs(hdr) < 1e-6  # the original's test
    return {"name": name, "offset": (ro, co), "slices": slices, "scale": scale,
            "hdr": not ldr, "hdr_value": 1.0 if ldr else hdr}


def _read_tile_map(folder: Path) -> np.ndarray | None:
    """tile_map.txt: `width height`, then width * height lines `x y` (x, y < 0: -x-1, -y-1)."""
    path = folder / "tile_map.txt"
    if not path.exists():
        return None
    lines = _Lines(path)
    w, h = lines.ints(2, "the tile map size")
    if w < 1 or h < 1:
        raise MLVQFormatError(lines.where, f"tile map size {w} x {h} must be positive")
    body = [ln for ln in lines.lines[lines.at:] if ln.strip()]
    if len(body) != w * h:
        raise MLVQFormatError(f"{path.name} line {lines.at + len(body) + 1}",
                              f"the header declares {w} x {h} = {w * h} entries, the file has "
                              f"{len(body)}")
    xy = np.empty((w * h, 2), np.int64)
    for k, line in enumerate(body):
        parts = line.split()
        where = f"{path.name} line {lines.at + k + 1}"
        if len(parts) != 2:
            raise MLVQFormatError(where, f"expected 'x y', got {len(parts)} fields")
        xy[k] = [_token(p, int, where) for p in parts]
    xy = np.where(xy < 0, -xy - 1, xy)  # the original's cut marks, decoded as it does
    return xy.reshape(h, w, 2)


def _read_post_scale(folder: Path) -> float:
    path = folder / "scale.txt"
    if not path.exists():
        return 1.0
    return float(_token(_Lines(path).next(1, "the post scale")[0], float, "scale.txt line 1"))


def quantized_bytes(mset: Any) -> int | None:
    """BTFbase's own quantized size recorded in an imported set's header, if any."""
    report = mset.info.get("btfbase")
    size = report.get("quantized_bytes") if isinstance(report, dict) else None
    return size if isinstance(size, int) else None


def read_quantreport(folder: Path) -> dict[str, int] | None:
    """BTFbase's own sizes from its quantreport.txt (None without one): the 8-bit raw data
    (`raw_bytes`), its compressed file (`bytes`) and that file with 8-bit tables
    (`quantized_bytes`)."""
    path = Path(folder) / "quantreport.txt"
    if not path.exists():
        return None
    text = path.read_text(errors="replace")
    found = {key: re.search(pattern, text) for key, pattern in (
        ("raw_bytes", r"The size data uncompressed = (\d+)"),
        ("bytes", r"The size data uncompressed = \d+ compressed = (\d+)"),
        ("quantized_bytes", r"The size data compressed quantized = (\d+)"))}
    out = {key: int(m.group(1)) for key, m in found.items() if m}
    return out or None


def _read_database(folder: Path, prefix: str, info: dict) -> dict[str, np.ndarray]:
    """The eleven tables PREFIX_<stem>.txt, each checked against the grid and every index
    against the table it points into."""
    file = lambda key: f"{prefix}_{_STEMS[key]}.txt"  # noqa: E731
    tables = {key: read_table(folder / file(key), integer=key not in _FLOAT_TABLES)
              for key in _STEMS}
    for key, axis in _COLUMNS.items():
        _check_shape(file(key), tables[key], 2 if axis == "2" else info[axis], axis)
    for idx, scale in (("p2_index", "p2_scale"), ("p3_index", "p3_scale"), ("p4_index", "p4_scale")):
        if tables[idx].shape != tables[scale].shape:
            raise MLVQFormatError(f"{file(scale)} line 1", f"holds {tables[scale].shape[0]} rows, "
                                  f"{file(idx)} {tables[idx].shape[0]}")
    for key, column, target in _POINTS_INTO:
        table = tables[key] if column is None else tables[key][:, column:column + 1]
        _check_index(file(key), table, tables[target].shape[0], file(target),
                     first_column=column or 0)
    return tables


def _merge(databases: list[dict[str, np.ndarray]]) -> tuple[dict[str, np.ndarray], list[int]]:
    """Separate databases as one: tables stacked, each index moved by the rows of its target
    table that come before it; and the P4 row where each database's rows start."""
    starts = {key: np.cumsum([0] + [d[key].shape[0] for d in databases])[:-1] for key in _STEMS}
    tables = [{key: table.copy() for key, table in d.items()} for d in databases]
    for key, column, target in _POINTS_INTO:
        for k, d in enumerate(tables):
            view = d[key] if column is None else d[key][:, column]
            view += starts[target][k]
    merged = {key: np.concatenate([d[key] for d in tables]) for key in _STEMS}
    return merged, [int(x) for x in starts["p4_index"]]


def read_folder(folder: str | Path, progress: Callable[[str], None] | None = None):
    """The whole folder as a validated `MaterialSet`: every material, of its shared database or
    (shared-database flag 0) of the per-material databases stacked into one. `progress`, if
    given, is told each stage as it starts."""
    from mlvq.materialset import Grid, Material, MaterialSet, valid_material_name

    folder = Path(folder)
    info = _read_info(folder)
    n_beta, n_alpha, n_theta, n_phi = (info[k] for k in ("n_beta", "n_alpha", "n_theta", "n_phi"))
    for name in info["names"]:
        if not valid_material_name(name):
            raise MLVQFormatError(INFO, f"material name {name!r} must match [A-Za-z0-9._-]{{1,64}}")
    if len(set(info["names"])) != len(info["names"]):
        raise MLVQFormatError(INFO, "lists a material twice")
    report = progress or (lambda stage: None)
    report(f"codebooks of {len(info['names'])} material(s)")
    if info["shared"]:
        tables, p4_start = _read_database(folder, "all", info), [0] * len(info["names"])
    else:
        tables, p4_start = _merge([_read_database(folder, n, info) for n in info["names"]])
    p4_end = p4_start[1:] + [tables["p4_index"].shape[0]] if not info["shared"] \
        else [tables["p4_index"].shape[0]] * len(info["names"])
    tile_map = _read_tile_map(folder)
    post_scale = _read_post_scale(folder)

    materials = {}
    hdr_flags = set()
    for k, name in enumerate(info["names"]):
        report(f"material {name} ({k + 1} of {len(info['names'])})")
        mat = _read_material(folder, name)
        _check_index(f"{name}_PDF6Dslices.txt", mat["slices"], p4_end[k] - p4_start[k],
                     f"{'all' if info['shared'] else name}_PDF4Dslices.txt", base=1)
        hdr_flags.add(mat["hdr"])
        # texel (row r, column c) of the original is its table's ((r - ro) mod rows, (c - co) mod cols)
        index = np.roll(mat["slices"] - 1 + p4_start[k], mat["offset"], axis=(0, 1))
        scale = np.roll(mat["scale"], mat["offset"], axis=(0, 1))
        if tile_map is not None:
            map_cols = tile_map[..., 0] % index.shape[1]
            map_rows = tile_map[..., 1] % index.shape[0]
            index, scale = index[map_rows, map_cols], scale[map_rows, map_cols]
        if info["code_btf"]:
            rgb_scale = 256.0 * post_scale / 255.0
        else:
            rgb_scale = 1.0 / (mat["hdr_value"] if mat["hdr"] else 255.0)
        materials[name] = Material(name, index.astype(np.uint32), scale.astype(np.float32),
                                   rgb_scale=rgb_scale)
    if len(hdr_flags) > 1:
        raise MLVQFormatError(INFO, "mixes HDR and LDR materials in one database; the original "
                              "decodes them all with one colour model")
    hdr = hdr_flags.pop()
    model = ("btfbase_logluv" if hdr else "btfbase_ycbcr") + ("_unit" if info["code_btf"] else "")
    uint = lambda a: a.astype(np.uint32)  # noqa: E731
    f32 = lambda a: a.astype(np.float32)  # noqa: E731
    grid = Grid(n_phi=n_phi, n_theta=n_theta, n_alpha=n_alpha, n_beta=n_beta,
                beta_spacing="sine_nodes" if info["cos_beta"] else "angle",
                beta_interpolation="hermite")
    source = {"format": "btfbase", "cos_beta": info["cos_beta"], "code_btf": info["code_btf"],
              "hdr": hdr, "tile_map": tile_map is not None}
    size = (read_quantreport(folder) or {}).get("quantized_bytes")
    if size is not None:
        source["quantized_bytes"] = size
    mset = MaterialSet(
        color_model=model, grid=grid, output_transfer="srgb",
        azimuth_sign=-1 if info["code_btf"] else 1,
        p4_index=uint(tables["p4_index"]), p4_scale=f32(tables["p4_scale"]),
        p3_index=uint(tables["p3_index"]),
        p3_scale=f32(np.maximum(tables["p3_scale"], PDF3D_SCALE_FLOOR)),
        m=uint(tables["m"]), p2_index=uint(tables["p2_index"]),
        p2_scale=f32(np.maximum(tables["p2_scale"], PDF2D_SCALE_FLOOR)),
        p1=f32(tables["p1"]), i2=uint(tables["i2"]), i1=uint(tables["i1"]), c=f32(tables["c"]),
        materials=materials, info={"btfbase": source})
    mset.validate()
    return mset

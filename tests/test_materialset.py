"""The `.mlvq` reader and writer (docs/specification.md section 5).

Malformed archives are built by writing a valid set with `random_material_set(...).write` and
then rebuilding the ZIP with one member replaced or dropped. Every rejection must be an
`MLVQFormatError` that names the offending member and says what is wrong; `read` never returns
a half-checked set and never raises anything else (except FileNotFoundError for a missing path).
"""

from __future__ import annotations

import functools
import io
import json
import re
import struct
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from mlvq.errors import MLVQFormatError
from mlvq.materialset import (CODEBOOK_NAMES, ArchiveLimitError, ArchiveLimits, Grid,
                              MaterialSet)
from mlvq.testing import random_material_set

VECTORS = Path(__file__).parent / "contract_vectors"

# Sizes of the base set (random_material_set's defaults), so out-of-range values are exact.
ROWS = {"p4_index": 20, "p3_index": 30, "m": 40, "p2_index": 35, "p1": 25, "i2": 30, "i1": 25,
        "c": 16}
GRID = Grid(n_phi=8, n_theta=5, n_alpha=9, n_beta=9, beta_spacing="angle")
MATERIALS = {"first": (16, 12), "second": (7, 9)}  # name -> (width, height)


# -- helpers ---------------------------------------------------------------------------------

def base_set(seed: int = 3, **kw) -> MaterialSet:
    kw.setdefault("grid", GRID)
    kw.setdefault("materials", MATERIALS)
    return random_material_set(seed, **kw)


def archive_bytes(mset: MaterialSet, compress: bool = True) -> bytes:
    buf = io.BytesIO()
    mset.write(buf, compress=compress)
    return buf.getvalue()


def members_of(raw: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(raw)) as zf:
        return {name: zf.read(name) for name in zf.namelist()}


def build_zip(members: dict[str, bytes], compression: int = zipfile.ZIP_DEFLATED) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=compression) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return out.getvalue()


def npy(arr: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def load(members: dict[str, bytes], name: str) -> np.ndarray:
    return np.load(io.BytesIO(members[name]), allow_pickle=False)


def header_of(members: dict[str, bytes]) -> dict:
    return json.loads(members["header.json"].decode("utf-8"))


def set_header(members: dict[str, bytes], head: dict) -> None:
    members["header.json"] = json.dumps(head).encode("utf-8")


def assert_sets_equal(a: MaterialSet, b: MaterialSet) -> None:
    assert a.color_model == b.color_model
    assert a.grid == b.grid
    for name in CODEBOOK_NAMES:
        x, y = a.codebook(name), b.codebook(name)
        assert x.dtype == y.dtype, name
        assert x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert list(a.materials) == list(b.materials)
    for name, ma in a.materials.items():
        mb = b.materials[name]
        assert ma.name == mb.name
        assert ma.rgb_scale == mb.rgb_scale
        for field in ("p6_index", "p6_scale"):
            x, y = getattr(ma, field), getattr(mb, field)
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)
    assert a.info == b.info


def read_error(data: bytes) -> MLVQFormatError:
    with pytest.raises(MLVQFormatError) as info:
        MaterialSet.read(data)
    return info.value


# -- round trip ------------------------------------------------------------------------------

@pytest.mark.parametrize("compress", [True, False], ids=["deflated", "stored"])
@pytest.mark.parametrize("color_model,spacing", [("ycbcr", "angle"), ("yuv", "sine")])
def test_round_trip(tmp_path, compress, color_model, spacing):
    grid = Grid(n_phi=6, n_theta=4, n_alpha=7, n_beta=11, beta_spacing=spacing)
    mset = base_set(11, color_model=color_model, grid=grid)
    mset.info["encoder"] = {"codebook_sizes": [1, 2, 3], "note": "ünïcode"}
    path = tmp_path / "set.mlvq"
    mset.write(path, compress=compress)
    with zipfile.ZipFile(path) as zf:
        want = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
        assert {i.compress_type for i in zf.infolist()} == {want}
        names = set(zf.namelist())
    assert names == ({"header.json"} | {f"{n}.npy" for n in CODEBOOK_NAMES}
                     | {f"materials/{m}/p6_{k}.npy" for m in MATERIALS for k in ("index", "scale")})
    back = MaterialSet.read(path)
    assert_sets_equal(mset, back)
    assert back.info["encoder"] == {"codebook_sizes": [1, 2, 3], "note": "ünïcode"}
    assert back.info["seed"] == 11
    head = back.header()
    assert head["format"] == "mlvq" and head["version"] == 1
    assert head["grid"] == {"n_phi": 6, "n_theta": 4, "n_alpha": 7, "n_beta": 11,
                            "beta_spacing": spacing}
    assert [(m["name"], m["width"], m["height"]) for m in head["materials"]] == [
        ("first", 16, 12), ("second", 7, 9)]
    assert head == mset.header()


def test_round_trip_header_on_disk(tmp_path):
    mset = base_set(5)
    path = tmp_path / "set.mlvq"
    mset.write(path)
    with zipfile.ZipFile(path) as zf:
        head = json.loads(zf.read("header.json").decode("utf-8"))
        p1 = np.load(io.BytesIO(zf.read("p1.npy")), allow_pickle=False)
    assert head["format"] == "mlvq" and head["version"] == 1 and head["color_model"] == "ycbcr"
    assert head["grid"]["n_theta"] == GRID.n_theta
    assert head["materials"][0] == {"name": "first", "width": 16, "height": 12,
                                    "rgb_scale": mset.materials["first"].rgb_scale}
    assert p1.dtype == np.dtype("<f4") and p1.flags.c_contiguous
    np.testing.assert_array_equal(p1, mset.p1)


def test_sources_accepted(tmp_path):
    """A path (str and Path), bytes, bytearray, memoryview and binary file objects."""
    mset = base_set(6)
    raw = archive_bytes(mset)
    path = tmp_path / "x.mlvq"
    path.write_bytes(raw)
    sources = [str(path), path, raw, bytearray(raw), memoryview(raw), io.BytesIO(raw)]
    for src in sources:
        assert_sets_equal(mset, MaterialSet.read(src))
    with open(path, "rb") as fh:
        assert_sets_equal(mset, MaterialSet.read(fh))


def test_mixed_stored_and_deflated_members():
    mset = base_set(7)
    members = members_of(archive_bytes(mset))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zf:
        for k, (name, data) in enumerate(members.items()):
            zf.writestr(name, data, compress_type=zipfile.ZIP_STORED if k % 2 else
                        zipfile.ZIP_DEFLATED)
    assert_sets_equal(mset, MaterialSet.read(out.getvalue()))


def test_member_order_and_extra_members_do_not_matter():
    mset = base_set(8)
    members = members_of(archive_bytes(mset))
    shuffled = dict(reversed(list(members.items())))
    shuffled["README.txt"] = b"informative"
    assert_sets_equal(mset, MaterialSet.read(build_zip(shuffled)))


def test_max_index_and_name_boundaries_accepted():
    """Every index at its largest legal value (rows - 1) and a 64-character name still read."""
    mset = base_set(9)
    for name in ("p4_index", "p3_index", "p2_index", "i2", "i1"):
        arr = mset.codebook(name)
        target = {"p4_index": "p3_index", "p3_index": "m", "p2_index": "p1", "i2": "i1",
                  "i1": "c"}[name]
        arr[-1, -1] = ROWS[target] - 1
    mset.m[-1] = (ROWS["p2_index"] - 1, ROWS["i2"] - 1)
    long_name = "A-z_0.9" + "x" * 57
    assert len(long_name) == 64
    mat = mset.materials.pop("second")
    mat.name = long_name
    mat.p6_index[-1, -1] = ROWS["p4_index"] - 1
    mset.materials[long_name] = mat
    back = MaterialSet.read(archive_bytes(mset))
    assert_sets_equal(mset, back)
    assert back.materials[long_name].p6_index[-1, -1] == ROWS["p4_index"] - 1


@pytest.mark.parametrize("path", sorted(VECTORS.glob("*.mlvq")), ids=lambda p: p.name)
def test_contract_vectors_read(path):
    mset = MaterialSet.read(path)
    assert set(mset.materials) == {"first", "second"}
    assert mset.color_model == path.name.split("-")[0]
    assert mset.grid.beta_spacing == path.stem.split("-")[1]
    g = mset.grid
    assert mset.p4_index.shape[1] == g.n_phi and mset.p3_index.shape[1] == g.n_theta
    assert mset.p2_index.shape[1] == g.n_alpha and mset.p1.shape[1] == g.n_beta
    mset.validate()
    assert_sets_equal(mset, MaterialSet.read(archive_bytes(mset, compress=False)))


def test_contract_vectors_present():
    assert len(sorted(VECTORS.glob("*.mlvq"))) == 4


# -- malformed archives ----------------------------------------------------------------------
# Each case: (id, mutate(members), member named by the error, regex the message must match).

def replace_array(name: str, fn):
    def mutate(members):
        members[name] = npy(fn(load(members, name)))
    return mutate


def set_value(name: str, value, where=(-1, -1)):
    def fn(arr):
        arr = arr.copy()
        arr[where] = value
        return arr
    return replace_array(name, fn)


def astype(name: str, dtype):
    return replace_array(name, lambda a: a.astype(dtype))


def add_column(a):
    return np.concatenate([a, a[:, :1]], 1)


def put(name: str, data: bytes):
    def mutate(members):
        members[name] = data
    return mutate


def npz_bytes() -> bytes:
    buf = io.BytesIO()
    np.savez(buf, x=np.zeros(3, np.float32))
    return buf.getvalue()


def drop(name: str):
    def mutate(members):
        del members[name]
    return mutate


def edit_header(fn):
    def mutate(members):
        head = header_of(members)
        fn(head)
        set_header(members, head)
    return mutate


def rename_material(new: str):
    def mutate(members):
        head = header_of(members)
        head["materials"][0]["name"] = new
        set_header(members, head)
        for kind in ("index", "scale"):
            members[f"materials/{new}/p6_{kind}.npy"] = members.pop(f"materials/first/p6_{kind}.npy")
    return mutate


def grid_key(key, value):
    def fn(head):
        head["grid"][key] = value
    return edit_header(fn)


def material_key(k, key, value):
    def fn(head):
        if value is DELETE:
            del head["materials"][k][key]
        else:
            head["materials"][k][key] = value
    return edit_header(fn)


DELETE = object()
P6I, P6S = "materials/first/p6_index.npy", "materials/first/p6_scale.npy"
Q6I, Q6S = "materials/second/p6_index.npy", "materials/second/p6_scale.npy"
HEADER = "header.json"
DTYPE = r"dtype.*(float32|uint32)|(float32|uint32).*dtype"
ENDIAN = r"little-endian|big-endian"
SHAPE = r"shape"
RANGE = r"out of range"
NONFINITE = r"non-finite|not finite|NaN|nan|inf"
MISSING = r"missing"

CASES = [
    # wrong dtype
    ("float64 p4_scale", astype("p4_scale.npy", np.float64), "p4_scale.npy", DTYPE),
    ("float64 p1", astype("p1.npy", np.float64), "p1.npy", DTYPE),
    ("float64 c", astype("c.npy", np.float64), "c.npy", DTYPE),
    ("float16 p2_scale", astype("p2_scale.npy", np.float16), "p2_scale.npy", DTYPE),
    ("int32 p2_index", astype("p2_index.npy", np.int32), "p2_index.npy", DTYPE),
    ("int64 m", astype("m.npy", np.int64), "m.npy", DTYPE),
    ("uint64 i2", astype("i2.npy", np.uint64), "i2.npy", DTYPE),
    ("float32 p3_index", astype("p3_index.npy", np.float32), "p3_index.npy", DTYPE),
    ("float64 p6_scale", astype(P6S, np.float64), P6S, DTYPE),
    ("int32 p6_index", astype(Q6I, np.int32), Q6I, DTYPE),
    ("big-endian c", astype("c.npy", ">f4"), "c.npy", ENDIAN),
    ("big-endian i1", astype("i1.npy", ">u4"), "i1.npy", ENDIAN),
    ("big-endian p4_index", astype("p4_index.npy", ">u4"), "p4_index.npy", ENDIAN),
    ("big-endian p6_scale", astype(Q6S, ">f4"), Q6S, ENDIAN),
    ("pickled object array", put("p1.npy", npy(np.array([[1.0, "x"]], object), allow_pickle=True)),
     "p1.npy", r"\.npy"),
    ("not npy data", put("i2.npy", b"definitely not numpy"), "i2.npy", r"\.npy"),
    ("truncated npy data", lambda m: m.__setitem__("p2_scale.npy", m["p2_scale.npy"][:-5]),
     "p2_scale.npy", r"\.npy"),
    ("npz instead of npy", put("p3_scale.npy", npz_bytes()), "p3_scale.npy", r"\.npy"),
    # wrong shape
    ("p2_index columns != n_alpha", replace_array("p2_index.npy", add_column),
     "p2_index.npy", SHAPE),
    ("p4_index columns != n_phi", replace_array("p4_index.npy", lambda a: a[:, :-1]),
     "p4_index.npy", SHAPE),
    ("p3_scale columns != n_theta", replace_array("p3_scale.npy", lambda a: a[:, 1:]),
     "p3_scale.npy", SHAPE),
    ("p1 columns != n_beta", replace_array("p1.npy", lambda a: np.concatenate([a, a], 1)),
     "p1.npy", SHAPE),
    ("i1 columns != n_beta", replace_array("i1.npy", lambda a: a[:, :3]), "i1.npy", SHAPE),
    ("i2 columns != n_alpha", replace_array("i2.npy", lambda a: a[:, :-2]), "i2.npy", SHAPE),
    ("c with 3 columns", replace_array("c.npy", add_column), "c.npy", SHAPE),
    ("m with 1 column", replace_array("m.npy", lambda a: a[:, :1]), "m.npy", SHAPE),
    ("1-D m", replace_array("m.npy", lambda a: a.reshape(-1)), "m.npy", SHAPE),
    ("1-D p1", replace_array("p1.npy", lambda a: a.reshape(-1)), "p1.npy", SHAPE),
    ("3-D p3_index", replace_array("p3_index.npy", lambda a: a[..., None]), "p3_index.npy", SHAPE),
    ("0-D c", replace_array("c.npy", lambda a: np.float32(1.0)), "c.npy", SHAPE),
    ("c with no rows", replace_array("c.npy", lambda a: a[:0]), "c.npy", r"no rows|shape"),
    ("p4_scale rows != p4_index rows", replace_array("p4_scale.npy", lambda a: a[:-1]),
     "p4_scale.npy", r"shape|differs"),
    ("p3_scale rows != p3_index rows",
     replace_array("p3_scale.npy", lambda a: np.concatenate([a, a[:1]])),
     "p3_scale.npy", r"shape|differs"),
    ("p2_scale rows != p2_index rows", replace_array("p2_scale.npy", lambda a: a[:-3]),
     "p2_scale.npy", r"shape|differs"),
    ("p6_index transposed", replace_array(P6I, lambda a: np.ascontiguousarray(a.T)), P6I, SHAPE),
    ("p6_scale one row short", replace_array(P6S, lambda a: a[:-1]), P6S, SHAPE),
    ("1-D p6_scale", replace_array(Q6S, lambda a: a.reshape(-1)), Q6S, SHAPE),
    ("1-D p6_index", replace_array(Q6I, lambda a: a.reshape(-1)), Q6I, SHAPE),
    # every index level out of range (value == rows of the target: the first illegal value)
    ("p6 -> p4 (first)", set_value(P6I, ROWS["p4_index"]), P6I, RANGE + r".*p4_index"),
    ("p6 -> p4 (second)", set_value(Q6I, 2**32 - 1, (0, 0)), Q6I, RANGE + r".*p4_index"),
    ("p4 -> p3", set_value("p4_index.npy", ROWS["p3_index"]),
     "p4_index.npy", RANGE + r".*p3_index"),
    ("p3 -> m", set_value("p3_index.npy", ROWS["m"], (0, 1)), "p3_index.npy", RANGE + r".*m\.npy"),
    ("m column 0 -> p2", set_value("m.npy", ROWS["p2_index"], (5, 0)),
     "m.npy (column 0)", RANGE + r".*p2_index"),
    ("m column 1 -> i2", set_value("m.npy", ROWS["i2"], (7, 1)),
     "m.npy (column 1)", RANGE + r".*i2\.npy"),
    ("p2 -> p1", set_value("p2_index.npy", ROWS["p1"]), "p2_index.npy", RANGE + r".*p1\.npy"),
    ("i2 -> i1", set_value("i2.npy", ROWS["i1"]), "i2.npy", RANGE + r".*i1\.npy"),
    ("i1 -> c", set_value("i1.npy", ROWS["c"], (3, 4)), "i1.npy", RANGE + r".*c\.npy"),
    ("i1 -> c (2**32-1)", set_value("i1.npy", 2**32 - 1), "i1.npy", RANGE + r".*c\.npy"),
    # non-finite floats
    ("NaN p4_scale", set_value("p4_scale.npy", np.nan), "p4_scale.npy", NONFINITE),
    ("Inf p3_scale", set_value("p3_scale.npy", np.inf, (2, 2)), "p3_scale.npy", NONFINITE),
    ("-Inf p2_scale", set_value("p2_scale.npy", -np.inf), "p2_scale.npy", NONFINITE),
    ("NaN p6_scale", set_value(P6S, np.nan, (0, 0)), P6S, NONFINITE),
    ("Inf p6_scale", set_value(Q6S, np.inf), Q6S, NONFINITE),
    ("NaN p1", set_value("p1.npy", np.nan, (4, 4)), "p1.npy", NONFINITE),
    ("Inf p1", set_value("p1.npy", np.inf), "p1.npy", NONFINITE),
    ("NaN c", set_value("c.npy", np.nan, (0, 1)), "c.npy", NONFINITE),
    ("-Inf c", set_value("c.npy", -np.inf), "c.npy", NONFINITE),
    # scales: never negative, and their product within float32, where the kernel computes
    ("negative p4_scale", set_value("p4_scale.npy", -0.5), "p4_scale.npy", "negative scale"),
    ("negative p2_scale", set_value("p2_scale.npy", -1e-3, (1, 2)), "p2_scale.npy",
     "negative scale"),
    ("negative p6_scale", set_value(P6S, -1.0, (0, 0)), P6S, "negative scale"),
    ("rgb_scale negative", material_key(0, "rgb_scale", -1.0), HEADER, r"rgb_scale.*negative"),
    ("rgb_scale 3e38", material_key(0, "rgb_scale", 3e38), P6S, r"past float32's range"),
    ("p3_scale 3e38", set_value("p3_scale.npy", 3e38), P6S, r"past float32's range"),
    # missing members
    *[(f"missing {n}.npy", drop(f"{n}.npy"), f"{n}.npy", MISSING) for n in CODEBOOK_NAMES],
    ("missing first p6_index", drop(P6I), P6I, MISSING),
    ("missing first p6_scale", drop(P6S), P6S, MISSING),
    ("missing second p6_index", drop(Q6I), Q6I, MISSING),
    ("missing second p6_scale", drop(Q6S), Q6S, MISSING),
    ("missing header.json", drop(HEADER), HEADER, MISSING),
    # material names
    ("name with a slash", rename_material("fi/rst"), HEADER, r"name"),
    ("name with a backslash", rename_material("fi\\rst"), HEADER, r"name"),
    ("empty name", rename_material(""), HEADER, r"name"),
    ("65-character name", rename_material("n" * 65), HEADER, r"name"),
    ("name with a space", rename_material("fi rst"), HEADER, r"name"),
    ("non-ASCII name", rename_material("fïrst"), HEADER, r"name"),
    ("name with a newline", rename_material("first\n"), HEADER, r"name"),
    ("name not a string", material_key(0, "name", 7), HEADER, r"name"),
    ("name missing", material_key(0, "name", DELETE), HEADER, r"name"),
    ("duplicate material name", edit_header(lambda h: h["materials"].append(dict(h["materials"][0]))),
     HEADER, r"twice|duplicate"),
    ("duplicate material name (renamed second)", material_key(1, "name", "first"), HEADER,
     r"twice|duplicate"),
    # header.json
    ("header not JSON", put(HEADER, b'{"format": "mlvq", '), HEADER, r"JSON"),
    ("header not UTF-8", put(HEADER, b'{"format": "ml\xffvq"}'), HEADER, r"UTF-8|JSON"),
    ("header empty", put(HEADER, b""), HEADER, r"JSON"),
    ("header a list", put(HEADER, b"[1, 2, 3]"), HEADER, r"object"),
    ("header a string", put(HEADER, b'"mlvq"'), HEADER, r"object"),
    ("header null", put(HEADER, b"null"), HEADER, r"object"),
    ("wrong format", edit_header(lambda h: h.update(format="mlvq2")), HEADER, r"format"),
    ("missing format", edit_header(lambda h: h.pop("format")), HEADER, r"format"),
    ("wrong version", edit_header(lambda h: h.update(version=2)), HEADER, r"version"),
    ("version as a string", edit_header(lambda h: h.update(version="1")), HEADER, r"version"),
    ("missing version", edit_header(lambda h: h.pop("version")), HEADER, r"version"),
    ("unknown color_model", edit_header(lambda h: h.update(color_model="rgb")),
     HEADER, r"color_model"),
    ("missing color_model", edit_header(lambda h: h.pop("color_model")), HEADER, r"color_model"),
    ("color_model in capitals", edit_header(lambda h: h.update(color_model="YUV")),
     HEADER, r"color_model"),
    ("unknown beta_spacing", grid_key("beta_spacing", "log"), HEADER, r"beta_spacing"),
    ("beta_spacing not a string", grid_key("beta_spacing", 1), HEADER, r"beta_spacing"),
    ("grid missing", edit_header(lambda h: h.pop("grid")), HEADER, r"grid"),
    ("grid a list", edit_header(lambda h: h.update(grid=[8, 5, 9, 9])), HEADER, r"grid"),
    ("n_phi a float", grid_key("n_phi", 8.5), HEADER, r"n_phi"),
    ("n_alpha a string", grid_key("n_alpha", "9"), HEADER, r"n_alpha"),
    ("n_beta a boolean", grid_key("n_beta", True), HEADER, r"n_beta"),
    ("n_theta missing", edit_header(lambda h: h["grid"].pop("n_theta")), HEADER, r"n_theta"),
    ("n_theta = 1", grid_key("n_theta", 1), HEADER, r"n_theta"),
    ("n_theta = 0", grid_key("n_theta", 0), HEADER, r"n_theta"),
    ("n_alpha = 1", grid_key("n_alpha", 1), HEADER, r"n_alpha"),
    ("n_phi = 0", grid_key("n_phi", 0), HEADER, r"n_phi"),
    ("n_phi negative", grid_key("n_phi", -8), HEADER, r"n_phi"),
    ("n_theta != p3 columns", grid_key("n_theta", 6), "p3_index.npy", SHAPE),
    ("n_beta != p1 columns", grid_key("n_beta", 10), "p1.npy", SHAPE),
    ("width != p6 width", material_key(0, "width", 17), P6I, SHAPE + r".*(width|17)"),
    ("height != p6 height", material_key(1, "height", 8), Q6I, SHAPE + r".*(height|8)"),
    ("width and height swapped", edit_header(lambda h: h["materials"][0].update(width=12, height=16)),
     P6I, SHAPE),
    ("width 0", material_key(0, "width", 0), HEADER, r"width"),
    ("width a string", material_key(0, "width", "16"), HEADER, r"width"),
    ("width missing", material_key(0, "width", DELETE), HEADER, r"width"),
    ("height a fraction", material_key(1, "height", 9.5), HEADER, r"height"),
    ("missing materials list", edit_header(lambda h: h.pop("materials")), HEADER, r"materials"),
    ("empty materials list", edit_header(lambda h: h.update(materials=[])), HEADER, r"materials"),
    ("materials an object", edit_header(lambda h: h.update(materials={"first": {}})),
     HEADER, r"materials"),
    ("material entry a string", edit_header(lambda h: h.update(materials=["first"])),
     HEADER, r"materials\[0\]"),
    ("rgb_scale NaN", material_key(0, "rgb_scale", float("nan")), HEADER, r"rgb_scale"),
    ("rgb_scale Infinity", material_key(1, "rgb_scale", float("inf")), HEADER, r"rgb_scale"),
    ("rgb_scale -Infinity", material_key(0, "rgb_scale", float("-inf")), HEADER, r"rgb_scale"),
    ("rgb_scale a string", material_key(0, "rgb_scale", "2.0"), HEADER, r"rgb_scale"),
    ("rgb_scale a boolean", material_key(0, "rgb_scale", True), HEADER, r"rgb_scale"),
    ("rgb_scale null", material_key(0, "rgb_scale", None), HEADER, r"rgb_scale"),
    ("rgb_scale 1e999 literal", lambda m: m.__setitem__(HEADER, m[HEADER].replace(
        b'"rgb_scale": ', b'"rgb_scale": 1e999, "x": ', 1)), HEADER, r"rgb_scale"),
]


@pytest.mark.parametrize("mutate,member,pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_rejects_malformed(mutate, member, pattern):
    members = members_of(archive_bytes(base_set()))
    mutate(members)
    for compression in (zipfile.ZIP_DEFLATED, zipfile.ZIP_STORED):
        err = read_error(build_zip(members, compression))
        assert err.member == member, str(err)
        assert str(err).startswith(member + ": ")
        message = str(err)[len(member) + 2:]
        assert message.strip(), "the error must say what is wrong"
        assert re.search(pattern, message), f"{message!r} !~ {pattern!r}"


def test_case_ids_unique():
    ids = [c[0] for c in CASES]
    assert len(ids) == len(set(ids))


def test_unmodified_rebuild_reads():
    """The rebuild helper itself produces a valid archive (so each rejection is the mutation's)."""
    mset = base_set()
    members = members_of(archive_bytes(mset))
    for compression in (zipfile.ZIP_DEFLATED, zipfile.ZIP_STORED):
        assert_sets_equal(mset, MaterialSet.read(build_zip(members, compression)))


# Header defects that a lax check would let through.

def test_rejects_version_true():
    members = members_of(archive_bytes(base_set()))
    edit_header(lambda h: h.update(version=True))(members)
    err = read_error(build_zip(members))
    assert err.member == HEADER and "version" in str(err)


def test_rejects_huge_integer_rgb_scale():
    members = members_of(archive_bytes(base_set()))
    members[HEADER] = members[HEADER].replace(b'"rgb_scale": ', b'"rgb_scale": 1' + b"0" * 400
                                              + b', "x": ', 1)
    err = read_error(build_zip(members))
    assert err.member == HEADER and "rgb_scale" in str(err)


# -- damaged archives ------------------------------------------------------------------------

@pytest.mark.parametrize("compress", [True, False], ids=["deflated", "stored"])
def test_truncated_in_half(compress):
    raw = archive_bytes(base_set(), compress)
    err = read_error(raw[:len(raw) // 2])
    assert err.member == "(archive)"
    assert "ZIP" in str(err)


@pytest.mark.parametrize("compress", [True, False], ids=["deflated", "stored"])
def test_every_truncation_rejected(compress):
    raw = archive_bytes(base_set(seed=4, sizes={k: 3 for k in ("N4", "N3", "NM", "N2", "N1",
                                                                 "NI2", "NI1", "NC")},
                                 materials={"first": (3, 2)}), compress)
    for cut in range(0, len(raw), 7):
        with pytest.raises(MLVQFormatError):
            MaterialSet.read(raw[:cut])
    with pytest.raises(MLVQFormatError):
        MaterialSet.read(raw[:-1])


@pytest.mark.parametrize("data", [b"", b"PK", b"not a zip archive at all" * 40,
                                  b"\x89PNG\r\n\x1a\n" + bytes(200), "npy"],
                         ids=["empty", "PK only", "text", "png", "a bare npy file"])
def test_non_zip_rejected(tmp_path, data):
    if data == "npy":
        data = npy(np.zeros((4, 4), np.float32))
    err = read_error(data)
    assert err.member == "(archive)" and "ZIP" in str(err)
    path = tmp_path / "bad.mlvq"
    path.write_bytes(data)
    with pytest.raises(MLVQFormatError):
        MaterialSet.read(path)


def data_span(raw: bytes, member: str) -> tuple[int, int]:
    """Byte range of a member's (stored or compressed) data inside the archive."""
    with zipfile.ZipFile(io.BytesIO(raw)) as zf:
        info = zf.getinfo(member)
    off = info.header_offset
    assert raw[off:off + 4] == b"PK\x03\x04"
    name_len, extra_len = struct.unpack("<HH", raw[off + 26:off + 30])
    start = off + 30 + name_len + extra_len
    return start, start + info.compress_size


@pytest.mark.parametrize("compress", [True, False], ids=["deflated", "stored"])
@pytest.mark.parametrize("member", ["header.json", "p1.npy", "m.npy", "c.npy", P6S, Q6I])
def test_corrupted_member(compress, member):
    raw = archive_bytes(base_set(), compress)
    start, end = data_span(raw, member)
    bad = bytearray(raw)
    for k in range(start + (end - start) // 2, min(end, start + (end - start) // 2 + 4)):
        bad[k] ^= 0x5A
    err = read_error(bytes(bad))
    assert err.member == member
    assert str(err).startswith(member + ": ")


def test_missing_path_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        MaterialSet.read(tmp_path / "nope.mlvq")


def test_directory_path_rejected(tmp_path):
    with pytest.raises(MLVQFormatError):
        MaterialSet.read(tmp_path)


# -- never a partial load --------------------------------------------------------------------

def small_archive(compress: bool) -> tuple[MaterialSet, bytes]:
    mset = base_set(seed=12, sizes={k: 4 for k in ("N4", "N3", "NM", "N2", "N1", "NI2", "NI1",
                                                   "NC")}, materials={"first": (3, 2), "b": (2, 2)})
    return mset, archive_bytes(mset, compress)


def read_outcome(data: bytes, original: MaterialSet):
    """Read damaged data: a returned set must be complete and valid; the only error allowed is
    MLVQFormatError."""
    try:
        got = MaterialSet.read(data)
    except MLVQFormatError as exc:
        assert exc.member and str(exc).startswith(exc.member + ": ")
        return "rejected"
    got.validate()
    assert set(got.materials) == set(original.materials)
    for name in CODEBOOK_NAMES:
        assert got.codebook(name).dtype == original.codebook(name).dtype
    return "read"


@pytest.mark.parametrize("compress", [True, False], ids=["deflated", "stored"])
def test_flips_inside_member_data_never_partial(compress):
    mset, raw = small_archive(compress)
    with zipfile.ZipFile(io.BytesIO(raw)) as zf:
        names = zf.namelist()
    spans = [data_span(raw, n) for n in names]
    rng = np.random.default_rng(2)
    outcomes = []
    for _ in range(400):
        bad = bytearray(raw)
        start, end = spans[rng.integers(len(spans))]
        for _ in range(rng.integers(1, 4)):
            bad[rng.integers(start, end)] ^= int(rng.integers(1, 256))
        outcomes.append(read_outcome(bytes(bad), mset))
    assert outcomes.count("rejected") == len(outcomes)  # CRC-32 catches every such flip


def set_in_central_directory(raw: bytes, member: str, offset: int, fmt: str, value) -> bytes:
    """Overwrite one field of a member's central-directory entry (offset from the 'PK\\1\\2')."""
    eocd = raw.rfind(b"PK\x05\x06")
    count, _, cd_offset = struct.unpack("<HII", raw[eocd + 10:eocd + 20])
    pos = cd_offset
    out = bytearray(raw)
    for _ in range(count):
        assert raw[pos:pos + 4] == b"PK\x01\x02"
        n, e, c = struct.unpack("<HHH", raw[pos + 28:pos + 34])
        if raw[pos + 46:pos + 46 + n].decode() == member:
            struct.pack_into(fmt, out, pos + offset, value)
            return bytes(out)
        pos += 46 + n + e + c
    raise KeyError(member)


LEAKS = {
    # central directory: compression method at +10, flags at +8, version needed at +6
    "unknown compression method (99)": lambda raw: set_in_central_directory(raw, "p1.npy", 10, "<H", 99),
    "encryption flag set": lambda raw: set_in_central_directory(raw, "i2.npy", 8, "<H", 0x0001),
    "strong encryption flag set": lambda raw: set_in_central_directory(raw, "c.npy", 8, "<H", 0x0040),
    "version needed to extract 9.9": lambda raw: set_in_central_directory(raw, "m.npy", 6, "<H", 99),
    "central directory offset too large": lambda raw: raw[:-6] + struct.pack(
        "<IH", struct.unpack("<I", raw[-6:-2])[0] + 10**6, 0),
}


@pytest.mark.parametrize("damage", list(LEAKS.values()), ids=list(LEAKS))
def test_damaged_zip_structure_is_format_error(damage):
    _, raw = small_archive(False)
    with pytest.raises(MLVQFormatError):
        MaterialSet.read(damage(raw))


def test_flips_anywhere_never_partial():
    mset, raw = small_archive(True)
    rng = np.random.default_rng(1)
    for _ in range(1500):
        bad = bytearray(raw)
        for _ in range(rng.integers(1, 4)):
            bad[rng.integers(len(bad))] ^= int(rng.integers(1, 256))
        read_outcome(bytes(bad), mset)


def test_damaged_zip_structure_controls():
    """The LEAKS helpers hit what they mean to: an untouched field value reads fine."""
    _, raw = small_archive(False)
    assert set_in_central_directory(raw, "p1.npy", 10, "<H", 0) == raw  # stored is method 0
    MaterialSet.read(set_in_central_directory(raw, "p1.npy", 10, "<H", 0))


# -- in-memory validation and the writer ----------------------------------------------------

def test_validate_in_memory_names_member():
    mset = base_set()
    mset.p1 = mset.p1.astype(np.float64)
    with pytest.raises(MLVQFormatError) as info:
        mset.validate()
    assert info.value.member == "p1.npy"


def test_validate_in_memory_range():
    mset = base_set()
    mset.i2[0, 0] = ROWS["i1"]
    with pytest.raises(MLVQFormatError) as info:
        mset.validate()
    assert info.value.member == "i2.npy" and "out of range" in str(info.value)


def test_validate_in_memory_bad_material_name():
    mset = base_set()
    mat = mset.materials.pop("first")
    mat.name = "a/b"
    mset.materials["a/b"] = mat
    with pytest.raises(MLVQFormatError) as info:
        mset.validate()
    assert "a/b" in str(info.value) and "name" in str(info.value)


def test_validate_in_memory_bad_color_model_and_grid():
    mset = base_set()
    mset.color_model = "rgb"
    with pytest.raises(MLVQFormatError, match="color_model"):
        mset.validate()
    mset = base_set()
    mset.grid = Grid(n_phi=8, n_theta=1, n_alpha=9, n_beta=9)
    with pytest.raises(MLVQFormatError, match="n_theta"):
        mset.validate()


def test_write_refuses_invalid_set_and_writes_nothing(tmp_path):
    mset = base_set()
    mset.c[0, 0] = np.nan
    path = tmp_path / "bad.mlvq"
    with pytest.raises(MLVQFormatError) as info:
        mset.write(path)
    assert info.value.member == "c.npy"
    assert not path.exists()


def test_write_requires_a_material(tmp_path):
    mset = base_set()
    mset.materials.clear()
    with pytest.raises(MLVQFormatError, match="material"):
        mset.write(tmp_path / "none.mlvq")


def test_write_is_byte_for_byte_deterministic(tmp_path):
    """The same set always writes the same bytes (fixed member timestamps), so regenerated
    files such as the embedded default material compare equal."""
    import time
    first, second = tmp_path / "a.mlvq", tmp_path / "b.mlvq"
    random_material_set(3).write(first)
    time.sleep(2.1)  # ZIP timestamps have a two-second resolution
    random_material_set(3).write(second)
    assert first.read_bytes() == second.read_bytes()


@pytest.mark.parametrize("name", [".", ".."])
def test_dot_names_are_refused(name, tmp_path):
    """docs/specification.md's name pattern admits "." and "..": as members `materials/../p6_index.npy` they
    would leave the folder when the archive is unpacked, so reader and writer refuse them."""
    mset = random_material_set(1, materials={"first": (3, 2)})
    mat = mset.materials.pop("first")
    mat.name = name
    mset.materials[name] = mat
    with pytest.raises(MLVQFormatError, match="not be '.' or '..'"):
        mset.write(tmp_path / "dots.mlvq")
    assert not (tmp_path / "dots.mlvq").exists()


# -- untrusted archives: limits checked before inflating -------------------------------------

@functools.lru_cache(maxsize=None)
def bomb_member(rows: int, cols: int) -> tuple[bytes, int]:
    """A deflated p1.npy of `rows` x `cols` zero float32s, built chunk by chunk (never whole
    in memory): (the member's compressed data, its inflated size)."""
    head = np.lib.format.header_data_from_array_1_0(np.zeros((0, cols), np.float32))
    head["shape"] = (rows, cols)
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, head)
    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    out = [comp.compress(buf.getvalue())]
    zeros = bytes(1 << 22)
    left = rows * cols * 4
    while left:
        n = min(left, len(zeros))
        out.append(comp.compress(zeros[:n]))
        left -= n
    out.append(comp.flush())
    return b"".join(out), len(buf.getvalue()) + rows * cols * 4


def raw_archive(entries: list[tuple[str, bytes, int, int, int]]) -> bytes:
    """A ZIP archive written by hand: (name, stored or deflated data, method, declared
    inflated size, CRC-32) per member, so a test can declare what it likes."""
    local, central, offset = [], [], 0
    for name, data, method, size, crc in entries:
        n = name.encode()
        head = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0x21, crc, len(data),
                           size, len(n), 0) + n
        central.append(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0, 0x21,
                                   crc, len(data), size, len(n), 0, 0, 0, 0, 0, offset) + n)
        local.append(head + data)
        offset += len(head) + len(data)
    cd = b"".join(central)
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(entries), len(entries), len(cd),
                      offset, 0)
    return b"".join(local) + cd + end


def deflated(data: bytes) -> bytes:
    comp = zlib.compressobj(6, zlib.DEFLATED, -15)
    return comp.compress(data) + comp.flush()


def raw_entries(members: dict[str, bytes]) -> list[tuple[str, bytes, int, int, int]]:
    return [(n, deflated(d), 8, len(d), zlib.crc32(d)) for n, d in members.items()]


def read_peak(data: bytes, **kw) -> tuple[MLVQFormatError | MaterialSet, int]:
    """What reading `data` gives (the set, or the error) and the peak of traced allocations."""
    tracemalloc.start()
    try:
        try:
            outcome = MaterialSet.read(data, **kw)
        except MLVQFormatError as exc:
            outcome = exc
        return outcome, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_hand_written_archive_reads():
    """The hand-built archives below differ from a valid one only in what each test changes."""
    mset = base_set()
    assert_sets_equal(mset, MaterialSet.read(raw_archive(raw_entries(members_of(archive_bytes(mset))))))


def test_zip_bomb_refused_before_inflating():
    """The attack: a ~0.1 MB upload whose p1.npy inflates to 128 MiB (the issue's was 1 GiB from
    1.05 MB). Refused from the directory alone: nothing near its size is ever allocated."""
    members = members_of(archive_bytes(base_set()))
    data, size = bomb_member(rows=(128 << 20) // 36, cols=GRID.n_beta)
    entries = [e for e in raw_entries(members) if e[0] != "p1.npy"]
    entries.append(("p1.npy", data, 8, size, 0))
    raw = raw_archive(entries)
    assert len(raw) < 1 << 20
    err, peak = read_peak(raw)
    assert isinstance(err, ArchiveLimitError) and err.member == "p1.npy"
    assert "refused before inflating" in str(err) and f"{size} bytes" in str(err)
    assert peak < 4 << 20  # the upload itself is ~0.1 MB; 128 MiB was never reserved


def test_lying_declared_size_cannot_inflate_past_it():
    """A member that declares a small size but inflates to 128 MiB: inflation stops at the
    declared size and the CRC-32 check refuses it; memory stays near the declared size."""
    members = members_of(archive_bytes(base_set()))
    real = members["p1.npy"]
    data, _ = bomb_member(rows=(128 << 20) // 36, cols=GRID.n_beta)
    entries = [e for e in raw_entries(members) if e[0] != "p1.npy"]
    entries.append(("p1.npy", data, 8, len(real), zlib.crc32(real)))
    err, peak = read_peak(raw_archive(entries))
    assert isinstance(err, MLVQFormatError) and err.member == "p1.npy"
    assert peak < 8 << 20


def test_total_inflated_size_limit():
    raw = archive_bytes(base_set())
    total = sum(zipfile.ZipFile(io.BytesIO(raw)).getinfo(n).file_size
                for n in members_of(raw) if n != HEADER)
    MaterialSet.read(raw, limits=ArchiveLimits(max_bytes=total))
    with pytest.raises(ArchiveLimitError, match=f"over the limit of {total - 1} bytes"):
        MaterialSet.read(raw, limits=ArchiveLimits(max_bytes=total - 1))


def test_ratio_limit_spares_small_members():
    """A small member may compress as far as it likes (a constant scale map): only members
    past ratio_floor are held to max_ratio."""
    mset = base_set()
    mset.materials["first"].p6_scale[:] = 1.0
    raw = archive_bytes(mset)
    assert_sets_equal(mset, MaterialSet.read(raw, limits=ArchiveLimits(max_ratio=2.0)))
    with pytest.raises(ArchiveLimitError) as info:
        MaterialSet.read(raw, limits=ArchiveLimits(max_ratio=2.0, ratio_floor=0))
    assert ":1), past the limit of 2:1" in str(info.value)


def test_member_count_limit_before_the_directory_is_parsed():
    members = members_of(archive_bytes(base_set()))
    members.update({f"extra/{k}": b"" for k in range(40)})
    raw = build_zip(members)
    MaterialSet.read(raw)  # extra members are ignored ...
    with pytest.raises(ArchiveLimitError) as info:  # ... up to the limit on their number
        MaterialSet.read(raw, limits=ArchiveLimits(max_members=len(members) - 1))
    assert info.value.member == "(archive)" and f"lists {len(members)} members" in str(info.value)


def test_header_declared_size_limit():
    members = members_of(archive_bytes(base_set()))
    head = header_of(members)
    head["padding"] = "x" * 5000
    set_header(members, head)
    MaterialSet.read(build_zip(members))
    with pytest.raises(ArchiveLimitError) as info:
        MaterialSet.read(build_zip(members), limits=ArchiveLimits(max_header_bytes=4096))
    assert info.value.member == HEADER


@pytest.mark.parametrize("depth", [100, 100_000])
def test_deeply_nested_header_is_format_error(depth):
    """The issue's 500 and start-up traceback: RecursionError from json.loads (100 000 levels)
    and a header that parses but nests past what is read (100)."""
    members = members_of(archive_bytes(base_set()))
    text = members[HEADER].decode()
    members[HEADER] = (text[:-1] + ', "deep": ' + "[" * depth + "]" * depth + "}").encode()
    err = read_error(build_zip(members))
    assert err.member == HEADER and "nest" in str(err)


def test_over_long_integer_in_header_is_format_error():
    members = members_of(archive_bytes(base_set()))
    text = members[HEADER].decode()
    members[HEADER] = (text[:-1] + ', "n": ' + "9" * 5000 + "}").encode()
    err = read_error(build_zip(members))
    assert err.member == HEADER and "not valid JSON" in str(err)


def npy_with_header(text: str, data: bytes = b"") -> bytes:
    body = text.encode("latin1")
    return b"\x93NUMPY\x01\x00" + len(body).to_bytes(2, "little") + body + data


@pytest.mark.parametrize("label,member", [
    ("header past 4 KiB", npy_with_header("{'descr': '<f4', 'fortran_order': False, "
                                          "'shape': (0, 9), 'x': '" + "y" * 5000 + "'}\n")),
    ("unknown key", npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (0, 9), "
                                    "'extra': 1}\n")),
    ("nested shape", npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': "
                                     + "(" * 1000 + ")" * 1000 + "}\n")),
    ("object dtype", npy_with_header("{'descr': '|O', 'fortran_order': False, 'shape': (1, 9)}\n",
                                     bytes(72))),
    ("structured dtype", npy_with_header("{'descr': [('a', '<f4')], 'fortran_order': False, "
                                         "'shape': (1, 9)}\n", bytes(36))),
    ("data shorter than the shape", npy_with_header("{'descr': '<f4', 'fortran_order': False, "
                                                    "'shape': (2, 9)}\n", bytes(40))),
    ("data past the shape", npy_with_header("{'descr': '<f4', 'fortran_order': False, "
                                            "'shape': (1, 9)}\n", bytes(40))),
    ("version 9", b"\x93NUMPY\x09\x00" + bytes(8)),
])
def test_bad_npy_member_is_format_error(label, member):
    members = members_of(archive_bytes(base_set()))
    members["p1.npy"] = member
    err, peak = read_peak(build_zip(members))
    assert isinstance(err, MLVQFormatError) and err.member == "p1.npy", label
    assert peak < 4 << 20


def test_fortran_ordered_member_reads_as_numpy_does():
    mset = base_set()
    members = members_of(archive_bytes(mset))
    members["p1.npy"] = npy(np.asfortranarray(mset.p1))
    back = MaterialSet.read(build_zip(members))
    np.testing.assert_array_equal(back.p1, mset.p1)


def test_read_memory_is_the_arrays_and_a_chunk():
    """Members are inflated into their arrays: the peak is the set plus bounded overhead,
    not the set twice (raw bytes, then a copy)."""
    mset = base_set(sizes={"N1": 60_000}, materials={"first": (512, 512)})
    raw = archive_bytes(mset, compress=False)
    back, peak = read_peak(raw)
    assert isinstance(back, MaterialSet)
    assert peak < 1.3 * back.nbytes + (2 << 20)


def test_not_a_zip_names_the_file_not_its_folder(tmp_path):
    path = tmp_path / "x.mlvq"
    path.write_bytes(b"hello, not an archive")
    with pytest.raises(MLVQFormatError) as info:
        MaterialSet.read(path)
    assert str(info.value) == "x.mlvq: not an .mlvq file (not a ZIP archive)"
    with pytest.raises(MLVQFormatError) as info:
        MaterialSet.read(tmp_path)
    assert str(info.value) == (f"{tmp_path.name}: is a folder, neither an .mlvq file nor a "
                               "BTFbase folder (it has no all_materialInfo.txt)")
    assert str(tmp_path.parent) not in str(info.value)

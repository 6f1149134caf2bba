"""BTFbase folders: the strict reader (mlvq/btfbase.py), and the decode of an imported set by
both backends against the test-only transcription of the original's GetBtfRad
(tests/btfbase_oracle.py), on the two real folders (MLVQ_BTFBASE) and on folders this file
writes in the format for what the real ones lack (HDR, offsets, a tile map, several materials,
uniform beta, codeBtf, malformed tables)."""

from __future__ import annotations

import os
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest

from btfbase_oracle import Btfbase
from mlvq.errors import MLVQFormatError
from mlvq.kernels.colour import srgb_to_linear
from mlvq.kernels.reference import ReferenceEvaluator
from mlvq.materialset import MaterialSet

REAL = ("alu", "proposte")
TOLERANCE = 1e-4  # the bound: relative RMSE against GetBtfRad, away from the horizon


@pytest.fixture(scope="session")
def real_folders(tmp_path_factory) -> Path:
    """The real folders, extracted from the archives in $MLVQ_BTFBASE (.ci/run sets it)."""
    where = os.environ.get("MLVQ_BTFBASE")
    if not where:
        pytest.skip("MLVQ_BTFBASE is not set: the real BTFbase folders (alu.tar.xz, "
                    "proposte.tar.xz) are not available")
    out = tmp_path_factory.mktemp("btfbase")
    for name in REAL:
        with tarfile.open(Path(where) / f"{name}.tar.xz") as tar:
            tar.extractall(out, filter="data")
    return out


# -- folders written in the format ------------------------------------------------------------

def _write_table(path: Path, table: np.ndarray) -> None:
    integer = table.dtype.kind in "iu"
    fmt = "%d" if integer else "%f"
    lo, hi = table.min(), table.max()
    head = f"{table.shape[0]} {table.shape[1]} " + ((f"{lo} {hi}") if integer else f"{lo:f} {hi:f}")
    body = "\n".join(" ".join(fmt % v for v in row) + " " for row in table)
    path.write_text(head + "\n" + body + "\n")


def write_folder(folder: Path, *, seed: int = 0, cos_beta: bool = True, n_beta: int = 7,
                 n_alpha: int = 5, n_theta: int = 4, n_phi: int = 6, hdr: float = 0.0,
                 materials: tuple[tuple[str, int, int, int, int], ...] = (("mat", 0, 0, 8, 6),),
                 code_btf: bool = False, post_scale: float | None = None,
                 tile_map: np.ndarray | None = None, view34: int = 0, shared: int = 1) -> Path:
    """A random but consistent shared database; `materials` are (name, rows offset, columns
    offset, rows, columns)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    n1, nc, ni1, n2l, n2c, nm, n3, n4 = 9, 5, 6, 8, 4, 10, 7, 5
    hdr_model = not (abs(hdr - 1) < 1e-6 or abs(hdr) < 1e-6)
    unit = 256.0 if code_btf else 1.0
    for prefix in ["all"] if shared else [m[0] for m in materials]:
        _write_database(folder, prefix, rng, hdr_model, unit, n_beta, n_alpha, n_theta, n_phi)
    lines = ["./btfbase/test/", str(len(materials)), str(len(materials)), str(shared), str(view34),
             "0", "2", "81", "81", "32",
             f"{int(cos_beta)} {n_beta} 0 {n_alpha} 0 {n_theta} 0 {n_phi} 0 0 0 {int(code_btf)}",
             "0 0 0 0 0 0 0 0 0 0", f"{n1} {nc} {ni1} {nm} {n2l} {n2c} {n3} 0 {n4} 0",
             "2 0.0065 0.9 0.8 0.9 0.95 0.92 0.92 0.97 0.9 1.0 0.0"]
    for name, ro, co, rows, cols in materials:
        line = f"{name} ./indata/{name}/ ./out/{name}/ ./tmp/{name}/ {ro} {co} {rows} {cols} {hdr:f}"
        lines.append(line)
        (folder / f"{name}_materialInfo.txt").write_text(line + "\n")
        _write_table(folder / f"{name}_PDF6Dslices.txt", rng.integers(1, n4 + 1, (rows, cols)))
        _write_table(folder / f"{name}_PDF6Dscale.txt", rng.uniform(0.9, 1.1, (rows, cols)))
    (folder / "all_materialInfo.txt").write_text("\n".join(lines) + "\n")
    if post_scale is not None:
        (folder / "scale.txt").write_text(f"{post_scale}\n")
    if tile_map is not None:
        h, w, _ = tile_map.shape
        (folder / "tile_map.txt").write_text(f"{w} {h}\n" + "".join(
            f"{x} {y}\n" for x, y in tile_map.reshape(-1, 2)))
    return folder


def _write_database(folder: Path, prefix: str, rng, hdr_model: bool, unit: float, n_beta: int,
                    n_alpha: int, n_theta: int, n_phi: int) -> None:
    n1, nc, ni1, n2l, n2c, nm, n3, n4 = 9, 5, 6, 8, 4, 10, 7, 5
    tables = {
        "PDF1Dslice": rng.uniform(0.01, 0.3, (n1, n_beta)),
        "colors": (rng.uniform(60, 400, (nc, 2)) if hdr_model else rng.uniform(100, 156, (nc, 2))) / unit,
        "indexAB": rng.integers(0, nc, (ni1, n_beta)),
        "PDF2Dslices": rng.integers(0, n1, (n2l, n_alpha)),
        "PDF2Dscale": (rng.uniform(100, 6000, (n2l, n_alpha)) if hdr_model
                       else rng.uniform(200, 900, (n2l, n_alpha))) / unit,
        "PDF2Dcolours": rng.integers(0, ni1, (n2c, n_alpha)),
        "PDF2Dindices": np.stack([rng.integers(0, n2l, nm), rng.integers(0, n2c, nm)], axis=1),
        "PDF3Dslices": rng.integers(0, nm, (n3, n_theta)),
        "PDF3Dscale": rng.uniform(0.8, 1.2, (n3, n_theta)),
        "PDF4Dslices": rng.integers(0, n3, (n4, n_phi)),
        "PDF4Dscale": rng.uniform(0.9, 1.1, (n4, n_phi)),
    }
    tables["PDF3Dscale"][0, 0] = tables["PDF2Dscale"][0, 0] = 0.0  # below the load floors
    for stem, table in tables.items():
        _write_table(folder / f"{prefix}_{stem}.txt", table)


# -- the decode against the oracle -------------------------------------------------------------

def random_rows(n: int, rows: int, cols: int, seed: int = 1, code_btf: bool = False):
    """Texels and angles away from the horizon (theta < 80 degrees); phi_v never exactly 0."""
    rng = np.random.default_rng(seed)
    r, c = rng.integers(0, rows, n), rng.integers(0, cols, n)
    ti, tv = rng.uniform(0, 1.39, n), rng.uniform(0, 1.39, n)
    pi_ = rng.uniform(-7, 7, n)
    pv = np.zeros(n) if code_btf else rng.uniform(1e-3, 2 * np.pi - 1e-3, n)
    return r, c, ti, pi_, tv, pv


def coords_of(r, c, ti, pi_, tv, pv, rows, cols) -> np.ndarray:
    return np.stack([(c + 0.5) / cols, (r + 0.5) / rows, ti, pi_, tv, pv], axis=1)


def rel_rmse(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.linalg.norm(got - want) / np.linalg.norm(want))


def oracle_linear(oracle: Btfbase, r, c, ti, pi_, tv, pv) -> np.ndarray:
    """GetBtfRad's 0..255 sRGB-encoded answer as linear RGB: / 255, then sRGB-decoded."""
    return srgb_to_linear(oracle.get_btf_rad(r, c, ti, pi_, tv, pv) / 255.0)


def check_against_oracle(folder: Path, evaluators, material: int = 0, n: int = 4000,
                         code_btf: bool = False, tile=None) -> dict[str, float]:
    mset = MaterialSet.read(folder)
    name = list(mset.materials)[material]
    mat = mset.materials[name]
    oracle = Btfbase(folder, material)
    r, c, ti, pi_, tv, pv = random_rows(n, mat.height, mat.width, code_btf=code_btf)
    coords = coords_of(r, c, ti, pi_, tv, pv, mat.height, mat.width)
    if tile is not None:  # the map's texel (row r, column c) is the original's (y, x)
        c, r = tile[r, c, 0] % oracle.p6_slices.shape[1], tile[r, c, 1] % oracle.p6_slices.shape[0]
    want = oracle_linear(oracle, r, c, ti, pi_, tv, pv)
    errors = {}
    for label, make in evaluators.items():
        got = make(mset).evaluate(name, coords.astype(np.float32), "standard")
        errors[label] = rel_rmse(got, want)
        assert errors[label] <= TOLERANCE, f"{folder.name}/{name} {label}: {errors[label]:.3g}"
    return errors


@pytest.fixture
def evaluators(device):
    from mlvq.kernels.opencl import OpenCLEvaluator
    return {"numpy": ReferenceEvaluator, "opencl": lambda m: OpenCLEvaluator(m, device)}


NUMPY = {"numpy": ReferenceEvaluator}


@pytest.mark.parametrize("name", REAL)
def test_real_folder_decodes_as_get_btf_rad(real_folders, name):
    errors = check_against_oracle(real_folders / name, NUMPY, n=20000)
    assert errors["numpy"] < 1e-6  # float32 tables, float64 decode: exact up to the tables


@pytest.mark.parametrize("name", REAL)
def test_real_folder_kernel_decodes_as_get_btf_rad(real_folders, name, evaluators):
    check_against_oracle(real_folders / name, evaluators, n=20000)


@pytest.mark.parametrize("options", [
    {}, {"cos_beta": False}, {"hdr": 3.5}, {"materials": (("a", 2, 3, 8, 6), ("b", 1, 0, 5, 7))},
    {"code_btf": True, "post_scale": 1.5}, {"code_btf": True, "hdr": 2.0},
    {"shared": 0, "materials": (("a", 0, 1, 6, 6), ("b", 2, 0, 4, 9), ("c", 0, 0, 3, 3))},
], ids=["ldr", "uniform-beta", "hdr", "offsets-two-sizes", "codebtf", "codebtf-hdr",
        "separate-databases"])
def test_written_folder_decodes_as_get_btf_rad(tmp_path, options, evaluators):
    folder = write_folder(tmp_path / "db", **options)
    for k in range(len(options.get("materials", [0]))):
        check_against_oracle(folder, evaluators, material=k, code_btf=options.get("code_btf", False))


def test_tile_map_makes_the_material_its_map(tmp_path, evaluators):
    rng = np.random.default_rng(5)
    tile = np.stack([rng.integers(-6, 6, (3, 4)), rng.integers(-8, 8, (3, 4))], axis=-1)
    folder = write_folder(tmp_path / "db", tile_map=tile)
    mset = MaterialSet.read(folder)
    assert (mset.materials["mat"].height, mset.materials["mat"].width) == (3, 4)
    decoded = np.where(tile < 0, -tile - 1, tile)  # the original's cut marks
    check_against_oracle(folder, evaluators, tile=decoded)


def test_import_records_the_contract_it_needs(real_folders):
    mset = MaterialSet.read(real_folders / "alu")
    assert (mset.color_model, mset.grid.beta_spacing, mset.grid.beta_interpolation,
            mset.output_transfer, mset.azimuth_sign) == (
        "btfbase_ycbcr", "sine_nodes", "hermite", "srgb", 1)
    assert mset.info["btfbase"]["quantized_bytes"] == 80460  # its quantreport's figure
    assert mset.materials["alu"].rgb_scale == pytest.approx(1 / 255)


def test_converted_file_decodes_bit_identically_to_the_folder(tmp_path):
    from mlvq.cli import main
    folder = write_folder(tmp_path / "db", hdr=2.5, materials=(("a", 1, 2, 6, 5),))
    assert main(["convert", str(folder), "-o", str(tmp_path / "out.mlvq")]) == 0
    direct, converted = MaterialSet.read(folder), MaterialSet.read(tmp_path / "out.mlvq")
    coords = coords_of(*random_rows(500, 6, 5), 6, 5)
    for quality in ("standard", "full"):
        a = ReferenceEvaluator(direct).evaluate("a", coords, quality)
        b = ReferenceEvaluator(converted).evaluate("a", coords, quality)
        assert np.array_equal(a, b)


def test_info_prints_btfbase_own_size_beside_the_file(tmp_path, capsys):
    from mlvq.cli import main
    folder = write_folder(tmp_path / "db")
    (folder / "quantreport.txt").write_text(
        "The size data compressed quantized = 12345  ratio = 99.000\n")
    assert main(["info", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "sine_nodes spacing, hermite luminance, srgb output" in out
    assert "BTFbase's quantized database 12,345 bytes (its quantreport.txt); this as .mlvq" in out


def test_eval_reads_a_folder(tmp_path):
    from mlvq.cli import main
    folder = write_folder(tmp_path / "db")
    coords = coords_of(*random_rows(50, 8, 6), 8, 6).astype(np.float32)
    np.save(tmp_path / "in.npy", coords)
    assert main(["eval", str(folder), "--material", "mat", "--coords", str(tmp_path / "in.npy"),
                 "--out", str(tmp_path / "out.npy"), "--backend", "numpy"]) == 0
    want = ReferenceEvaluator(MaterialSet.read(folder)).evaluate("mat", coords)
    assert np.allclose(np.load(tmp_path / "out.npy"), want, rtol=1e-6)


def test_bench_scene_takes_a_folder_by_its_name(tmp_path):
    from mlvq.bench.scene import load_material
    folder = write_folder(tmp_path / "weave")
    label, mset, path, material = load_material(str(folder), tmp_path)
    assert (label, path, material) == ("weave", folder, "mat")
    assert mset.grid.beta_interpolation == "hermite"


def test_a_folder_over_the_memory_budget_is_refused(tmp_path):
    from mlvq.materialset import ArchiveLimitError, ArchiveLimits
    folder = write_folder(tmp_path / "db")
    with pytest.raises(ArchiveLimitError) as info:
        MaterialSet.read(folder, ArchiveLimits(max_bytes=1000))
    assert info.value.limit == "max_bytes"


def test_negated_azimuths_agree_between_layouts(tmp_path):
    """azimuth_sign -1 (codeBtf) negates phi_i, phi_v in angles and w.y in vectors alike."""
    from mlvq.testing import to_vectors
    mset = MaterialSet.read(write_folder(tmp_path / "db", code_btf=True))
    assert mset.azimuth_sign == -1
    coords = coords_of(*random_rows(2000, 8, 6), 8, 6)
    ref = ReferenceEvaluator(mset)
    # the vectors are float32 (to_vectors): agreement to their rounding, not to the last bit
    assert rel_rmse(ref.evaluate("mat", to_vectors(coords), layout="vectors"),
                    ref.evaluate("mat", coords)) < 1e-5


def test_render_shows_a_folder_on_the_papers_sphere(tmp_path, capsys):
    """A folder without a scene file: one sphere under the one light beside the camera (the
    default scene, for a .mlvq of the default kind, has two lights)."""
    from mlvq.cli import main
    folder = write_folder(tmp_path / "db")
    assert main(["render", "--local", str(folder), "--backend", "numpy", "--width", "64",
                 "--height", "48", "-o", str(tmp_path / "ball.png")]) == 0
    assert "64x48, 1 light(s)" in capsys.readouterr().err


def test_scale_floors_applied_at_load(tmp_path):
    """The original floors PDF3D scales at 1e-6 and PDF2D luminance scales at 1e-12 on load."""
    mset = MaterialSet.read(write_folder(tmp_path / "db"))
    assert mset.p3_scale[0, 0] == np.float32(1e-6) and mset.p2_scale[0, 0] == np.float32(1e-12)


def test_hermite_and_linear_beta_differ(tmp_path):
    """The Hermite luminance is what the decode uses: linear P1 rows miss the oracle."""
    from dataclasses import replace
    folder = write_folder(tmp_path / "db")
    mset = MaterialSet.read(folder)
    linear = replace(mset, grid=replace(mset.grid, beta_interpolation="linear"))
    oracle = Btfbase(folder)
    rows = random_rows(3000, 8, 6)
    want = oracle_linear(oracle, *rows)
    coords = coords_of(*rows, 8, 6)
    assert rel_rmse(ReferenceEvaluator(mset).evaluate("mat", coords), want) < 1e-6
    assert rel_rmse(ReferenceEvaluator(linear).evaluate("mat", coords), want) > 1e-4


def test_studio_swing_black_and_white():
    """BT.601 studio swing: Y' 16 is black and 235 white on 0..255, chroma neutral at 128."""
    from mlvq.kernels.colour import from_rgb, to_rgb
    y = np.array([16.0, 235.0])
    rgb = to_rgb("btfbase_ycbcr", y, np.full(2, 128.0), np.full(2, 128.0))
    np.testing.assert_allclose(rgb, [[0, 0, 0], [255, 255, 255]], atol=0.01)
    unit = to_rgb("btfbase_ycbcr_unit", y / 256, np.full(2, 0.5), np.full(2, 0.5))
    np.testing.assert_allclose(unit, rgb / 256, atol=1e-4)
    with pytest.raises(ValueError, match="read from BTFbase folders only"):
        from_rgb("btfbase_ycbcr", rgb)


@pytest.mark.parametrize("options", [{}, {"hdr": 3.5}, {"code_btf": True, "hdr": 2.0},
                                     {"cos_beta": False, "code_btf": True}],
                         ids=["ldr", "hdr", "codebtf-hdr", "codebtf-uniform"])
def test_kernel_matches_reference_on_every_preset_and_layout(tmp_path, options, device):
    """The contract's new parts (sine_nodes, Hermite, the BTFbase models, the sRGB output, the
    azimuth sign) hold between the backends on hard inputs too, angles and vectors."""
    from conftest import assert_matches_reference
    from mlvq.kernels.opencl import OpenCLEvaluator
    from mlvq.kernels.presets import PRESETS
    from mlvq.testing import hard_coords, random_coords, to_vectors
    mset = MaterialSet.read(write_folder(tmp_path / "db", **options))
    kernel, reference = OpenCLEvaluator(mset, device), ReferenceEvaluator(mset)
    batches = {"random": random_coords(2000, seed=4), **hard_coords(mset.grid, 6, 8, n=100)}
    for label, coords in batches.items():
        for preset in PRESETS:
            for layout, rows in (("angles", coords), ("vectors", to_vectors(coords))):
                assert_matches_reference(kernel.evaluate("mat", rows, preset, layout),
                                         reference.evaluate("mat", rows, preset, layout),
                                         f"{label} {preset} {layout}")


# -- malformed folders ------------------------------------------------------------------------

def _edit_line(path: Path, line: int, new: str) -> None:
    lines = path.read_text().split("\n")
    lines[line - 1] = new
    path.write_text("\n".join(lines))


def _refused(folder: Path) -> str:
    with pytest.raises(MLVQFormatError) as info:
        MaterialSet.read(folder)
    return str(info.value)


def test_missing_table_is_named(tmp_path):
    folder = write_folder(tmp_path / "db")
    (folder / "all_PDF3Dscale.txt").unlink()
    assert _refused(folder) == "all_PDF3Dscale.txt: missing from the BTFbase folder"


def test_truncated_table_names_the_file_and_line(tmp_path):
    folder = write_folder(tmp_path / "db")
    path = folder / "all_PDF1Dslice.txt"
    path.write_text("\n".join(path.read_text().split("\n")[:-2]) + "\n")  # drop the last row
    assert _refused(folder) == ("all_PDF1Dslice.txt line 9: the header declares 9 rows, the file "
                                "has 8 (truncated?)")


def test_row_of_the_wrong_length_names_its_line(tmp_path):
    folder = write_folder(tmp_path / "db")
    _edit_line(folder / "all_PDF4Dscale.txt", 3, "1.0 1.0")
    assert _refused(folder) == "all_PDF4Dscale.txt line 3: holds 2 values, the header declares 6"


def test_bad_value_names_its_line(tmp_path):
    folder = write_folder(tmp_path / "db")
    path = folder / "all_PDF3Dslices.txt"
    lines = path.read_text().split("\n")
    lines[4] = "x" + lines[4][1:]
    path.write_text("\n".join(lines))
    assert _refused(folder).startswith("all_PDF3Dslices.txt line 5: 'x")


@pytest.mark.parametrize("token, message", [
    ("99999999999999999999", "'99999999999999999999' is not an integer (below 2^62)"),
    ("1.5", "'1.5' is not an integer"), ("nan", "'nan' is not an integer")])
def test_index_that_is_not_an_integer_names_its_line(tmp_path, token, message):
    folder = write_folder(tmp_path / "db")
    path = folder / "all_indexAB.txt"
    lines = path.read_text().split("\n")
    lines[2] = token + lines[2][1:]
    path.write_text("\n".join(lines))
    assert _refused(folder).startswith(f"all_indexAB.txt line 3: {message}")


def test_header_disagreeing_with_its_rows(tmp_path):
    folder = write_folder(tmp_path / "db")
    path = folder / "all_PDF4Dslices.txt"
    head, rest = path.read_text().split("\n", 1)
    nr, nc, lo, hi = head.split()
    path.write_text(f"{nr} {int(nc) + 1} {lo} {hi}\n{rest}")
    assert _refused(folder) == (f"all_PDF4Dslices.txt line 2: holds {nc} values, the header "
                                f"declares {int(nc) + 1}")
    path.write_text(f"{nr} {nc} {lo} {int(hi) + 1}\n{rest}")
    assert "header gives min/max" in _refused(folder)


def _set_value(path: Path, line: int, column: int, value: int) -> None:
    """One value of an integer table set, its header's min and max kept true to the rows."""
    lines = path.read_text().split("\n")
    values = lines[line - 1].split()
    values[column - 1] = str(value)
    lines[line - 1] = " ".join(values)
    data = [int(v) for ln in lines[1:] for v in ln.split()]
    nr, nc = lines[0].split()[:2]
    lines[0] = f"{nr} {nc} {min(data)} {max(data)}"
    path.write_text("\n".join(lines))


def test_index_out_of_range_names_file_line_and_target(tmp_path):
    folder = write_folder(tmp_path / "db")
    _set_value(folder / "all_PDF3Dslices.txt", 4, 2, 10)  # NM = 10 rows of all_PDF2Dindices.txt
    assert _refused(folder) == ("all_PDF3Dslices.txt line 4: index 10 in column 2 is out of range "
                                "for all_PDF2Dindices.txt (10 rows)")


def test_texel_never_compressed_is_refused(tmp_path):
    folder = write_folder(tmp_path / "db")
    _set_value(folder / "mat_PDF6Dslices.txt", 3, 1, 0)
    assert _refused(folder).startswith("mat_PDF6Dslices.txt line 3: index 0 in column 1 is out "
                                       "of range")
    assert "never compressed" in _refused(folder)


@pytest.mark.parametrize("options, message", [
    ({"n_beta": 6}, "all_materialInfo.txt line 11: the beta count 6 must be odd"),
    ({"n_alpha": 4}, "all_materialInfo.txt line 11: the alpha count 4 must be odd"),
    ({"view34": 1}, "all_materialInfo.txt: uses the 34D view representation"),
])
def test_unsupported_folders_are_refused(tmp_path, options, message):
    assert _refused(write_folder(tmp_path / "db", **options)).startswith(message)


def test_separate_database_index_names_its_own_table(tmp_path):
    folder = write_folder(tmp_path / "db", shared=0, materials=(("a", 0, 0, 4, 4), ("b", 0, 0, 4, 4)))
    _set_value(folder / "b_PDF2Dindices.txt", 6, 2, 4)  # b_PDF2Dcolours.txt has 4 rows
    assert _refused(folder) == ("b_PDF2Dindices.txt line 6: index 4 in column 2 is out of range "
                                "for b_PDF2Dcolours.txt (4 rows)")


@pytest.mark.parametrize("text, message", [
    ("2 2\n0 0\n1 1\n2 2\n", "tile_map.txt line 5: the header declares 2 x 2 = 4 entries, "
     "the file has 3"),
    ("2 1\n0 0\n1 x\n", "tile_map.txt line 3: 'x' is not an integer"),
    ("0 3\n", "tile_map.txt line 1: tile map size 0 x 3 must be positive"),
])
def test_malformed_tile_map_names_its_line(tmp_path, text, message):
    folder = write_folder(tmp_path / "db")
    (folder / "tile_map.txt").write_text(text)
    assert _refused(folder).startswith(message)


def test_mixed_hdr_and_ldr_is_refused(tmp_path):
    folder = write_folder(tmp_path / "db", materials=(("a", 0, 0, 4, 4), ("b", 0, 0, 4, 4)))
    _edit_line(folder / "b_materialInfo.txt", 1,
               "b ./indata/b/ ./out/b/ ./tmp/b/ 0 0 4 4 3.000000")
    assert _refused(folder).startswith("all_materialInfo.txt: mixes HDR and LDR materials")


def test_material_info_disagreeing_with_its_p6(tmp_path):
    folder = write_folder(tmp_path / "db")
    _edit_line(folder / "mat_materialInfo.txt", 1,
               "mat ./indata/mat/ ./out/mat/ ./tmp/mat/ 0 0 7 6 0.000000")
    assert _refused(folder) == ("mat_PDF6Dslices.txt line 1: holds 8 x 6 texels; "
                                "mat_materialInfo.txt declares 7 x 6")


def test_a_broken_folder_is_never_served(tmp_path):
    from mlvq.service.config import ServiceConfig
    from mlvq.service.core import Core, StartupError
    good = write_folder(tmp_path / "good")
    bad = write_folder(tmp_path / "bad", seed=3)
    (bad / "all_indexAB.txt").write_text("5 7 0 1\n0 0 0\n")
    core = Core(ServiceConfig(materials=[str(good), str(bad)], backend="numpy"))
    core.load_materials()
    assert [s.name for s in core.registry.sets()] == ["good"]
    core = Core(ServiceConfig(materials=[str(bad)], backend="numpy"))
    with pytest.raises(StartupError):
        core.load_materials()
    assert not core.registry.sets()


@pytest.mark.slow
def test_serve_a_folder_end_to_end(tmp_path):
    """`mlvq serve --material FOLDER` as a process: its answers are the reference's."""
    import httpx
    from test_service_process import start, stop
    folder = write_folder(tmp_path / "weave", hdr=2.5)
    proc, port, _ = start(["--material", str(folder), "--backend", "numpy"])
    try:
        coords = coords_of(*random_rows(300, 8, 6), 8, 6).astype(np.float32)
        r = httpx.post(f"http://127.0.0.1:{port}/evaluate?material=mat", content=coords.tobytes(),
                       timeout=30)
        assert r.status_code == 200, r.text
        got = np.frombuffer(r.content, np.float32).reshape(-1, 3)
        want = ReferenceEvaluator(MaterialSet.read(folder), np.float32).evaluate("mat", coords)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    finally:
        stop(proc)


def test_a_real_256_material_converts(real_folders, tmp_path):
    """The 256^2 fabric converts whole (its time is measured in docs/benchmarks.md, not here)."""
    from mlvq.cli import main
    folder = tmp_path / "proposte"
    shutil.copytree(real_folders / "proposte", folder)
    assert main(["convert", str(folder), "-o", str(tmp_path / "p.mlvq")]) == 0
    assert MaterialSet.read(tmp_path / "p.mlvq").materials["proposte"].width == 256

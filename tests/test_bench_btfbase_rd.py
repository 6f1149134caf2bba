"""`mlvq bench rd --btfbase FOLDER`: the folder decoded in a texel window into 8-bit images, the
reference at unseen random pairs, BTFbase's own sizes, the table and its target line; on folders
tests/test_btfbase.py writes in the format, at a few directions (the Bonn 81 x 81 set is for the
benchmark run itself)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mlvq.bench import btfbase_rd
from mlvq.btfbase import read_folder, read_quantreport
from mlvq.cli import main
from mlvq.encoder.btf import product_sampling, ring_directions
from mlvq.encoder.colourspace import linear_to_srgb8
from mlvq.encoder.compress import DEFAULT_GRID, DEFAULT_QUALITY
from mlvq.errors import InvalidInput
from mlvq.kernels.reference import ReferenceEvaluator
from mlvq.materialset import Grid, Material
from test_btfbase import write_folder

SMALL = product_sampling(ring_directions(((0, 1), (30, 6), (60, 8))),
                         ring_directions(((0, 1), (30, 4), (60, 6))))     # 165 pairs
REPORT = ("The size data uncompressed = 80621568 compressed = 201649  ratio = 399.811\n"
          "The size data compressed quantized = 80460  ratio = 1002.008\n")
WINDOW = (2, 1, 4, 4)   # rows 2-5, columns 1-4 of an 8 x 6 material


@pytest.fixture
def folder(tmp_path) -> Path:
    out = write_folder(tmp_path / "db")                     # one material "mat", 8 rows x 6 columns
    (out / "quantreport.txt").write_text(REPORT)
    return out


def _by_hand(mset, r, c, light, view) -> np.ndarray:
    """The folder's 8-bit answer at texel (row r, column c) of the whole material."""
    mat = mset.material("mat")
    coords = np.array([[(c + 0.5) / mat.width, (r + 0.5) / mat.height, *light, *view]], np.float32)
    rgb = ReferenceEvaluator(mset, np.float32).evaluate("mat", coords)
    return linear_to_srgb8(np.clip(rgb, 0, 1))[0]


def test_the_window_is_the_folder_at_its_texels(folder):
    mset = read_folder(folder)
    light, view = SMALL
    btf = btfbase_rd.decode_btf(ReferenceEvaluator(mset, np.float32), mset, "mat", WINDOW,
                                light, view)
    assert btf.raw.shape == (len(light), 4, 4, 3) and btf.raw.dtype == np.uint8 and not btf.hdr
    for d, r, c in ((0, 0, 0), (40, 3, 1), (164, 1, 3)):
        np.testing.assert_array_equal(btf.raw[d, r, c],
                                      _by_hand(mset, 2 + r, 1 + c, light[d], view[d]))


def test_unseen_pairs_compare_the_window_with_the_folder(folder):
    """A file that is exactly the folder's window is the unseen-pair reference up to 8-bit rounding
    and clipping (the random tables go above 1, where the 8-bit reference clips); the window one
    texel over is not."""
    mset = read_folder(folder)
    held = btfbase_rd.Unseen(ReferenceEvaluator(mset, np.float32), mset, "mat", WINDOW,
                              np.radians(60), pairs=50)
    mat = mset.material("mat")

    def window_file(row: int, col: int):
        cut = (slice(row, row + 4), slice(col, col + 4))
        return replace(mset, materials={"mat": Material("mat", mat.p6_index[cut],
                                                        mat.p6_scale[cut], mat.rgb_scale)})

    exact, shifted = (held.errors(window_file(*at), "mat")["psnr_db"] for at in ((2, 1), (2, 2)))
    assert exact > 30 and shifted < 20


def test_grids_by_name_or_counts(folder):
    mset = read_folder(folder)
    assert btfbase_rd.grid_from("default", mset) == DEFAULT_GRID
    assert btfbase_rd.grid_from("folder", mset) == Grid(6, 4, 5, 7, beta_spacing="sine")
    assert btfbase_rd.grid_from("16,7,11,11,sine", mset) == Grid(16, 7, 11, 11, beta_spacing="sine")
    assert btfbase_rd.grid_from("8,5,9,9", mset) == Grid(8, 5, 9, 9)


def test_quantreport_sizes_are_read(folder, tmp_path):
    assert read_quantreport(folder) == {"raw_bytes": 80621568, "bytes": 201649,
                                        "quantized_bytes": 80460}
    assert read_quantreport(tmp_path) is None


def test_an_hdr_folder_is_refused(tmp_path):
    folder = write_folder(tmp_path / "hdr", hdr=2.0)
    with pytest.raises(InvalidInput, match="is HDR; this benchmark decodes LDR folders"):
        btfbase_rd.run(folder, backend="numpy", directions=SMALL)


@pytest.mark.slow
def test_the_table_has_both_grids_and_says_how_far_the_target_is(folder, capsys):
    result = btfbase_rd.run(folder, backend="numpy", directions=SMALL, samples=20_000, pairs=50)
    out = capsys.readouterr().out
    grids = [r["grid"] for r in result["rows"]]
    assert grids == ["12,7,11,11 angle", "6,4,5,7 sine"]   # the default and the folder's own
    assert all(r["quality"] == DEFAULT_QUALITY and r["ratio"] == result["source_bytes"] / r["bytes"]
               and np.isfinite(r["measured"]["psnr_db"]) and r["unseen"]["pairs"] == 50
               for r in result["rows"])
    assert result["source_bytes"] == 165 * 8 * 6 * 3
    assert "its file 201649 bytes" in out   # the whole material: BTFbase's sizes are printed
    target = result["default_target"]
    assert target["target"] == {"psnr_db": 38.0, "unseen_psnr_db": 33.0, "bytes": 201649}
    assert target["miss"]["psnr_db"] == pytest.approx(max(0, 38 - target["psnr_db"]))
    assert ("not met" if not target["met"] else ": met") in out.splitlines()[-1]


@pytest.mark.slow
def test_a_window_prints_no_whole_material_size(folder, capsys):
    result = btfbase_rd.run(folder, texels=4, offset=(2, 1), backend="numpy", directions=SMALL,
                            samples=5_000, pairs=20, grids=[DEFAULT_GRID])
    assert result["btfbase"] is None and result["window"] == dict(zip(
        ("row", "col", "height", "width"), WINDOW))
    assert "bytes" not in result["default_target"]["miss"]
    assert "BTFbase's own sizes" not in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["--texels", "7"], "the 7x7 window at row 0, column 0 does not fit material 'mat' (6x8"),
    (["--texels", "4", "--offset", "5,0"], "the 4x4 window at row 5, column 0 does not fit"),
    (["--texels", "0"], "--texels must be at least 1, got 0"),
    (["--offset", "1"], "--offset wants ROW,COL (two integers), got '1'"),
    (["--material", "nope"], "nope"),
    (["--plot", "x.png"], "--plot and --sizes are for synthetic materials"),
    (["--grid", "12,7,11"], "--grid wants four integers n_phi,n_theta,n_alpha,n_beta, got '12,7,11'"),
    (["--grid", "16,7,11,11,cos"], "--grid wants four integers"),
    (["--grid", "1,1,11,11"], "--grid 1,1,11,11: n_phi >= 1 and the others >= 2"),
    (["--quality", "1.5"], "--quality must be in [0, 1], got 1.5"),
])
def test_bad_windows_are_one_line_errors(folder, capsys, args, message):
    assert main(["bench", "rd", "--btfbase", str(folder), "--backend", "numpy", *args]) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_window_options_without_a_folder_are_refused(capsys):
    assert main(["bench", "rd", "--texels", "8"]) == 1
    assert "--grid, --texels, --offset and --material go with --btfbase FOLDER" in \
        capsys.readouterr().err

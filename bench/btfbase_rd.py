"""Rate-distortion of the compressor on a real material: a BTFbase folder (mlvq/btfbase.py)
decoded at the Bonn 81 x 81 directions into 8-bit sRGB images, which is the measurement as
BTFbase reconstructs it, and compressed again.

For each grid (the encoder's default, and the folder's own counts with its beta spacing) and
quality: the file's bytes, the ratio against the 8-bit raw size, PSNR and CIEDE2000 at the
measured directions (against the 8-bit images) and at random direction pairs the encoder never
saw (against the folder decoded there, quantized to 8 bits like the images), and the compress
time. When the texel window is the whole material, BTFbase's own sizes (its quantreport.txt)
are printed beside them.

The targets at the default quality on real materials: >= 38 dB measured and >= 33 dB at unseen
pairs, and, for the whole material, a file no larger than BTFbase's own (unquantized) file.

    mlvq bench rd --btfbase FOLDER [--texels N] [--offset ROW,COL] [--material NAME]
                  [--grid default|folder|N,N,N,N[,sine] ...] [--quality Q ...] [--json F]
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mlvq.btfbase import read_folder, read_quantreport
from mlvq.encoder.btf import BTF, product_sampling, ring_directions
from mlvq.encoder.cli import parse_grid
from mlvq.encoder.colourspace import linear_to_srgb8, srgb8_to_linear
from mlvq.encoder.compress import DEFAULT_GRID, DEFAULT_QUALITY, Settings, Thresholds, \
    compress_btfs
from mlvq.encoder.metrics import UNSEEN_PAIRS, UNSEEN_ROWS, errors, material_errors, \
    random_pairs, texel_coords
from mlvq.errors import InvalidInput
from mlvq.kernels import make_evaluator
from mlvq.kernels.reference import ReferenceEvaluator
from mlvq.materialset import Grid, MaterialSet
from mlvq.ratio import compression_ratio, file_bytes

TARGET = (38.0, 33.0)   # measured dB, unseen-pair dB at the default quality on real materials
SAMPLES = 200_000       # error samples at the measured directions
DECODE_ROWS = 1 << 20   # rows decoded at a time


def parse_offset(text: str) -> tuple[int, int]:
    try:
        row, col = (int(v) for v in text.split(","))
    except ValueError:
        raise InvalidInput(f"--offset wants ROW,COL (two integers), got {text!r}") from None
    return row, col


def window(mset: MaterialSet, material: str, texels: int | None,
           offset: tuple[int, int]) -> tuple[int, int, int, int]:
    """(row, col, height, width) of the texel window, checked against the material."""
    mat = mset.material(material)
    row, col = offset
    height, width = (mat.height, mat.width) if texels is None else (texels, texels)
    if height < 1 or width < 1:
        raise InvalidInput(f"--texels must be at least 1, got {texels}")
    if row < 0 or col < 0 or row + height > mat.height or col + width > mat.width:
        raise InvalidInput(f"the {width}x{height} window at row {row}, column {col} does not fit "
                           f"material {material!r} ({mat.width}x{mat.height} texels)")
    return row, col, height, width


def _decode(ev: ReferenceEvaluator, material: str, coords: np.ndarray) -> np.ndarray:
    """8-bit sRGB codes of the decode at `coords`: what an 8-bit image of it holds."""
    return linear_to_srgb8(np.clip(ev.evaluate(material, coords), 0.0, 1.0))


def decode_btf(ev, mset: MaterialSet, material: str, win: tuple[int, int, int, int],
               light: np.ndarray, view: np.ndarray) -> BTF:
    """The window of `material` decoded by `ev` (an evaluator of `mset`) at every (light, view)
    pair: an 8-bit BTF."""
    row, col, height, width = win
    mat = mset.material(material)
    rows, cols = np.divmod(np.arange(height * width), width)
    images = np.empty((len(light), height, width, 3), np.uint8)
    per = max(1, DECODE_ROWS // (height * width))   # directions decoded at a time
    for d0 in range(0, len(light), per):
        d = np.arange(d0, min(d0 + per, len(light))).repeat(height * width)
        t = np.tile(np.arange(height * width), len(d) // (height * width))
        coords = texel_coords(col + cols[t], row + rows[t], mat.width, mat.height, light[d],
                              view[d])
        images[d0:d0 + per] = _decode(ev, material, coords).reshape(-1, height, width, 3)
    return BTF(images, light, view, hdr=False, name=material,
               info={"source": f"BTFbase {material} texels {width}x{height} at ({row}, {col})"})


class Unseen:
    """Random (pair, texel) rows of the window within the measured cap, and the folder decoded
    there as 8-bit codes: the reference every file of the window is compared with."""

    def __init__(self, ev, mset: MaterialSet, material: str, win: tuple[int, int, int, int],
                 max_theta: float, pairs: int = UNSEEN_PAIRS, seed: int = 1):
        row, col, self.height, self.width = win
        mat = mset.material(material)
        self.light, self.view = random_pairs(pairs, max_theta, seed)
        n = min(pairs * self.height * self.width, UNSEEN_ROWS)
        flat = np.random.default_rng(seed).choice(pairs * self.height * self.width, n,
                                                  replace=False)
        self.pair, t = np.divmod(flat, self.height * self.width)
        self.row, self.col = np.divmod(t, self.width)
        coords = texel_coords(col + self.col, row + self.row, mat.width, mat.height,
                              self.light[self.pair], self.view[self.pair])
        self.reference = srgb8_to_linear(_decode(ev, material, coords))

    def errors(self, compressed: MaterialSet, material: str) -> dict:
        coords = texel_coords(self.col, self.row, self.width, self.height,
                              self.light[self.pair], self.view[self.pair])
        decoded = ReferenceEvaluator(compressed, np.float32).evaluate(material, coords)
        out = errors(self.reference, decoded, hdr=False)
        out.update(samples=int(len(self.pair)), pairs=int(len(self.light)))
        return out


def folder_grid(mset: MaterialSet) -> Grid:
    """The folder's own counts, with the encoder's form of its beta spacing (the `sine` samples
    of BTFbase's cos-beta quantization)."""
    g = mset.grid
    return Grid(n_phi=g.n_phi, n_theta=g.n_theta, n_alpha=g.n_alpha, n_beta=g.n_beta,
                beta_spacing="angle" if g.beta_spacing == "angle" else "sine")


def grid_from(text: str, mset: MaterialSet) -> Grid:
    """A `--grid` value: 'default', 'folder' (its own counts and spacing) or
    n_phi,n_theta,n_alpha,n_beta[,angle|sine]."""
    if text in ("default", "folder"):
        return DEFAULT_GRID if text == "default" else folder_grid(mset)
    counts, _, spacing = text.rpartition(",")
    if spacing in ("angle", "sine"):
        return parse_grid(counts, spacing)
    return parse_grid(text)


def grid_label(g: Grid) -> str:
    return f"{g.n_phi},{g.n_theta},{g.n_alpha},{g.n_beta} {g.beta_spacing}"


def _print_row(row: dict) -> None:
    m, h = row["measured"], row["unseen"]
    print(f"{row['grid']:<16} {row['quality']:>4g} {row['bytes']:>9} {'1:%.0f' % row['ratio']:>7} "
          f"{m['psnr_db']:>6.2f} {m['delta_e2000_mean']:>5.2f} {h['psnr_db']:>6.2f} "
          f"{h['delta_e2000_mean']:>5.2f} {row['seconds']:>7.1f}", flush=True)


def target_check(rows: list[dict], own_bytes: int | None) -> dict | None:
    """The default grid at the default quality against TARGET (and BTFbase's own size, when
    known): met or not, and by how much each part misses."""
    point = next((r for r in rows if r["grid"] == grid_label(DEFAULT_GRID)
                  and r["quality"] == DEFAULT_QUALITY), None)
    if point is None:
        return None
    db, held_db = TARGET
    miss = {"psnr_db": max(0.0, db - point["measured"]["psnr_db"]),
            "unseen_psnr_db": max(0.0, held_db - point["unseen"]["psnr_db"])}
    if own_bytes is not None:
        miss["bytes"] = max(0, point["bytes"] - own_bytes)
    return {"psnr_db": point["measured"]["psnr_db"], "unseen_psnr_db": point["unseen"]["psnr_db"],
            "bytes": point["bytes"], "target": {"psnr_db": db, "unseen_psnr_db": held_db,
                                                "bytes": own_bytes},
            "miss": miss, "met": not any(miss.values())}


def _print_target(t: dict) -> None:
    want, miss = t["target"], t["miss"]
    parts = [f"{t['psnr_db']:.2f} dB measured (target >= {want['psnr_db']:g}, "
             + (f"misses by {miss['psnr_db']:.2f} dB)" if miss["psnr_db"] else "met)"),
             f"{t['unseen_psnr_db']:.2f} dB at unseen pairs (target >= {want['unseen_psnr_db']:g}, "
             + (f"misses by {miss['unseen_psnr_db']:.2f} dB)" if miss["unseen_psnr_db"]
                else "met)")]
    if want["bytes"] is not None:
        parts.append(f"{t['bytes']} bytes (target <= BTFbase's {want['bytes']}, "
                     + (f"{miss['bytes']} over)" if miss["bytes"] else "met)"))
    print(f"default grid, quality {DEFAULT_QUALITY:g}: " + "; ".join(parts) + ": "
          + ("met" if t["met"] else "not met"), flush=True)


def run(folder: Path, texels: int | None = None, offset: tuple[int, int] = (0, 0),
        material: str | None = None, qualities=(DEFAULT_QUALITY,),
        grids: list[Grid | str] | None = None,
        samples: int = SAMPLES, pairs: int = UNSEEN_PAIRS, backend: str = "opencl",
        directions: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """The table for the window of `material` (default: the folder's first), decoded at
    `directions` ((light, view) pairs; default the Bonn 81 x 81)."""
    t0 = time.perf_counter()
    mset = read_folder(folder)
    material = material or next(iter(mset.materials))
    if mset.color_model.startswith("btfbase_logluv"):
        raise InvalidInput(f"{folder}: material {material!r} is HDR; this benchmark decodes LDR "
                           "folders into 8-bit images")
    win = window(mset, material, texels, offset)
    bad = [q for q in qualities if not 0 <= q <= 1]
    if bad:
        raise InvalidInput(f"--quality must be in [0, 1], got {bad[0]:g}")
    grids = [g if isinstance(g, Grid) else grid_from(g, mset)
             for g in grids or ("default", "folder")]
    mat = mset.material(material)
    whole = win[2:] == (mat.height, mat.width)
    light, view = directions or product_sampling(ring_directions(), ring_directions())
    # the float32 decode either way: the OpenCL kernel, or the reference at the device's precision
    ev = ReferenceEvaluator(mset, np.float32) if backend == "numpy" else make_evaluator(mset, backend)
    btf = decode_btf(ev, mset, material, win, light, view)
    held = Unseen(ev, mset, material, win, float(max(light[:, 0].max(), view[:, 0].max())), pairs)
    decode_seconds = time.perf_counter() - t0
    report = read_quantreport(folder) if whole else None
    print(f"rate-distortion: BTFbase {material} ({folder}), texels {win[3]}x{win[2]} at row "
          f"{win[0]}, column {win[1]}, decoded at {btf.n_directions} directions into 8-bit "
          f"images ({btf.source_bytes()} bytes raw) by the {backend} decode in {decode_seconds:.0f} s; "
          f"{held.reference.shape[0]} unseen-pair rows at {len(held.light)} random pairs")
    if report:
        print("BTFbase's own sizes (its quantreport.txt): " + "; ".join(
            f"{what} {report[key]} bytes (1:{btf.source_bytes() / report[key]:.0f})"
            for key, what in (("bytes", "its file"), ("quantized_bytes", "with 8-bit tables"))
            if key in report))
    print(f"{'grid':<16} {'q':>4} {'bytes':>9} {'ratio':>7} {'PSNR':>6} {'dE00':>5} {'uPSNR':>6} "
          f"{'udE00':>5} {'sec':>7}", flush=True)
    rows = []
    for grid in grids:
        for q in qualities:
            t1 = time.perf_counter()
            settings = Settings(grid=grid, thresholds=Thresholds.from_quality(q, "ycbcr"),
                                max_bytes=btf.source_bytes())
            out = compress_btfs({material: btf}, settings)
            seconds = time.perf_counter() - t1
            nbytes = file_bytes(out)
            rows.append({"grid": grid_label(grid), "quality": q, "bytes": nbytes,
                         "ratio": compression_ratio(btf.source_bytes(), nbytes),
                         "measured": material_errors(out, material, btf, samples),
                         "unseen": held.errors(out, material), "seconds": seconds})
            _print_row(rows[-1])
    target = target_check(rows, (report or {}).get("bytes"))
    if target:
        _print_target(target)
    return {"folder": str(folder), "material": material, "window": dict(zip(
        ("row", "col", "height", "width"), win)), "source_bytes": btf.source_bytes(),
        "decode_seconds": decode_seconds, "btfbase": report, "rows": rows,
        "default_target": target}

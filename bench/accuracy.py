"""`mlvq bench accuracy`: run time against error, and numerical stability on hard inputs.

Table 1, for each quality preset on a real material (the embedded default unless `--material`):
the kernel's rate, its float32 error against the float64 reference of the same preset (what the
device's arithmetic costs), and the preset's error against the float64 `full` decode (what the
preset's shortcuts cost) and against the float64 `standard` decode (the papers' decode; for
`half`, what float16 storage costs). Errors are relative RMSE (over the batch's RMS value) and the largest
row error over the batch's largest value.

Table 2, stress test: for every hard input class of `mlvq.testing.hard_coords` (poles, grazing,
wrap-around, texel edges, huge u/v and phi, ...), the kernel's float32 error against the
float64 reference of the same preset, for every preset and both layouts: relative RMSE, the
largest and the 99th-percentile row error, and the rows whose validity (NaN or not) or
finiteness differs from the reference's.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Callable

import numpy as np

from mlvq.bench.report import Column, Table, write_json
from mlvq.cli import add_command
from mlvq.kernels import PRESETS, ReferenceEvaluator
from mlvq.kernels.opencl import Device, OpenCLEvaluator
from mlvq.materialset import MaterialSet, default_material_path
from mlvq.testing import frame_coords, hard_coords, random_coords, to_vectors

HARD_ROWS = 2000  # rows per hard class


def errors(got: np.ndarray, want: np.ndarray) -> dict[str, float]:
    ok = np.isfinite(want).all(axis=1)
    g, w = got[ok].astype(np.float64), want[ok]
    rms = np.sqrt(np.mean(w ** 2)) if w.size else 0.0
    diff = g - w
    return {"rel_rmse": float(np.sqrt(np.mean(diff ** 2)) / rms) if rms > 0 else 0.0,
            "max_row_over_max": float(np.abs(diff).max() / np.abs(w).max()) if w.size and np.abs(w).max() > 0 else 0.0}


def stability_errors(got: np.ndarray, want: np.ndarray) -> dict[str, float | int]:
    """`errors` plus what a hard input can break beyond accuracy: the 99th percentile of the
    row errors (over the largest value), and rows whose validity differs (NaN in one answer
    and not the other) or that come back non-finite where the reference is finite."""
    ok = np.isfinite(want).all(axis=1)
    top = np.abs(want[ok]).max() if ok.any() else 0.0
    row = np.abs(got[ok].astype(np.float64) - want[ok]).max(axis=1) if ok.any() else np.zeros(0)
    return {**errors(got, want), "rows": int(len(want)), "valid_rows": int(ok.sum()),
            "p99_row_over_max": float(np.percentile(row, 99) / top) if row.size and top > 0 else 0.0,
            "validity_mismatch": int((np.isnan(got).any(axis=1) != np.isnan(want).any(axis=1)).sum()),
            "nonfinite_where_finite": int((~np.isfinite(got[ok])).any(axis=1).sum())}


def _e(key: str, stat: str, spec: str) -> Callable[[dict], str]:
    return lambda r: format(r[key][stat], spec)


# Table 1, one row per (pattern, material, preset)
SPEED_COLUMNS = (
    Column("pattern", "pattern", "<7"), Column("material", "material", "<12"),
    Column("preset", "preset", "<9"), Column("kernel_Mps", "kernel M/s", ".2f"),
    Column("numpy_f64_Mps", "numpy64 M/s", ".3f"),
    Column("f32_rmse", "f32 rmse", _e("float32_vs_float64", "rel_rmse", ".1e"), 9),
    Column("f32_max", "f32 max", _e("float32_vs_float64", "max_row_over_max", ".1e"), 9),
    Column("full_rmse", "vs full rmse", _e("preset_vs_full_float64", "rel_rmse", ".2e"), 12),
    Column("full_max", "vs full max", _e("preset_vs_full_float64", "max_row_over_max", ".2e"), 11),
    Column("std_rmse", "vs std rmse", _e("preset_vs_standard_float64", "rel_rmse", ".2e"), 11),
)
LAYOUTS = ("angles", "vectors")


def _cell(r: dict) -> str:
    """relative RMSE / max row error; `!N`: N rows whose validity or finiteness went wrong."""
    bad = r["validity_mismatch"] + r["nonfinite_where_finite"]
    return f"{r['rel_rmse']:.1e}/{r['max_row_over_max']:.1e}" + (f" !{bad}" if bad else "")


# Table 2, one row per hard class, a column per (preset, layout)
STABILITY_COLUMNS = (Column("class", "class", "<42"), *(
    Column(f"{p} {l}", f"{p[:8]} {l[:3]}", lambda row, k=(p, l): _cell(row["cells"][k]), 17)
    for p in PRESETS for l in LAYOUTS))


def run(material_path: Path, rows: int, device_spec=None, table: Table | None = None,
        stability_table: Table | None = None) -> dict:
    """Both tables; each row prints (on `table` and `stability_table`, default: new ones on
    stdout) as it is measured."""
    mset = MaterialSet.read(material_path)
    device = Device(device_spec, profiling=True)
    kernel = OpenCLEvaluator(mset, device)
    reference = ReferenceEvaluator(mset)
    table = table or Table(SPEED_COLUMNS)
    table.note(f"device: {device.name}; material: {material_path}; {rows:,d} rows")
    speed_error = []
    for pattern, make in (("frame", frame_coords), ("random", random_coords)):
        coords = make(rows, seed=7)
        for name in mset.materials:
            best = reference.evaluate(name, coords, "full")
            papers = reference.evaluate(name, coords, "standard")
            for preset in PRESETS:
                got = kernel.evaluate(name, coords, preset)
                seconds = []
                for _ in range(3):
                    kernel.evaluate(name, coords, preset)
                    seconds.append(kernel.last_dispatch["kernel_seconds"])
                t0 = time.perf_counter()
                own = reference.evaluate(name, coords, preset)
                ref_seconds = time.perf_counter() - t0
                speed_error.append({
                    "pattern": pattern, "material": name, "preset": preset,
                    "kernel_Mps": rows / min(seconds) / 1e6,
                    "numpy_f64_Mps": rows / ref_seconds / 1e6,
                    "float32_vs_float64": errors(got, own),
                    "preset_vs_full_float64": errors(got, best),
                    "preset_vs_standard_float64": errors(got, papers)})
                table.add(speed_error[-1])
    table.note()
    stable = stability(kernel, reference, HARD_ROWS, stability_table)
    kernel.release()
    return {"benchmark": "accuracy", "device": device.name, "material": str(material_path),
            "rows": rows, "speed_error": speed_error, "stability": stable}


def stability(kernel: OpenCLEvaluator, reference: ReferenceEvaluator, n: int,
              table: Table | None = None) -> list[dict]:
    """`n` rows of every hard class on the set's first material, for every preset and layout;
    a row of `table` (default: a new one on stdout) per class as it is measured, then the
    worst class of each column."""
    table = table or Table(STABILITY_COLUMNS)
    table.note("stability: float32 kernel against the float64 reference of the same preset on "
               "hard inputs, relative RMSE / max row error (over the class's largest value); "
               "!N: N rows whose validity (NaN) or finiteness differs")
    mset = kernel.materials
    first = next(iter(mset.materials.values()))
    out = []
    for label, coords in hard_coords(mset.grid, first.width, first.height, n=n).items():
        cells = {}
        for preset in PRESETS:
            for layout, rows_in in (("angles", coords), ("vectors", to_vectors(coords))):
                got = kernel.evaluate(first.name, rows_in, preset, layout)
                want = reference.evaluate(first.name, rows_in, preset, layout)
                out.append({"class": label, "preset": preset, "layout": layout,
                            **stability_errors(got, want)})
                cells[preset, layout] = out[-1]
        table.add({"class": label[:42], "cells": cells})
    worst = {(p, l): max((r for r in out if (r["preset"], r["layout"]) == (p, l)),
                         key=lambda r: r["max_row_over_max"]) for p in PRESETS for l in LAYOUTS}
    table.add({"class": "worst of any class", "cells": worst})
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--material", type=Path, default=None,
                   help="a .mlvq file or a BTFbase folder (default: the embedded default material)")
    p.add_argument("--rows", type=int, default=200_000,
                   help="rows per pattern and material of the first table (default 200000)")
    p.add_argument("--device", default=None, help="OpenCL device index or name substring")
    p.add_argument("--json", type=Path, default=Path("results/bench_accuracy.json"),
                   help="write the result here (default: results/bench_accuracy.json)")


def main(args: argparse.Namespace) -> int:
    path = args.material or default_material_path()
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such material file (pass --material FILE.mlvq or "
                                "a BTFbase folder)")
    result = run(path, args.rows, args.device)
    write_json(result, args.json)
    return 0


def register_bench(sub: argparse._SubParsersAction) -> None:
    add_command(sub, "accuracy", "run time against error per preset; stability on hard inputs",
                add_arguments, main, __doc__)

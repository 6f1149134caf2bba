"""`mlvq eval`, `mlvq info` and `mlvq devices`: the decode from the command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mlvq.btfbase import quantized_bytes
from mlvq.kernels import BACKENDS, PRESETS, make_evaluator
from mlvq.kernels import parametrization as pm
from mlvq.kernels.calibration import AUTO, QUALITIES, calibration, choose_quality
from mlvq.materialset import ROW_MEMBERS, MaterialSet, default_material_path
from mlvq.ratio import compression_ratio, file_bytes, format_ratio, header_source_bytes


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="decode coordinates from a .npy file",
                       description="Evaluate a material at float32 [N, 6] (angles) or [N, 8] "
                                   "(vectors) coordinates; writes float32 [N, 3] linear RGB.")
    p.add_argument("file", metavar="FILE.mlvq", help="the material set")
    p.add_argument("--material", required=True, help="material name inside the file")
    p.add_argument("--coords", required=True, metavar="IN.npy",
                   help="coordinates, a float .npy array [N, 6] (angles) or [N, 8] (vectors)")
    p.add_argument("--out", required=True, metavar="OUT.npy", help="where to write float32 [N, 3]")
    p.add_argument("--backend", choices=BACKENDS, default="opencl",
                   help="opencl (the device kernel) or numpy (the float64 reference)")
    p.add_argument("--quality", choices=list(QUALITIES), default="standard",
                   help="quality preset, or auto: chosen by the set's calibration")
    p.add_argument("--max-error", type=float, default=None, metavar="E",
                   help="with --quality auto: the fastest preset whose measured relative RMSE "
                        "against full is at most E")
    p.add_argument("--layout", choices=list(pm.LAYOUT_WIDTH), default=pm.ANGLES,
                   help="coordinate layout of --coords")
    p.add_argument("--device", default=None, help="OpenCL device index or name substring")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("info", help="header, sizes and compression figures of a .mlvq file")
    p.add_argument("file", metavar="FILE.mlvq", nargs="?", type=Path,
                   help="the material set (default: the embedded default material, what "
                   "`mlvq serve` serves without --material)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--calibrate", action="store_true",
                   help="also measure each preset's error against full and its rate (what "
                        "quality auto chooses by) on --backend")
    p.add_argument("--backend", choices=BACKENDS, default="opencl",
                   help="the evaluator --calibrate measures")
    p.add_argument("--device", default=None, help="OpenCL device index or name substring")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("devices", help="list the OpenCL devices mlvq can use")
    p.set_defaults(func=cmd_devices)


def cmd_eval(args: argparse.Namespace) -> int:
    mset = MaterialSet.read(args.file)
    mset.material(args.material)
    coords = load_npy(args.coords)
    width = pm.LAYOUT_WIDTH[args.layout]
    if coords.ndim != 2 or coords.shape[1] != width or coords.dtype.kind != "f":
        raise ValueError(f"{args.coords}: expected a float array [N, {width}] for the "
                         f"{args.layout} layout, got {coords.dtype} {list(coords.shape)}")
    options = {"device": args.device} if args.backend == "opencl" else {}
    evaluator = make_evaluator(mset, args.backend, **options)
    quality = choose_quality(evaluator, args.quality, args.max_error)
    if args.quality == AUTO:
        print(f"quality auto: {quality}", file=sys.stderr)
    rgb = evaluator.evaluate(args.material, coords.astype(np.float32), quality, args.layout)
    np.save(args.out, rgb.astype(np.float32))
    return 0


def load_npy(path: str) -> np.ndarray:
    """An array from a .npy file, or a ValueError that says what the file is instead."""
    with open(path, "rb") as f:  # FileNotFoundError names the path
        magic = f.read(6)
    if magic != b"\x93NUMPY":
        what = "a ZIP archive such as .npz" if magic[:2] == b"PK" else "no \\x93NUMPY magic"
        raise ValueError(f"{path}: not a .npy file ({what}); write the array with numpy.save")
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable .npy file ({exc})") from None


def info(mset: MaterialSet) -> dict:
    """Header, bytes per level and compression figures (against 8-bit and half-float sources
    sampled on the file's own grid, and on the 81 x 81 Bonn directions)."""
    g = mset.grid
    levels = mset.level_bytes()
    total = sum(levels.values())
    texels = sum(m.width * m.height for m in mset.materials.values())
    grid_values = g.n_phi * g.n_theta * g.n_alpha * g.n_beta
    stored = file_bytes(mset)
    figures = {}
    measured = header_source_bytes(mset)
    if measured is not None:  # the figure `mlvq compress` prints
        figures["source"] = compression_ratio(measured, stored)
    for source, bytes_per_value in (("8-bit RGB", 3), ("half RGB", 6)):
        for directions, per_texel in (("grid", grid_values), ("81x81", 81 * 81)):
            figures[f"{source}, {directions}"] = compression_ratio(
                texels * per_texel * bytes_per_value, stored)
    btfbase_bytes = quantized_bytes(mset)
    return {
        "color_model": mset.color_model, "grid": g.to_json(),
        "output_transfer": mset.output_transfer, "azimuth_sign": mset.azimuth_sign,
        "file_bytes": stored, "btfbase_bytes": btfbase_bytes,
        "materials": [{"name": m.name, "width": m.width, "height": m.height,
                       "rgb_scale": m.rgb_scale} for m in mset.materials.values()],
        "rows": {n: int(mset.codebook(n).shape[0]) for n in ROW_MEMBERS.values()},
        "bytes_per_level": levels, "bytes": total, "compression_ratio": figures,
        "reads_per_evaluation": {name: p.reads() for name, p in PRESETS.items()},
        "info": mset.info,
    }


def cmd_info(args: argparse.Namespace) -> int:
    path = args.file if args.file is not None else default_material_path()
    mset = MaterialSet.read(path)
    data = info(mset)
    if args.calibrate:
        options = {"device": args.device} if args.backend == "opencl" else {}
        data["calibration"] = calibration(make_evaluator(mset, args.backend, **options)).to_json()
    if args.json:
        print(json.dumps(data, indent=1))
        return 0
    g = data["grid"]
    print(f"{path if args.file is not None else f'the embedded default material ({path})'}: "
          f"colour model {data['color_model']}, grid phi_v {g['n_phi']} x theta_v "
          f"{g['n_theta']} x alpha {g['n_alpha']} x beta {g['n_beta']} ({g['beta_spacing']} spacing"
          + (f", {g['beta_interpolation']} luminance" if "beta_interpolation" in g else "")
          + (f", {data['output_transfer']} output" if data["output_transfer"] != "linear" else "")
          + (", azimuths negated" if data["azimuth_sign"] < 0 else "") + ")")
    for m in data["materials"]:
        print(f"  material {m['name']}: {m['width']} x {m['height']} texels, rgb_scale {m['rgb_scale']:g}")
    print("  rows: " + ", ".join(f"{k} {v}" for k, v in data["rows"].items()))
    print("  bytes per level:")
    for level, nbytes in data["bytes_per_level"].items():
        print(f"    {level:3s} {nbytes:>12,d}  {100 * nbytes / data['bytes']:5.1f} %")
    print(f"    all {data['bytes']:>12,d}")
    if data["btfbase_bytes"] is not None:  # an imported BTFbase folder: its own figure beside ours
        print(f"  size: BTFbase's quantized database {data['btfbase_bytes']:,d} bytes (its "
              f"quantreport.txt); this as .mlvq {data['file_bytes']:,d} bytes")
    print("  compression ratio (source / file bytes):")
    for what, ratio in data["compression_ratio"].items():
        print(f"    {what:18s} {format_ratio(ratio)}")
    for k, v in data["info"].items():
        print(f"  {k}: {json.dumps(v)}")
    if "calibration" in data:
        cal = data["calibration"]
        print(f"  calibration ({cal['backend']}, {cal['rows']} rows, {cal['seconds']:.2f} s; "
              f"error against {cal['reference']}): auto = {cal['auto']}")
        for name, p in cal["presets"].items():
            print(f"    {name:9s} rel. RMSE {p['rel_rmse']:9.3g}  {p['rows_per_second'] / 1e6:8.2f} "
                  f"M rows/s  cost {p['cost']:5.2f}x")
        for name, why in cal["unavailable"].items():
            print(f"    {name:9s} unavailable: {why}")
    return 0


def cmd_devices(args: argparse.Namespace) -> int:
    from mlvq.kernels.opencl import list_devices
    for k, (name, dev) in enumerate(list_devices()):
        print(f"{k}: {name} ({dev.max_compute_units} compute units, "
              f"{dev.global_mem_size >> 20} MiB)")
    return 0

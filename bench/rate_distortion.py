"""Rate-distortion of the MLVQ compressor on a synthetic BTF, beside a truncated-SVD baseline.

For each resampling (fit, and barycentric sampling for comparison) and quality: compression
ratio (`mlvq.ratio`: source bytes at 8 bits or half floats over `.mlvq` file bytes), PSNR and
CIEDE2000 at the measured directions and at random direction pairs the encoder never saw (the
synthetic material shaded afresh), and the compression time. "floor" is the grid values
themselves, decoded without any quantization: the best a file on this grid can do. The baseline,
in the same run, is a truncated SVD of the BTF matrix [texels, directions x RGB] (the factorized
form UBO2014 distributes) with as many float32 components as fit in the same bytes; it has no
value at unmeasured directions.

The default quality is held to a target on the default material (`weave`, 32^2 texels, the Bonn
81 x 81 directions, whose fitted floor is near 40 dB): at least 34 dB at the measured directions
and 31 dB at unseen pairs, at 1:40 or better. The run prints whether it holds, beside the
floor; on materials whose floor is under the target (`bumps`, `tiles`) it cannot.

`--sizes 64,128,256` adds the default compress at those texture sizes, each in a fresh process
(its peak RSS is that process's), beside Havran et al.'s 1:233-1:2040 on 256^2-texel BTFs.

`--btfbase FOLDER` measures a real material instead (`mlvq.bench.btfbase_rd`).

    python -m mlvq.bench.rate_distortion [--kind weave] [--size 32] [--sizes 64,128] [--json F]
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import sys
import time
from pathlib import Path
from queue import Empty

import numpy as np

from mlvq.bench.memory import peak_rss_mb
from mlvq.encoder.btf import BTF
from mlvq.encoder.compress import DEFAULT_GRID, DEFAULT_QUALITY, Compressor, Settings, Thresholds, \
    compress_btfs, rgb_scale_for
from mlvq.encoder.fit import decode_weights
from mlvq.encoder.metrics import UNSEEN_PAIRS, errors, material_errors, sample_pairs, \
    unseen_pair_errors, unseen_set
from mlvq.encoder.resample import Resampler
from mlvq.encoder.synth import DEFAULT_SEED, KINDS, synthesize
from mlvq.errors import InvalidInput
from mlvq.ratio import compression_ratio, file_bytes

log = logging.getLogger(__name__)

KIND, SIZE, SEED = "weave", 32, DEFAULT_SEED   # a height field with parallax, masking, shadows
QUALITIES = (0.25, 0.5, 0.75)   # --quality 1 adds the near-lossless point (2 min more)
# the default quality's target on KIND at SIZE: (measured dB, unseen-pair dB, ratio)
TARGET = (34.0, 31.0, 40.0)
SAMPLES = 200_000
HAVRAN = "1:233-1:2040"          # Havran, Filip, Myszkowski 2010, 256^2-texel Bonn BTFs


def svd_baseline(btf: BTF, budget: int, samples: tuple[np.ndarray, np.ndarray]) -> dict:
    """Truncated SVD of [texels, directions*3] with k components in at most `budget` bytes."""
    t, d = btf.height * btf.width, btf.n_directions * 3
    matrix = btf.images.transpose(1, 2, 0, 3).reshape(t, d)
    k = max(1, min(t, budget // (4 * (t + d + 1))))
    u, s, vt = np.linalg.svd(matrix, full_matrices=False)
    di, ti = samples
    # texel factor times direction factor, only at the sampled (direction, texel) pairs
    recon = np.einsum("nk,knc->nc", u[ti, :k] * s[:k],
                      vt[:k].reshape(k, btf.n_directions, 3)[:, di])
    ref = btf.images.reshape(btf.n_directions, -1, 3)[di, ti]
    out = errors(ref, recon, btf.hdr)
    out.update(components=int(k), bytes=int(4 * k * (t + d + 1)))
    return out


def _floor(btf: BTF, values: np.ndarray, fresh: BTF) -> dict:
    """Errors of the grid values decoded directly (no codebooks), measured and at unseen pairs."""
    grid = DEFAULT_GRID
    flat = values.reshape(len(values), -1, 3).transpose(1, 0, 2).reshape(-1, len(values) * 3)
    out = {}
    for what, src in (("mlvq", btf), ("unseen", fresh)):
        dec = decode_weights(src.light, src.view, grid).decode(flat)
        ref = src.images.reshape(src.n_directions, -1)
        out[what] = errors(ref.reshape(-1, 3), dec.reshape(-1, 3), btf.hdr)
    return out


def _print(row: dict) -> None:
    m, h = row["mlvq"], row["unseen"]
    if row["setting"] == "floor":
        head = f"{row['resample']:<6} {'floor':<7} {'(grid values, no VQ)':>17}"
        tail = ""
    else:
        svd = row["svd"]
        head = (f"{row['resample']:<6} {row['setting']:<7} {row['bytes']:>9} "
                f"{'1:%.0f' % row['ratio']:>7}")
        tail = (f" {row['seconds']:>6.1f} | {svd['components']:>5} {svd['psnr_db']:>6.2f} "
                f"{svd['delta_e2000_mean']:>5.2f}")
    print(f"{head} {m['psnr_db']:>6.2f} {m['delta_e2000_mean']:>5.2f} {h['psnr_db']:>6.2f} "
          f"{h['delta_e2000_mean']:>5.2f}{tail}", flush=True)


def default_target(rows: list[dict]) -> dict | None:
    """Whether the fit at the default quality meets TARGET, beside the fitted floor."""
    fit = {r["setting"]: r for r in rows if r["resample"] == "fit"}
    point, floor = fit.get(f"q={DEFAULT_QUALITY:g}"), fit.get("floor")
    if point is None or floor is None:
        return None
    db, held_db, ratio = TARGET
    return {"quality": DEFAULT_QUALITY, "psnr_db": point["mlvq"]["psnr_db"],
            "unseen_psnr_db": point["unseen"]["psnr_db"], "ratio": point["ratio"],
            "floor_db": floor["mlvq"]["psnr_db"], "unseen_floor_db": floor["unseen"]["psnr_db"],
            "target": {"psnr_db": db, "unseen_psnr_db": held_db, "ratio": ratio},
            "met": bool(point["mlvq"]["psnr_db"] >= db and point["unseen"]["psnr_db"] >= held_db
                        and point["ratio"] >= ratio)}


def _print_target(t: dict, kind: str, size: int) -> None:
    want = t["target"]
    print(f"default quality {t['quality']:g}: {t['psnr_db']:.2f} dB measured, "
          f"{t['unseen_psnr_db']:.2f} dB at unseen pairs, 1:{t['ratio']:.0f} (floor {t['floor_db']:.2f} "
          f"/ {t['unseen_floor_db']:.2f} dB); target >= {want['psnr_db']:g} / "
          f">= {want['unseen_psnr_db']:g} dB at 1:{want['ratio']:.0f} or better: "
          f"{'met' if t['met'] else 'not met'}"
          + ("" if (kind, size) == (KIND, SIZE) else f" (the target is set on {KIND} at {SIZE}^2)"),
          flush=True)


def run(size: int = SIZE, qualities=QUALITIES, samples: int = SAMPLES,
        modes=("fit", "sample"), kind: str = KIND) -> dict:
    grid, model = DEFAULT_GRID, "ycbcr"
    btf = synthesize(kind, size, SEED, name=f"{kind}-ldr")
    held = unseen_set(btf, UNSEEN_PAIRS)         # shaded once, shared by every row
    fresh = held[0]
    pairs = sample_pairs(btf, samples)
    print(f"rate-distortion: {kind} (8-bit sRGB), {size}^2 texels, {btf.n_directions} measured "
          f"directions, {fresh.n_directions} unseen pairs (shaded afresh), grid {grid.to_json()}")
    print(f"{'resample':<6} {'setting':<7} {'bytes':>9} {'ratio':>7} {'PSNR':>6} {'dE00':>5} "
          f"{'uPSNR':>6} {'udE00':>5} {'sec':>6} | {'SVD k':>5} {'PSNR':>6} {'dE00':>5}",
          flush=True)
    rows, target = [], None
    for mode in modes:
        t0 = time.perf_counter()
        resampler = Resampler(btf, grid, mode)
        scale = rgb_scale_for(btf)
        values = np.concatenate(list(resampler.blocks(btf, scale)))
        t_resample = time.perf_counter() - t0
        floor = _floor(btf, values * np.float32(scale), fresh)
        rows.append({"resample": mode, "setting": "floor", **floor,
                     "resample_seconds": t_resample, **resampler.info})
        _print(rows[-1])
        for q in qualities:
            th = Thresholds.from_quality(q, model)
            t1 = time.perf_counter()
            comp = Compressor(Settings(grid=grid, color_model=model, thresholds=th))
            comp.add(btf.name, values, btf.width, btf.height, scale)
            mset = comp.build()
            seconds = time.perf_counter() - t1 + t_resample
            nbytes = file_bytes(mset)
            row = {"resample": mode, "setting": f"q={q:g}", "thresholds": th.__dict__,
                   "bytes": nbytes, "source_bytes": btf.source_bytes(),
                   "ratio": compression_ratio(btf.source_bytes(), nbytes),
                   "mlvq": material_errors(mset, btf.name, btf, samples),
                   "unseen": unseen_pair_errors(mset, btf.name, btf, held=held),
                   "seconds": seconds, "entries": comp.stats[btf.name]["new_entries"],
                   "svd": svd_baseline(btf, nbytes, pairs)}
            rows.append(row)
            _print(row)
        if mode == "fit" and (target := default_target(rows)):
            _print_target(target, kind, size)
    return {"kind": kind, "texels_per_side": size, "grid": grid.to_json(), "samples": samples,
            "rows": rows, "default_target": target}


def _scale_point(kind: str, size: int, quality: float, out) -> None:
    """One default compress (fit) at size^2 texels; runs in a fresh process."""
    btf = synthesize(kind, size, SEED, name=f"{kind}-ldr")
    t0 = time.perf_counter()
    settings = Settings(thresholds=Thresholds.from_quality(quality, "ycbcr"),
                        max_bytes=btf.source_bytes())
    mset = compress_btfs({btf.name: btf}, settings)
    seconds = time.perf_counter() - t0
    nbytes = file_bytes(mset)
    out.put({"kind": kind, "size": size, "quality": quality, "bytes": nbytes, "seconds": seconds,
             "ratio": compression_ratio(btf.source_bytes(), nbytes),
             "measured": material_errors(mset, btf.name, btf, SAMPLES),
             "unseen": unseen_pair_errors(mset, btf.name, btf),
             "peak_rss_mb": peak_rss_mb()})


def _result(queue, proc, size: int) -> dict:
    """The child's row; a child that dies (out of memory, say) is an error, not a hang."""
    while True:
        try:
            return queue.get(timeout=5)
        except Empty:
            if not proc.is_alive():
                raise RuntimeError(f"the {size}^2 compress died (exit code {proc.exitcode})") \
                    from None


def run_sizes(sizes: list[int], quality: float = DEFAULT_QUALITY, kind: str = KIND) -> list[dict]:
    print(f"texture size: default compress (fit, quality {quality:g}), {kind}; Havran et al. "
          f"report {HAVRAN} at 256^2")
    print(f"{'texels':>8} {'bytes':>10} {'ratio':>8} {'PSNR':>6} {'uPSNR':>6} {'sec':>7} "
          f"{'peak RSS MB':>11}", flush=True)
    ctx = multiprocessing.get_context("spawn")
    rows = []
    for size in sizes:
        queue = ctx.Queue()
        proc = ctx.Process(target=_scale_point, args=(kind, size, quality, queue))
        proc.start()
        row = _result(queue, proc, size)
        proc.join()
        rows.append(row)
        print(f"{size:>5}^2 {row['bytes']:>10} {'1:%.0f' % row['ratio']:>8} "
              f"{row['measured']['psnr_db']:>6.2f} {row['unseen']['psnr_db']:>6.2f} "
              f"{row['seconds']:>7.0f} {row['peak_rss_mb']:>11.0f}", flush=True)
    return rows


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, mode in enumerate(("fit", "sample")):
        rows = [r for r in result["rows"] if r["resample"] == mode and r["setting"] != "floor"]
        if not rows:
            continue
        ratio = [r["ratio"] for r in rows]
        ax.plot(ratio, [r["mlvq"]["psnr_db"] for r in rows], "o-", color=f"C{i}",
                label=f"{mode}, measured")
        ax.plot(ratio, [r["unseen"]["psnr_db"] for r in rows], "s--", color=f"C{i}",
                label=f"{mode}, unseen pairs")
        if mode == "fit":
            ax.plot(ratio, [r["svd"]["psnr_db"] for r in rows], "x:", color="k",
                    label="SVD, same bytes, measured")
    ax.set_xscale("log")
    ax.set_xlabel("compression ratio (source bytes / .mlvq bytes)")
    ax.set_ylabel("PSNR [dB]")
    ax.set_title(f"MLVQ, {result['kind']}, {result['texels_per_side']}$^2$ texels")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kind", choices=KINDS, default=KIND,
                   help="synthetic material (default %(default)s)")
    p.add_argument("--size", type=int, default=SIZE, help="texels per side (default %(default)s)")
    p.add_argument("--quality", type=float, action="append",
                   help="quality settings to run (repeatable; default 0.25, 0.5, 0.75)")
    p.add_argument("--samples", type=int, default=SAMPLES, help="error samples at the measured "
                   "directions (default %(default)s)")
    p.add_argument("--sizes", default="", help="comma-separated texture sizes for the ratio "
                   "and peak-memory table, e.g. 64,128,256 (default: none)")
    p.add_argument("--no-sample", action="store_true",
                   help="skip the barycentric-sampling comparison")
    p.add_argument("--btfbase", type=Path, metavar="FOLDER",
                   help="instead of a synthetic material: a BTFbase folder decoded at the Bonn "
                   "directions into 8-bit images, compressed at the default grid and the "
                   "folder's own (default quality unless --quality)")
    p.add_argument("--texels", type=int, help="with --btfbase: an N x N texel window (default: "
                   "the whole material)")
    p.add_argument("--offset", default="0,0", metavar="ROW,COL",
                   help="with --btfbase: the window's first texel (default %(default)s)")
    p.add_argument("--material", help="with --btfbase: the folder's material (default its first)")
    p.add_argument("--grid", action="append", metavar="N,N,N,N[,sine]",
                   help="with --btfbase: a grid n_phi,n_theta,n_alpha,n_beta to compress at, "
                   "beta even in angle or with ',sine' in sin(beta); 'default' and 'folder' "
                   "(its own counts and spacing) are names (repeatable; default: both)")
    p.add_argument("--backend", choices=("opencl", "numpy"), default="opencl",
                   help="with --btfbase: what decodes the folder (default %(default)s)")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    p.add_argument("--plot", type=Path, help="PNG plot of PSNR against ratio")


def cmd_btfbase(args: argparse.Namespace) -> int:
    from mlvq.bench import btfbase_rd

    if args.plot or args.sizes:
        raise InvalidInput("--plot and --sizes are for synthetic materials, not --btfbase")
    result = btfbase_rd.run(args.btfbase, args.texels, btfbase_rd.parse_offset(args.offset),
                            args.material, tuple(args.quality or (DEFAULT_QUALITY,)),
                            samples=args.samples, backend=args.backend, grids=args.grid)
    if args.json:
        write_json(result, args.json)
    return 0


def cmd_rd(args: argparse.Namespace) -> int:
    if args.btfbase:
        return cmd_btfbase(args)
    if args.grid or args.texels or args.material or args.offset != "0,0":
        raise InvalidInput("--grid, --texels, --offset and --material go with --btfbase FOLDER")
    try:
        sizes = [int(v) for v in args.sizes.split(",") if v.strip()]
    except ValueError:
        print(f"--sizes wants integers like 64,128, got {args.sizes!r}", file=sys.stderr)
        return 2
    result = run(args.size, tuple(args.quality) if args.quality else QUALITIES,
                 samples=args.samples, modes=("fit",) if args.no_sample else ("fit", "sample"),
                 kind=args.kind)
    if sizes:
        result["sizes"] = run_sizes(sizes, kind=args.kind)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    if args.plot:
        plot(result, args.plot)
    written = [str(p) for p in (args.json, args.plot) if p]
    if written:
        print("written: " + ", ".join(written))
    return 0


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    p = bench_subparsers.add_parser("rd", help="rate-distortion of the compressor vs truncated SVD",
                                    description=__doc__.splitlines()[0])
    add_arguments(p)
    p.set_defaults(func=cmd_rd)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mlvq.bench.rate_distortion",
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    return cmd_rd(args)


if __name__ == "__main__":
    raise SystemExit(main())

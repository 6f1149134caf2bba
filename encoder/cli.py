"""`mlvq synth`, `mlvq compress` and `mlvq metrics`: the encoder's command line."""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mlvq.encoder.btf import BTF, product_sampling, ring_directions, save_npz
from mlvq.encoder.progress import LINE_SECONDS, MODES, bar, mode
from mlvq.encoder.compress import DEFAULT_GRID, DEFAULT_QUALITY, MANTISSA_BITS, RESAMPLE_MODES, \
    Settings, Thresholds, compress_btfs, default_color_model
from mlvq.errors import InvalidInput
from mlvq.kernels.colour import ENCODER_COLOR_MODELS
from mlvq.materialset import MATERIAL_NAME, Grid, MaterialSet, valid_material_name

log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("synth", help="generate a synthetic BTF (image folder, .npz or .btf)",
                              description="Generate a tileable synthetic BTF. OUT is an image "
                              "folder (tlXXX_plXXX_tvXXX_pvXXX.png/.exr), an .npz array file "
                              "or a UBO2014 BDIF .btf file, chosen by its suffix.")
    p.add_argument("out", type=Path, help="output folder, or FILE.npz, or FILE.btf")
    from mlvq.encoder.synth import DEFAULT_SEED, KINDS
    p.add_argument("--kind", choices=KINDS, default="bumps", help="height-field surface to synthesize")
    p.add_argument("--size", type=int, default=32, help="texels per side (default 32)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help=f"random seed (the same seed, the same BTF; default {DEFAULT_SEED}, the "
                   "seed of mlvq bench rd and the README's figures)")
    p.add_argument("--hdr", action="store_true", help="linear half floats (EXR) instead of 8-bit sRGB")
    p.add_argument("--directions", type=Path,
                   help="text or .npy file of directions in degrees: rows (theta, phi) used for "
                   "both light and view (all pairs), or rows (tl, pl, tv, pv); default: the Bonn "
                   "81 x 81 set")
    p.add_argument("--depth", type=float, default=0.04, help="height-field depth in tile widths")
    p.add_argument("--exposure", type=float, default=1.0, help="scale of the rendered radiance")
    p.add_argument("--per-view", action="store_true", help="one subfolder per view direction")
    p.add_argument("--format", choices=("png", "jpg", "exr"),
                   help="image type of a folder (default png, exr with --hdr)")
    p.set_defaults(func=cmd_synth)

    c = subparsers.add_parser("compress", help="compress BTFs into one .mlvq file",
                              description="Resample BTFs onto the MLVQ grid and compress them "
                              "into one set of shared codebooks (Havran et al. 2010).")
    c.add_argument("input", nargs="?", type=Path,
                   help="a BTF: image folder, UBO2014 BDIF .btf or .npz (material named after it)")
    c.add_argument("-o", "--output", type=Path, required=True, help="the .mlvq file to write")
    c.add_argument("-m", "--material", action="append", default=[], metavar="NAME=PATH",
                   help="a further material (repeatable); all share the codebooks")
    add_encoder_options(c)
    c.add_argument("--crop", metavar="WxH", help="use only the top-left W x H texels")
    c.add_argument("--metrics", action="store_true",
                   help="errors at the measured directions and at ones the encoder never saw, "
                   "stored in the header: a synthetic source at unseen pairs (shaded afresh at "
                   "random pairs, key 'unseen'), a measured one at held-out directions (compressed "
                   "once more without a seeded 10%% of its directions, key 'heldout')")
    c.add_argument("--progress", choices=MODES, default="auto",
                   help="bar: progress bars with the time left; lines: a plain line per stage "
                   f"every {LINE_SECONDS:.0f} s and when it ends, for logs; off: none; auto "
                   "(default): bars on a terminal, lines otherwise")
    c.add_argument("--no-progress", action="store_true", help="the same as --progress off")
    c.set_defaults(func=cmd_compress)

    m = subparsers.add_parser("metrics", help="error of a .mlvq against its source BTFs",
                              description="Decode each material at its source's measured "
                              "directions: RMSE, PSNR and CIE Delta E 2000.")
    m.add_argument("file", type=Path, help="the .mlvq file")
    m.add_argument("-m", "--material", action="append", default=[], required=True,
                   metavar="NAME=PATH", help="material and its source BTF (repeatable)")
    m.add_argument("--samples", type=int, default=400_000,
                   help="texel x direction pairs per material (a seeded subset); 0 = all")
    m.add_argument("--quality", default="standard", help="decode preset (default standard)")
    m.add_argument("--json", type=Path, help="also write the numbers as JSON")
    m.set_defaults(func=cmd_metrics)


def add_encoder_options(c: argparse.ArgumentParser) -> None:
    c.add_argument("--quality", type=float, default=DEFAULT_QUALITY,
                   help="0 (smallest) to 1 (near lossless); sets every threshold (default "
                   "%(default)s)")
    for level, what in (("p4", "1 - SSIM for P4 (per texel)"), ("p3", "1 - SSIM for P3 (phi_v slices)"),
                        ("p2", "1 - SSIM for P2 (luminance alpha x beta)"),
                        ("p1", "1 - SSIM for P1 (luminance beta rows)"),
                        ("chroma", "RMS chroma distance for I2, I1 and C")):
        c.add_argument(f"--eps-{level}", type=float, help=f"{what}; overrides --quality")
    c.add_argument("--color-model", choices=ENCODER_COLOR_MODELS,
                   help="default: ycbcr for 8-bit sources, yuv if any source is HDR")
    c.add_argument("--grid", default=",".join(str(v) for v in (
        DEFAULT_GRID.n_phi, DEFAULT_GRID.n_theta, DEFAULT_GRID.n_alpha, DEFAULT_GRID.n_beta)),
        help="n_phi,n_theta,n_alpha,n_beta (default %(default)s)")
    c.add_argument("--beta-spacing", choices=("angle", "sine"), default="angle",
                   help="beta grid: even in angle or in sin(beta) (docs/specification.md section 3)")
    c.add_argument("--resample", choices=RESAMPLE_MODES, default="fit",
                   help="fit: grid values by regularised least squares through the decode "
                   "(default); sample: barycentric sampling of the measurements")
    c.add_argument("--penalty", type=float,
                   help="the fit's Laplacian weight, relative to the data term; default: chosen "
                   "on held-out directions")
    c.add_argument("--mantissa-bits", type=int, default=MANTISSA_BITS,
                   help="significant bits kept of the stored scales and P1 values, 1 to 23: "
                   "the zeroed low bits deflate (default %(default)s, a relative error of at "
                   "most 2^-11; 23 keeps float32)")


def progress_mode(args: argparse.Namespace) -> str:
    """--progress (auto resolved on stderr); --no-progress, or a command without either: off."""
    if getattr(args, "no_progress", False):
        return "off"
    return mode(getattr(args, "progress", "off"))


def parse_grid(text: str, beta_spacing: str = "angle") -> Grid:
    """`--grid n_phi,n_theta,n_alpha,n_beta` as a Grid, with its counts checked."""
    try:
        grid = Grid(*(int(v) for v in text.split(",")), beta_spacing=beta_spacing)
    except (TypeError, ValueError):
        raise InvalidInput(f"--grid wants four integers n_phi,n_theta,n_alpha,n_beta, "
                           f"got {text!r}") from None
    if grid.n_phi < 1 or min(grid.n_theta, grid.n_alpha, grid.n_beta) < 2:
        raise InvalidInput(f"--grid {text}: n_phi >= 1 and the others >= 2")
    return grid


def settings_from(args: argparse.Namespace, btfs: list[BTF]) -> Settings:
    grid = parse_grid(args.grid, args.beta_spacing)
    model = args.color_model or default_color_model(btfs)
    if not 0 <= args.quality <= 1:
        raise InvalidInput(f"--quality must be in [0, 1], got {args.quality}")
    th = Thresholds.from_quality(args.quality, model)
    overrides = {k: getattr(args, f"eps_{k}") for k in ("p4", "p3", "p2", "p1", "chroma")}
    for k, v in overrides.items():
        if v is not None and not (np.isfinite(v) and v >= 0):
            raise InvalidInput(f"--eps-{k} must be a number >= 0 (0 is lossless), got {v}")
    th = Thresholds(**{k: (v if v is not None else getattr(th, k)) for k, v in overrides.items()})
    penalty = getattr(args, "penalty", None)
    if penalty is not None and not (np.isfinite(penalty) and penalty > 0):
        raise InvalidInput(f"--penalty must be a number > 0, got {penalty}")
    bits = getattr(args, "mantissa_bits", MANTISSA_BITS)
    if not 1 <= bits <= 23:
        raise InvalidInput(f"--mantissa-bits must be an integer from 1 to 23, got {bits}")
    return Settings(grid=grid, color_model=model, thresholds=th,
                    progress=progress_mode(args),
                    resample=getattr(args, "resample", "fit"), penalty=penalty,
                    mantissa_bits=bits)


def _parse_materials(specs: list[str]) -> list[tuple[str, Path]]:
    out = []
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not valid_material_name(name) or not path:
            raise InvalidInput(f"-m {spec!r}: want NAME=PATH with NAME matching [A-Za-z0-9._-]{{1,64}}")
        out.append((name, Path(path)))
    return out


def _crop(spec: str | None) -> tuple[int, int] | None:
    if not spec:
        return None
    try:
        w, h = (int(v) for v in spec.lower().split("x"))
    except ValueError:
        raise InvalidInput(f"--crop wants WxH, got {spec!r}") from None
    if w < 1 or h < 1:
        raise InvalidInput(f"--crop {spec}: W and H must be at least 1")
    return w, h


def _load_all(pairs: list[tuple[str, Path]], crop: tuple[int, int] | None = None,
              progress: bool | str = False) -> dict[str, BTF]:
    from mlvq.encoder.readers import load_btf

    btfs: dict[str, BTF] = {}
    for name, path in pairs:
        if name in btfs:
            raise InvalidInput(f"material {name!r} is given twice")
        btfs[name] = load_btf(path, crop, name, progress)
        if crop and (btfs[name].width < crop[0] or btfs[name].height < crop[1]):
            log.warning("--crop %dx%d is larger than %s (%dx%d texels): using all of it",
                        crop[0], crop[1], path, btfs[name].width, btfs[name].height)
    return btfs


def _write(path: Path, write) -> None:
    """Run `write(path)`; an unwritable place is a clear error naming the path."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(path)
    except OSError as exc:
        raise InvalidInput(f"{path}: cannot write: {exc.strerror or exc}") from None


def cmd_compress(args: argparse.Namespace) -> int:
    from mlvq.ratio import compression_ratio, format_ratio

    pairs = _parse_materials(args.material)
    if args.input is not None:
        given = args.input.resolve()  # "." and ".." are named after the folder they are
        stem = given.stem if given.is_file() else given.name
        name = "".join(ch if MATERIAL_NAME.fullmatch(ch) else "_" for ch in stem)[:64] or "material"
        pairs.insert(0, (name, args.input))
    if not pairs:
        raise InvalidInput("nothing to compress: give IN and/or -m NAME=PATH")
    crop = _crop(args.crop)
    progress = settings_from(args, []).progress  # a bad option fails before a big set is read
    seconds = {}  # the summary line's stages, which add up to the command's time
    t = time.perf_counter()
    btfs = _load_all(pairs, crop, progress)
    settings = settings_from(args, list(btfs.values()))
    source = sum(b.source_bytes() for b in btfs.values())
    settings = replace(settings, max_bytes=source)
    seconds["reading"], t = _lap(t)
    mset = compress_btfs(btfs, settings, {"command": "mlvq compress"})
    seconds["compress"], t = _lap(t)
    if args.metrics:
        from mlvq.encoder.metrics import generalisation

        mset.info["errors"] = {n: generalisation(mset, n, b, settings) for n, b in btfs.items()}
        seconds["metrics"], t = _lap(t)
    with bar("writing", 1, progress, unit="file") as meter:
        _write(args.output, mset.write)
        meter.update()
    seconds["writing"], t = _lap(t)
    size = args.output.stat().st_size
    texels = sum(b.width * b.height for b in btfs.values())
    stages = ", ".join(f"{stage} {s:.1f} s" for stage, s in seconds.items())
    print(f"wrote {args.output}: {len(btfs)} material(s), {size} bytes, ratio "
          f"{format_ratio(compression_ratio(source, size))} against {source} source bytes, "
          f"{sum(seconds.values()):.1f} s ({stages}; compress "
          f"{1e6 * seconds['compress'] / texels:.0f} us/texel)")
    for name, err in mset.info.get("errors", {}).items():
        for where in ("measured", "unseen" if "unseen" in err else "heldout"):
            e = err[where]
            print(f"  {name} at {e['what']}: PSNR {e['psnr_db']:.2f} dB, RMSE {e['rmse']:.4g}, "
                  f"Delta E 2000 mean {e['delta_e2000_mean']:.2f}")
    return 0


def _lap(start: float) -> tuple[float, float]:
    """(seconds since `start`, now)."""
    now = time.perf_counter()
    return now - start, now


def _directions(path: Path | None) -> tuple[np.ndarray, np.ndarray]:
    if path is None:
        return product_sampling(ring_directions(), ring_directions())
    try:
        rows = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as exc:
        raise InvalidInput(f"{path}: cannot read directions: {exc}") from None
    rows = np.radians(np.asarray(rows, np.float64))
    if rows.ndim != 2 or rows.shape[1] not in (2, 4):
        raise InvalidInput(f"{path}: directions need 2 columns (theta phi) or 4 (tl pl tv pv), "
                           f"got shape {list(rows.shape)}")
    theta = rows[:, 0::2]
    if not np.isfinite(rows).all() or theta.min() < 0 or theta.max() > np.pi / 2 + 1e-9:
        raise InvalidInput(f"{path}: every theta must be in 0 to 90 degrees (from the normal)")
    if rows.shape[1] == 2:
        return product_sampling(rows, rows)
    return rows[:, :2], rows[:, 2:]


def cmd_synth(args: argparse.Namespace) -> int:
    from mlvq.encoder.folders import write_folder
    from mlvq.encoder.synth import synthesize
    from mlvq.encoder.ubo2014 import write_bdif

    light, view = _directions(args.directions)
    btf = synthesize(args.kind, args.size, args.seed, hdr=args.hdr, light=light, view=view,
                     depth=args.depth, exposure=args.exposure)
    suffix = args.out.suffix.lower()
    if suffix == ".npz":
        _write(args.out, lambda p: save_npz(btf, p))
    elif suffix == ".btf":
        if not args.hdr:
            raise InvalidInput("a BDIF .btf holds half floats: use --hdr")
        _write(args.out, lambda p: write_bdif(btf, p))
    else:
        fmt = args.format or ("exr" if args.hdr else "png")
        if (fmt == "exr") != args.hdr:
            raise InvalidInput(f"--format {fmt} does not fit {'HDR' if args.hdr else 'LDR'} data "
                               "(exr is for --hdr, png/jpg for 8-bit)")
        _write(args.out, lambda p: write_folder(btf, p, "." + fmt, args.per_view))
    print(f"wrote {args.out}: {args.kind}, {args.size}x{args.size} texels, "
          f"{btf.n_directions} direction pairs, {'HDR' if args.hdr else 'LDR'}, seed {args.seed}")
    return 0


def cmd_metrics(args: argparse.Namespace) -> int:
    from mlvq.encoder.metrics import material_errors

    mset = MaterialSet.read(args.file)
    btfs = _load_all(_parse_materials(args.material))
    out = {}
    print(f"{'material':<20} {'samples':>9} {'RMSE':>10} {'PSNR dB':>8} {'dE00 mean':>9} {'dE00 p95':>9}")
    for name, btf in btfs.items():
        mset.material(name)
        e = material_errors(mset, name, btf, args.samples or None, args.quality)
        out[name] = e
        print(f"{name:<20} {e['samples']:>9} {e['rmse']:>10.4g} {e['psnr_db']:>8.2f} "
              f"{e['delta_e2000_mean']:>9.2f} {e['delta_e2000_p95']:>9.2f}")
    if args.json:
        _write(args.json, lambda p: p.write_text(json.dumps(out, indent=1)))
    return 0

"""`mlvq mitsuba`: render a Mitsuba 3 XML scene whose materials are `<bsdf type="mlvq">`.

    mlvq mitsuba examples/mitsuba/sphere.xml -o sphere.exr --png sphere.png --spp 64
    mlvq mitsuba scene.xml -o frame.exr --url http://10.0.0.5:8000

Mitsuba's own `mitsuba` command cannot load Python plugins; this one registers the plugin
(mlvq.clients.mitsuba) and renders with `mi.render` in passes of --pass-spp samples per pixel,
averaged, with the progress and an estimate of the time left on stderr. --url sends every mlvq
BSDF's decode to those servers (its `filename` is then ignored; the material names must be
served there). -D KEY=VALUE sets the scene's `$KEY` parameters, as Mitsuba's command does.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mlvq.cli import add_command
from mlvq.clients.cli import urls_from

OUTPUTS = (".exr",)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", help="Mitsuba 3 scene (.xml) using <bsdf type=\"mlvq\">")
    parser.add_argument("-o", "--out", required=True, help="output image (.exr, linear)")
    parser.add_argument("--png", help="also write an sRGB PNG here")
    parser.add_argument("--spp", type=int, help="samples per pixel (default: the scene's sampler)")
    parser.add_argument("--pass-spp", type=int, default=4,
                        help="samples per pixel in one pass (progress is reported per pass)")
    parser.add_argument("--url", action="append", help="render the mlvq BSDFs through these "
                        "servers (repeat; env MLVQ_URL, comma-separated)")
    parser.add_argument("--variant", default="llvm_ad_rgb",
                        help="Mitsuba variant (llvm_ad_rgb, scalar_rgb)")
    parser.add_argument("-D", dest="defines", action="append", default=[], metavar="KEY=VALUE",
                        help="a scene parameter ($KEY in the XML; repeatable)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first pass")


def register(subparsers: argparse._SubParsersAction) -> None:
    add_command(subparsers, "mitsuba", "render a Mitsuba 3 scene with mlvq materials",
                add_arguments, run, __doc__)


def scene_parameters(defines: list[str]) -> dict[str, str]:
    out = {}
    for item in defines:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"-D {item}: expected KEY=VALUE")
        out[key] = value
    return out


def pass_sizes(spp: int, per_pass: int) -> list[int]:
    """spp split into passes of per_pass (the last one takes the rest)."""
    if spp < 1 or per_pass < 1:
        raise ValueError(f"--spp and --pass-spp must be at least 1 (got {spp}, {per_pass})")
    sizes = [per_pass] * (spp // per_pass)
    if spp % per_pass:
        sizes.append(spp % per_pass)
    return sizes


def run(args: argparse.Namespace) -> int:
    for option, path, suffixes in (("-o", args.out, OUTPUTS), ("--png", args.png, (".png",))):
        if path is not None and Path(path).suffix.lower() not in suffixes:
            raise ValueError(f"{option} {path}: the name must end in {' or '.join(suffixes)}")
    if not Path(args.scene).is_file():
        raise ValueError(f"{args.scene}: no such scene file")
    params = scene_parameters(args.defines)
    from mlvq.clients import mitsuba as plugin  # imports Mitsuba (the extra `mitsuba`)
    mi = plugin.mi
    plugin.use_variant(args.variant, urls=urls_from(args) or None)
    t0 = time.perf_counter()
    try:
        scene = mi.load_file(args.scene, **params)
    except RuntimeError as exc:  # Mitsuba's parser, over several lines: one line here
        raise ValueError(f"{args.scene}: {' '.join(str(exc).split())}") from None
    sensor = scene.sensors()[0]
    spp = args.spp if args.spp is not None else sensor.sampler().sample_count()
    sizes = pass_sizes(spp, args.pass_spp)
    loaded = time.perf_counter()
    total = None
    done = 0
    for k, n in enumerate(sizes):
        image = mi.TensorXf(mi.render(scene, spp=n, seed=args.seed + k))
        total = image * n if total is None else total + image * n
        done += n
        spent = time.perf_counter() - loaded
        left = spent * (spp - done) / done
        tty = sys.stderr.isatty()  # a terminal: one line rewritten in place
        end, start = ("\r", "") if tty and done < spp else ("\n", "")
        print(f"{start}mitsuba: pass {k + 1} of {len(sizes)} "
              f"({done} of {spp} spp), {spent:.1f} s, about {left:.1f} s left",
              end=end, file=sys.stderr, flush=True)
    bitmap = mi.Bitmap(total / spp)
    bitmap.write(args.out)
    if args.png:
        bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=True) \
            .write(args.png)
    print(f"mitsuba: wrote {args.out}{' and ' + args.png if args.png else ''} "
          f"({bitmap.width()}x{bitmap.height()}, {spp} spp, {args.variant}) in "
          f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0

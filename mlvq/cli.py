"""The `mlvq` command. Each part of the project registers its own subcommands:

    eval, info, devices   mlvq.kernels.cli
    serve                 mlvq.service.cli
    client                mlvq.clients.cli
    render                mlvq.clients.render
    synth, compress, ...  mlvq.encoder.cli
    bench ...             mlvq.bench.cli
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from mlvq import __version__
from mlvq.errors import MLVQError

# Modules with `register(subparsers)`; each adds its subcommands with `func=` set.
SUBCOMMAND_MODULES = ("mlvq.kernels.cli", "mlvq.service.cli", "mlvq.clients.cli",
                      "mlvq.clients.render", "mlvq.encoder.cli", "mlvq.bench.cli")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mlvq", description="Evaluate, serve, build and benchmark MLVQ-compressed BTFs.")
    parser.add_argument("--version", action="version", version=f"mlvq {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (MLVQError, ValueError, KeyError, FileNotFoundError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"mlvq {args.command}: error: {message}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

"""The `mlvq` command. Each part of the project registers its own subcommands:

    eval, info, devices       mlvq.kernels.cli
    convert                   mlvq.convert            (BTFbase folders)
    serve                     mlvq.service.cli        (extra: service)
    client                    mlvq.clients.cli        (extra: client)
    render                    mlvq.clients.render     (extra: client)
    mitsuba                   mlvq.clients.mitsuba_cli (extra: mitsuba)
    synth, compress, metrics  mlvq.encoder.cli        (extra: encoder)
    bench ...                 mlvq.bench.cli

The base install (numpy, pyopencl) has the decode; a part whose extra is not installed still
lists its subcommands, and running one says which extra to install.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from typing import Callable

from mlvq import __version__
from mlvq.errors import MLVQError

# module with `register(subparsers)`, the pip extra its imports need, the subcommands it adds
SUBCOMMAND_MODULES = (
    ("mlvq.kernels.cli", None, ("eval", "info", "devices")),
    ("mlvq.convert", None, ("convert",)),
    ("mlvq.service.cli", "service", ("serve",)),
    ("mlvq.clients.cli", "client", ("client",)),
    ("mlvq.clients.render", "client", ("render",)),
    ("mlvq.clients.mitsuba_cli", "mitsuba", ("mitsuba",)),
    ("mlvq.encoder.cli", "encoder", ("synth", "compress", "metrics")),
    ("mlvq.bench.cli", None, ("bench",)),
)


def add_command(sub: argparse._SubParsersAction, name: str, help: str,
                add_arguments: Callable[[argparse.ArgumentParser], None],
                func: Callable[[argparse.Namespace], int],
                description: str | None = None) -> argparse.ArgumentParser:
    """A subcommand: its one-line help, its description (a module docstring, kept as written),
    its options and the function that runs it."""
    parser = sub.add_parser(name, help=help, description=description,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.set_defaults(func=func)
    return parser


def register_or_explain(sub: argparse._SubParsersAction, module: str, extra: str | None,
                        commands: tuple[str, ...], register: str = "register",
                        prefix: str = "") -> None:
    """Import `module` and let it add its subcommands; if a third-party package it needs is
    missing, add the subcommands anyway, each answering which extra to install."""
    try:
        getattr(importlib.import_module(module), register)(sub)
    except ModuleNotFoundError as exc:
        if exc.name is None or exc.name.split(".")[0] == "mlvq":
            raise  # our own module missing is a bug, not a missing extra
        missing, hint = exc.name, f"pip install 'mlvq[{extra or 'test'}]'"
        for command in commands:
            # no option prefix: whatever follows is taken as it is, and the run explains
            p = sub.add_parser(command, help=f"(needs {hint})", add_help=False, prefix_chars="\x00")
            p.add_argument("rest", nargs=argparse.REMAINDER)
            p.set_defaults(func=lambda args, c=prefix + command: _missing(c, missing, hint))


def _missing(command: str, package: str, hint: str) -> int:
    print(f"mlvq {command}: needs the Python package {package!r}, which is not installed: "
          f"{hint}", file=sys.stderr)
    return 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mlvq", description="Evaluate, serve, build and benchmark MLVQ-compressed BTFs.")
    parser.add_argument("--version", action="version", version=f"mlvq {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module, extra, commands in SUBCOMMAND_MODULES:
        register_or_explain(sub, module, extra, commands)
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
    except ModuleNotFoundError as exc:  # a package a subcommand imports when it runs
        if exc.name is None or exc.name.split(".")[0] == "mlvq":
            raise
        extra = next((e for _, e, commands in SUBCOMMAND_MODULES if args.command in commands), None)
        return _missing(args.command, exc.name, f"pip install 'mlvq[{extra or 'test'}]'")
    except BrokenPipeError:  # the reader of our output went away (`mlvq info | head`)
        sys.stdout = open(os.devnull, "w")
        return 0
    except (MLVQError, ValueError, KeyError, OSError) as exc:  # OSError: a path to read or write
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"mlvq {args.command}: error: {message}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

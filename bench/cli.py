"""`mlvq bench kernel|accuracy|service|rd`: each benchmark module adds its own subcommand."""

from __future__ import annotations

import argparse
import importlib

BENCH_MODULES = ("mlvq.bench.kernel", "mlvq.bench.accuracy", "mlvq.bench.service",
                 "mlvq.bench.rate_distortion")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks: print a table, write JSON",
                       description="Benchmarks that compare, in the same run, against a baseline "
                                   "(the NumPy reference, a measured machine limit, the raw kernel).")
    bench = p.add_subparsers(dest="benchmark", metavar="BENCHMARK")
    for name in BENCH_MODULES:
        importlib.import_module(name).register_bench(bench)
    p.set_defaults(func=lambda args: p.print_help() or 2)

"""`mlvq serve`: the HTTP/gRPC service (flags and MLVQ_* environment variables)."""

from __future__ import annotations

import argparse

from mlvq.service import config as cfg

EPILOG = """\
Every option is also an environment variable: MLVQ_ and the option's name in capitals with
underscores (MLVQ_PORT=9000, MLVQ_TOKEN=..., MLVQ_MATERIALS=a.mlvq:b.mlvq); a flag wins.

--material takes files and folders (a folder: every .mlvq file in it). A file that cannot be
served is logged in one line and skipped; the server exits (status 1, one line) only when
nothing is left, or with --strict when any is bad. Repository uploads and unloads need
--token (sent as Authorization: Bearer) or --allow-repository-writes.

Routes: POST /evaluate?material=NAME[&quality=PRESET|auto[&max_error=E]][&layout=angles|vectors]
(float32 rows as application/octet-stream or application/x-npy, or JSON; described at /docs),
GET /materials, GET /metrics, and the Open Inference Protocol (KServe v2): /v2,
/v2/health/{live,ready}, /v2/models/NAME[/ready|/stats|/infer], /v2/repository/...,
/v2/systemsharedmemory/... (loopback clients), and gRPC inference.GRPCInferenceService on
--grpc-port. Readiness waits until every material set is calibrated and its kernels built;
sets upload to the device again on their first request (--preload: they stay from the start)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "serve", help="serve materials over HTTP (REST and KServe v2) and gRPC",
        description="Serve MLVQ materials: batched evaluation on one OpenCL device.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    cfg.add_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mlvq.service.server import serve  # FastAPI/uvicorn load only when serving
    serve(cfg.from_args(args))
    return 0

"""`mlvq bench fuzz`: every parser of untrusted bytes, fed by Hypothesis, and the HTTP API from
its OpenAPI schema, fed by Schemathesis against a live `mlvq serve`.

Each parser must either decode its input or refuse it with its own error (BadRequest and the
service's table, MLVQFormatError for archives, ValueError for a .npy header, DecodeError for
protobuf); anything else is a crash. Inputs are random bytes and mutations (byte flips,
truncations, insertions) of valid inputs, and JSON documents of any shape. The table counts
inputs per parser and what became of them; the API run counts requests and server errors.
The test suite runs the same properties at a small size (tests/test_service_fuzz.py).

    mlvq bench fuzz [--examples 2000] [--api-examples 200] [--json PATH]
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from google.protobuf.message import DecodeError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mlvq.bench.report import Column, Table, write_json
from mlvq.cli import add_command
from mlvq.errors import MLVQFormatError
from mlvq.materialset import ArchiveLimits, MaterialSet, read_npy_header
from mlvq.service import open_inference_pb2 as pb
from mlvq.service import sampling, wire
from mlvq.service.errors import ServiceError
from mlvq.service.shared_memory import RequestRegions, SharedMemoryRegistry
from mlvq.testing import random_coords, random_material_set

# what each parser may raise for input it refuses
REFUSALS: tuple[type[BaseException], ...] = (ServiceError, MLVQFormatError, DecodeError)

_X = random_coords(5, seed=1)
_S = np.column_stack([_X[:, :2], _X[:, 4:6], np.linspace(0, 0.9, 10).reshape(5, 2)]).astype(
    np.float32)  # /sample rows: texel, view, xi1, xi2
_ARCHIVE = io.BytesIO()
random_material_set(0, materials={"first": (4, 3)}).write(_ARCHIVE)
VALID = {
    "octets": _X.tobytes(),
    "npy": wire.npy_header(_X.shape) + _X.tobytes(),
    "json": json.dumps({"material": "first", "coords": _X.tolist(), "layout": "angles"}).encode(),
    "sample octets": _S.tobytes(),
    "sample json": json.dumps({"material": "first", "rows": _S.tolist()}).encode(),
    "v2": json.dumps({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [5, 6],
                                  "data": _X.reshape(-1).tolist()},
                                 {"name": "MASK", "datatype": "BOOL", "shape": [5],
                                  "data": [True, False, True, True, False]}],
                      "outputs": [{"name": "RGB", "parameters": {"binary_data": True}}]}).encode(),
    "grpc": pb.ModelInferRequest(
        model_name="first", inputs=[pb.ModelInferRequest.InferInputTensor(
            name="COORDS", datatype="FP32", shape=[5, 6])],
        raw_input_contents=[_X.tobytes()]).SerializeToString(),
    "archive": _ARCHIVE.getvalue(),
}


def mutated(valid: bytes) -> st.SearchStrategy[bytes]:
    """`valid` with up to 8 bytes changed, then cut short or extended."""
    edits = st.lists(st.tuples(st.integers(0, len(valid) - 1), st.integers(0, 255)), max_size=8)

    def apply(args: tuple[list, int, bytes]) -> bytes:
        flips, cut, tail = args
        out = bytearray(valid)
        for at, value in flips:
            out[at] = value
        return bytes(out[:cut]) + tail
    return st.tuples(edits, st.integers(0, len(valid)), st.binary(max_size=16)).map(apply)


def inputs(valid: bytes) -> st.SearchStrategy[bytes]:
    return st.one_of(st.binary(max_size=2048), mutated(valid))


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=8) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=6),
    max_leaves=40)
PARAMS = st.fixed_dictionaries({}, optional={
    "material": st.sampled_from(["first", "", "nosuch", "a" * 100]),
    "quality": st.sampled_from(["standard", "full", "half", "auto", "", "best"]),
    "layout": st.sampled_from(["angles", "vectors", "", "polar"]),
    "max_error": st.sampled_from(["0.01", "-1", "nan", "x"])})
HEADER_LENGTHS = st.none() | st.integers(-5, 2000).map(str) | st.text(max_size=4)


def _json_body(valid: bytes) -> st.SearchStrategy[bytes]:
    return st.one_of(inputs(valid), JSON_VALUES.map(lambda v: json.dumps(v).encode()))


def _evaluate(media: str) -> Callable[..., Any]:
    return lambda body, params, mask: wire.query_from_rest(bytearray(body), media, params, mask)


def _sample(media: str) -> Callable[..., Any]:
    return lambda body, params: sampling.sample_query_from_rest(bytearray(body), media, params)


def _grpc(data: bytes) -> Any:
    return wire.query_from_grpc("first", pb.ModelInferRequest.FromString(data),
                                RequestRegions(SharedMemoryRegistry()))


# name -> (strategies of the arguments, the parser)
PARSERS: dict[str, tuple[tuple[st.SearchStrategy, ...], Callable[..., Any]]] = {
    "REST octet-stream body": ((inputs(VALID["octets"]), PARAMS, HEADER_LENGTHS),
                               _evaluate(wire.OCTETS)),
    "REST .npy body": ((inputs(VALID["npy"]), PARAMS, HEADER_LENGTHS), _evaluate(wire.NPY)),
    "REST JSON body": ((_json_body(VALID["json"]), PARAMS, st.none()), _evaluate(wire.JSON)),
    "REST /sample octet-stream body": ((inputs(VALID["sample octets"]), PARAMS),
                                       _sample(wire.OCTETS)),
    "REST /sample JSON body": ((_json_body(VALID["sample json"]), PARAMS), _sample(wire.JSON)),
    "v2 JSON and binary body": (
        (_json_body(VALID["v2"]), HEADER_LENGTHS),
        lambda body, hl: wire.query_from_v2_rest("first", body, hl, RequestRegions(SharedMemoryRegistry()))),
    "gRPC ModelInferRequest": ((inputs(VALID["grpc"]),), _grpc),
    "repository load parameters": ((JSON_VALUES,), wire.load_params_from_json),
    ".mlvq archive": ((inputs(VALID["archive"]),),
                      lambda data: MaterialSet.read(data, ArchiveLimits(max_bytes=64 << 20))),
    ".npy header": ((inputs(VALID["npy"]),), lambda data: read_npy_header(io.BytesIO(data).read)),
}


def fuzz_parser(name: str, examples: int, counts: collections.Counter | None = None) -> collections.Counter:
    """Run one parser on `examples` inputs; AssertionError (Hypothesis's, shrunk) on a crash.
    Returns how many inputs were accepted and refused."""
    strategies, parse = PARSERS[name]
    counts = collections.Counter() if counts is None else counts
    refusals = REFUSALS + ((ValueError,) if name == ".npy header" else ())

    @settings(max_examples=examples, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(st.tuples(*strategies))
    def check(args: tuple) -> None:
        try:
            parse(*args)
        except refusals:
            counts["refused"] += 1
            return
        counts["accepted"] += 1
    check()
    return counts


def fuzz_api(url: str, examples: int) -> dict:
    """Schemathesis's CLI on the live server's schema: every operation, `examples` cases each,
    checked for server errors."""
    cmd = [sys.executable, "-m", "schemathesis.cli", "run", url + "/openapi.json",
           "--checks", "not_a_server_error", "--max-examples", str(examples), "--no-color"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    return {"returncode": proc.returncode, "seconds": time.perf_counter() - t0,
            "summary": proc.stdout.strip().splitlines()[-12:]}


COLUMNS = (Column("parser", "parser", "<27"), Column("inputs", "inputs", ",d"),
           Column("accepted", "accepted", ",d"), Column("refused", "refused", ",d"),
           Column("crashes", "crashes", "d"), Column("seconds", "s", ".1f"))


def run(args: argparse.Namespace) -> int:
    table = Table(COLUMNS)
    table.note(f"each parser: {args.examples} inputs (random bytes, mutations of a valid input, "
               "JSON of any shape); a crash is any error but the parser's own refusal")
    rows, failed = [], False
    for name in PARSERS:
        t0 = time.perf_counter()
        counts: collections.Counter = collections.Counter()
        crash = None
        try:
            fuzz_parser(name, args.examples, counts)
        except Exception as exc:  # Hypothesis re-raises the shrunk crash
            crash, failed = f"{type(exc).__name__}: {exc}"[:300], True
        row = {"parser": name, "inputs": sum(counts.values()), "accepted": counts["accepted"],
               "refused": counts["refused"], "crashes": int(crash is not None),
               "seconds": time.perf_counter() - t0, "crash": crash}
        rows.append(row)
        table.add(row)
    api = None
    if args.api_examples:
        from mlvq.bench.service import Server, bench_material
        with tempfile.TemporaryDirectory() as tmp:
            path, _ = bench_material(None, Path(tmp))
            server = Server(path, "numpy", None, [])
            try:
                api = fuzz_api(f"http://127.0.0.1:{server.port}", args.api_examples)
            finally:
                server.stop()
        table.note(f"API (schemathesis, {args.api_examples} cases per operation, no server "
                   f"error allowed): exit {api['returncode']} in {api['seconds']:.0f} s")
        for line in api["summary"]:
            table.note("  " + line)
        failed = failed or api["returncode"] != 0
    if args.json:
        write_json({"examples_per_parser": args.examples, "parsers": rows, "api": api},
                   Path(args.json))
    return 1 if failed else 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--examples", type=int, default=2000, help="inputs per parser")
    parser.add_argument("--api-examples", type=int, default=200,
                        help="schemathesis cases per API operation (0: skip the API)")
    parser.add_argument("--json", help="write the results as JSON here")


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    add_command(bench_subparsers, "fuzz", "every body parser (Hypothesis) and the HTTP API "
                "(Schemathesis): no input may crash", add_arguments, run, __doc__)

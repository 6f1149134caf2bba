"""`mlvq bench service`: end-to-end rows/s and latency percentiles of `mlvq serve` over loopback,
for batch sizes 1e3..2e6 and 1..32 concurrent clients, beside the raw kernel rate measured in
the same run (in this process, before the server starts, so the two never share the CPU).

    mlvq bench service [--backend opencl] [--batches 1000,1e4,...] [--clients 1,4,32]
                       [--seconds 2] [--json PATH]
    mlvq bench service --mixed [--mixed-slices 131072,unsliced] [--seconds 10]

`--mixed` runs the render farm's mixed load instead (bench/mixed_load.py): frames back to back
and small requests every 50 ms, with the server's --slice-rows at each of --mixed-slices.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from mlvq.bench.mixed_load import FRAME_ROWS, ROUNDS, UNSLICED, post_rows, run_mixed
from mlvq.bench import stages
from mlvq.bench.report import Column, Table
from mlvq.cli import add_command
from mlvq.kernels import make_evaluator
from mlvq.materialset import MaterialSet, default_material_path
from mlvq.testing import random_coords, random_material_set, sizes_for_bytes

DEFAULT_BATCHES = "1000,10000,100000,1000000,2000000"
DEFAULT_CLIENTS = "1,4,32"
MAX_ROWS_IN_FLIGHT = 16_000_000  # skip cells beyond this (memory and minutes on 2 cores)


def _ints(text: str) -> list[int]:
    return [int(float(v)) for v in text.split(",") if v]


def bench_material(path: str | None, folder: Path) -> tuple[Path, str]:
    """The material to serve: --material, else the packaged default, else a random set."""
    if path:
        mset = MaterialSet.read(path)
        return Path(path), next(iter(mset.materials))
    try:
        default = default_material_path()
        return default, next(iter(MaterialSet.read(default).materials))
    except FileNotFoundError:
        from mlvq.materialset import Grid
        grid = Grid(n_phi=24, n_theta=7, n_alpha=13, n_beta=13)
        mset = random_material_set(0, grid=grid, sizes=sizes_for_bytes(2 << 20, grid),
                                   materials={"bench": (256, 256)})
        out = folder / "bench.mlvq"
        mset.write(out)
        return out, "bench"


def kernel_rate(path: Path, material: str, backend: str, device: str | None,
                rows: int = 2_000_000, repeats: int = 5) -> dict:
    """The evaluator alone: best and median rows/s of `repeats` dispatches of `rows` rows."""
    mset = MaterialSet.read(path)
    options = {"dtype": np.float32} if backend == "numpy" else {"device": device}
    ev = make_evaluator(mset, backend, **options)
    x = random_coords(rows, seed=1)
    ev.evaluate(material, x)  # warm-up at full size: builds, grows buffers, faults pages in
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ev.evaluate(material, x)
        times.append(time.perf_counter() - t0)
    ev.release()
    return {"rows": rows, "best_rows_per_s": rows / min(times),
            "median_rows_per_s": rows / float(np.median(times))}


class Server:
    """`mlvq serve` in its own process on a free loopback port."""

    def __init__(self, material: Path, backend: str, device: str | None, extra: list[str],
                 env: dict[str, str] | None = None):
        import socket
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        cmd = [sys.executable, "-m", "mlvq", "serve", "--material", str(material), "--port",
               str(self.port), "--grpc-port", "-1", "--backend", backend, *extra]
        if device is not None:
            cmd += ["--device", device]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     env=env)
        deadline = time.monotonic() + 120
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError("mlvq serve exited: " + self.proc.stderr.read().decode()[-2000:])
            try:
                conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=2)
                conn.request("GET", "/v2/health/ready")
                if conn.getresponse().status == 200:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("mlvq serve did not become ready")
            time.sleep(0.1)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def run_cell(port: int, material: str, rows: int, clients: int, seconds: float) -> dict:
    """`clients` threads, each on its own keep-alive connection, sending `rows`-row requests
    back to back until `seconds` have passed (at least one request each)."""
    body = random_coords(rows, seed=rows).tobytes()
    path = f"/evaluate?material={material}"
    latencies: list[list[float]] = [[] for _ in range(clients)]
    errors: list[str] = []
    start_gate = threading.Barrier(clients + 1)

    def client(k: int) -> None:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=600)

        def one() -> bool:
            error = post_rows(conn, path, body, rows)
            if error is not None:
                errors.append(error)
            return error is None
        warm = one()  # connection set up and buffers sized before the clock starts
        start_gate.wait()
        end = time.perf_counter() + seconds
        while warm and (not latencies[k] or time.perf_counter() < end):
            t0 = time.perf_counter()
            if not one():
                return
            latencies[k].append(time.perf_counter() - t0)
        conn.close()

    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    start_gate.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    flat = np.array([x for lat in latencies for x in lat])
    if errors:
        return {"rows": rows, "clients": clients, "error": errors[0]}
    return {"rows": rows, "clients": clients, "requests": int(flat.size),
            "rows_per_s": flat.size * rows / wall,
            "p50_ms": 1e3 * float(np.percentile(flat, 50)),
            "p90_ms": 1e3 * float(np.percentile(flat, 90)),
            "p99_ms": 1e3 * float(np.percentile(flat, 99))}


def run_pipelined(port: int, material: str, rows: int, chunk_rows: int, concurrency: int,
                  repeats: int = 3) -> dict:
    """One big array through the Python client (split into pipelined chunk requests)."""
    from mlvq.clients import Client
    x = random_coords(rows, seed=rows)
    times = []
    with Client(f"http://127.0.0.1:{port}", chunk_rows=chunk_rows,
                concurrency=concurrency) as client:
        client.evaluate(material, x[:1000])
        for _ in range(repeats):
            t0 = time.perf_counter()
            client.evaluate(material, x)
            times.append(time.perf_counter() - t0)
    return {"rows": rows, "chunk_rows": chunk_rows, "concurrency": concurrency,
            "rows_per_s": rows / float(np.median(times)),
            "p50_ms": 1e3 * float(np.median(times))}


def _cell(key: str, spec: str, scale: float = 1.0) -> Callable[[dict], str]:
    """A measured value; a cell that failed shows its error under `requests` instead."""
    def text(c: dict) -> str:
        if "error" in c:
            return f"error: {c['error']}" if key == "requests" else ""
        return format(c[key] * scale if scale != 1 else c[key], spec)
    return text


COLUMNS = (
    Column("rows", "rows", "9"), Column("clients", "clients", "7"),
    Column("requests", "requests", _cell("requests", "d"), 8),
    Column("rows_per_s", "M rows/s", _cell("rows_per_s", ".2f", 1e-6), 9),
    Column("of_kernel", "of kernel", _cell("of_kernel", ".0%"), 9),
    *(Column(k, k.replace("_", " "), _cell(k, ".2f"), 9) for k in ("p50_ms", "p90_ms", "p99_ms")),
)


def run(args: argparse.Namespace) -> int:
    if args.mixed:
        return mixed(args)
    batches, client_counts = _ints(args.batches), _ints(args.clients)
    with tempfile.TemporaryDirectory() as tmp:
        material_path, material = bench_material(args.material, Path(tmp))
        material = args.material_name or material
        table = Table(COLUMNS)
        table.note(f"material {material} from {material_path}; backend {args.backend}")
        kernel = kernel_rate(material_path, material, args.backend, args.device)
        table.note(f"kernel alone: {kernel['median_rows_per_s'] / 1e6:.2f} M rows/s median, "
                   f"{kernel['best_rows_per_s'] / 1e6:.2f} best ({kernel['rows']} rows a dispatch)")
        server = Server(material_path, args.backend, args.device, args.serve_arg or [])
        cells = []
        try:
            for rows in batches:
                for clients in client_counts:
                    if rows * clients > MAX_ROWS_IN_FLIGHT:
                        continue
                    cell = run_cell(server.port, material, rows, clients, args.seconds)
                    cells.append(cell)
                    if "error" not in cell:
                        cell["of_kernel"] = cell["rows_per_s"] / kernel["median_rows_per_s"]
                    table.add({"rows": rows, "clients": clients, **cell})
            pipelined = run_pipelined(server.port, material, max(batches), args.chunk_rows, 4)
            pipelined["of_kernel"] = pipelined["rows_per_s"] / kernel["median_rows_per_s"]
            table.note(f"Client.evaluate of {pipelined['rows']} rows in {args.chunk_rows}-row "
                       f"chunks, 4 in flight: {pipelined['rows_per_s'] / 1e6:.2f} M rows/s "
                       f"({100 * pipelined['of_kernel']:.0f}% of kernel), "
                       f"{pipelined['p50_ms']:.1f} ms")
            frame_stages = one_frame_stages(server.port, material, args.frame_rows, table)
        finally:
            server.stop()
        # this machine's rate drifts; a second kernel measurement brackets the run
        kernel["after"] = kernel_rate(material_path, material, args.backend, args.device)
        table.note(f"kernel alone after the run: {kernel['after']['median_rows_per_s'] / 1e6:.2f} "
                   "M rows/s median")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "backend": args.backend, "material": material, "cpu_count": os.cpu_count(),
            "kernel": kernel, "cells": cells, "pipelined_client": pipelined,
            "frame_stages": frame_stages}, indent=1))
        print(f"wrote {args.json}")
    return 0


def one_frame_stages(port: int, material: str, rows: int, table: Table) -> dict:
    """The stages of one --frame-rows request (raw float32 over REST), alone in flight, from
    the server's timers, against this machine's copy rate."""
    body = random_coords(rows, seed=3).tobytes()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=600)
    path = f"/evaluate?material={material}"
    post_rows(conn, path, body, rows)  # warm-up: buffers sized, pages faulted in
    got = stages.measure(f"http://127.0.0.1:{port}", lambda: post_rows(conn, path, body, rows))
    conn.close()
    rates = stages.copy_rates()
    stages.print_stages({"http": got}, len(body), 12 * rows, rates, table.out)
    return {"rows": rows, "stages": got, "copy_rates": rates}


def mixed(args: argparse.Namespace) -> int:
    slices = [UNSLICED if v.strip() == "unsliced" else int(float(v))
              for v in args.mixed_slices.split(",") if v.strip()]
    with tempfile.TemporaryDirectory() as tmp:
        material_path, material = bench_material(args.material, Path(tmp))
        material = args.material_name or material
        rows = run_mixed(material_path, material, args.backend, args.device,
                         args.serve_arg or [], slices, args.seconds, args.frame_rows,
                         args.mixed_rounds)
    if args.json:
        Path(args.json).write_text(json.dumps({
            "backend": args.backend, "material": material, "cpu_count": os.cpu_count(),
            "seconds": args.seconds, "mixed": rows}, indent=1))
        print(f"wrote {args.json}")
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--material", help=".mlvq file (default: the packaged default, else a "
                                           "random 8 MB set)")
    parser.add_argument("--material-name", help="material of the file to evaluate (default: first)")
    add_server_arguments(parser)
    parser.add_argument("--batches", default=DEFAULT_BATCHES, help="rows per request, comma-separated")
    parser.add_argument("--clients", default=DEFAULT_CLIENTS,
                        help="concurrent clients, comma-separated")
    parser.add_argument("--seconds", type=float, default=2.0,
                        help="duration of each cell (with --mixed: of each phase)")
    parser.add_argument("--mixed", action="store_true",
                        help="the mixed load (frames and small requests) instead of the grid")
    parser.add_argument("--mixed-slices", default="131072,unsliced",
                        help="the server's --slice-rows values the mixed load runs at, "
                             "comma-separated ('unsliced': one dispatch a request)")
    parser.add_argument("--mixed-rounds", type=int, default=ROUNDS,
                        help="turns of frames alone and mixed (the rates' median is shown)")
    parser.add_argument("--frame-rows", type=int, default=FRAME_ROWS,
                        help="rows of one frame of the mixed load (default: bench scene's "
                             "1920x1080 sphere)")
    parser.add_argument("--chunk-rows", type=int, default=1 << 18,
                        help="chunk size of the pipelined-client run")


def add_server_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of a benchmark that starts `mlvq serve` (Server) and writes JSON."""
    parser.add_argument("--backend", choices=["opencl", "numpy"], default="opencl",
                        help="the served evaluator")
    parser.add_argument("--device", help="OpenCL device index or name substring")
    parser.add_argument("--serve-arg", action="append",
                        help="extra argument for mlvq serve (repeat), e.g. --serve-arg=--batch-wait-ms=0")
    parser.add_argument("--json", help="write the results as JSON here")


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    add_command(bench_subparsers, "service", "end-to-end service throughput and latency",
                add_arguments, run, __doc__)

"""`mlvq bench soak`: `mlvq serve` under a long mixed load, every answer checked, its memory
watched. 32 clients (each on its own keep-alive connection) send requests of 1 to 100 000 rows
as raw float32, .npy, JSON and v2 binary bodies, with malformed requests and attacks mixed in
(each must get its 4xx and disturb nobody: compressed bodies, huge header values and heads,
made-up long names, symlinked shared-memory keys, reloads without the write permission). Every
200 is compared with the float64 reference; the server's RSS is sampled every second and
printed at the start, the peak and the end. After warm-up it must be
flat: the baseline is the RSS when warm-up ends, and the throughput of the first interval.
Latency percentiles are given for all answers and, apart, for small requests (up to 1 000 rows,
a renderer's preview tiles) and big ones (10 000 rows and more), which a fair device queue
keeps apart.

    mlvq bench soak [--seconds 600] [--clients 32] [--backend opencl] [--json PATH]

Exit status 1 if any answer was lost (no answer, or an unexpected status) or wrong, or memory
grew after warm-up by more than --max-growth-mb.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import random
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mlvq.bench.memory import rss_bytes
from mlvq.bench.report import Column, Table, write_json
from mlvq.bench.service import Server, add_server_arguments, bench_material
from mlvq.cli import add_command
from mlvq.kernels import make_evaluator
from mlvq.materialset import MaterialSet
from mlvq.service.probe import ATOL, RTOL
from mlvq.service.wire import npy_header
from mlvq.testing import random_coords

SIZES = (1, 10, 100, 1_000, 10_000, 100_000)
WEIGHTS = (3, 3, 3, 3, 2, 1)  # small requests are the common case; big ones come too
BODIES = ("octets", "npy", "json", "v2")
BAD_SHARE = 0.05
SMALL_ROWS = 1_000  # requests up to this size are small, the rest big, in the p99 columns
HEAD_BOMB_BYTES = 300_000  # a header past the 64 KiB head limit, whatever the read sizes


@dataclass
class Tally:
    """What the clients saw; one lock, taken once per request."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    ok: int = 0
    rows: int = 0
    refused_as_expected: int = 0
    lost: list[str] = field(default_factory=list)
    wrong: list[str] = field(default_factory=list)
    latencies: list[tuple[int, float]] = field(default_factory=list)  # (rows, seconds)


def coordinate_pool(mset: MaterialSet, material: str) -> list[tuple[np.ndarray, np.ndarray, dict]]:
    """Two arrays per size with their float64 reference answers and their request in each body
    type (all made once, so the clients only send and check)."""
    ev = make_evaluator(mset, "numpy")
    pool = []
    for k, n in enumerate(SIZES):
        for seed in (2 * k, 2 * k + 1):
            x = random_coords(n, seed=100 + seed)
            pool.append((x, ev.evaluate(material, x),
                         {kind: request_for(kind, material, x) for kind in BODIES}))
    return pool


def request_for(kind: str, material: str, x: np.ndarray) -> tuple[str, bytes, dict[str, str]]:
    """(path, body, headers) of one evaluation of `x` as a `kind` body."""
    if kind == "octets":
        return (f"/evaluate?material={material}", x.tobytes(),
                {"Content-Type": "application/octet-stream"})
    if kind == "npy":
        return (f"/evaluate?material={material}", npy_header(x.shape) + x.tobytes(),
                {"Content-Type": "application/x-npy", "Accept": "application/octet-stream"})
    if kind == "json":
        return (f"/evaluate?material={material}", json.dumps({"coords": x.tolist()}).encode(),
                {"Content-Type": "application/json", "Accept": "application/octet-stream"})
    head = json.dumps({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": list(x.shape),
                                   "parameters": {"binary_data_size": x.nbytes}}],
                       "outputs": [{"name": "RGB", "parameters": {"binary_data": True}}]}).encode()
    return (f"/v2/models/{material}/infer", head + x.tobytes(),
            {"Content-Type": "application/octet-stream",
             "Inference-Header-Content-Length": str(len(head))})


def answer_rgb(kind: str, headers: http.client.HTTPMessage, data: bytes, rows: int) -> np.ndarray:
    if kind == "v2":
        data = data[int(headers["Inference-Header-Content-Length"]):]
    return np.frombuffer(data, np.float32).reshape(rows, 3)


def bad_requests(material: str, set_name: str, symlink_key: str
                 ) -> list[tuple[str, bytes, dict[str, str], int]]:
    """Malformed requests and attacks, and the status each must get (`symlink_key`: a
    shared-memory key that is a symlink to a file outside /dev/shm)."""
    x = random_coords(8, seed=7)
    raw = x.tobytes()
    nan = x.copy()
    nan[3, 2] = np.nan
    register = "/v2/systemsharedmemory/region/soak/register"
    return [
        # issue 21: compressed, echoed, long-named, symlinked, reloaded, endless heads
        (f"/evaluate?material={material}", raw, {"Content-Encoding": "gzip"}, 415),
        (f"/evaluate?material={material}", raw, {"Mask-Length": "9" * 30_000}, 400),
        ("/evaluate?material=" + "n" * 30_000, raw, {}, 404),
        (register, b'{"key": 5, "byte_size": 8}', {"Content-Type": "application/json"}, 400),
        (register, json.dumps({"key": symlink_key, "byte_size": 8}).encode(),
         {"Content-Type": "application/json"}, 400),
        (f"/v2/repository/models/{set_name}/load", b"{}", {}, 403),
        (f"/evaluate?material={material}", raw, {"X-Pad": "a" * HEAD_BOMB_BYTES}, 431),
        (f"/evaluate?material={material}", raw[:-5], {"Content-Type": "application/octet-stream"}, 400),
        (f"/evaluate?material={material}", nan.tobytes(), {}, 400),
        ("/evaluate?material=nosuch", raw, {}, 404),
        (f"/evaluate?material={material}", raw, {"Content-Type": "text/plain"}, 415),
        (f"/evaluate?material={material}", b'{"coords": [[1, 2, 3, true, 5, 6]]}',
         {"Content-Type": "application/json"}, 400),
        (f"/evaluate?material={material}", b"\x93NUMPY\x01\x00\xff\x7f" + b" " * 300,
         {"Content-Type": "application/x-npy"}, 400),
        (f"/v2/models/{material}/infer", b'{"inputs": [{"name": "COORDS"', {}, 400),
        (f"/evaluate?material={material}&quality=best", raw, {}, 400),
    ]


def client(port: int, material: str, pool: list, bad: list, tally: Tally, stop: threading.Event,
           seed: int) -> None:
    rng = random.Random(seed)
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
    while not stop.is_set():
        if rng.random() < BAD_SHARE:
            path, body, headers, status = rng.choice(bad)
            kind, x, want = "bad", None, None
        else:
            x, want, requests = pool[2 * rng.choices(range(len(SIZES)), WEIGHTS)[0]
                                     + rng.randrange(2)]
            kind = rng.choice(BODIES)
            path, body, headers = requests[kind]
            status = 200
        t0 = time.perf_counter()
        try:
            conn.request("POST", path, body=body, headers=headers)
            response = conn.getresponse()
            data = response.read()
        except (OSError, http.client.HTTPException) as exc:
            with tally.lock:
                if status == 431:  # closed while the rest of the head was sent: as due
                    tally.refused_as_expected += 1
                else:
                    tally.lost.append(f"{kind} {path[:200]}: {type(exc).__name__}: {exc}")
            conn.close()
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
            continue
        took = time.perf_counter() - t0
        problem = None
        if response.status != status:
            problem = ("lost", f"{kind} {path[:200]}: HTTP {response.status} (expected {status}): "
                               f"{data[:200]!r}")
        elif x is not None:
            got = answer_rgb(kind, response.headers, data, len(x))
            if not np.allclose(got, want, rtol=RTOL, atol=ATOL):
                problem = ("wrong", f"{kind} {len(x)} rows: max error "
                                    f"{float(np.max(np.abs(got - want))):.3g}")
        with tally.lock:
            if problem:
                getattr(tally, problem[0]).append(problem[1])
            elif x is None:
                tally.refused_as_expected += 1
            else:
                tally.ok += 1
                tally.rows += len(x)
                tally.latencies.append((len(x), took))
    conn.close()


def _drain(stream, count: list[int]) -> None:
    for _ in stream:
        count[0] += 1


COLUMNS = (Column("elapsed_s", "elapsed s", ".0f"), Column("requests", "answers", ",d"),
           Column("refused", "4xx as due", ",d"), Column("rows_per_s", "M rows/s", ".3f"),
           Column("p50_ms", "p50 ms", ".1f"), Column("p99_ms", "p99 ms", ".1f"),
           Column("p99_small_ms", "p99 small ms", ".1f"), Column("p99_big_ms", "p99 big ms", ".1f"),
           Column("rss_mb", "RSS MB", ".0f"), Column("lost", "lost", "d"),
           Column("wrong", "wrong", "d"))


def percentiles(latencies: list[tuple[int, float]]) -> dict[str, float | None]:
    """p50 and p99 in ms of all answers, and p99 of the small and of the big ones apart."""
    lat = np.array(latencies, dtype=np.float64).reshape(-1, 2)
    small = lat[:, 0] <= SMALL_ROWS

    def ms(seconds: np.ndarray, q: float) -> float | None:
        return 1e3 * float(np.percentile(seconds, q)) if seconds.size else None
    return {"p50_ms": ms(lat[:, 1], 50), "p99_ms": ms(lat[:, 1], 99),
            "p99_small_ms": ms(lat[small, 1], 99), "p99_big_ms": ms(lat[~small, 1], 99)}


def run(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        material_path, material = bench_material(args.material, Path(tmp))
        pool = coordinate_pool(MaterialSet.read(material_path), material)
        symlink = Path(f"/dev/shm/mlvq_soak_{os.getpid()}")  # to a file outside /dev/shm
        symlink.symlink_to(material_path.resolve())
        server = Server(material_path, args.backend, args.device, args.serve_arg or [])
        log_lines: list[int] = [0]
        # the server logs each refused request: a pipe nobody reads fills, and its log call
        # then blocks the server's event loop
        drain = threading.Thread(target=_drain, args=(server.proc.stderr, log_lines), daemon=True)
        drain.start()
        try:
            bad = bad_requests(material, material_path.stem, "/" + symlink.name)
            result = soak(server, material, pool, bad, args)
        finally:
            server.stop()
            drain.join(10)
            symlink.unlink()
        result["server_log_lines"] = log_lines[0]
    result.update(backend=args.backend, material=material, material_file=material_path.name)
    if args.json:
        write_json(result, Path(args.json))
    return 0 if result["passed"] else 1


def soak(server: Server, material: str, pool: list, bad: list,
         args: argparse.Namespace) -> dict:
    table = Table(COLUMNS)
    pid = server.proc.pid
    rss_start = rss_bytes(pid)
    table.note(f"soak: {args.clients} clients for {args.seconds:.0f} s on material {material}, "
               f"backend {args.backend}; sizes {SIZES}, bodies {BODIES}, {BAD_SHARE:.0%} "
               f"malformed; server RSS at start {rss_start / 2**20:.0f} MB")
    tally, stop = Tally(), threading.Event()
    threads = [threading.Thread(target=client, args=(server.port, material, pool, bad, tally,
                                                     stop, k), daemon=True)
               for k in range(args.clients)]
    t_start = time.monotonic()
    for t in threads:
        t.start()
    warm_up = min(args.warm_up_s, args.seconds / 3)
    samples: list[tuple[float, int]] = []
    intervals: list[dict] = []
    last = (0.0, 0, 0, 0)  # elapsed, answers, rows, latency count at the last report
    next_report = args.report_s
    while (elapsed := time.monotonic() - t_start) < args.seconds:
        time.sleep(min(1.0, max(0.0, args.seconds - elapsed)))
        elapsed = time.monotonic() - t_start
        samples.append((elapsed, rss_bytes(pid)))
        if elapsed >= next_report or elapsed >= args.seconds:
            next_report += args.report_s
            with tally.lock:
                ok, rows, refused = tally.ok, tally.rows, tally.refused_as_expected
                lat = tally.latencies[last[3]:]
                lost, wrong = len(tally.lost), len(tally.wrong)
            row = {"elapsed_s": elapsed, "requests": ok, "refused": refused,
                   "rows_per_s": (rows - last[2]) / max(elapsed - last[0], 1e-9) / 1e6,
                   **percentiles(lat), "rss_mb": samples[-1][1] / 2**20, "lost": lost,
                   "wrong": wrong}
            intervals.append(row)
            table.add(row)
            last = (elapsed, ok, rows, last[3] + len(lat))
    stop.set()
    for t in threads:
        t.join(120)
    rss = np.array([r for _, r in samples])
    after = np.array([(t, r) for t, r in samples if t >= warm_up])
    rss_warm = int(after[0, 1]) if len(after) else int(rss[0])
    slope = float(np.polyfit(after[:, 0], after[:, 1], 1)[0]) * 60 if len(after) > 2 else 0.0
    growth = int(rss[-1]) - rss_warm
    flat = growth <= args.max_growth_mb * 2**20
    result = {
        "seconds": args.seconds, "clients": args.clients, "sizes": SIZES, "bodies": BODIES,
        "answers_ok": tally.ok, "rows": tally.rows, "refused_as_expected": tally.refused_as_expected,
        "lost": len(tally.lost), "wrong": len(tally.wrong),
        "lost_examples": tally.lost[:5], "wrong_examples": tally.wrong[:5],
        "rows_per_s": tally.rows / args.seconds, "small_rows": SMALL_ROWS,
        **percentiles(tally.latencies),
        "first_interval_rows_per_s": intervals[0]["rows_per_s"] * 1e6 if intervals else None,
        "last_interval_rows_per_s": intervals[-1]["rows_per_s"] * 1e6 if intervals else None,
        "rss_start_bytes": rss_start, "rss_peak_bytes": int(rss.max()),
        "rss_end_bytes": int(rss[-1]), "rss_after_warm_up_bytes": rss_warm,
        "warm_up_s": warm_up, "growth_after_warm_up_bytes": growth,
        "slope_after_warm_up_bytes_per_min": slope, "memory_flat": flat, "intervals": intervals}
    result["passed"] = not tally.lost and not tally.wrong and flat
    table.note(f"RSS start {rss_start / 2**20:.0f} MB, peak {rss.max() / 2**20:.0f} MB, end "
               f"{rss[-1] / 2**20:.0f} MB; after the {warm_up:.0f} s warm-up "
               f"{rss_warm / 2**20:.0f} MB, growth {growth / 2**20:+.1f} MB "
               f"({slope / 2**20:+.2f} MB/min): {'flat' if flat else 'GROWING'}")
    table.note(f"{tally.ok:,} answers checked against the float64 reference, "
               f"{tally.refused_as_expected:,} malformed requests refused as due; "
               f"{len(tally.lost)} lost, {len(tally.wrong)} wrong"
               + (f" (first: {(tally.lost + tally.wrong)[0]})" if tally.lost or tally.wrong
                  else ""))
    if intervals:
        table.note(f"throughput first interval {intervals[0]['rows_per_s']:.3f} M rows/s, "
                   f"last {intervals[-1]['rows_per_s']:.3f}")
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=600.0, help="how long the load runs")
    parser.add_argument("--clients", type=int, default=32, help="concurrent clients")
    parser.add_argument("--material", help=".mlvq file (default: the packaged default)")
    add_server_arguments(parser)
    parser.add_argument("--report-s", type=float, default=30.0, help="seconds between table rows")
    parser.add_argument("--warm-up-s", type=float, default=60.0,
                        help="memory is judged from here on (at most a third of the run)")
    parser.add_argument("--max-growth-mb", type=float, default=32.0,
                        help="largest RSS growth after warm-up that counts as flat")


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    add_command(bench_subparsers, "soak", "long mixed load: every answer checked, memory watched",
                add_arguments, run, __doc__)

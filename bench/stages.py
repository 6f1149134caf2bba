"""Where one request's time goes in `mlvq serve`, from the server's own timers: the sums of
/metrics' mlvq_transfer_seconds by stage (receive, parse, encode, send), mlvq_queue_seconds
(queue) and mlvq_compute_seconds (decode) before and after one request, which must be the only
one in flight. Each stage is shown against its bytes and this machine's copy rate, measured in
the same run; what the client saw beyond the server's stages is `outside` (the client's own
work, the wire, and what gRPC does before and after the handler)."""

from __future__ import annotations

import time
import urllib.request
from typing import Any, Callable

import numpy as np

from mlvq.bench.report import Column, Table

STAGES = ("receive", "parse", "queue", "decode", "encode", "send")
_SERIES = {"mlvq_queue_seconds": "queue", "mlvq_compute_seconds": "decode"}
COPY_BYTES = 64 << 20


def scrape(url: str) -> dict[str, float]:
    """Seconds summed so far per stage, over every model, and the requests answered."""
    from prometheus_client.parser import text_string_to_metric_families
    with urllib.request.urlopen(url.rstrip("/") + "/metrics", timeout=30) as r:
        text = r.read().decode()
    sums = dict.fromkeys((*STAGES, "requests"), 0.0)
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == "mlvq_request_seconds_count":
                sums["requests"] += sample.value
            if not sample.name.endswith("_sum"):
                continue
            base = sample.name[:-len("_sum")]
            stage = sample.labels.get("stage") if base == "mlvq_transfer_seconds" \
                else _SERIES.get(base)
            if stage in sums:
                sums[stage] += sample.value
    return sums


def measure(url: str, call: Callable[[], Any]) -> dict[str, float]:
    """One call's stages (seconds; None for a stage the server did not time on this path),
    `total` as the caller saw it, and the requests it made (a client that splits a frame into
    chunks in flight at once makes several: their stages add up, and overlap)."""
    before = scrape(url)
    t0 = time.perf_counter()
    call()
    total = time.perf_counter() - t0
    after = scrape(url)
    got: dict[str, Any] = {s: after[s] - before[s] if after[s] > before[s] else None
                           for s in STAGES}
    timed = sum(v for v in got.values() if v is not None)
    requests = int(after["requests"] - before["requests"])
    return {**got, "outside": total - timed if requests == 1 else None, "total": total,
            "requests": requests}


def copy_rates(nbytes: int = COPY_BYTES, repeats: int = 5) -> dict[str, float]:
    """Bytes/s of a memcpy into memory already touched (warm) and into fresh memory (each
    page faulted in on its first write, as a new buffer's are)."""
    src = np.random.default_rng(0).integers(0, 255, nbytes, np.uint8)
    dst = np.empty_like(src)
    dst[...] = src
    warm, fresh = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        dst[...] = src
        warm.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        new = np.empty_like(src)
        new[...] = src
        fresh.append(time.perf_counter() - t0)
        del new
    return {"warm_bytes_per_s": nbytes / float(np.median(warm)),
            "fresh_bytes_per_s": nbytes / float(np.median(fresh))}


def stage_bytes(bytes_in: int, bytes_out: int) -> dict[str, int]:
    """The bytes each stage handles: the rows in, the answer out, both for the decode."""
    return {"receive": bytes_in, "parse": bytes_in, "queue": 0, "decode": bytes_in + bytes_out,
            "encode": bytes_out, "send": bytes_out}


COLUMNS = (Column("path", "path", "<5"), Column("stage", "stage", "<8"),
           Column("ms", "ms", ".1f", 7), Column("mb", "MB", ".1f", 6),
           Column("gb_per_s", "GB/s", ".2f", 6),
           Column("copy_ms", "memcpy ms", ".1f", 9), Column("of_copy", "x memcpy", ".1f", 8))


def print_stages(stages: dict[str, dict], bytes_in: int, bytes_out: int, rates: dict,
                 out: Any = None) -> None:
    """A table of each path's stages: ms, bytes, rate, and the time a memcpy of those bytes
    takes at the warm copy rate."""
    table = Table(COLUMNS, out=out)
    table.note(f"stages of one frame, from the server's timers ({bytes_in / 1e6:.1f} MB in, "
               f"{bytes_out / 1e6:.1f} MB out); memcpy here {rates['warm_bytes_per_s'] / 1e9:.2f}"
               f" GB/s warm, {rates['fresh_bytes_per_s'] / 1e9:.2f} GB/s into fresh pages")
    for path, got in stages.items():
        if got["requests"] != 1:
            table.note(f"{path}: the frame went as {got['requests']} requests in flight at once; "
                       "their stages are summed")
    sizes = stage_bytes(bytes_in, bytes_out)
    for path, got in stages.items():
        for stage in (*STAGES, "outside", "total"):
            seconds, nbytes = got.get(stage), sizes.get(stage, 0)
            copy_s = nbytes / rates["warm_bytes_per_s"] if nbytes else None
            table.add({"path": path, "stage": stage,
                       "ms": None if seconds is None else 1e3 * seconds,
                       "mb": nbytes / 1e6 if nbytes else None,
                       "gb_per_s": nbytes / seconds / 1e9 if nbytes and seconds else None,
                       "copy_ms": None if copy_s is None else 1e3 * copy_s,
                       "of_copy": seconds / copy_s if copy_s and seconds is not None else None})

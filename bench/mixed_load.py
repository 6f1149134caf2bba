"""`mlvq bench service --mixed`: a render farm's mixed load on `mlvq serve`. Render nodes send
whole frames back to back (three clients, 682 280 rows each: the covered pixels of bench
scene's 1920x1080 frame) while a preview client sends a 1 000-row request every 50 ms. For each
`--slice-rows` value the server starts afresh; the small requests run alone once, then the
frames alone and both at once take turns for `--mixed-rounds` rounds (so that a load burst on a
shared machine hits both alike). The table gives the frames' median rate mixed against alone,
and the small requests' p50/p99 alone and mixed (all mixed rounds pooled)."""

from __future__ import annotations

import http.client
import threading
import time
from pathlib import Path

import numpy as np

from mlvq.bench.report import Column, Table
from mlvq.testing import random_coords

FRAME_ROWS = 682_280
FRAME_CLIENTS = 3
SMALL_ROWS = 1_000
SMALL_PERIOD_S = 0.05
UNSLICED = 1 << 24  # a slice bigger than any frame: each request is one dispatch
ROUNDS = 3


def post_rows(conn: http.client.HTTPConnection, path: str, body: bytes, rows: int) -> str | None:
    """POST raw float32 rows; None when the answer has its rows, else what went wrong."""
    conn.request("POST", path, body=body, headers={"Content-Type": "application/octet-stream"})
    response = conn.getresponse()
    data = response.read()
    if response.status != 200 or len(data) != rows * 12:
        return f"HTTP {response.status}: {data[:200]!r}"
    return None


def _frames(port: int, path: str, body: bytes, stop: threading.Event, done: list[float],
            errors: list[str]) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=600)
    while not stop.is_set():
        if (error := post_rows(conn, path, body, len(body) // 24)) is not None:
            errors.append(error)
            return
        done.append(time.perf_counter())
    conn.close()


def _small(port: int, path: str, body: bytes, stop: threading.Event, latencies: list[float],
           errors: list[str]) -> None:
    """One request every SMALL_PERIOD_S (the next at once when one took longer)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=600)
    due = time.perf_counter()
    while not stop.is_set():
        time.sleep(max(0.0, due - time.perf_counter()))
        t0 = time.perf_counter()
        if (error := post_rows(conn, path, body, SMALL_ROWS)) is not None:
            errors.append(error)
            return
        latencies.append(time.perf_counter() - t0)
        due = max(due + SMALL_PERIOD_S, t0)
    conn.close()


def phase(port: int, material: str, frames: bool, small: bool, seconds: float,
          frame_rows: int = FRAME_ROWS) -> dict:
    """One phase: the frame clients and/or the small client for `seconds` (after each has
    answered once). Frames per second from the completions inside the window."""
    path = f"/evaluate?material={material}"
    frame_body = random_coords(frame_rows, seed=1).tobytes()
    small_body = random_coords(SMALL_ROWS, seed=2).tobytes()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=600)
    for body, rows in ((frame_body, frame_rows), (small_body, SMALL_ROWS)):  # warm-up
        if (error := post_rows(conn, path, body, rows)) is not None:
            raise RuntimeError(f"mixed load warm-up: {error}")
    conn.close()
    stop, done, latencies, errors = threading.Event(), [], [], []
    threads = [threading.Thread(target=_frames, args=(port, path, frame_body, stop, done, errors))
               for _ in range(FRAME_CLIENTS if frames else 0)]
    if small:
        threads.append(threading.Thread(target=_small, args=(port, path, small_body, stop,
                                                             latencies, errors)))
    for t in threads:
        t.start()
    start = time.perf_counter()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join()
    if errors:
        raise RuntimeError(f"mixed load: {errors[0]}")
    inside = [t for t in done if t > start]
    return {"frames_per_s": (len(inside) - 1) / (inside[-1] - inside[0]) if len(inside) > 2
            else None, "small_seconds": latencies}


def _summary(phases: list[dict]) -> dict:
    """The phases' median frame rate and their small requests' pooled percentiles."""
    rates = [p["frames_per_s"] for p in phases if p["frames_per_s"] is not None]
    lat = np.array([s for p in phases for s in p["small_seconds"]])
    return {"frames_per_s": float(np.median(rates)) if rates else None,
            "small_p50_ms": 1e3 * float(np.percentile(lat, 50)) if lat.size else None,
            "small_p99_ms": 1e3 * float(np.percentile(lat, 99)) if lat.size else None,
            "small_requests": int(lat.size)}


COLUMNS = (Column("slice_rows", "slice rows", ""), Column("frames_alone", "frames/s alone", ".2f"),
           Column("frames_mixed", "frames/s mixed", ".2f"), Column("of_alone", "of alone", ".0%"),
           Column("small_p50_alone", "small p50 alone ms", ".1f"),
           Column("small_p99_alone", "small p99 alone ms", ".1f"),
           Column("small_p50_mixed", "small p50 mixed ms", ".1f"),
           Column("small_p99_mixed", "small p99 mixed ms", ".1f"))


def run_mixed(material_path: Path, material: str, backend: str, device: str | None,
              extra: list[str], slices: list[int], seconds: float,
              frame_rows: int = FRAME_ROWS, rounds: int = ROUNDS) -> list[dict]:
    from mlvq.bench.service import Server
    table = Table(COLUMNS)
    table.note(f"mixed load: {FRAME_CLIENTS} clients sending {frame_rows:,}-row frames back to "
               f"back, one sending {SMALL_ROWS:,} rows every {1e3 * SMALL_PERIOD_S:.0f} ms; "
               f"material {material}, backend {backend}, {seconds:.0f} s a phase, "
               f"{rounds} rounds")
    rows = []
    for slice_rows in slices:
        server = Server(material_path, backend, device, [*extra, "--slice-rows", str(slice_rows)])
        try:
            small = _summary([phase(server.port, material, False, True, min(seconds, 5.0),
                                    frame_rows)])
            turns = [[phase(server.port, material, True, both, seconds, frame_rows)
                      for both in (False, True)] for _ in range(rounds)]
        finally:
            server.stop()
        frames, mixed = _summary([t[0] for t in turns]), _summary([t[1] for t in turns])
        row = {"slice_rows": "unsliced" if slice_rows >= UNSLICED else f"{slice_rows:,}",
               "frames_alone": frames["frames_per_s"], "frames_mixed": mixed["frames_per_s"],
               "of_alone": mixed["frames_per_s"] / frames["frames_per_s"]
               if mixed["frames_per_s"] and frames["frames_per_s"] else None,
               "small_p50_alone": small["small_p50_ms"], "small_p99_alone": small["small_p99_ms"],
               "small_p50_mixed": mixed["small_p50_ms"], "small_p99_mixed": mixed["small_p99_ms"],
               "small_requests_mixed": mixed["small_requests"], "slice": slice_rows}
        table.add(row)
        rows.append(row)
    return rows

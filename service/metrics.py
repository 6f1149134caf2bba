"""Prometheus metrics of one service instance (its own registry, so several instances, as in
tests, never share counters) and the per-model statistics of `/v2/models/{m}/stats`."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from prometheus_client import (CollectorRegistry, Counter, Gauge, Histogram,
                               disable_created_metrics, generate_latest)

# `_created` series double every counter and histogram and carry nothing a scraper uses.
disable_created_metrics()

_LATENCY = (1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1, 2.5, 5, 10)
_ROWS = tuple(float(4 ** k) for k in range(2, 12))  # 16 .. 4M rows
MODEL = ["model", "version"]  # per-model labels, as Triton's nv_inference_* metrics have


class Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.requests = Counter("mlvq_requests", "Evaluation requests answered (model empty "
                                "when the request named none that exists)",
                                ["protocol", *MODEL], registry=r)
        self.failures = Counter("mlvq_request_failures", "Requests answered with an error",
                                ["protocol", *MODEL, "status"], registry=r)
        self.rows = Counter("mlvq_rows_evaluated", "Coordinate rows evaluated on the device",
                            MODEL, registry=r)
        self.dispatches = Counter("mlvq_dispatches", "Kernel dispatches (merged batches)",
                                  MODEL, registry=r)
        self.rows_per_dispatch = Histogram("mlvq_rows_per_dispatch", "Rows in one dispatch",
                                           buckets=_ROWS, registry=r)
        self.requests_per_dispatch = Histogram(
            "mlvq_requests_per_dispatch", "Requests merged into one dispatch",
            buckets=(1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64, 128), registry=r)
        self.dropped = Counter("mlvq_requests_dropped", "Requests dropped before launch because "
                               "their client went away", registry=r)
        self.queue_seconds = Histogram("mlvq_queue_seconds", "Time from queueing to launch",
                                       MODEL, buckets=_LATENCY, registry=r)
        self.compute_seconds = Histogram("mlvq_compute_seconds", "Device time of one dispatch "
                                         "(upload, kernel, download)", MODEL, buckets=_LATENCY,
                                         registry=r)
        self.transfer_seconds = Histogram(
            "mlvq_transfer_seconds", "A request's transport stages: receive (its HTTP body "
            "read), parse (bytes to a validated query), encode (the answer to bytes), send (the "
            "HTTP answer written to the connection)", ["stage", *MODEL], buckets=_LATENCY,
            registry=r)
        self.request_seconds = Histogram("mlvq_request_seconds", "Request latency in the server",
                                         ["protocol", *MODEL], buckets=_LATENCY, registry=r)
        self.queue_depth = Gauge("mlvq_queue_depth", "Requests waiting for the device", registry=r)
        self.resident_bytes = Gauge("mlvq_resident_bytes", "Device memory held by resident "
                                    "material sets", registry=r)
        self.resident_sets = Gauge("mlvq_resident_material_sets", "Material sets resident on the "
                                   "device", registry=r)
        self.evictions = Counter("mlvq_evictions", "Material sets evicted from the device (LRU)",
                                 registry=r)

    def exposition(self) -> bytes:
        return generate_latest(self.registry)


@dataclass
class Duration:
    count: int = 0
    ns: int = 0

    def add(self, seconds: float, count: int = 1) -> None:
        self.count += count
        self.ns += int(seconds * 1e9)

    def to_json(self) -> dict[str, int]:
        return {"count": self.count, "ns": self.ns}


@dataclass
class ModelStats:
    """Triton-style statistics of one material: inference_count counts rows, execution_count
    dispatches; durations are sums over requests."""

    name: str
    last_inference_ms: int = 0
    inference_count: int = 0
    execution_count: int = 0
    success: Duration = field(default_factory=Duration)
    fail: Duration = field(default_factory=Duration)
    queue: Duration = field(default_factory=Duration)
    compute_input: Duration = field(default_factory=Duration)
    compute_infer: Duration = field(default_factory=Duration)
    compute_output: Duration = field(default_factory=Duration)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def dispatched(self, rows: int, queue_s: list[float], compute_s: float) -> None:
        with self.lock:
            self.last_inference_ms = int(time.time() * 1000)
            self.inference_count += rows
            self.execution_count += 1
            for q in queue_s:
                self.queue.add(q)
            self.compute_infer.add(compute_s, len(queue_s))

    def finished(self, ok: bool, seconds: float, input_s: float = 0.0, output_s: float = 0.0) -> None:
        with self.lock:
            (self.success if ok else self.fail).add(seconds)
            if ok:
                self.compute_input.add(input_s)
                self.compute_output.add(output_s)

    def to_json(self) -> dict:
        with self.lock:
            return {"name": self.name, "version": "1", "last_inference": self.last_inference_ms,
                    "inference_count": self.inference_count,
                    "execution_count": self.execution_count,
                    "inference_stats": {k: getattr(self, k).to_json() for k in (
                        "success", "fail", "queue", "compute_input", "compute_infer",
                        "compute_output")},
                    "batch_stats": []}

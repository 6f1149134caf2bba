"""The one thread that owns the device: it uploads material sets (evaluators) under the memory
budget, merges queued requests of the same key into one dispatch, and scatters the answers.
Nothing else calls into the device."""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from mlvq.errors import InvalidInput
from mlvq.kernels import PRESETS, Evaluator, make_evaluator
from mlvq.kernels.calibration import AUTO, Calibration, calibration
from mlvq.kernels import parametrization as pm
from mlvq.materialset import MaterialSet
from mlvq.service.config import ServiceConfig
from mlvq.service.errors import BadRequest, Internal, NotFound, ServiceError, Unavailable
from mlvq.service.metrics import Metrics, ModelStats

logger = logging.getLogger(__name__)

# A request of this many rows goes to the device alone: its launch is amortized already, and
# merging it would copy its rows into the merged batch (7 ms a 1920x1080 frame sent in chunks).
ALONE_ROWS = 1 << 16


@dataclass(eq=False)
class LoadedSet:
    """A validated material set; `evaluator` is set while it is resident on the device and is
    only touched by the device worker."""

    name: str
    mset: MaterialSet
    source: str
    evaluator: Evaluator | None = None
    calibration: Calibration | None = None  # measured on the first upload, kept after
    resident_bytes: int = 0
    last_used: float = 0.0
    unloaded: bool = False

    @property
    def estimated_bytes(self) -> int:
        return self.resident_bytes or self.mset.nbytes


@dataclass(eq=False)
class Job:
    """One request waiting for the device. `key` decides what can share a dispatch."""

    lset: LoadedSet
    material: str
    quality: str
    layout: str
    coords: np.ndarray
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future
    max_error: float | None = None  # quality "auto" only
    queued_at: float = field(default_factory=time.perf_counter)
    cancelled: bool = False

    @property
    def key(self) -> tuple:
        return (id(self.lset), self.material, self.quality, self.layout, self.max_error)

    @property
    def rows(self) -> int:
        return self.coords.shape[0]

    def deliver(self, result: Any, error: bool = False) -> None:
        self.loop.call_soon_threadsafe(_settle, self.future, result, error)


def _settle(fut: asyncio.Future, result: Any, error: bool) -> None:
    if fut.done():  # the client went away meanwhile
        return
    if error:
        fut.set_exception(result)
    else:
        fut.set_result(result)


class DeviceWorker:
    """Runs every device call on its own thread: control tasks (uploads, releases, the
    readiness probe) first, then merged batches of jobs."""

    def __init__(self, config: ServiceConfig, metrics: Metrics, stats: Callable[[str], ModelStats]):
        self.config = config
        self.metrics = metrics
        self.stats = stats
        self.device: Any = None
        self._jobs: collections.deque[Job] = collections.deque()
        self._controls: collections.deque[Callable[[], None]] = collections.deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._resident: list[LoadedSet] = []  # worker thread only
        self._thread = threading.Thread(target=self._run, name="mlvq-device", daemon=True)

    # -- called from the event loop -----------------------------------------------------------
    def start(self) -> None:
        if self.config.backend == "opencl":
            from mlvq.kernels.opencl import Device
            self.device = Device(self.config.device)  # raises DeviceUnavailable, clearly
        self._thread.start()

    def submit(self, job: Job) -> None:
        with self._cond:
            if self._stopping:
                raise Unavailable("the server is shutting down", self.config.retry_after_s)
            if len(self._jobs) >= self.config.max_queue:
                raise Unavailable(f"the device queue is full ({self.config.max_queue} requests "
                                  "waiting); retry later", self.config.retry_after_s)
            self._jobs.append(job)
            self.metrics.queue_depth.set(len(self._jobs))
            self._cond.notify()

    def control(self, fn: Callable[[], None]) -> None:
        """Run fn on the device thread before the next dispatch (uploads, releases)."""
        with self._cond:
            self._controls.append(fn)
            self._cond.notify()

    def stop(self) -> None:
        """Finish what is queued, release every evaluator, end the thread."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive() and not self._stopping

    def make_resident(self, lset: LoadedSet) -> None:
        self.control(lambda: self._ensure_resident(lset))

    def release(self, lset: LoadedSet) -> None:
        self.control(lambda: self._release(lset))

    # -- device thread: the loop --------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._jobs and not self._controls and not self._stopping:
                    self._cond.wait()
                controls = list(self._controls)
                self._controls.clear()
            if controls:
                for fn in controls:
                    self._safe(fn)
                # while it waits, the worker must not hold the last task's set (an unloaded
                # one would never be freed), nor the last batch's coordinates
                controls = fn = None
                continue
            batch = self._take_batch()
            if batch:
                try:
                    self._dispatch(batch)
                except Exception:  # the thread must outlive any bug, or every request hangs
                    logger.exception("dispatch of %d requests failed", len(batch))
                    for job in batch:  # answered ones ignore this
                        job.deliver(Internal("the device worker failed on this request"),
                                    error=True)
                batch = job = None
            elif self._stopping:
                break
        for lset in list(self._resident):
            self._release(lset)
        logger.info("device worker stopped")

    def _safe(self, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception:
            logger.exception("device control task failed")

    def _take_batch(self) -> list[Job]:
        """The oldest job plus every queued job with the same key and under ALONE_ROWS rows,
        until the batch has ALONE_ROWS rows or the row budget would be passed; waits up to
        batch_wait_ms for more to arrive."""
        budget, wait = self.config.batch_rows, self.config.batch_wait_ms / 1000
        with self._cond:
            if not self._jobs:
                return []
            head = self._jobs.popleft()
            batch, rows = [head], head.rows
            deadline = time.perf_counter() + wait
            while rows < min(budget, ALONE_ROWS):
                keep: collections.deque[Job] = collections.deque()
                for job in self._jobs:
                    if job.key == head.key and job.rows < ALONE_ROWS and rows + job.rows <= budget:
                        batch.append(job)
                        rows += job.rows
                    else:
                        keep.append(job)
                self._jobs = keep
                left = deadline - time.perf_counter()
                if left <= 0 or self._stopping or self._controls:
                    break
                self._cond.wait(left)
            self.metrics.queue_depth.set(len(self._jobs))
        live = [j for j in batch if not (j.cancelled or j.future.done())]
        if len(live) < len(batch):
            self.metrics.dropped.inc(len(batch) - len(live))
        return live

    # -- device thread: one dispatch ----------------------------------------------------------
    def _dispatch(self, batch: list[Job]) -> None:
        """Resident evaluator, the preset ("auto" resolved on the set's calibration), one
        evaluate call for the merged rows, answers, metrics."""
        ev = self._resident_or_fail(batch)
        if ev is None:
            return
        quality = self._preset_or_fail(batch)
        if quality is None:
            return
        head = batch[0]
        coords = head.coords if len(batch) == 1 else np.concatenate([j.coords for j in batch])
        start = time.perf_counter()
        rgb = self._evaluate_or_fail(ev, batch, coords, quality)
        if rgb is None:
            return
        done = time.perf_counter()
        head.lset.resident_bytes = ev.resident_bytes  # a compact layout uploads on first use
        self._update_gauges()
        _scatter(batch, rgb, quality)
        self._record(batch, len(coords), start, done)

    def _preset_or_fail(self, batch: list[Job]) -> str | None:
        head = batch[0]
        if head.quality != AUTO:
            return head.quality
        if head.lset.calibration is None:
            error = BadRequest(f"quality 'auto' is unavailable for material set "
                               f"{head.lset.name!r}: its calibration failed (see the log)")
            for job in batch:
                job.deliver(error, error=True)
            return None
        return head.lset.calibration.resolve(head.max_error)

    def _resident_or_fail(self, batch: list[Job]) -> Evaluator | None:
        """The batch's evaluator, uploading it if needed; None once every job is answered
        with the reason it cannot be."""
        lset = batch[0].lset
        try:
            return self._ensure_resident(lset)
        except ServiceError as exc:
            error: ServiceError = exc
        except Exception as exc:
            logger.exception("upload of material set %s failed", lset.name)
            error = Internal(f"uploading material set {lset.name!r} failed: {exc}")
        for job in batch:
            job.deliver(error, error=True)
        return None

    def _evaluate_or_fail(self, ev: Evaluator, batch: list[Job], coords: np.ndarray,
                          quality: str) -> np.ndarray | None:
        """float32 [N, 3] for the merged rows; on failure the batch is answered (one request's
        trouble must not fail the others: they are retried one by one) and None returned."""
        head = batch[0]
        try:
            rgb = np.asarray(ev.evaluate(head.material, coords, quality, head.layout))
            if rgb.shape != (len(coords), 3):  # scattering it would answer others wrongly
                raise RuntimeError(f"the evaluator answered shape {list(rgb.shape)} for "
                                   f"{len(coords)} rows")
            return rgb if rgb.dtype == np.float32 else rgb.astype(np.float32)
        except InvalidInput as exc:  # the set cannot serve this quality (e.g. too big for half)
            for job in batch:
                job.deliver(BadRequest(str(exc)), error=True)
        except Exception:
            if len(batch) > 1:
                for job in batch:
                    self._dispatch([job])
                return None
            logger.exception("evaluate failed for material %s (%d rows)", head.material,
                             len(coords))
            head.deliver(Internal(f"the device failed to evaluate {len(coords)} rows of "
                                  f"{head.material!r}"), error=True)
        return None

    def _record(self, batch: list[Job], rows: int, start: float, done: float) -> None:
        m, material = self.metrics, batch[0].material
        m.rows.labels(material, "1").inc(rows)
        m.dispatches.labels(material, "1").inc()
        m.rows_per_dispatch.observe(rows)
        m.requests_per_dispatch.observe(len(batch))
        m.compute_seconds.labels(material, "1").observe(done - start)
        queue_s = [start - j.queued_at for j in batch]
        for q in queue_s:
            m.queue_seconds.labels(material, "1").observe(q)
        self.stats(material).dispatched(rows, queue_s, done - start)

    # -- device thread: residency -------------------------------------------------------------
    def _ensure_resident(self, lset: LoadedSet) -> Evaluator:
        lset.last_used = time.monotonic()
        if lset.evaluator is not None:
            return lset.evaluator
        if lset.unloaded:
            raise NotFound(f"material set {lset.name!r} was unloaded")
        self._evict_for(lset.estimated_bytes)
        t0 = time.perf_counter()
        ev = self.new_evaluator(lset.mset)
        lset.evaluator = ev
        self._resident.append(lset)
        if lset.calibration is None:
            lset.calibration = self._calibrate(lset, ev)
            # calibration prepared every preset: keep only what requests have asked for
            for quality in PRESETS:
                ev.forget(quality)
        if self.config.quality != AUTO:
            ev.prepare(self.config.quality, pm.ANGLES)
        lset.resident_bytes = ev.resident_bytes
        logger.info("material set %s resident: %d bytes in %.1f ms", lset.name,
                    lset.resident_bytes, 1000 * (time.perf_counter() - t0))
        self._update_gauges()
        return ev

    @staticmethod
    def _calibrate(lset: LoadedSet, ev: Evaluator) -> Calibration | None:
        """Each preset's error and rate on this set, for "auto" and GET /materials; a set
        whose calibration fails still serves the presets by name."""
        try:
            return calibration(ev)
        except Exception:
            logger.exception("calibration of material set %s failed", lset.name)
            return None

    def new_evaluator(self, mset: MaterialSet) -> Evaluator:
        """An evaluator of the configured backend on this worker's device (device thread)."""
        options = {"device": self.device} if self.config.backend == "opencl" \
            else {"dtype": np.float32}
        return make_evaluator(mset, self.config.backend, **options)

    def _evict_for(self, need: int) -> None:
        """Release least recently used sets until `need` more bytes fit the budget."""
        budget = self.config.device_memory_bytes
        while self._resident and sum(s.resident_bytes for s in self._resident) + need > budget:
            victim = min(self._resident, key=lambda s: s.last_used)
            logger.info("evicting material set %s (%d bytes) from the device", victim.name,
                        victim.resident_bytes)
            self.metrics.evictions.inc()
            self._release(victim)

    def _release(self, lset: LoadedSet) -> None:
        if lset.evaluator is not None:
            lset.evaluator.release()
        lset.evaluator = None
        lset.resident_bytes = 0
        if lset in self._resident:
            self._resident.remove(lset)
        self._update_gauges()

    def _update_gauges(self) -> None:
        self.metrics.resident_bytes.set(sum(s.resident_bytes for s in self._resident))
        self.metrics.resident_sets.set(len(self._resident))


def _scatter(batch: list[Job], rgb: np.ndarray, quality: str) -> None:
    """Each job its rows, the preset, and whether any row came back NaN (an invalid input row,
    for the core to name)."""
    offset = 0
    for job in batch:
        part = rgb[offset:offset + job.rows]
        job.deliver((part, quality, bool(np.isnan(part).any())))
        offset += job.rows

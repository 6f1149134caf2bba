"""The one thread that owns the device: it uploads material sets (evaluators) under the memory
budget, dispatches queued requests in the scheduler's order (scheduler.py: slices of big
requests, merged small ones), and scatters the answers. Nothing else calls into the device."""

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
from mlvq.service.scheduler import Part, Scheduler

logger = logging.getLogger(__name__)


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
    done_rows: int = 0              # rows decoded by earlier slices
    answer: np.ndarray | None = None  # float32 [rows, 3] once a first slice is decoded
    has_nan: bool = False           # a decoded row answered NaN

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
        self._jobs = Scheduler(config.slice_rows, config.batch_rows)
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
            self._jobs.add(job)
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

    def warm_up(self, lset: LoadedSet, keep: bool) -> None:
        """Upload and calibrate `lset` (building every preset's kernel: most of a first
        request's time, 10 s on a cold PoCL cache), then release it unless `keep`. The built
        kernels stay with the device, so its first request later costs an upload."""
        def task() -> None:
            if lset.unloaded:
                return
            self._ensure_resident(lset)
            if not keep:
                self._release(lset)
        self.control(task)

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
                    self._fail(batch)
                batch = None
            elif self._stopping and not self._jobs:  # every queued request answered
                break
        for lset in list(self._resident):
            self._release(lset)
        logger.info("device worker stopped")

    def _safe(self, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception:
            logger.exception("device control task failed")

    def _take_batch(self) -> list[Part]:
        """The scheduler's next dispatch; one of small requests waits up to batch_wait_ms for
        more of its key to merge. Parts of requests whose client went away are dropped."""
        wait = self.config.batch_wait_ms / 1000
        with self._cond:
            parts = self._jobs.next()
            if parts and self._jobs.mergeable(parts[0].job):
                deadline = time.perf_counter() + wait
                while sum(p.rows for p in parts) < self._jobs.merge_rows:
                    left = deadline - time.perf_counter()
                    if left <= 0 or self._stopping or self._controls:
                        break
                    self._cond.wait(left)
                    self._jobs.merge(parts)
            self.metrics.queue_depth.set(len(self._jobs))
        live = [p for p in parts if not (p.job.cancelled or p.job.future.done())]
        if len(live) < len(parts):
            self.metrics.dropped.inc(len(parts) - len(live))
        return live

    def _fail(self, batch: list[Part]) -> None:
        """Answer every request of a dispatch that failed outside the evaluate call (answered
        ones ignore it) and take their rest off the queue."""
        with self._cond:
            for part in batch:
                if part.job in self._jobs:
                    self._jobs.remove(part.job)
        for part in batch:
            part.job.deliver(Internal("the device worker failed on this request"), error=True)

    # -- device thread: one dispatch ----------------------------------------------------------
    def _dispatch(self, batch: list[Part]) -> None:
        """Resident evaluator, the preset ("auto" resolved on the set's calibration), one
        evaluate call for the parts' rows, answers (or the request back in the queue for its
        next slice), metrics."""
        jobs = [p.job for p in batch]
        ev = self._resident_or_fail(jobs)
        if ev is None:
            return
        quality = self._preset_or_fail(jobs)
        if quality is None:
            return
        head = batch[0]
        if len(batch) == 1:  # decoded where its answer goes, without a copy
            rows = slice(head.start, head.stop)
            coords, out = head.job.coords[rows], _answer(head.job)[rows]
        else:
            coords, out = np.concatenate([p.job.coords[p.start:p.stop] for p in batch]), None
        start = time.perf_counter()
        rgb = self._evaluate_or_fail(ev, batch, coords, quality, out)
        if rgb is None:
            return
        done = time.perf_counter()
        head.job.lset.resident_bytes = ev.resident_bytes  # a compact layout uploads on first use
        self._update_gauges()
        finished = _scatter(batch, rgb, quality)
        with self._cond:
            self._jobs.observe(len(coords), done - start)
            for part in batch:
                if part.job not in finished:
                    self._jobs.requeue(part.job)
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

    def _evaluate_or_fail(self, ev: Evaluator, batch: list[Part], coords: np.ndarray,
                          quality: str, out: np.ndarray | None) -> np.ndarray | None:
        """float32 [N, 3] for the parts' rows (in `out` when given); on failure the parts'
        requests are answered (one request's trouble must not fail the others: they are
        retried one by one) and None returned."""
        head = batch[0].job
        try:
            rgb = np.asarray(ev.evaluate(head.material, coords, quality, head.layout, out=out))
            if rgb.shape != (len(coords), 3):  # scattering it would answer others wrongly
                raise RuntimeError(f"the evaluator answered shape {list(rgb.shape)} for "
                                   f"{len(coords)} rows")
            return rgb if rgb.dtype == np.float32 else rgb.astype(np.float32)
        except InvalidInput as exc:  # the set cannot serve this quality (e.g. too big for half)
            for part in batch:
                part.job.deliver(BadRequest(str(exc)), error=True)
        except Exception:
            if len(batch) > 1:
                for part in batch:
                    self._dispatch([part])
                return None
            logger.exception("evaluate failed for material %s (%d rows)", head.material,
                             len(coords))
            head.deliver(Internal(f"the device failed to evaluate {head.rows} rows of "
                                  f"{head.material!r}"), error=True)
        return None

    def _record(self, batch: list[Part], rows: int, start: float, done: float) -> None:
        m, material = self.metrics, batch[0].job.material
        m.rows.labels(material, "1").inc(rows)
        m.dispatches.labels(material, "1").inc()
        m.rows_per_dispatch.observe(rows)
        m.requests_per_dispatch.observe(len(batch))
        m.compute_seconds.labels(material, "1").observe(done - start)
        # a request's queue time ends with its first slice
        queue_s = [start - p.job.queued_at for p in batch if p.start == 0]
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
        default = self.config.quality if self.config.quality != AUTO else \
            lset.calibration.resolve() if lset.calibration is not None else None
        if default is not None:  # what requests that name no quality use, in both layouts
            for layout in pm.LAYOUT_COLUMNS:
                ev.prepare(default, layout)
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


def _answer(job: Job) -> np.ndarray:
    """The request's float32 [rows, 3] answer, allocated on its first slice."""
    if job.answer is None:
        job.answer = np.empty((job.rows, 3), np.float32)
    return job.answer


def _scatter(batch: list[Part], rgb: np.ndarray, quality: str) -> set[Job]:
    """Each part its rows (a view of `rgb` for a whole request, else copied into its answer
    unless decoded there), whether any came back NaN (an invalid input row, for the
    core to name); the requests whose last rows these were are answered and returned."""
    offset, finished = 0, set()
    for part in batch:
        job, rows = part.job, rgb[offset:offset + part.rows]
        offset += part.rows
        if job.answer is None and part.rows == job.rows:
            job.answer = rows
        else:
            target = _answer(job)[part.start:part.stop]
            if not np.may_share_memory(rows, target):
                target[...] = rows
        job.has_nan = job.has_nan or bool(np.isnan(rows).any())
        job.done_rows = part.stop
        if job.done_rows == job.rows:
            job.deliver((job.answer, quality, job.has_nan))
            finished.add(job)
    return finished

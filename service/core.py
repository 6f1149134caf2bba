"""The protocol-independent core of the service: material sets, validation, the bounded queue,
the one device worker that merges requests into kernel dispatches, and the scatter of results.

Front ends (rest.py, grpc_server.py) decode a request into a `wire.Query`, await
`Core.evaluate`, and encode the answer; they never touch the device.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mlvq import __version__
from mlvq.errors import InvalidInput, MLVQFormatError
from mlvq.kernels import make_evaluator
from mlvq.kernels import parametrization as pm
from mlvq.materialset import MaterialSet, default_material_path, valid_material_name
from mlvq.service import wire
from mlvq.service.config import ServiceConfig
from mlvq.service.errors import BadRequest, Internal, NotFound, ServiceError, TooLarge, Unavailable
from mlvq.service.metrics import Metrics, ModelStats

logger = logging.getLogger(__name__)

# Above this many rows validation runs off the event loop (a thread hop costs ~0.1 ms).
_OFFLOAD_ROWS = 1 << 16


@dataclass(eq=False)
class LoadedSet:
    """A validated material set; `evaluator` is set while it is resident on the device and is
    only touched by the device worker."""

    name: str
    mset: MaterialSet
    source: str
    evaluator: Any = None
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
    queued_at: float = field(default_factory=time.perf_counter)
    cancelled: bool = False

    @property
    def key(self) -> tuple:
        return (id(self.lset), self.material, self.quality, self.layout)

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
    """The one thread that owns the device: it creates evaluators (uploads), evicts them under
    the memory budget, and runs every evaluate call; nothing else calls into the device."""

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

    # -- device thread ------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._jobs and not self._controls and not self._stopping:
                    self._cond.wait()
                controls = list(self._controls)
                self._controls.clear()
            for fn in controls:
                self._safe(fn)
            if controls:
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
        """The oldest job plus every queued job with the same key, up to the row budget; waits
        up to batch_wait_ms for more to arrive."""
        budget, wait = self.config.batch_rows, self.config.batch_wait_ms / 1000
        with self._cond:
            if not self._jobs:
                return []
            head = self._jobs.popleft()
            batch, rows = [head], head.rows
            deadline = time.perf_counter() + wait
            while rows < budget:
                keep: collections.deque[Job] = collections.deque()
                for job in self._jobs:
                    if job.key == head.key and rows + job.rows <= budget:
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

    def _dispatch(self, batch: list[Job]) -> None:
        head = batch[0]
        try:
            ev = self._ensure_resident(head.lset)
        except ServiceError as exc:
            for job in batch:
                job.deliver(exc, error=True)
            return
        except Exception as exc:
            logger.exception("upload of material set %s failed", head.lset.name)
            for job in batch:
                job.deliver(Internal(f"uploading material set {head.lset.name!r} failed: {exc}"),
                            error=True)
            return
        coords = head.coords if len(batch) == 1 else np.concatenate([j.coords for j in batch])
        start = time.perf_counter()
        try:
            rgb = np.asarray(ev.evaluate(head.material, coords, head.quality, head.layout))
            if rgb.shape != (len(coords), 3):  # scattering it would answer others wrongly
                raise RuntimeError(f"the evaluator answered shape {list(rgb.shape)} for "
                                   f"{len(coords)} rows")
        except InvalidInput as exc:  # the set cannot serve this quality (e.g. too big for half)
            for job in batch:
                job.deliver(BadRequest(str(exc)), error=True)
            return
        except Exception:
            if len(batch) > 1:  # one request's trouble must not fail the others: go one by one
                for job in batch:
                    self._dispatch([job])
                return
            logger.exception("evaluate failed for material %s (%d rows)", head.material, len(coords))
            head.deliver(Internal(f"the device failed to evaluate {len(coords)} rows of "
                                  f"{head.material!r}"), error=True)
            return
        done = time.perf_counter()
        # a compact preset's layout is uploaded on its first request
        head.lset.resident_bytes = int(getattr(ev, "resident_bytes", head.lset.resident_bytes))
        self._update_gauges()
        if rgb.dtype != np.float32:
            rgb = rgb.astype(np.float32)
        offset = 0
        for job in batch:
            job.deliver(rgb[offset:offset + job.rows])
            offset += job.rows
        m = self.metrics
        m.rows.labels(head.material).inc(len(coords))
        m.dispatches.labels(head.material).inc()
        m.rows_per_dispatch.observe(len(coords))
        m.requests_per_dispatch.observe(len(batch))
        m.compute_seconds.observe(done - start)
        queue_s = [start - j.queued_at for j in batch]
        for q in queue_s:
            m.queue_seconds.observe(q)
        self.stats(head.material).dispatched(len(coords), queue_s, done - start)

    def _ensure_resident(self, lset: LoadedSet) -> Any:
        lset.last_used = time.monotonic()
        if lset.evaluator is not None:
            return lset.evaluator
        if lset.unloaded:
            raise NotFound(f"material set {lset.name!r} was unloaded")
        budget = self.config.device_memory_bytes
        need = lset.estimated_bytes
        while self._resident and sum(s.resident_bytes for s in self._resident) + need > budget:
            victim = min(self._resident, key=lambda s: s.last_used)
            logger.info("evicting material set %s (%d bytes) from the device", victim.name,
                        victim.resident_bytes)
            self.metrics.evictions.inc()
            self._release(victim)
        options = {"device": self.device} if self.config.backend == "opencl" \
            else {"dtype": np.float32}
        t0 = time.perf_counter()
        ev = make_evaluator(lset.mset, self.config.backend, **options)
        lset.evaluator = ev
        lset.resident_bytes = int(getattr(ev, "resident_bytes", lset.mset.nbytes))
        self._resident.append(lset)
        if hasattr(ev, "prepare"):
            ev.prepare(self.config.quality, pm.ANGLES)
        logger.info("material set %s resident: %d bytes in %.1f ms", lset.name,
                    lset.resident_bytes, 1000 * (time.perf_counter() - t0))
        self._update_gauges()
        return ev

    def _release(self, lset: LoadedSet) -> None:
        if lset.evaluator is not None and hasattr(lset.evaluator, "release"):
            lset.evaluator.release()
        lset.evaluator = None
        lset.resident_bytes = 0
        if lset in self._resident:
            self._resident.remove(lset)
        self._update_gauges()

    def _update_gauges(self) -> None:
        self.metrics.resident_bytes.set(sum(s.resident_bytes for s in self._resident))
        self.metrics.resident_sets.set(len(self._resident))

    def make_resident(self, lset: LoadedSet) -> None:
        self.control(lambda: self._ensure_resident(lset))

    def release(self, lset: LoadedSet) -> None:
        self.control(lambda: self._release(lset))


class Core:
    """Material sets by name, the models (materials) they hold, and evaluation."""

    def __init__(self, config: ServiceConfig, metrics: Metrics | None = None):
        self.config = config
        self.metrics = metrics or Metrics()
        self._sets: dict[str, LoadedSet] = {}
        self._by_material: dict[str, LoadedSet] = {}
        self._stats: dict[str, ModelStats] = {}
        self._lock = threading.Lock()
        self.worker = DeviceWorker(config, self.metrics, self.stats)
        self.ready = False
        wire.check_quality(config.quality)

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Validate and register every configured material set, then start the device worker
        and make the sets resident. Errors here stop the server before it listens."""
        paths = [Path(p) for p in self.config.materials] or [default_material_path()]
        for path in paths:
            self.load_file(path)
        self.worker.start()
        for lset in list(self._sets.values()):
            self.worker.make_resident(lset)
        self.worker.control(self._became_ready)  # after the uploads and kernel builds

    def _became_ready(self) -> None:
        self.ready = True
        logger.info("serving %d materials from %d sets on backend %s", len(self._by_material),
                    len(self._sets), self.config.backend)

    def stop(self) -> None:
        self.ready = False
        self.worker.stop()

    # -- material sets ------------------------------------------------------------------------
    def load_file(self, path: Path, name: str | None = None) -> LoadedSet:
        if not path.is_file():
            raise NotFound(f"material file {str(path)!r} does not exist")
        try:
            mset = MaterialSet.read(path)
        except MLVQFormatError as exc:
            raise BadRequest(f"{path}: {exc}") from None
        return self.register(name or path.stem, mset, str(path))

    def load_bytes(self, name: str, data: bytes) -> LoadedSet:
        try:
            mset = MaterialSet.read(data)
        except MLVQFormatError as exc:
            raise BadRequest(f"uploaded material set {name!r}: {exc}") from None
        return self.register(name, mset, "(uploaded)")

    def load_from_repository(self, name: str) -> LoadedSet:
        """Load NAME.mlvq from the model repository; a loaded name is reloaded from its file."""
        if not valid_material_name(name):
            raise BadRequest(f"model name {name!r} must match [A-Za-z0-9._-]{{1,64}}")
        repo = self.config.model_repository
        if repo:
            path = Path(repo) / f"{name}.mlvq"
            if path.is_file():
                return self.load_file(path, name)
        with self._lock:
            lset = self._sets.get(name) or self._by_material.get(name)
        if lset is not None and Path(lset.source).is_file():
            return self.load_file(Path(lset.source), lset.name)
        where = f"in the model repository {repo!r}" if repo else \
            "(no --model-repository is configured; upload the file as parameter \"file:...\")"
        raise NotFound(f"no material set {name!r} {where}")

    def register(self, name: str, mset: MaterialSet, source: str) -> LoadedSet:
        if not valid_material_name(name):
            raise BadRequest(f"material set name {name!r} must match [A-Za-z0-9._-]{{1,64}}")
        if mset.nbytes > self.config.device_memory_bytes:
            raise TooLarge(f"material set {name!r} needs about {mset.nbytes} bytes on the device; "
                           f"the budget is {self.config.device_memory_bytes} "
                           "(--device-memory-bytes)")
        lset = LoadedSet(name, mset, source)
        with self._lock:
            old = self._sets.get(name)
            for material in mset.materials:
                owner = self._by_material.get(material)
                if owner is not None and owner is not old:
                    raise BadRequest(f"material {material!r} of set {name!r} is already served "
                                     f"from set {owner.name!r}; unload that set first")
            if old is not None:
                self._forget(old)
            self._sets[name] = lset
            for material in mset.materials:
                self._by_material[material] = lset
                self._stats.setdefault(material, ModelStats(material))
        logger.info("loaded material set %s from %s: materials %s", name, source,
                    ", ".join(mset.materials))
        if self.ready:
            self.worker.make_resident(lset)
        return lset

    def unload(self, name: str) -> LoadedSet:
        """Unload a set by its name, or the set holding the material `name`."""
        with self._lock:
            lset = self._sets.get(name) or self._by_material.get(name)
            if lset is None:
                raise NotFound(self._unknown(name))
            self._forget(lset)
        logger.info("unloaded material set %s", lset.name)
        return lset

    def _forget(self, lset: LoadedSet) -> None:
        lset.unloaded = True
        del self._sets[lset.name]
        for material in lset.mset.materials:
            if self._by_material.get(material) is lset:
                del self._by_material[material]
        self.worker.release(lset)

    def _unknown(self, material: str) -> str:
        known = ", ".join(sorted(self._by_material)) or "none"
        return f"unknown material {material!r} (loaded: {known})"

    def lookup(self, material: str | None) -> tuple[str, LoadedSet]:
        with self._lock:
            if material is None:
                if len(self._by_material) == 1:
                    material = next(iter(self._by_material))
                else:
                    raise BadRequest("no material given (parameter material=NAME); loaded: "
                                     + (", ".join(sorted(self._by_material)) or "none"))
            lset = self._by_material.get(material)
            if lset is None:
                raise NotFound(self._unknown(material))
            return material, lset

    def stats(self, material: str) -> ModelStats:
        with self._lock:
            return self._stats.setdefault(material, ModelStats(material))

    def model_stats(self, material: str | None) -> list[dict]:
        if material is not None:
            self.lookup(material)
            return [self.stats(material).to_json()]
        with self._lock:
            names = sorted(self._by_material)
        return [self.stats(m).to_json() for m in names]

    def materials(self) -> list[dict[str, Any]]:
        with self._lock:
            sets = list(self._sets.values())
        out = []
        for lset in sets:
            for mat in lset.mset.materials.values():
                out.append({"name": mat.name, "set": lset.name, "width": mat.width,
                            "height": mat.height, "color_model": lset.mset.color_model,
                            "resident": lset.evaluator is not None, "source": lset.source})
        return sorted(out, key=lambda m: m["name"])

    def repository_index(self) -> list[dict[str, str]]:
        entries = {m["name"]: {"name": m["name"], "version": "1", "state": "READY", "reason": ""}
                   for m in self.materials()}
        repo = self.config.model_repository
        if repo and Path(repo).is_dir():
            with self._lock:
                loaded = set(self._sets) | set(self._by_material)
            for path in sorted(Path(repo).glob("*.mlvq")):
                if path.stem not in loaded:
                    entries[path.stem] = {"name": path.stem, "version": "1",
                                          "state": "UNAVAILABLE", "reason": "unloaded"}
        return list(entries.values())

    def server_metadata(self) -> dict[str, Any]:
        return {"name": "mlvq", "version": __version__,
                "extensions": ["binary_tensor_data", "model_repository", "statistics"]}

    def model_metadata(self, material: str) -> dict[str, Any]:
        material, _ = self.lookup(material)
        return {"name": material, "versions": ["1"], "platform": "mlvq",
                "inputs": [{"name": wire.INPUT, "datatype": "FP32", "shape": [-1, 6]},
                           {"name": wire.MASK_INPUT, "datatype": "BOOL", "shape": [-1]}],
                "outputs": [{"name": wire.OUTPUT, "datatype": "FP32", "shape": [-1, 3]}]}

    @property
    def live(self) -> bool:
        return self.worker.alive

    # -- evaluation ---------------------------------------------------------------------------
    async def evaluate(self, material: str | None, query: wire.Query) -> tuple[str, np.ndarray]:
        """Validate, queue, await the device; float32 [N, 3] in request order. Rows the mask
        marks as having no surface are (0, 0, 0) and never reach the device."""
        material, lset = self.lookup(material)
        if not self.ready:
            raise Unavailable("the server is not ready", self.config.retry_after_s)
        quality = wire.check_quality(query.quality) or self.config.quality
        layout = wire.check_layout(query.layout)
        coords = query.coords
        width = pm.LAYOUT_WIDTH[layout]
        if coords.ndim != 2 or coords.shape[1] != width:
            raise BadRequest(f"coordinates have shape {list(coords.shape)}; the {layout} layout "
                             f"takes [N, {width}]")
        mask = wire.check_mask(query.mask, coords.shape[0])
        if coords.shape[0] > _OFFLOAD_ROWS:
            covered = await asyncio.get_running_loop().run_in_executor(
                None, _prepare, coords, layout, mask)
        else:
            covered = _prepare(coords, layout, mask)
        rgb = await self._run(lset, material, quality, layout, covered)
        if mask is None:
            return material, rgb
        full = np.zeros((coords.shape[0], 3), np.float32)
        full[mask] = rgb
        return material, full

    async def _run(self, lset: LoadedSet, material: str, quality: str, layout: str,
                   coords: np.ndarray) -> np.ndarray:
        if coords.shape[0] == 0:
            return np.zeros((0, 3), np.float32)
        loop = asyncio.get_running_loop()
        job = Job(lset, material, quality, layout, coords, loop, loop.create_future())
        self.worker.submit(job)
        try:
            return await job.future
        except asyncio.CancelledError:
            job.cancelled = True  # dropped before launch if still queued
            raise


def _prepare(coords: np.ndarray, layout: str, mask: np.ndarray | None) -> np.ndarray:
    """Validation (and compaction under a mask) before anything is queued."""
    if mask is None:
        wire.validate_coords(coords, layout)
        return coords
    rows = np.flatnonzero(mask)
    covered = coords[rows]
    wire.validate_coords(covered, layout, rows)
    return covered

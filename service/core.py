"""Evaluation, the protocol-independent core of the service: its life cycle (start, readiness,
stop) and `evaluate`, which queues a validated `wire.Query` for the device worker and scatters
the answer back over the request's mask.

The material registry (registry.py), the model repository (repository.py) and the device
worker (worker.py) are its parts; the dataplane (dataplane.py) is the one thing that calls it.
"""

from __future__ import annotations

import asyncio
import logging

import numpy as np

from mlvq.errors import MLVQError
from mlvq.kernels.calibration import AUTO
from mlvq.materialset import default_material_path
from mlvq.service import wire
from mlvq.service.config import ServiceConfig, material_files
from mlvq.service.errors import ServiceError, Unavailable
from mlvq.service.metrics import Metrics, ModelStats
from mlvq.service.probe import run_probe
from mlvq.service.registry import MaterialRegistry
from mlvq.service.repository import ModelRepository
from mlvq.service.worker import DeviceWorker, Job, LoadedSet

logger = logging.getLogger(__name__)


class StartupError(MLVQError):
    """The configured materials leave nothing to serve (or --strict and one was bad)."""


class Core:
    def __init__(self, config: ServiceConfig, metrics: Metrics | None = None):
        self.config = config
        self.metrics = metrics or Metrics()
        self.registry = MaterialRegistry(config.device_memory_bytes, self._added, self._removed)
        self.repository = ModelRepository(self.registry, config.model_repository,
                                          config.host_memory_budget)
        self.worker = DeviceWorker(config, self.metrics, self.registry.stats)
        self.ready = False
        wire.check_quality(config.quality)

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Register the configured material sets (unless `load_materials` did), start the
        device worker, warm every set up (calibrated, kernels built; kept on the device with
        --preload, else uploaded again on its first request) and run the readiness probe:
        ready means a request is answered at its usual speed, `auto` included."""
        if not self.registry.sets():
            self.load_materials()
        self.worker.start()
        for lset in self.registry.sets():
            self.worker.warm_up(lset, keep=self.config.preload)
        self.worker.control(self._probe)  # after the warm-ups: readiness waits for them

    def load_materials(self) -> None:
        """Validate and register every --material file (a folder: its .mlvq files; none: the
        packaged default). A file that cannot be served is logged in one line and skipped;
        StartupError when none is left, or with --strict when any was skipped."""
        if self.config.materials:
            files, problems = material_files(self.config.materials)
        else:
            files, problems = [default_material_path()], []
        for path in files:
            try:
                self.repository.load_file(path)
            except ServiceError as exc:
                problems.append(exc.message)
        for problem in problems:
            logger.error("not serving %s", problem)
        if problems and (self.config.strict or not self.registry.sets()):
            why = "--strict is given" if self.registry.sets() else "no material set is left"
            raise StartupError(f"{len(problems)} of the --material entries cannot be served "
                               f"and {why}")

    def _probe(self) -> None:
        """Device thread: ready once the probe evaluates correctly (logged if it does not)."""
        try:
            run_probe(self.worker.new_evaluator, self.config.quality)
        except Exception:
            logger.exception("not ready: the readiness probe failed")
            return
        self.ready = True
        logger.info("serving %d materials from %d sets on backend %s",
                    len(self.registry.material_names()), len(self.registry.sets()),
                    self.config.backend)

    def stop(self) -> None:
        self.ready = False
        self.worker.stop()

    @property
    def live(self) -> bool:
        return self.worker.alive

    def _added(self, lset: LoadedSet) -> None:
        """A set loaded through the repository (`start` warms up the configured ones): warmed
        up by its first request, or here with --preload."""
        if self.ready and self.config.preload:
            self.worker.warm_up(lset, keep=True)

    def _removed(self, lset: LoadedSet) -> None:
        self.worker.release(lset)

    def stats(self, material: str) -> ModelStats:
        return self.registry.stats(material)

    # -- evaluation ---------------------------------------------------------------------------
    def calibration(self, material: str) -> dict | None:
        """Each preset's measured error and rate on the material's set (kernels.calibration),
        once the set has been resident; None before."""
        _, lset = self.registry.lookup(material)
        return lset.calibration.to_json() if lset.calibration is not None else None

    async def evaluate(self, query: wire.Query) -> wire.Answer:
        """Queue, await the device; float32 [N, 3] in request order and the preset used (what
        "auto" chose). Rows the mask marks as having no surface are (0, 0, 0) and never reached
        the device. A row the device answered with NaN is looked up in the request: an invalid
        one fails the request with BadRequest naming it."""
        material, lset = self.registry.lookup(query.material)
        if not self.ready:
            raise Unavailable("the server is not ready", self.config.retry_after_s)
        quality = query.quality or self.config.quality
        rgb, used, has_nan = await self._run(lset, material, quality, query, query.coords)
        if has_nan:
            await self._name_invalid_row(query)
        if query.mask is not None:
            full = np.empty((query.rows, 3), np.float32)
            full[~query.mask] = 0.0
            full[query.mask] = rgb
            rgb = full
        return wire.Answer(material, rgb, used)

    @staticmethod
    async def _name_invalid_row(query: wire.Query) -> None:
        """BadRequest naming the request's first invalid row, if it has one (a NaN answer
        from valid rows, which only absurd codebooks give, is returned as it is)."""
        rows = None if query.mask is None else np.flatnonzero(query.mask)
        await asyncio.get_running_loop().run_in_executor(
            None, wire.validate_coords, query.coords, query.layout, rows)

    async def _run(self, lset: LoadedSet, material: str, quality: str, query: wire.Query,
                   coords: np.ndarray) -> tuple[np.ndarray, str, bool]:
        if coords.shape[0] == 0 and quality != AUTO:
            return np.zeros((0, 3), np.float32), quality, False
        loop = asyncio.get_running_loop()
        job = Job(lset, material, quality, query.layout, coords, loop, loop.create_future(),
                  query.max_error)
        self.worker.submit(job)
        try:
            return await job.future
        except asyncio.CancelledError:
            job.cancelled = True  # dropped before launch if still queued
            raise

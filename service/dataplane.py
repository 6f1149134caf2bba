"""The dataplane: every rule of the service API, once, for all transports. REST (rest.py) and
gRPC (grpc_server.py) only decode a request (with wire.py), call one method here, and encode
the answer; the bearer-token rule, the model-version check, readiness, metadata, the repository
(load parameters, index filter, write permission), system shared memory (who may register, the
output write) and the observation of inference requests (metrics and per-model statistics)
live here and nowhere else.

Operations a transport names for `authorize`: "live" and "ready" (the health probes, open
without a token) and anything else (which needs the token when one is set).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import time
from typing import Any, Awaitable, Callable, TypeVar

import numpy as np

from mlvq import __version__
from mlvq.kernels import parametrization as pm
from mlvq.kernels.calibration import QUALITIES
from mlvq.service import json_process, wire
from mlvq.service.config import ServiceConfig
from mlvq.service.core import Core
from mlvq.service.errors import (BadRequest, Forbidden, NotFound, ServiceError, Unauthorized,
                                 Unavailable)
from mlvq.service.http_limits import BodyBudget
from mlvq.service.metrics import Metrics
from mlvq.service.shared_memory import RequestRegions, SharedMemoryRegistry

T = TypeVar("T")

PROBES = frozenset({"live", "ready"})  # health probes need no token
EXTENSIONS = ["binary_tensor_data", "model_repository", "statistics", "system_shared_memory"]
# Bodies above this many bytes are decoded off the event loop where decoding can take long (a
# thread hop costs ~0.1 ms on an idle machine, 5-15 ms on a busy one; 1 MiB of JSON rows
# takes ~10 ms to parse).
OFFLOAD_BYTES = 1 << 20


def _never(query: wire.Query) -> bool:
    return False


class DataPlane:
    def __init__(self, core: Core):
        self.core = core
        self._expected = f"Bearer {core.config.token}".encode() if core.config.token else None
        self.shared_memory = SharedMemoryRegistry()
        self.bodies = BodyBudget(core.config.inflight_budget, core.config.retry_after_s)
        self._stopped = asyncio.Event()  # set by `drain`

    @property
    def config(self) -> ServiceConfig:
        return self.core.config

    @property
    def metrics(self) -> Metrics:
        return self.core.metrics

    # -- rules --------------------------------------------------------------------------------
    def authorize(self, operation: str, credential: str | bytes | None) -> None:
        """Raise Unauthorized unless `credential` (the Authorization header or gRPC metadata
        value) is the bearer token, for every operation but the probes."""
        if self._expected is None or operation in PROBES:
            return
        given = credential.encode() if isinstance(credential, str) else (credential or b"")
        if not hmac.compare_digest(given, self._expected):
            raise Unauthorized("missing or wrong bearer token (Authorization: Bearer ...)")

    @staticmethod
    def model(name: str, version: str | None) -> str:
        """The model named by a v2 route or message: every material has only version 1."""
        if version not in (None, "", "1"):
            raise NotFound(f"model {name!r} has only version 1, not {version!r}")
        return name

    def failed(self, protocol: str, exc: ServiceError, model: str = "") -> None:
        """Count an error answer; gRPC counts its status code's name, HTTP its status."""
        status = exc.grpc_code.name if protocol == "grpc" else str(exc.http_status)
        self.metrics.failures.labels(protocol, self._label(model), "1", status).inc()

    def _label(self, model: str) -> str:
        """A served material's name, else "": a client's made-up names never become series."""
        return model if model and self.core.registry.serves(model) else ""

    # -- health -------------------------------------------------------------------------------
    @property
    def live(self) -> bool:
        return self.core.live

    @property
    def ready(self) -> bool:
        """The readiness probe passed on the device and the worker runs."""
        return self.core.ready and self.core.live

    def model_ready(self, name: str, version: str | None = None) -> bool:
        self.core.registry.lookup(self.model(name, version))
        return self.ready

    # -- metadata -----------------------------------------------------------------------------
    def server_metadata(self) -> dict[str, Any]:
        return {"name": "mlvq", "version": __version__, "extensions": list(EXTENSIONS)}

    def model_metadata(self, name: str, version: str | None = None) -> dict[str, Any]:
        """v2 model metadata. COORDS is [-1, width] for the layout named by the `layout`
        parameter; `parameters.layouts` gives each layout's shape and columns."""
        material, _ = self.core.registry.lookup(self.model(name, version))
        layouts = {layout: {"shape": [-1, len(columns)], "columns": list(columns)}
                   for layout, columns in pm.LAYOUT_COLUMNS.items()}
        return {"name": material, "versions": ["1"], "platform": "mlvq",
                "inputs": [{"name": wire.INPUT, "datatype": "FP32", "shape": [-1, -1]},
                           {"name": wire.MASK_INPUT, "datatype": "BOOL", "shape": [-1]}],
                "outputs": [{"name": wire.OUTPUT, "datatype": "FP32", "shape": [-1, 3]}],
                "parameters": {"layouts": layouts, "default_layout": pm.ANGLES,
                               "qualities": list(QUALITIES),
                               "default_quality": self.config.quality,
                               "calibration": self.core.calibration(material)}}

    def model_stats(self, name: str | None, version: str | None = None) -> list[dict]:
        return self.core.registry.model_stats(self.model(name, version) if name else None)

    def materials(self) -> list[dict[str, Any]]:
        return self.core.registry.materials()

    # -- repository ---------------------------------------------------------------------------
    def repository_index(self, ready_only: bool) -> list[dict[str, str]]:
        return self.core.repository.index(ready_only)

    async def load(self, name: str, params: dict[str, Any]) -> None:
        """Load `name` from an uploaded file (parameter "file:<name>", bytes) or from the
        repository folder."""
        files = []
        for key, value in params.items():
            if not key.startswith("file:"):
                raise BadRequest(f"unknown load parameter {key!r}; send the .mlvq file as "
                                 "\"file:NAME.mlvq\", or load NAME.mlvq from the repository")
            files.append(value)
        if len(files) > 1:
            raise BadRequest("send one .mlvq file per load request")
        if files:
            self._check_writes("load an uploaded file")
        elif self.core.registry.find(name) is not None:  # a reload stops what clients are served
            self._check_writes("reload a served material set")
        repo, loop = self.core.repository, asyncio.get_running_loop()
        if files:
            await loop.run_in_executor(None, repo.load_bytes, name, files[0])
        else:
            await loop.run_in_executor(None, repo.load, name)

    def unload(self, name: str) -> None:
        self._check_writes("unload a material set")
        self.core.registry.unload(name)

    def _check_writes(self, what: str) -> None:
        """Repository writes change what everyone is served: only behind a token (checked by
        `authorize` before this), or where the operator allows them openly."""
        if not self.config.repository_writes:
            raise Forbidden(f"the repository API may not {what} on this server: start it with "
                            "--token (and send the token) or --allow-repository-writes")

    # -- system shared memory -----------------------------------------------------------------
    # Only a client on this host (loopback) may use the extension: a remote one could
    # otherwise read or overwrite any object this server can open, or see and drop the
    # regions of local clients.
    def register_shared_memory(self, name: str, key: Any, offset: Any, byte_size: Any,
                               local: bool) -> None:
        """Open a client's shared-memory object under `name`."""
        _check_local(local)
        self.shared_memory.register(name, key, offset, byte_size)

    def unregister_shared_memory(self, local: bool, name: str = "") -> None:
        _check_local(local)
        self.shared_memory.unregister(name)

    def shared_memory_status(self, local: bool, name: str = "") -> list[dict[str, Any]]:
        _check_local(local)
        return self.shared_memory.status(name)

    def _write_output(self, query: wire.Query, answer: wire.Answer) -> None:
        """The answer's rows into the request's output region (written, never mapped: see
        shared_memory.py)."""
        region = query.output_region
        rgb = np.ascontiguousarray(answer.rgb, wire.F32)
        self.shared_memory.write(region.region, region.offset, memoryview(rgb).cast("B"),
                                 f"output {wire.OUTPUT}")

    # -- stopping -----------------------------------------------------------------------------
    def drain(self, after_s: float) -> None:
        """The server is stopping (on the event loop): inference requests still unanswered
        after `after_s` get 503 / UNAVAILABLE with Retry-After, where the transport's graceful
        timeout would cancel them into a bare 500 or CANCELLED."""
        asyncio.get_running_loop().call_later(after_s, self._stopped.set)

    async def _unless_stopped(self, work: Awaitable[T]) -> T:
        return await unless(work, self._stopped.wait(), lambda: Unavailable(
            "the server is shutting down; retry (another replica, or this one once it is "
            "back)", self.config.retry_after_s))

    # -- inference ----------------------------------------------------------------------------
    async def infer(self, protocol: str, decode: Callable[[wire.Regions], wire.Query], size: int,
                    encode: Callable[[wire.Query, wire.Answer], T],
                    started: float | None = None,
                    guard: Callable[[Awaitable[Any]], Awaitable[Any]] | None = None,
                    views: bool = False,
                    json_answer: Callable[[wire.Query], bool] = _never) -> T:
        """`_infer`, answered 503 / UNAVAILABLE if the server stops first (`drain`)."""
        return await self._unless_stopped(self._infer(protocol, decode, size, encode, started,
                                                      guard, views, json_answer))

    async def _infer(self, protocol: str, decode: Callable[[wire.Regions], wire.Query],
                     size: int, encode: Callable[[wire.Query, wire.Answer], T],
                     started: float | None,
                     guard: Callable[[Awaitable[Any]], Awaitable[Any]] | None,
                     views: bool, json_answer: Callable[[wire.Query], bool]) -> T:
        """Decode (off the event loop above OFFLOAD_BYTES, unless `views` says the decode
        only makes views of the body), evaluate, encode (off the event loop when
        `json_answer` says the answer is JSON, of many rows), observe. `decode` reads
        shared-memory inputs through the regions it is given, which account them in the
        in-flight budget until the answer is encoded. `started` is when the transport began
        receiving the request (its body is in hand now); `guard` wraps the wait for the device
        (REST cancels it when the client goes away)."""
        received = time.perf_counter()
        t0 = received if started is None else started
        model = ""
        loop = asyncio.get_running_loop()
        try:
            with self.bodies.account() as take:
                regions = RequestRegions(self.shared_memory, take)
                # `size` cannot count tensors that a request takes from shared memory
                if not views and (size > OFFLOAD_BYTES or self.shared_memory.active):
                    query = await loop.run_in_executor(None, decode, regions)
                else:
                    query = decode(regions)
                model = query.material or ""
                t1 = time.perf_counter()
                work = self.core.evaluate(query)
                answer = await (guard(work) if guard else work)
                model = answer.material
                t2 = time.perf_counter()
                big = answer.rgb.nbytes > json_process.ARRAY_THRESHOLD
                if query.output_region is not None:
                    if big:
                        await loop.run_in_executor(None, self._write_output, query, answer)
                    else:
                        self._write_output(query, answer)
                # a JSON answer holds the GIL; binary ones are views
                if big and json_answer(query):
                    encoded = await loop.run_in_executor(None, encode, query, answer)
                else:
                    encoded = encode(query, answer)
            t3 = time.perf_counter()
        except BaseException:
            label = self._label(model)
            self.metrics.requests.labels(protocol, label, "1").inc()
            if label:
                self.core.stats(label).finished(False, time.perf_counter() - t0)
            raise
        self.metrics.requests.labels(protocol, model, "1").inc()
        self._observe(protocol, model, t0, received, t1, t2, t3)
        return encoded

    def sent(self, model: str, seconds: float) -> None:
        """An HTTP answer took `seconds` to write to its connection."""
        self.metrics.transfer_seconds.labels("send", model, "1").observe(seconds)

    def _observe(self, protocol: str, model: str, t0: float, received: float, t1: float,
                 t2: float, t3: float) -> None:
        m = self.metrics
        if received > t0:  # gRPC receives the message before the handler runs
            m.transfer_seconds.labels("receive", model, "1").observe(received - t0)
        m.transfer_seconds.labels("parse", model, "1").observe(t1 - received)
        m.transfer_seconds.labels("encode", model, "1").observe(t3 - t2)
        m.request_seconds.labels(protocol, model, "1").observe(t3 - t0)
        self.core.stats(model).finished(True, t3 - t0, t1 - t0, t3 - t2)


def _check_local(local: bool) -> None:
    if not local:
        raise Forbidden("system shared memory is for clients on the server's host; use it "
                        "over loopback")


async def unless(work: Awaitable[T], stop: Awaitable[Any],
                 refusal: Callable[[], BaseException]) -> T:
    """`work`'s result, unless `stop` completes first: then `work` is cancelled (a queued job
    is dropped) and `refusal()` raised. Cancelling the caller cancels `work` too."""
    task = asyncio.ensure_future(work)
    other = asyncio.ensure_future(stop)
    try:
        await asyncio.wait({task, other}, return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        task.cancel()
        raise
    finally:
        other.cancel()
    if not task.done():
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task
        raise refusal()
    return task.result()

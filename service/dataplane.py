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
from mlvq.service.errors import BadRequest, Forbidden, NotFound, ServiceError, Unauthorized
from mlvq.service.http_limits import BodyBudget
from mlvq.service.metrics import Metrics
from mlvq.service.shared_memory import SharedMemoryRegistry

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
    def register_shared_memory(self, name: str, key: str, offset: Any, byte_size: Any,
                               local: bool) -> None:
        """Map a client's shared-memory object; only a client on this host (loopback) may:
        a remote one could otherwise read or overwrite any object this server can open."""
        if not local:
            raise Forbidden("system shared memory is for clients on the server's host; "
                            "register regions over loopback")
        self.shared_memory.register(name, key, offset, byte_size)

    def unregister_shared_memory(self, name: str = "") -> None:
        self.shared_memory.unregister(name)

    def shared_memory_status(self, name: str = "") -> list[dict[str, Any]]:
        return self.shared_memory.status(name)

    def _output_array(self, query: wire.Query) -> np.ndarray | None:
        """The request's output region as float32 [N, 3], for the device to decode into."""
        region = query.output_region
        if region is None:
            return None
        nbytes = query.rows * 3 * wire.F32.itemsize
        view = self.shared_memory.view(region.region, region.offset, nbytes,
                                       f"output {wire.OUTPUT}")
        return np.frombuffer(view, wire.F32, query.rows * 3).reshape(query.rows, 3)

    # -- inference ----------------------------------------------------------------------------
    async def infer(self, protocol: str, decode: Callable[[], wire.Query], size: int,
                    encode: Callable[[wire.Query, wire.Answer], T],
                    started: float | None = None,
                    guard: Callable[[Awaitable[Any]], Awaitable[Any]] | None = None,
                    views: bool = False,
                    json_answer: Callable[[wire.Query], bool] = _never) -> T:
        """Decode (off the event loop above OFFLOAD_BYTES, unless `views` says the decode
        only makes views of the body), evaluate, encode (off the event loop when
        `json_answer` says the answer is JSON, of many rows), observe. `started` is when the
        transport began receiving the request (its body is in hand now); `guard` wraps the
        wait for the device (REST cancels it when the client goes away)."""
        received = time.perf_counter()
        t0 = received if started is None else started
        model = ""
        try:
            # `size` cannot count tensors that a request takes from shared memory
            if not views and (size > OFFLOAD_BYTES or self.shared_memory.active):
                query = await asyncio.get_running_loop().run_in_executor(None, decode)
            else:
                query = decode()
            model = query.material or ""
            t1 = time.perf_counter()
            work = self.core.evaluate(query, self._output_array(query))
            answer = await (guard(work) if guard else work)
            model = answer.material
            t2 = time.perf_counter()
            # a JSON answer holds the GIL; binary ones are views
            if answer.rgb.nbytes > json_process.ARRAY_THRESHOLD and json_answer(query):
                encoded = await asyncio.get_running_loop().run_in_executor(
                    None, encode, query, answer)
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

"""HTTP front end: REST `/evaluate` and `/materials` (docs/specification.md section 6), the Open
Inference Protocol (KServe v2) over HTTP, `/metrics`. A thin layer: each route decodes with
wire.py, calls the dataplane, and encodes; the gRPC front end starts and stops with this app's
lifespan when it is enabled."""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import time
from typing import Any, AsyncIterator, Awaitable, Callable, Sequence

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from mlvq.service import json_process, openapi, sampling, wire
from mlvq.service.config import ServiceConfig
from mlvq.service.core import Core
from mlvq.service.dataplane import DataPlane, unless
from mlvq.service.errors import (BadRequest, ServiceError, TooLarge, Unauthorized, Unavailable,
                                 UnsupportedMedia)
from mlvq.service.http_limits import ThrottledLog

logger = logging.getLogger(__name__)

PROBE_PATHS = {"/v2/health/live": "live", "/v2/health/ready": "ready"}  # dataplane operations
GRPC_GRACE_S = 2.0  # at shutdown, for gRPC calls in flight


class PartsResponse(Response):
    """A response whose body is sent as several buffers (header + array view), no join copy."""

    def __init__(self, parts: Sequence[bytes | memoryview], media_type: str,
                 headers: dict[str, str] | None = None, status_code: int = 200,
                 sent: Callable[[float], None] | None = None):
        self.parts = parts
        self.sent = sent  # told the seconds the parts took to write
        total = sum(len(p) if isinstance(p, bytes) else p.nbytes for p in parts)
        super().__init__(None, status_code, {**(headers or {}), "content-length": str(total)},
                         media_type)

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        await send({"type": "http.response.start", "status": self.status_code,
                    "headers": self.raw_headers})
        last, t0 = len(self.parts) - 1, time.perf_counter()
        for k, part in enumerate(self.parts):
            await send({"type": "http.response.body", "body": part, "more_body": k < last})
        if self.sent is not None:
            self.sent(time.perf_counter() - t0)


class BearerAuth:
    """ASGI middleware: the dataplane's token rule on every HTTP request (the health probes are
    the operations "live" and "ready")."""

    def __init__(self, app: Any, dataplane: DataPlane):
        self.app = app
        self.dataplane = dataplane

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "http":
            operation = PROBE_PATHS.get(scope["path"], scope["path"])
            try:
                self.dataplane.authorize(operation, dict(scope["headers"]).get(b"authorization"))
            except Unauthorized as exc:
                await error_response(exc)(scope, receive, send)
                return
        await self.app(scope, receive, send)


def error_response(exc: ServiceError) -> JSONResponse:
    headers = {}
    if isinstance(exc, Unavailable):
        headers["Retry-After"] = str(max(1, round(exc.retry_after)))
    if isinstance(exc, Unauthorized):
        headers["WWW-Authenticate"] = "Bearer"
    return JSONResponse({"error": exc.message}, exc.http_status, headers)


PREALLOCATE_BYTES = (1 << 20, 64 << 20)  # bodies announced in this range are preallocated


async def read_body(request: Request, limit: int, take: Callable[[int], None]) -> memoryview:
    """The whole body in one buffer, 413 past `limit` before reading when Content-Length says
    so, or as soon as it is passed. A Content-Length alone never takes memory, so clients that
    announce the limit and send nothing cannot exhaust the server: a body announced within
    PREALLOCATE_BYTES goes into a NumPy buffer of that size, which is address space until
    bytes arrive (in huge pages where the kernel offers them: a 22 MB frame takes about 10 ms
    fewer page faults than in a growing buffer); others grow as they arrive. `take` accounts
    each chunk (http_limits.BodyBudget) as it arrives, before it is kept. A compressed body is
    refused (415): it would be read as raw rows, and inflating it is a bomb's way in."""
    encoding = request.headers.get("content-encoding", "identity").strip().lower()
    if encoding not in ("", "identity"):
        raise UnsupportedMedia(f"Content-Encoding {wire.shown(encoding)} is not read here; "
                               "send the body uncompressed")
    length = request.headers.get("content-length")
    n = None
    if length is not None:
        try:
            n = int(length)
        except ValueError:
            raise BadRequest(f"Content-Length {wire.shown(length)} is not an integer") from None
        if n > limit:
            raise TooLarge(f"body of {n} bytes is over the limit of {limit} bytes "
                           "(--max-body-bytes); split the request")
    announced = n is not None and PREALLOCATE_BYTES[0] <= n <= PREALLOCATE_BYTES[1]
    buf: memoryview | bytearray = memoryview(np.empty(n, np.uint8)) if announced else bytearray()
    got = 0
    try:
        async for chunk in request.stream():
            take(len(chunk))
            if announced:  # the HTTP parser frames the body: no byte past n arrives
                buf[got:got + len(chunk)] = chunk
            else:
                buf += chunk
            got += len(chunk)
            if got > limit:
                raise TooLarge(f"body is over the limit of {limit} bytes (--max-body-bytes); "
                               "split the request")
    except ClientDisconnect:
        raise ClientGone() from None
    if n is not None and got != n:
        raise BadRequest(f"body ended after {got} of {n} bytes (Content-Length)")
    return buf if announced else memoryview(buf)


async def _until_disconnect(request: Request) -> None:
    while (await request.receive())["type"] != "http.disconnect":
        pass


async def guarded(request: Request, work: Awaitable[Any]) -> Any:
    """Run `work`, cancelling it (so its queued job is dropped) if the client goes away."""
    return await unless(work, _until_disconnect(request), ClientGone)


class ClientGone(Exception):
    """The client closed the connection before its answer was ready."""


class CatchBugs:
    """ASGI middleware: an unexpected exception becomes a JSON 500 (logged with its traceback)
    and the connection stays usable. Starlette's own `Exception` handler answers too, but then
    re-raises, and uvicorn drops the connection, failing the client's next request on it."""

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracked(message: Any) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)
        try:
            await self.app(scope, receive, tracked)
        except Exception as exc:
            if started:
                raise  # too late for an answer; uvicorn closes the connection
            logger.exception("unexpected error on %s %s", scope.get("method"), scope.get("path"))
            response = JSONResponse({"error": f"internal error: {type(exc).__name__}: {exc}"},
                                    500)
            await response(scope, receive, send)


# -- the app ------------------------------------------------------------------------------------

def create_app(config: ServiceConfig, core: Core | None = None) -> FastAPI:
    dataplane = DataPlane(core or Core(config))
    app = FastAPI(title="mlvq", summary="Evaluate MLVQ-compressed BTFs",
                  lifespan=_lifespan(dataplane))
    app.state.core = dataplane.core
    app.state.dataplane = dataplane
    app.state.grpc_port = None
    app.add_middleware(CatchBugs)
    if config.token:
        app.add_middleware(BearerAuth, dataplane=dataplane)
    _error_handlers(app, dataplane)
    _sampling_routes(app, dataplane)
    _rest_routes(app, dataplane)
    _v2_routes(app, dataplane)
    _repository_routes(app, dataplane)
    _shared_memory_routes(app, dataplane)
    openapi.install(app, dataplane)
    return app


def _lifespan(dataplane: DataPlane):
    """Start the core (and gRPC when enabled) before serving; stop both after."""
    core, config = dataplane.core, dataplane.config

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        core.start()
        grpc_server = None
        if config.grpc_enabled:
            from mlvq.service.grpc_server import start_grpc
            grpc_server, app.state.grpc_port = await start_grpc(dataplane)
        logger.info("listening on http://%s:%d%s", config.host, config.port,
                    f" and gRPC port {app.state.grpc_port}" if grpc_server else "")
        try:
            yield
        finally:
            core.ready = False
            if grpc_server is not None:
                dataplane.drain(GRPC_GRACE_S / 2)  # UNAVAILABLE, not CANCELLED at the grace
                await grpc_server.stop(grace=GRPC_GRACE_S)
            await asyncio.get_running_loop().run_in_executor(None, core.stop)
            dataplane.shared_memory.close()
    return lifespan


def _error_handlers(app: FastAPI, dataplane: DataPlane) -> None:
    """The error table (errors.py) as JSON answers; every ServiceError is counted, and logged in
    one line per interval at most (a flood of bad requests must not flood the log)."""
    refused = ThrottledLog(lambda what: logger.info("refused requests: %s", what))

    @app.exception_handler(ClientGone)
    async def on_client_gone(request: Request, exc: ClientGone) -> Response:
        return Response(status_code=499)  # nobody reads it; nginx's "client closed request"

    @app.exception_handler(ServiceError)
    async def on_service_error(request: Request, exc: ServiceError) -> JSONResponse:
        protocol = "v2" if request.url.path.startswith("/v2") else "rest"
        model = request.path_params.get("model") or request.query_params.get("material") or ""
        dataplane.failed(protocol, exc, model)
        # keyed by the route's template, not the path: made-up names must not grow the log
        route = getattr(request.scope.get("route"), "path", "?")
        refused.note(f"{request.method} {route} -> {exc.http_status}", _cut(exc.message))
        return error_response(exc)

    @app.exception_handler(StarletteHTTPException)
    async def on_http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        message = f"no route {request.method} {request.url.path}" if exc.status_code == 404 \
            else str(exc.detail)
        return JSONResponse({"error": message}, exc.status_code)

    @app.exception_handler(RequestValidationError)
    async def on_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = [f"{' '.join(str(x) for x in e.get('loc', ()))}: {e.get('msg')}"
                 for e in exc.errors()]
        return JSONResponse({"error": "; ".join(parts)}, 400)


def _rest_routes(app: FastAPI, dataplane: DataPlane) -> None:
    """docs/specification.md section 6: /evaluate, /materials, /metrics."""
    config = dataplane.config

    @app.post("/evaluate", **openapi.EVALUATE)
    async def evaluate(request: Request) -> Response:
        """Evaluate coordinate rows of one material: linear RGB, one row per coordinate row."""
        if sampling.wants_pdf(request.query_params):  # and the pdf beside it (sampling.py)
            return await evaluate_with_pdf(request, dataplane)
        started = time.perf_counter()
        media = wire.body_media(request.headers.get("content-type"))
        with dataplane.bodies.account() as take:
            body = await read_body(request, config.max_body_bytes, take)
            answer = wire.answer_media(request.headers.get("accept"), media)

            def decode(regions: wire.Regions) -> wire.Query:
                args = (media, dict(request.query_params), request.headers.get("mask-length"))
                if media == wire.JSON:  # json.loads holds the GIL: a big body is parsed elsewhere
                    return json_process.call(wire.query_from_rest, body, *args)
                return wire.query_from_rest(body, *args)

            def encode(query: wire.Query, result: wire.Answer) -> Response:
                return PartsResponse(wire.rest_answer(result.rgb, answer), answer,
                                     {"X-Material": result.material, "X-Quality": result.quality},
                                     sent=lambda s: dataplane.sent(result.material, s))

            # a binary body without a mask is decoded as views of it
            views = media != wire.JSON and request.headers.get("mask-length") is None
            return await dataplane.infer("rest", decode, len(body), encode, started,
                                         lambda work: guarded(request, work), views,
                                         lambda query: answer == wire.JSON)

    @app.get("/materials")
    async def materials() -> dict:
        return {"materials": dataplane.materials()}

    @app.get("/metrics")
    async def prometheus() -> Response:
        return Response(dataplane.metrics.exposition(), media_type="text/plain; version=0.0.4")


def _sampling_routes(app: FastAPI, dataplane: DataPlane) -> None:
    """POST /sample (service/sampling.py); /evaluate?pdf=true is `evaluate_with_pdf`."""
    app.state.sampling = sampling.Sampling(dataplane.core)

    @app.post("/sample")
    async def sample(request: Request) -> Response:
        """Draw light directions by importance for rows (u, v, view, xi1, xi2) of one material:
        per row the direction, the value there and the pdf per solid angle."""
        media = wire.body_media(request.headers.get("content-type"))
        with dataplane.bodies.account() as take:
            body = await read_body(request, dataplane.config.max_body_bytes, take)
            answer = wire.answer_media(request.headers.get("accept"), media)
            loop = asyncio.get_running_loop()
            query = await loop.run_in_executor(None, sampling.sample_query_from_rest, body,
                                               media, dict(request.query_params))
            material, preset, columns = await guarded(
                request, request.app.state.sampling.sample(query))
            parts = await loop.run_in_executor(
                None, sampling.answer_parts, columns,
                len(sampling.DIRECTION_COLUMNS[query.layout]), answer)
        dataplane.metrics.requests.labels("rest", material, "1").inc()
        return PartsResponse(parts, answer, {"X-Material": material, "X-Quality": preset})


async def evaluate_with_pdf(request: Request, dataplane: DataPlane) -> Response:
    """POST /evaluate?pdf=true: the answer gains a fourth column (JSON: "pdf"), the pdf per
    solid angle with which /sample draws each row's light direction."""
    media = wire.body_media(request.headers.get("content-type"))
    with dataplane.bodies.account() as take:
        body = await read_body(request, dataplane.config.max_body_bytes, take)
        answer_media = wire.answer_media(request.headers.get("accept"), media)
        loop = asyncio.get_running_loop()
        query = await loop.run_in_executor(None, wire.query_from_rest, body, media,
                                           dict(request.query_params),
                                           request.headers.get("mask-length"))
        answer = await guarded(request, dataplane.core.evaluate(query))
        pdf = await request.app.state.sampling.pdf(query, answer)
        columns = np.concatenate([answer.rgb, pdf[:, None]], axis=1)
        parts = await loop.run_in_executor(None, sampling.answer_parts, columns, 0,
                                           answer_media)
    dataplane.metrics.requests.labels("rest", answer.material, "1").inc()
    return PartsResponse(parts, answer_media,
                         {"X-Material": answer.material, "X-Quality": answer.quality})


def _v2_routes(app: FastAPI, dataplane: DataPlane) -> None:
    """The Open Inference Protocol's health, metadata, statistics and inference routes."""
    @app.get("/v2")
    async def server_metadata() -> dict:
        return dataplane.server_metadata()

    @app.get("/v2/health/live")
    async def live() -> Response:
        return JSONResponse({"live": dataplane.live}, 200 if dataplane.live else 503)

    @app.get("/v2/health/ready")
    async def ready() -> Response:
        return JSONResponse({"ready": dataplane.ready}, 200 if dataplane.ready else 503)

    @app.get("/v2/models/stats")  # before /v2/models/{model}
    async def all_stats() -> dict:
        return {"model_stats": dataplane.model_stats(None)}

    async def model_metadata(model: str, version: str | None = None) -> dict:
        return dataplane.model_metadata(model, version)

    async def model_ready(model: str, version: str | None = None) -> Response:
        ok = dataplane.model_ready(model, version)
        return JSONResponse({"name": model, "ready": ok}, 200 if ok else 503)

    async def model_stats(model: str, version: str | None = None) -> dict:
        return {"model_stats": dataplane.model_stats(model, version)}

    async def infer(model: str, request: Request, version: str | None = None) -> Response:
        started = time.perf_counter()
        name = dataplane.model(model, version)
        with dataplane.bodies.account() as take:
            body = await read_body(request, dataplane.config.max_body_bytes, take)

            def decode(regions: wire.Regions) -> wire.Query:
                header_length = request.headers.get("inference-header-content-length")
                if header_length is None and len(body) > json_process.THRESHOLD:  # all JSON
                    try:
                        return json_process.call(json_process.v2_query, body, name)
                    except json_process.RegionsNeeded:  # decoded here, where the regions are
                        pass
                return wire.query_from_v2_rest(name, body, header_length, regions)

            def encode(query: wire.Query, result: wire.Answer) -> Response:
                parts, header_length = wire.v2_rest_answer(query, result)
                sent = lambda s: dataplane.sent(result.material, s)  # noqa: E731
                if header_length is None:
                    return PartsResponse(parts, wire.JSON, sent=sent)
                return PartsResponse(parts, wire.OCTETS,
                                     {"Inference-Header-Content-Length": str(header_length)},
                                     sent=sent)

            return await dataplane.infer("v2", decode, len(body), encode, started,
                                         lambda work: guarded(request, work),
                                         json_answer=lambda query: not query.binary_output
                                         and query.output_region is None)

    for prefix in ("/v2/models/{model}", "/v2/models/{model}/versions/{version}"):
        app.add_api_route(prefix, model_metadata, methods=["GET"])
        app.add_api_route(prefix + "/ready", model_ready, methods=["GET"])
        app.add_api_route(prefix + "/stats", model_stats, methods=["GET"])
        app.add_api_route(prefix + "/infer", infer, methods=["POST"])


def _repository_routes(app: FastAPI, dataplane: DataPlane) -> None:
    """The v2 model repository extension: index, load, unload."""
    @app.post("/v2/repository/index")
    async def repository_index(request: Request) -> list:
        with dataplane.bodies.account() as take:
            body = await read_body(request, 1 << 16, take)
            ready = _json_object(body, "repository index request").get("ready", False)
            return dataplane.repository_index(bool(ready))

    @app.post("/v2/repository/models/{model}/load")
    async def repository_load(model: str, request: Request) -> dict:
        with dataplane.bodies.account() as take:
            body = await read_body(request, dataplane.config.max_body_bytes, take)
            params = _json_object(body, "load request").get("parameters") or {}
            await dataplane.load(model, wire.load_params_from_json(params))
            return {}

    @app.post("/v2/repository/models/{model}/unload")
    async def repository_unload(model: str) -> dict:
        dataplane.unload(model)
        return {}


def _shared_memory_routes(app: FastAPI, dataplane: DataPlane) -> None:
    """Triton's system shared-memory extension: status, register, unregister."""
    prefix = "/v2/systemsharedmemory"

    @app.get(prefix + "/status")
    async def status_all(request: Request) -> list:
        return dataplane.shared_memory_status(_local(request))

    @app.get(prefix + "/region/{name}/status")
    async def status(name: str, request: Request) -> list:
        return dataplane.shared_memory_status(_local(request), name)

    @app.post(prefix + "/region/{name}/register")
    async def register(name: str, request: Request) -> dict:
        with dataplane.bodies.account() as take:
            body = _json_object(await read_body(request, 1 << 16, take), "register request")
            dataplane.register_shared_memory(name, body.get("key"), body.get("offset", 0),
                                             body.get("byte_size"), _local(request))
            return {}

    @app.post(prefix + "/unregister")
    async def unregister_all(request: Request) -> dict:
        dataplane.unregister_shared_memory(_local(request))
        return {}

    @app.post(prefix + "/region/{name}/unregister")
    async def unregister(name: str, request: Request) -> dict:
        dataplane.unregister_shared_memory(_local(request), name)
        return {}


def _local(request: Request) -> bool:
    """Whether the client is on this host; behind a trusted proxy uvicorn has put the
    forwarded client's address here."""
    return _loopback(request.client.host if request.client else "")


def _cut(message: str, most: int = 300) -> str:
    return message if len(message) <= most else message[:most] + "..."


def _loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _json_object(body: memoryview, what: str) -> dict:
    """An optional JSON object body ({} when empty)."""
    text = bytes(body)
    obj = wire.parse_json(text) if text.strip() else None
    if obj is None:
        return {}
    if not isinstance(obj, dict):
        raise BadRequest(f"{what} must be a JSON object, got {type(obj).__name__}")
    return obj

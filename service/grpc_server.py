"""gRPC front end: the Open Inference Protocol's `inference.GRPCInferenceService`, a thin layer
over `core.Core` like the REST one. Messages come from service/proto/open_inference.proto."""

from __future__ import annotations

import asyncio
import hmac
import logging
import time
from typing import Any, Awaitable, Callable

import grpc
import numpy as np

from mlvq.service import open_inference_pb2 as pb
from mlvq.service import wire
from mlvq.service.config import ServiceConfig
from mlvq.service.core import Core
from mlvq.service.errors import BadRequest, NotFound, ServiceError, Unauthorized

logger = logging.getLogger(__name__)

SERVICE = "inference.GRPCInferenceService"
_OPEN = ("ServerLive", "ServerReady")  # probes need no token


class Servicer:
    def __init__(self, core: Core, config: ServiceConfig):
        self.core = core
        self.token = f"Bearer {config.token}".encode() if config.token else None

    async def ServerLive(self, request: Any, context: Any) -> Any:
        return pb.ServerLiveResponse(live=self.core.live)

    async def ServerReady(self, request: Any, context: Any) -> Any:
        return pb.ServerReadyResponse(ready=self.core.ready and self.core.live)

    async def ServerMetadata(self, request: Any, context: Any) -> Any:
        return pb.ServerMetadataResponse(**self.core.server_metadata())

    async def ModelReady(self, request: Any, context: Any) -> Any:
        self.core.lookup(_versioned(request.name, request.version))
        return pb.ModelReadyResponse(ready=self.core.ready)

    async def ModelMetadata(self, request: Any, context: Any) -> Any:
        meta = self.core.model_metadata(_versioned(request.name, request.version))
        tensor = pb.ModelMetadataResponse.TensorMetadata
        return pb.ModelMetadataResponse(
            name=meta["name"], versions=meta["versions"], platform=meta["platform"],
            inputs=[tensor(**t) for t in meta["inputs"]],
            outputs=[tensor(**t) for t in meta["outputs"]])

    async def ModelInfer(self, request: Any, context: Any) -> Any:
        core = self.core
        t0 = time.perf_counter()
        core.metrics.requests.labels("grpc").inc()
        model = _versioned(request.model_name, request.model_version)
        query = wire.query_from_grpc(request)
        t1 = time.perf_counter()
        material, rgb = await core.evaluate(model, query)
        t2 = time.perf_counter()
        out = pb.ModelInferResponse.InferOutputTensor(name=wire.OUTPUT, datatype="FP32",
                                                      shape=list(rgb.shape))
        response = pb.ModelInferResponse(model_name=material, model_version="1", id=request.id,
                                         outputs=[out],
                                         raw_output_contents=[np.ascontiguousarray(rgb).tobytes()])
        t3 = time.perf_counter()
        m = core.metrics
        m.transfer_seconds.labels("in").observe(t1 - t0)
        m.transfer_seconds.labels("out").observe(t3 - t2)
        m.request_seconds.labels("grpc").observe(t3 - t0)
        core.stats(material).finished(True, t3 - t0, t1 - t0, t3 - t2)
        return response

    async def ModelStatistics(self, request: Any, context: Any) -> Any:
        name = _versioned(request.name, request.version) or None
        stats = []
        for s in self.core.model_stats(name):
            inf = {k: pb.StatisticDuration(**v) for k, v in s["inference_stats"].items()}
            stats.append(pb.ModelStatistics(
                name=s["name"], version=s["version"], last_inference=s["last_inference"],
                inference_count=s["inference_count"], execution_count=s["execution_count"],
                inference_stats=pb.InferStatistics(**inf)))
        return pb.ModelStatisticsResponse(model_stats=stats)

    async def RepositoryIndex(self, request: Any, context: Any) -> Any:
        entries = [e for e in self.core.repository_index()
                   if not request.ready or e["state"] == "READY"]
        return pb.RepositoryIndexResponse(
            models=[pb.RepositoryIndexResponse.ModelIndex(**e) for e in entries])

    async def RepositoryModelLoad(self, request: Any, context: Any) -> Any:
        files = []
        for key, value in request.parameters.items():
            if not key.startswith("file:") or value.WhichOneof("parameter_choice") != "bytes_param":
                raise BadRequest(f"unknown load parameter {key!r}; send the .mlvq file as "
                                 "\"file:NAME.mlvq\" bytes_param")
            files.append(value.bytes_param)
        if len(files) > 1:
            raise BadRequest("send one .mlvq file per load request")
        loop = asyncio.get_running_loop()
        if files:
            await loop.run_in_executor(None, self.core.load_bytes, request.model_name, files[0])
        else:
            await loop.run_in_executor(None, self.core.load_from_repository, request.model_name)
        return pb.RepositoryModelLoadResponse()

    async def RepositoryModelUnload(self, request: Any, context: Any) -> Any:
        self.core.unload(request.model_name)
        return pb.RepositoryModelUnloadResponse()


def _versioned(model: str, version: str) -> str:
    if version not in ("", "1"):
        raise NotFound(f"model {model!r} has only version 1, not {version!r}")
    return model


_METHODS = {
    "ServerLive": (pb.ServerLiveRequest, pb.ServerLiveResponse),
    "ServerReady": (pb.ServerReadyRequest, pb.ServerReadyResponse),
    "ServerMetadata": (pb.ServerMetadataRequest, pb.ServerMetadataResponse),
    "ModelReady": (pb.ModelReadyRequest, pb.ModelReadyResponse),
    "ModelMetadata": (pb.ModelMetadataRequest, pb.ModelMetadataResponse),
    "ModelInfer": (pb.ModelInferRequest, pb.ModelInferResponse),
    "ModelStatistics": (pb.ModelStatisticsRequest, pb.ModelStatisticsResponse),
    "RepositoryIndex": (pb.RepositoryIndexRequest, pb.RepositoryIndexResponse),
    "RepositoryModelLoad": (pb.RepositoryModelLoadRequest, pb.RepositoryModelLoadResponse),
    "RepositoryModelUnload": (pb.RepositoryModelUnloadRequest, pb.RepositoryModelUnloadResponse),
}


def _wrap(servicer: Servicer, name: str) -> Callable[[Any, Any], Awaitable[Any]]:
    """The method with the error table applied: ServiceError -> its status code."""
    method = getattr(servicer, name)
    metrics = servicer.core.metrics

    async def handler(request: Any, context: Any) -> Any:
        try:
            if servicer.token and name not in _OPEN:
                given = dict(context.invocation_metadata()).get("authorization", "")
                if not hmac.compare_digest(given.encode(), servicer.token):
                    raise Unauthorized("missing or wrong bearer token (metadata authorization)")
            return await method(request, context)
        except ServiceError as exc:
            metrics.failures.labels("grpc", exc.grpc_code.name).inc()
            await context.abort(exc.grpc_code, exc.message)
        except (asyncio.CancelledError, grpc.aio.AbortError):
            raise
        except Exception as exc:
            logger.exception("unexpected error in %s", name)
            await context.abort(grpc.StatusCode.INTERNAL, f"internal error: {type(exc).__name__}: {exc}")
    return handler


async def start_grpc(core: Core, config: ServiceConfig) -> tuple[grpc.aio.Server, int]:
    """Start the gRPC server on the running event loop; returns it and its port."""
    limit = config.max_body_bytes
    server = grpc.aio.server(options=[("grpc.max_receive_message_length", limit),
                                      ("grpc.max_send_message_length", limit)])
    servicer = Servicer(core, config)
    handlers = {name: grpc.unary_unary_rpc_method_handler(
        _wrap(servicer, name), request_deserializer=req.FromString,
        response_serializer=resp.SerializeToString) for name, (req, resp) in _METHODS.items()}
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))
    port = server.add_insecure_port(f"{config.host}:{config.grpc_port}")
    await server.start()
    return server, port

"""gRPC front end: the Open Inference Protocol's `inference.GRPCInferenceService`, a thin layer
over the dataplane like the REST one: each method decodes with wire.py, calls the dataplane and
builds its response message. Messages come from service/proto/open_inference.proto."""

from __future__ import annotations

import asyncio
import ipaddress
import logging
from typing import Any, Awaitable, Callable

import grpc

from mlvq.errors import MLVQError
from mlvq.service import open_inference_pb2 as pb
from mlvq.service import wire
from mlvq.service.dataplane import DataPlane
from mlvq.service.errors import BadRequest, ServiceError, Unavailable
from mlvq.service.http_limits import BodyBudget

logger = logging.getLogger(__name__)

SERVICE = "inference.GRPCInferenceService"
PROBE_METHODS = {"ServerLive": "live", "ServerReady": "ready"}  # dataplane operations
IDENTITY_ONLY = 1 << grpc.Compression.NoCompression.value  # the enabled-algorithms bitset


class Servicer:
    def __init__(self, dataplane: DataPlane):
        self.dataplane = dataplane

    async def ServerLive(self, request: Any, context: Any) -> Any:
        return pb.ServerLiveResponse(live=self.dataplane.live)

    async def ServerReady(self, request: Any, context: Any) -> Any:
        return pb.ServerReadyResponse(ready=self.dataplane.ready)

    async def ServerMetadata(self, request: Any, context: Any) -> Any:
        return pb.ServerMetadataResponse(**self.dataplane.server_metadata())

    async def ModelReady(self, request: Any, context: Any) -> Any:
        return pb.ModelReadyResponse(ready=self.dataplane.model_ready(request.name,
                                                                      request.version))

    async def ModelMetadata(self, request: Any, context: Any) -> Any:
        meta = self.dataplane.model_metadata(request.name, request.version)
        tensor = pb.ModelMetadataResponse.TensorMetadata
        return pb.ModelMetadataResponse(
            name=meta["name"], versions=meta["versions"], platform=meta["platform"],
            inputs=[tensor(**t) for t in meta["inputs"]],
            outputs=[tensor(**t) for t in meta["outputs"]])

    async def ModelInfer(self, request: wire.SplitInfer, context: Any) -> Any:
        message = request.message
        model = self.dataplane.model(message.model_name, message.model_version)
        return await self.dataplane.infer(
            "grpc", lambda regions: wire.query_from_grpc(model, message, regions,
                                                         request.raw_inputs),
            request.nbytes, wire.grpc_answer_bytes)

    async def ModelStatistics(self, request: Any, context: Any) -> Any:
        stats = []
        for s in self.dataplane.model_stats(request.name or None, request.version):
            inf = {k: pb.StatisticDuration(**v) for k, v in s["inference_stats"].items()}
            stats.append(pb.ModelStatistics(
                name=s["name"], version=s["version"], last_inference=s["last_inference"],
                inference_count=s["inference_count"], execution_count=s["execution_count"],
                inference_stats=pb.InferStatistics(**inf)))
        return pb.ModelStatisticsResponse(model_stats=stats)

    async def RepositoryIndex(self, request: Any, context: Any) -> Any:
        return pb.RepositoryIndexResponse(
            models=[pb.RepositoryIndexResponse.ModelIndex(**e)
                    for e in self.dataplane.repository_index(request.ready)])

    async def RepositoryModelLoad(self, request: Any, context: Any) -> Any:
        await self.dataplane.load(request.model_name,
                                  wire.load_params_from_grpc(request.parameters))
        return pb.RepositoryModelLoadResponse()

    async def RepositoryModelUnload(self, request: Any, context: Any) -> Any:
        self.dataplane.unload(request.model_name)
        return pb.RepositoryModelUnloadResponse()

    async def SystemSharedMemoryStatus(self, request: Any, context: Any) -> Any:
        status = pb.SystemSharedMemoryStatusResponse.RegionStatus
        return pb.SystemSharedMemoryStatusResponse(regions={
            r["name"]: status(**r)
            for r in self.dataplane.shared_memory_status(_loopback(context.peer()), request.name)})

    async def SystemSharedMemoryRegister(self, request: Any, context: Any) -> Any:
        self.dataplane.register_shared_memory(request.name, request.key, request.offset,
                                              request.byte_size, _loopback(context.peer()))
        return pb.SystemSharedMemoryRegisterResponse()

    async def SystemSharedMemoryUnregister(self, request: Any, context: Any) -> Any:
        self.dataplane.unregister_shared_memory(_loopback(context.peer()), request.name)
        return pb.SystemSharedMemoryUnregisterResponse()


def _loopback(peer: str) -> bool:
    """gRPC peers read "ipv4:127.0.0.1:5000", "ipv6:[::1]:5000" or "unix:..."."""
    kind, _, address = peer.partition(":")
    if kind == "unix":
        return True
    host = address.rsplit(":", 1)[0].strip("[]")
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


METHODS = {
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
    "SystemSharedMemoryStatus": (pb.SystemSharedMemoryStatusRequest,
                                 pb.SystemSharedMemoryStatusResponse),
    "SystemSharedMemoryRegister": (pb.SystemSharedMemoryRegisterRequest,
                                   pb.SystemSharedMemoryRegisterResponse),
    "SystemSharedMemoryUnregister": (pb.SystemSharedMemoryUnregisterRequest,
                                     pb.SystemSharedMemoryUnregisterResponse),
}


class Undecodable:
    """What the deserializer gives for bytes that are not the method's message, so that the
    handler answers INVALID_ARGUMENT (grpc answers UNKNOWN for a deserializer's exception)."""

    def __init__(self, message_type: str, error: Exception):
        self.message_type, self.error = message_type, error


class OverBudget:
    """What the deserializer gives for a message that the in-flight budget cannot hold now:
    refused (UNAVAILABLE) before it is parsed into a second copy."""


def _parser(message: Any, budget: BodyBudget) -> Callable[[bytes], Any]:
    # ModelInfer's tensors stay in the received bytes (wire.split_infer_request)
    parse_bytes = wire.split_infer_request if message is pb.ModelInferRequest \
        else message.FromString

    def parse(data: bytes) -> Any:
        if not budget.fits(len(data)):
            return OverBudget()
        try:
            return parse_bytes(data)
        except Exception as exc:  # DecodeError, or a nesting limit
            return Undecodable(message.DESCRIPTOR.name, exc)
    return parse


def _serialized(message: Any) -> bytes:
    """A response message's bytes; one already serialized (ModelInfer's) as it is."""
    return message if isinstance(message, bytes) else message.SerializeToString()


def _received_bytes(request: Any) -> int:
    """A parsed request message's size as received (a split ModelInfer keeps it)."""
    return request.nbytes if isinstance(request, wire.SplitInfer) else request.ByteSize()


def _model_of(request: Any) -> str:
    """The model a request message names, for the failure metric."""
    if isinstance(request, (Undecodable, OverBudget)):
        return ""
    if isinstance(request, wire.SplitInfer):
        request = request.message
    for field in ("model_name", "name"):
        if field in request.DESCRIPTOR.fields_by_name:
            return getattr(request, field)
    return ""


def _wrap(servicer: Servicer, name: str) -> Callable[[Any, Any], Awaitable[Any]]:
    """The method behind the dataplane's token rule, with the error table applied:
    ServiceError -> its status code."""
    method = getattr(servicer, name)
    dataplane = servicer.dataplane
    operation = PROBE_METHODS.get(name, name)

    async def handler(request: Any, context: Any) -> Any:
        try:
            dataplane.authorize(operation,
                                dict(context.invocation_metadata()).get("authorization"))
            if isinstance(request, OverBudget):
                raise dataplane.bodies.refusal()
            if isinstance(request, Undecodable):
                raise BadRequest(f"the {name} request is not a valid {request.message_type} "
                                 f"protobuf message: {request.error}")
            with dataplane.bodies.account() as take:  # the message's bytes, as inflated
                take(_received_bytes(request))
                return await method(request, context)
        except ServiceError as exc:
            dataplane.failed("grpc", exc, _model_of(request))
            # gRPC's own retry rule reads the pause from this trailer
            pushback = (("grpc-retry-pushback-ms", str(round(exc.retry_after * 1000))),) \
                if isinstance(exc, Unavailable) else ()
            await context.abort(exc.grpc_code, exc.message, pushback)
        except (asyncio.CancelledError, grpc.aio.AbortError):
            raise
        except Exception as exc:
            logger.exception("unexpected error in %s", name)
            await context.abort(grpc.StatusCode.INTERNAL,
                                f"internal error: {type(exc).__name__}: {exc}")
    return handler


async def start_grpc(dataplane: DataPlane) -> tuple[grpc.aio.Server, int]:
    """Start the gRPC server on the running event loop; returns it and its port."""
    config = dataplane.config
    limit = config.max_body_bytes
    # the HTTP port's limits, for gRPC's own connections: a connection that has not finished
    # its HTTP/2 handshake in header_timeout_s is closed, and at most max_connections are open
    # gRPC core sets SO_REUSEPORT by default: a second server on a taken port then listened
    # beside the first, and the kernel split the calls between two material sets at random.
    # Compressed messages are refused (UNIMPLEMENTED) before they are inflated: 0.5 MB of
    # gzip inflates to 480 MB, several times over in grpc's buffers and Python's copies.
    server = grpc.aio.server(options=[
        ("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", limit),
        ("grpc.server_handshake_timeout_ms", int(config.header_timeout_s * 1000)),
        ("grpc.max_allowed_incoming_connections", config.max_connections),
        ("grpc.so_reuseport", 0),
        ("grpc.compression_enabled_algorithms_bitset", IDENTITY_ONLY)])
    servicer = Servicer(dataplane)
    handlers = {name: grpc.unary_unary_rpc_method_handler(
        _wrap(servicer, name), request_deserializer=_parser(req, dataplane.bodies),
        response_serializer=_serialized) for name, (req, _) in METHODS.items()}
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))
    try:
        port = server.add_insecure_port(f"{config.host}:{config.grpc_port}")
    except RuntimeError:  # what gRPC raises for a port it cannot bind
        raise MLVQError(f"cannot listen on {config.host}:{config.grpc_port} (--grpc-port): "
                        "the port is in use or the address is not this machine's") from None
    await server.start()
    return server, port

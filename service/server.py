"""Running the app: `serve` (blocking, what `mlvq serve` calls) and `ServerThread` (uvicorn on
a background thread of this process, for tests and benchmarks).

Both bind the HTTP socket first (and `serve` tries the gRPC port), so a port in use is one
clear error before anything loads and "listening on" is only logged once the socket is bound,
and both run uvicorn with the protocol class of http_limits.py (request-head deadline, body
pauses, connection cap). `serve` loads the materials before uvicorn starts, so a file that
cannot be served is one log line, and nothing left to serve one error line."""

from __future__ import annotations

import ctypes
import dataclasses
import json
import logging
import os
import queue
import signal
import socket
import threading
import time
from logging.handlers import QueueHandler, QueueListener
from typing import Any

import uvicorn

from mlvq.errors import MLVQError
from mlvq.service import json_process
from mlvq.service.config import ServiceConfig
from mlvq.service.http_limits import HttpLimits, fit_to_descriptors, protocol_class
from mlvq.service.rest import create_app

logger = logging.getLogger(__name__)

_M_MMAP_THRESHOLD, _M_ARENA_MAX = -3, -8  # mallopt's parameter numbers (malloc.h)
_ARENAS = 2  # glibc's default is 8 per core
_LOG_QUEUE = 10_000  # records waiting to be written, at most


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and any `extra=` fields."""

    _STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {"time": self.formatTime(record), "level": record.levelname,
                               "logger": record.name, "message": record.getMessage()}
        out.update({k: v for k, v in vars(record).items() if k not in self._STANDARD})
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class _DroppingQueueHandler(QueueHandler):
    """Hands records to the writer thread; when its queue is full, drops and counts them."""

    dropped = 0

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            type(self).dropped += 1


def log_off_the_event_loop() -> QueueListener:
    """Send every log record through a bounded queue to a thread that writes it. A log call
    writes to stderr synchronously: when nobody reads the pipe (a stalled log collector, a
    parent that does not drain it), the write blocks, and the event loop with it: the server
    froze after about 600 logged 4xx answers. Now a full queue drops records instead."""
    root = logging.getLogger()
    handlers = list(root.handlers)
    for handler in handlers:
        root.removeHandler(handler)
    records: queue.Queue = queue.Queue(_LOG_QUEUE)
    root.addHandler(_DroppingQueueHandler(records))
    listener = QueueListener(records, *handlers, respect_handler_level=True)
    listener.start()
    return listener


def release_freed_memory() -> None:
    """Make glibc serve every allocation of 1 MiB or more (arrays, bodies) from its own mapping,
    returned to the system when freed. Its default threshold rises to 32 MiB after the first
    large free, after which freed arrays stay in the process: an unloaded material set's memory
    never came back. And keep glibc to _ARENAS heaps: gRPC's, the executor's and the device's
    threads each took an arena of their own, where freed messages below the threshold stayed
    (6 000 cancelled 480 KB calls: 125 -> 686 MiB held, with two arenas 287 MiB)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc
        return
    libc.mallopt(_M_MMAP_THRESHOLD, 1 << 20)
    libc.mallopt(_M_ARENA_MAX, _ARENAS)


def connection_limits(config: ServiceConfig) -> tuple[ServiceConfig, HttpLimits]:
    """The HTTP port's limits, fitted to the process's descriptors, and `config` with the
    fitted per-port connection cap, which the gRPC port applies too."""
    limits = fit_to_descriptors(HttpLimits(config.header_timeout_s, config.body_timeout_s,
                                           config.max_connections),
                                ports=2 if config.grpc_enabled else 1)
    return dataclasses.replace(config, max_connections=limits.max_connections), limits


def listen(host: str, port: int, backlog: int, flag: str = "") -> socket.socket:
    """The bound, listening HTTP socket; MLVQError with one line (naming `flag`, the option
    that gave the port, if given) when it cannot be had."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, proto=socket.IPPROTO_TCP,
            flags=socket.AI_PASSIVE)[0]
        # proto IPPROTO_TCP, as uvicorn's own binding has it: asyncio sets TCP_NODELAY only on
        # sockets that say so, and without it every keep-alive answer waited 40 ms (Nagle)
        sock = socket.socket(family, kind, proto)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(address)
            sock.listen(backlog)
        except OSError:
            sock.close()
            raise
        return sock
    except OSError as exc:  # gaierror included; create_server adds the address to strerror
        reason = os.strerror(exc.errno) if isinstance(exc.errno, int) and exc.errno > 0 \
            and not isinstance(exc, socket.gaierror) else (exc.strerror or str(exc))
        raise MLVQError(f"cannot listen on {host}:{port}{f' ({flag})' if flag else ''}: "
                        f"{reason}") from None


def check_grpc_port(config: ServiceConfig) -> None:
    """A taken gRPC port is one line before anything loads, as the HTTP port is. gRPC's own
    bind (without SO_REUSEPORT) refuses it too, but only once uvicorn starts, after the
    materials have loaded, and with a traceback."""
    if config.grpc_enabled and config.grpc_port:
        listen(config.host, config.grpc_port, 1, "--grpc-port").close()


GRACEFUL_SHUTDOWN_S = 5.0  # uvicorn waits this long for answers, then cancels (a bare 500)
_DRAIN_MARGIN_S = 1.0  # ... so the dataplane answers what is left 503 this much earlier


def _uvicorn_config(app: Any, limits: HttpLimits) -> uvicorn.Config:
    return uvicorn.Config(app, log_config=None, access_log=False, lifespan="on",
                          timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
                          http=protocol_class(limits), backlog=limits.backlog)


class DrainingServer(uvicorn.Server):
    """uvicorn's server, telling the dataplane when shutdown begins (SIGTERM or should_exit),
    so that requests its graceful timeout would cancel get a 503 with Retry-After instead."""

    async def shutdown(self, sockets: Any = None) -> None:
        self.config.app.state.dataplane.drain(GRACEFUL_SHUTDOWN_S - _DRAIN_MARGIN_S)
        await super().shutdown(sockets)


def serve(config: ServiceConfig) -> None:
    if config.log_format == "json":
        for handler in logging.getLogger().handlers:
            handler.setFormatter(JsonFormatter())
    logging.getLogger("mlvq").setLevel(min(logging.INFO, logging.getLogger().level or logging.INFO))
    release_freed_memory()
    json_process.start()
    config, limits = connection_limits(config)
    sock = listen(config.host, config.port, limits.backlog)
    config = dataclasses.replace(config, port=sock.getsockname()[1])
    app = create_app(config)
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        check_grpc_port(config)
        app.state.core.load_materials()  # before uvicorn: a StartupError is one line, no traceback
    except BaseException:
        sock.close()
        raise
    server = DrainingServer(_uvicorn_config(app, limits))
    listener = log_off_the_event_loop()
    try:
        server.run(sockets=[sock])
    except KeyboardInterrupt:  # uvicorn re-raises Ctrl-C after its graceful shutdown
        return
    finally:
        sock.close()
        json_process.stop()
        listener.stop()
        logging.getLogger().handlers[:] = list(listener.handlers)
        if _DroppingQueueHandler.dropped:
            logger.warning("%d log records were dropped: stderr did not keep up",
                           _DroppingQueueHandler.dropped)
    if not server.started:
        raise SystemExit(1)  # start-up failed; uvicorn has logged why


def _exit_on_sigterm(signum: int, frame: Any) -> None:
    """uvicorn shuts down gracefully on SIGTERM, then raises it again once its own handler is
    gone: exit then as after Ctrl-C (status 0, after `serve`'s clean-up). Killed by it, the
    process skipped the JSON process's clean-up, and the resource tracker warned of leaked
    semaphores."""
    raise SystemExit(0)


class ServerThread:
    """`with ServerThread(config) as s: s.url` -- the service on free loopback ports."""

    def __init__(self, config: ServiceConfig):
        release_freed_memory()
        json_process.start()
        config, limits = connection_limits(config)
        self.socket = listen(config.host, config.port or 0, limits.backlog)
        self.config = dataclasses.replace(config, port=self.socket.getsockname()[1])
        self.app = create_app(self.config)
        uconfig = _uvicorn_config(self.app, limits)
        self.guard = uconfig.http.guard  # what the connection limits closed, for tests
        self.server = DrainingServer(uconfig)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.socket]},
                                       name="mlvq-uvicorn", daemon=True)

    @property
    def core(self):
        return self.app.state.core

    def __enter__(self) -> "ServerThread":
        self.thread.start()
        deadline = time.monotonic() + 60
        while not (self.server.started and self.core.ready):
            if not self.thread.is_alive() or time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError("the service did not start (see the log)")
            time.sleep(0.01)
        self.url = f"http://{self.config.host}:{self.config.port}"
        self.grpc_target = f"{self.config.host}:{self.app.state.grpc_port}" \
            if self.app.state.grpc_port else None
        return self

    def __exit__(self, *exc: Any) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)
        self.socket.close()
        json_process.stop()

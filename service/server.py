"""Running the app: `serve` (blocking, what `mlvq serve` calls) and `ServerThread` (uvicorn on
a background thread of this process, for tests and benchmarks)."""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from typing import Any

import uvicorn

from mlvq.service.config import ServiceConfig
from mlvq.service.rest import create_app

logger = logging.getLogger(__name__)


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


def _uvicorn_config(config: ServiceConfig, app: Any) -> uvicorn.Config:
    return uvicorn.Config(app, host=config.host, port=config.port, log_config=None,
                          access_log=False, lifespan="on", timeout_graceful_shutdown=5)


def serve(config: ServiceConfig) -> None:
    if config.log_format == "json":
        for handler in logging.getLogger().handlers:
            handler.setFormatter(JsonFormatter())
    logging.getLogger("mlvq").setLevel(min(logging.INFO, logging.getLogger().level or logging.INFO))
    server = uvicorn.Server(_uvicorn_config(config, create_app(config)))
    try:
        server.run()
    except KeyboardInterrupt:  # uvicorn re-raises Ctrl-C after its graceful shutdown
        return
    if not server.started:
        raise SystemExit(1)  # start-up failed; uvicorn has logged why


class ServerThread:
    """`with ServerThread(config) as s: s.url` -- the service on free loopback ports."""

    def __init__(self, config: ServiceConfig):
        self.config = dataclasses.replace(config, port=config.port or 0)
        self.app = create_app(self.config)
        self.server = uvicorn.Server(_uvicorn_config(self.config, self.app))
        self.thread = threading.Thread(target=self.server.run, name="mlvq-uvicorn", daemon=True)

    @property
    def core(self):
        return self.app.state.core

    def __enter__(self) -> "ServerThread":
        self.thread.start()
        deadline = time.monotonic() + 60
        while not (self.server.started and self.core.ready):
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the service did not start (see the log)")
            time.sleep(0.01)
        port = self.server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://{self.config.host}:{port}"
        self.grpc_target = f"{self.config.host}:{self.app.state.grpc_port}" \
            if self.app.state.grpc_port else None
        return self

    def __exit__(self, *exc: Any) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)

"""One typed configuration for `mlvq serve`: every field is a flag and an environment variable
(`MLVQ_<FIELD>` upper-cased, e.g. MLVQ_PORT); a flag wins over the environment, which wins over
the default."""

from __future__ import annotations

import argparse
import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mlvq.btfbase import is_btfbase_folder

MIB = 1 << 20
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off", "")


@dataclass
class ServiceConfig:
    materials: list[str] = field(default_factory=list)
    host: str = "127.0.0.1"
    port: int = 8000
    grpc_port: int = 8001
    backend: str = "opencl"
    device: str | None = None
    quality: str = "standard"
    max_body_bytes: int = 512 * MIB
    max_inflight_bytes: int = 0
    max_queue: int = 256
    batch_rows: int = 1 << 21
    slice_rows: int = 1 << 17
    batch_wait_ms: float = 0.5
    device_memory_bytes: int = 2048 * MIB
    model_repository: str | None = None
    token: str | None = None
    retry_after_s: float = 1.0
    log_format: str = "text"
    header_timeout_s: float = 10.0
    body_timeout_s: float = 30.0
    max_connections: int = 4096
    host_memory_bytes: int = 0
    allow_repository_writes: bool = False
    strict: bool = False
    preload: bool = False

    @property
    def grpc_enabled(self) -> bool:
        return self.grpc_port >= 0

    @property
    def repository_writes(self) -> bool:
        """Uploads and unloads through the repository API: only with a token to guard them,
        or when the operator says so."""
        return bool(self.token) or self.allow_repository_writes

    @property
    def inflight_budget(self) -> int:
        """Bytes of request data held at once (http_limits.BodyBudget): the flag, or a quarter
        of this machine's (or its container's) memory; never below one body of
        --max-body-bytes."""
        return max(self.max_inflight_bytes or available_memory() // 4, self.max_body_bytes)

    @property
    def host_memory_budget(self) -> int:
        """Bytes of host memory the loaded material sets may take together: the flag, or half
        of what this machine (or its container's memory limit) has."""
        return self.host_memory_bytes or available_memory() // 2


# (field, help); the flag is --field-with-dashes, the variable MLVQ_FIELD.
HELP: dict[str, str] = {
    "materials": "a .mlvq file, a BTFbase folder (imported), or a folder whose .mlvq files are "
                 "all loaded, at start (repeat "
                 "for several); a file that cannot be served is reported and skipped (see "
                 "--strict); none: the packaged default",
    "host": "address to listen on (0.0.0.0 inside containers)",
    "port": "HTTP port (REST /evaluate and the v2 protocol)",
    "grpc_port": "gRPC port of the v2 protocol (inference.GRPCInferenceService); -1 disables it, "
                 "0 picks a free port",
    "backend": "evaluator: opencl (the device kernel) or numpy (the reference, for tests)",
    "device": "OpenCL device: index or name substring (default: $PYOPENCL_CTX or the first)",
    "quality": "quality when a request names none: a preset (standard, full, fast, half) or "
               "auto (the most accurate within 1.5x the fastest's cost, on each set's "
               "calibration)",
    "max_body_bytes": "largest request body (HTTP) or message (gRPC); larger ones get 413",
    "max_inflight_bytes": "bytes of request data held at once, every way in together (HTTP "
                          "bodies and gRPC messages as they arrive, inputs copied from shared "
                          "memory; at least --max-body-bytes); past it 503 / UNAVAILABLE with "
                          "Retry-After; 0: a quarter of this machine's or container's memory",
    "max_queue": "requests waiting for the device; beyond it 503 with Retry-After",
    "batch_rows": "coordinate budget of one merged kernel dispatch",
    "slice_rows": "rows of one request decoded in one dispatch: a bigger request is decoded in "
                  "slices, and a small one waits behind at most one slice of another's",
    "batch_wait_ms": "how long the device worker waits for more requests to merge",
    "device_memory_bytes": "device-memory budget for resident material sets (LRU eviction)",
    "model_repository": "folder of NAME.mlvq files the repository API can load by name",
    "token": "bearer token every request must carry (health probes excepted); unset: open",
    "retry_after_s": "Retry-After seconds sent with 503",
    "log_format": "text or json (one JSON object per line)",
    "header_timeout_s": "seconds a connection has to send a complete request head (new or "
                        "between requests); then it gets 408 and is closed",
    "body_timeout_s": "longest pause while a request body arrives; then the connection closes",
    "max_connections": "open HTTP connections at most (kept below the descriptor limit); past "
                       "it a new one closes the longest-idle one, or is refused if all are busy",
    "host_memory_bytes": "host-memory budget of the loaded material sets together (start-up "
                         "files and uploads); 0: half of this machine's or container's memory",
    "allow_repository_writes": "let the repository API load uploaded files and unload sets "
                               "without a --token (refused otherwise)",
    "strict": "exit at start-up if any --material cannot be served (default: serve the rest)",
    "preload": "keep every material set on the device from start-up (default: each is "
               "calibrated and its kernels built before readiness either way, then uploaded "
               "again on its first request)",
}


def env_name(name: str) -> str:
    return "MLVQ_" + name.upper()


def rows(raw: str) -> int:
    """A row count of at least 1 (argparse type)."""
    value = int(raw)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not a row count (at least 1)")
    return value


def _convert(kind: Any, raw: str) -> Any:
    if kind is rows:
        return rows(raw)
    if kind in (int, "int"):
        return int(raw)
    if kind in (float, "float"):
        return float(raw)
    if kind is bool:
        if raw.strip().lower() not in _TRUE + _FALSE:
            raise ValueError(f"{raw!r} is not a boolean (1/0, true/false, yes/no, on/off)")
        return raw.strip().lower() in _TRUE
    return raw


def available_memory() -> int:
    """Physical memory, or the cgroup (container) limit where that is lower."""
    total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    for limit in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            raw = Path(limit).read_text().strip()
        except OSError:
            continue
        if raw.isdigit():
            total = min(total, int(raw))
    return total


def material_files(entries: list[str]) -> tuple[list[Path], list[str]]:
    """The files `--material` names: a file or a BTFbase folder as given, another folder as the
    .mlvq files in it (sorted). Returns (files, one line per entry that names nothing to load)."""
    files, problems = [], []
    for entry in entries:
        path = Path(entry)
        if is_btfbase_folder(path):
            files.append(path)
        elif path.is_dir():
            found = sorted(p for p in path.glob("*.mlvq") if p.is_file())
            if not found:
                problems.append(f"{entry}: a folder with no .mlvq files in it")
            files += found
        elif path.is_file():
            files.append(path)
        else:
            problems.append(f"{entry}: no such file or folder")
    return files, problems


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags for every field; defaults come from the environment, then the dataclass."""
    for f in dataclasses.fields(ServiceConfig):
        flag = "--" + f.name.replace("_", "-")
        env = env_name(f.name)
        helptext = f"{HELP[f.name]} [env {env}]"
        if f.name == "materials":
            raw = os.environ.get(env)
            default = [p for p in raw.split(os.pathsep) if p] if raw else []
            # `--material a.mlvq --material b.mlvq` and `--material a.mlvq b.mlvq` both work
            parser.add_argument("--material", dest="materials", action="extend", nargs="+",
                                metavar="FILE", default=None,
                                help=helptext + f" (paths joined by '{os.pathsep}')")
            parser.set_defaults(_env_materials=default)
            continue
        default = f.default
        kind = {int: int, float: float, bool: bool}.get(type(default), str)
        if f.name == "device":
            kind = str
        if f.name in ("batch_rows", "slice_rows"):
            kind = rows
        if env in os.environ:
            try:
                default = _convert(kind, os.environ[env])
            except (ValueError, argparse.ArgumentTypeError) as exc:
                parser.error(f"{env}: {exc}")
        if kind is bool:
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction,
                                default=default, help=helptext + f" (default: {default})")
            continue
        choices = {"backend": ["opencl", "numpy"], "log_format": ["text", "json"]}.get(f.name)
        parser.add_argument(flag, dest=f.name, type=kind, default=default, choices=choices,
                            help=helptext + (f" (default: {default})"
                                              if default is not None and f.name != "token" else ""))


def from_args(args: argparse.Namespace) -> ServiceConfig:
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(ServiceConfig)
              if f.name != "materials"}
    materials = args.materials if args.materials is not None else getattr(args, "_env_materials", [])
    return ServiceConfig(materials=list(materials), **values)

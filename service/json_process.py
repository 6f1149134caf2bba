"""Big JSON request bodies are parsed, and big JSON answers written, in a separate process.

json.loads holds the GIL for its whole run (about 1 s for 25 MB here), whichever thread runs
it, and so do tolist() and json.dumps of a big answer: on a worker thread they still stalled
every other request, health probes included, for that long. One spawned process parses bodies
over `THRESHOLD` bytes and sends back the decoded request (a NumPy array pickles as its bytes),
and writes the JSON of answers over `ARRAY_THRESHOLD` bytes of rows; smaller ones are handled
in place, where a process hop would cost more than it saves.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, TypeVar

import numpy as np

from mlvq.service.errors import Unavailable

logger = logging.getLogger(__name__)

T = TypeVar("T")
THRESHOLD = 1 << 20
ARRAY_THRESHOLD = THRESHOLD // 8  # float32 rows of this many bytes write about THRESHOLD of JSON

_pool: ProcessPoolExecutor | None = None
_lock = threading.Lock()


def _die_with(parent: int) -> None:
    """The parse process's initializer: end when the server ends, however it ends, and not
    before (no Ctrl-C of its own). Without
    this a killed server's parse process lives on, holding the server's stdout and stderr open
    (whoever waits for those pipes to close, a supervisor or a test, waits forever)."""
    # Ctrl-C reaches the whole process group: the server ends this process as it shuts down,
    # where a KeyboardInterrupt here printed a traceback from its idle wait
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the server died before the line above
        os._exit(0)


def _executor() -> ProcessPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            # spawn, not fork: the server has threads (the device worker, gRPC's)
            _pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_die_with, initargs=(os.getpid(),))
        return _pool


def start() -> None:
    """Start the process now (it takes about a second to import), not on the first big body."""
    try:
        _executor().submit(int)
    except BrokenProcessPool:  # the last one died: `call` starts the next
        _forget()


def stop() -> None:
    """End the parse process (the server is stopping); a later `call` starts a new one."""
    global _pool
    with _lock:
        pool, _pool = _pool, None
    if pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)


def _forget() -> None:
    global _pool
    with _lock:
        _pool = None


class RegionsNeeded(Exception):
    """A v2 request names a shared-memory region: it is decoded in the server, which has the
    regions (this process has none)."""


class _NoRegions:
    """wire.Regions for this process: naming a region sends the request back."""

    def read(self, name: str, offset: Any, byte_size: Any, what: str) -> memoryview:
        raise RegionsNeeded()

    def check(self, name: str, offset: Any, byte_size: Any, what: str) -> None:
        raise RegionsNeeded()


def v2_query(body: bytes | bytearray, model: str) -> Any:
    """A v2 REST request that is all JSON; RegionsNeeded where it names a shared-memory
    region."""
    from mlvq.service import wire
    return wire.query_from_v2_rest(model, body, None, _NoRegions())


def call(fn: Callable[..., T], body: bytes | bytearray, *args: Any) -> T:
    """fn(body, *args), in the parse process when the body is big: a blocking call, for the
    worker threads the dataplane decodes on. Its errors (BadRequest...) come back as raised."""
    if len(body) <= THRESHOLD:
        return fn(body, *args)
    return _in_process(fn, f"parsing a {len(body)}-byte body", bytes(body), *args)


def with_rows(obj: dict, path: tuple[str | int, ...], rows: np.ndarray) -> bytes:
    """The JSON of `obj` with `rows.tolist()` put at `path` (keys and indices from the top),
    written in the JSON process when the rows are big: a blocking call, for the worker
    threads the dataplane encodes on."""
    if rows.nbytes <= ARRAY_THRESHOLD:
        return _with_rows(obj, path, rows)
    return _in_process(_with_rows, f"writing {rows.nbytes} bytes of rows as JSON", obj, path,
                       rows)


def _with_rows(obj: dict, path: tuple[str | int, ...], rows: np.ndarray) -> bytes:
    from mlvq.service import wire
    where: Any = obj
    for key in path[:-1]:
        where = where[key]
    where[path[-1]] = rows.tolist()
    return wire.json_bytes(obj)


def _in_process(fn: Callable[..., T], what: str, *args: Any) -> T:
    try:
        return _executor().submit(fn, *args).result()
    except BrokenProcessPool:  # killed (out of memory?): the next call gets a new process
        _forget()
        logger.error("the JSON process ended while %s", what)
        raise Unavailable(f"the JSON process was restarted while {what}; retry, or use the "
                          "binary form") from None

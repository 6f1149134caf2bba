"""Connection limits uvicorn lacks, as an HTTP protocol class wrapping uvicorn's own (httptools
or h11): a deadline for a request's head, a longest pause while its body arrives, and a cap on
open connections.

uvicorn has no request-start timeout (its keep-alive timer is cancelled by any byte), so a client
that sends a header line now and then holds a connection, and a file descriptor, forever; enough
of them exhaust the process's descriptors and accept() fails for everyone, health probes included.
Here:

- a connection waiting for a request head (new, or idle between requests) gets
  `header_timeout_s` to complete it, however slowly the bytes trickle in; then it is answered
  408 (if it sent anything) and closed;
- a request head may take `max_head_bytes`: past it, 431 and closed (httptools keeps every
  header line it is sent, with no limit of its own);
- while a body arrives, a pause longer than `body_timeout_s` closes the connection (time spent
  with reading paused because the application has not consumed the body does not count);
- at most `max_connections` are open. A new connection beyond the cap closes the one that has
  waited longest for a request head (the likeliest slow-loris), so a health probe gets through a
  flood of idle connections; only when every open connection is busy with a request is the new
  one refused. The cap is also kept below the process's descriptor limit (`fit_to_descriptors`),
  so accept() never fails.

Every such close is counted (`ConnectionGuard.counts`) and reported in one log line per
`LOG_INTERVAL_S` at most (`ThrottledLog`, which the refused requests' log uses too): a flood
does not flood the log.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import resource
import threading
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Iterator

from uvicorn.protocols.http.auto import AutoHTTPProtocol

from mlvq.service.errors import Unavailable
from mlvq.service.shared_memory import MAX_REGIONS

logger = logging.getLogger(__name__)

LOG_INTERVAL_S = 10.0
_TIMEOUT_MESSAGE = b"the request head did not arrive in time"
_HEAD_MESSAGE = b"the request head is over the limit of %d bytes"
# material files, gRPC, the device runtime, logs; and one per shared-memory region
_DESCRIPTOR_RESERVE = 64 + MAX_REGIONS


def _closing_answer(status: bytes, message: bytes) -> bytes:
    return (b"HTTP/1.1 %s\r\ncontent-type: text/plain; charset=utf-8\r\ncontent-length: %d\r\n"
            b"connection: close\r\n\r\n%s" % (status, len(message), message))


@dataclass(frozen=True)
class HttpLimits:
    header_timeout_s: float = 10.0
    body_timeout_s: float = 30.0
    max_connections: int = 4096
    backlog: int = 2048
    max_head_bytes: int = 64 << 10


def fit_to_descriptors(limits: HttpLimits, ports: int = 1) -> HttpLimits:
    """Raise the soft descriptor limit to the hard one, then keep the connection cap, plus the
    sockets asyncio accepts before any can be refused, below it: accept() never runs out. The
    cap is per listening port, `ports` of them sharing the descriptors (HTTP and gRPC)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft < hard:
        want = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 16)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
        except (ValueError, OSError):
            pass
    # Each turn of the event loop accepts up to `backlog` sockets, which are admitted or
    # refused on the next turn and closed on the one after: three backlogs in flight at most.
    backlog = max(16, min(limits.backlog, soft // 8))
    cap = max(16, min(limits.max_connections,
                      (soft - 3 * backlog - _DESCRIPTOR_RESERVE) // max(1, ports)))
    if cap < limits.max_connections:
        logger.warning("connection limit lowered from %d to %d to stay below the process's "
                       "descriptor limit of %d (ulimit -n)", limits.max_connections, cap, soft)
    return replace(limits, max_connections=cap, backlog=backlog)


class ThrottledLog:
    """Events counted by kind and written out in one line at most once per LOG_INTERVAL_S (the
    first at once), with the last detail given for each kind: a flood does not flood the log.
    Used on the event loop only."""

    def __init__(self, write: Callable[[str], None]):
        self._write = write
        self._unlogged: collections.Counter[str] = collections.Counter()
        self._detail: dict[str, str] = {}
        self._flush: asyncio.TimerHandle | None = None
        self._logged_at = -LOG_INTERVAL_S

    def note(self, kind: str, detail: str = "") -> None:
        self._unlogged[kind] += 1
        if detail:
            self._detail[kind] = detail
        if self._flush is None:
            delay = max(0.0, self._logged_at + LOG_INTERVAL_S - time.monotonic())
            self._flush = asyncio.get_running_loop().call_later(delay, self._log)

    def _log(self) -> None:
        self._flush = None
        self._logged_at = time.monotonic()
        self._write(", ".join(f"{n} {kind}" + (f" (last: {self._detail[kind]})"
                                                 if kind in self._detail else "")
                              for kind, n in sorted(self._unlogged.items())))
        self._unlogged.clear()
        self._detail.clear()


class BodyBudget:
    """The bytes of request data held at once, every way in together: HTTP bodies, gRPC
    messages (as inflated) and inputs copied out of shared memory. Many big requests at the
    same time cannot take the server's memory, each one within --max-body-bytes though it is.
    Bytes are taken as they arrive, never as announced: a client that announces a big body and
    sends nothing holds nothing. Thread-safe (shared-memory inputs are read on worker
    threads)."""

    def __init__(self, limit: int, retry_after_s: float):
        self.limit, self.retry_after_s = limit, retry_after_s
        self.held = 0
        self._lock = threading.Lock()

    def fits(self, n: int) -> bool:
        """Whether `n` more bytes would fit now (a check before parsing; `take` is the rule)."""
        return self.held + n <= self.limit

    def refusal(self) -> Unavailable:
        # no byte counts: they would tell a client exactly how much to send to fill the budget
        return Unavailable("the server holds too much request data at once "
                           "(--max-inflight-bytes); retry later", self.retry_after_s)

    @contextlib.contextmanager
    def account(self) -> Iterator[Callable[[int], None]]:
        """`take(n)` for bytes a request holds, given back when the block ends; Unavailable
        (503, Retry-After) where they would pass the limit."""
        taken = 0

        def take(n: int) -> None:
            nonlocal taken
            with self._lock:
                if self.held + n > self.limit:
                    raise self.refusal()
                self.held += n
            taken += n
        try:
            yield take
        finally:
            with self._lock:
                self.held -= taken


class ConnectionGuard:
    """State shared by every connection of one server: which are open, which wait for a
    request head (oldest first), what was closed and why."""

    def __init__(self, limits: HttpLimits):
        self.limits = limits
        self.open: set[Any] = set()
        self.waiting: dict[Any, None] = {}  # insertion order: the oldest waiter first
        self.counts: collections.Counter[str] = collections.Counter()
        self._log = ThrottledLog(lambda what: logger.warning(
            "connection limits: %s (open %d of %d; header deadline %g s)", what, len(self.open),
            limits.max_connections, limits.header_timeout_s))

    def admit(self, conn: Any) -> bool:
        if len(self.open) >= self.limits.max_connections:
            victim = next(iter(self.waiting), None)
            if victim is None:
                self.note("refused (every connection busy)")
                return False
            victim.close_now("closed idle for a new connection")
        self.open.add(conn)
        return True

    def forget(self, conn: Any) -> None:
        self.open.discard(conn)
        self.waiting.pop(conn, None)

    def note(self, reason: str) -> None:
        """Count a close; log what was counted at most once per LOG_INTERVAL_S."""
        self.counts[reason] += 1
        self._log.note(reason)


def protocol_class(limits: HttpLimits, base: type[asyncio.Protocol] = AutoHTTPProtocol
                   ) -> type[asyncio.Protocol]:
    """A subclass of uvicorn's HTTP protocol (httptools or h11) enforcing `limits`, with its own
    `ConnectionGuard` as the class attribute `guard`: one class per server (uvicorn.Config's
    `http=`)."""

    class GuardedHTTP(base):  # type: ignore[misc, valid-type]
        guard = ConnectionGuard(limits)

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._timer: asyncio.TimerHandle | None = None
            self._head_since: float | None = None  # waiting for a request head since
            self._head_bytes = False               # ... and some of it has arrived
            self._head_size = 0                    # ... how many bytes
            self._body_at = 0.0                    # when body bytes last arrived
            if not self.guard.admit(self):
                transport.abort()
                return
            self._progress(False)

        def connection_lost(self, exc: Exception | None) -> None:
            self.guard.forget(self)
            if getattr(self, "_timer", None) is not None:
                self._timer.cancel()
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            self._progress(True)
            cycle = self.cycle
            if self._head_since is not None and not self.transport.is_closing() and (
                    cycle is None or not cycle.more_body):  # not the rest of an answered body
                # bytes of a head not yet complete (the parser keeps every header line)
                self._head_size += len(data)
                if self._head_size > limits.max_head_bytes:
                    self._disarm()
                    self._answer_and_close(_closing_answer(
                        b"431 Request Header Fields Too Large",
                        _HEAD_MESSAGE % limits.max_head_bytes), "request head too large")

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._progress(False)

        # -- state -------------------------------------------------------------------------
        def _progress(self, got_data: bool) -> None:
            """After any event: waiting for a head (deadline running), or busy with a request
            (its body, if still arriving, watched for pauses)."""
            if self.transport.is_closing():
                return
            cycle = self.cycle
            if cycle is None or cycle.response_complete:
                if self._head_since is None:
                    self._head_since = time.monotonic()
                    self._head_bytes = False
                    self._head_size = 0
                    self.guard.waiting[self] = None
                    self._arm(limits.header_timeout_s, self._head_deadline)
                self._head_bytes = self._head_bytes or got_data
                return
            if self._head_since is not None:  # the head is complete
                self._head_since = None
                self.guard.waiting.pop(self, None)
                self._disarm()
            if cycle.more_body:
                self._body_at = time.monotonic()
                if self._timer is None:
                    self._arm(limits.body_timeout_s, self._body_pause)

        def _arm(self, delay: float, fn: Any) -> None:
            self._disarm()
            self._timer = self.loop.call_later(delay, fn)

        def _disarm(self) -> None:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

        def _head_deadline(self) -> None:
            self._timer = None
            if self._head_since is None or self.transport.is_closing():
                return
            self._answer_and_close(_closing_answer(b"408 Request Timeout", _TIMEOUT_MESSAGE)
                                   if self._head_bytes else b"",
                                   "request head not complete in time")

        def _answer_and_close(self, answer: bytes, reason: str) -> None:
            """Send `answer` (if any), then close once it is flushed; `reason` is counted."""
            if answer:
                self.transport.write(answer)
            self.guard.note(reason)
            self.guard.forget(self)
            self.transport.close()

        def _body_pause(self) -> None:
            self._timer = None
            cycle = self.cycle
            if self.transport.is_closing() or cycle is None or cycle.response_complete \
                    or not cycle.more_body:
                return
            now = time.monotonic()
            if self.flow.read_paused:  # the application has not consumed what came: not a pause
                self._body_at = now
            left = self._body_at + limits.body_timeout_s - now
            if left > 0:
                self._arm(left, self._body_pause)
                return
            self.close_now("body paused too long")

        def close_now(self, reason: str | None) -> None:
            """Close at once (nothing is flushed); `reason` is counted."""
            if reason:
                self.guard.note(reason)
            self.guard.forget(self)
            self._disarm()
            self.transport.abort()

    return GuardedHTTP

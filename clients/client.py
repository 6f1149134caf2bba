"""The Python client render nodes use: `Client(url).evaluate(material, coords) -> ndarray`.

Huge arrays are split into chunks sent as pipelined requests (several in flight, each a raw
float32 body); a chunk is retried with exponential backoff on 503 (honouring Retry-After),
429, 502, 504 and lost connections -- safe, since evaluation is idempotent -- and chunks are
spread round-robin over several server URLs, a retry moving on to the next one. Rows a coverage
mask marks as having no surface are never sent and come back as (0, 0, 0).
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterator, NamedTuple, Sequence

import httpx
import numpy as np

from mlvq.errors import MLVQError
from mlvq.kernels.parametrization import LAYOUT_WIDTH

logger = logging.getLogger(__name__)

RETRY_STATUS = (429, 502, 503, 504)
RAW = {"Content-Type": "application/octet-stream"}
EVALUATE, SAMPLE = "/evaluate", "/sample"


class Sample(NamedTuple):
    """`Client.sample`'s answer, as `kernels.sampling.Sample`: the light direction (angles:
    theta_i, phi_i [N, 2]; vectors: [N, 3]), the value there [N, 3] and the pdf [N]."""

    direction: np.ndarray
    value: np.ndarray
    pdf: np.ndarray


class EvaluateError(MLVQError):
    """The server refused a request (4xx, or 5xx after the retries); `status` is the HTTP status
    (0 when no server could be reached) and the message is the server's `error`."""

    def __init__(self, status: int, message: str):
        super().__init__(f"HTTP {status}: {message}" if status else message)
        self.status = status
        self.message = message


class _Part(NamedTuple):
    rgb: np.ndarray  # float32 [rows, width] of one chunk: r, g, b (/sample: the direction first,
    #                the pdf after; /evaluate?pdf=true: the pdf after)
    quality: str     # the preset that decoded it (the answer's X-Quality)


@dataclass
class _Plan:
    rows: np.ndarray | None         # indices of the covered rows (None: all)
    coords: np.ndarray              # float32 [M, width], C-contiguous
    chunks: list[tuple[int, int]]   # [start, stop) into coords


class _Base:
    def __init__(self, url: str | Sequence[str], *, token: str | None = None,
                 timeout: float = 120.0, chunk_rows: int = 1 << 18, concurrency: int = 4,
                 retries: int = 8, backoff_s: float = 0.05, max_backoff_s: float = 5.0,
                 transport: httpx.BaseTransport | httpx.AsyncBaseTransport | None = None):
        self.urls = [url] if isinstance(url, str) else list(url)
        if not self.urls:
            raise ValueError("give at least one server URL")
        self.urls = [u.rstrip("/") for u in self.urls]
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.timeout = timeout
        self.chunk_rows = max(1, int(chunk_rows))
        self.concurrency = max(1, int(concurrency))
        self.retries = retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.transport = transport  # httpx transport override (tests, custom TLS)
        self._next = 0
        self._lock = threading.Lock()

    def _first_url(self) -> int:
        with self._lock:
            k = self._next
            self._next = (self._next + 1) % len(self.urls)
            return k

    def _plan(self, coords: np.ndarray, layout: str, mask: np.ndarray | None,
              widths: dict[str, int] = LAYOUT_WIDTH, what: str = "coords") -> _Plan:
        if layout not in widths:
            raise ValueError(f"unknown layout {layout!r} (one of: {', '.join(widths)})")
        coords = np.asarray(coords)
        width = widths[layout]
        if coords.ndim != 2 or coords.shape[1] != width:
            raise ValueError(f"{what} must have shape [N, {width}] for the {layout} layout, "
                             f"got {list(coords.shape)}")
        rows = None
        if mask is not None:
            mask = np.asarray(mask, bool)
            if mask.shape != (coords.shape[0],):
                raise ValueError(f"mask must have shape [{coords.shape[0]}], got {list(mask.shape)}")
            rows = np.flatnonzero(mask)
            coords = coords[rows]
        coords = np.ascontiguousarray(coords, dtype="<f4")
        n = coords.shape[0]
        chunks = [(s, min(n, s + self.chunk_rows)) for s in range(0, n, self.chunk_rows)]
        return _Plan(rows, coords, chunks)

    def _attempts(self, route: str) -> Iterator[tuple[int, str]]:
        """(attempt, URL) for each try of one chunk, moving to the next server each time."""
        k = self._first_url()
        for attempt in range(self.retries + 1):
            yield attempt, self.urls[(k + attempt) % len(self.urls)] + route

    def _outcome(self, url: str, rows: int, response: httpx.Response | None,
                 failure: Exception | None, width: int) -> _Part | EvaluateError:
        """One try's result: the rows and the preset that decoded them, or the error worth
        retrying; an error not worth retrying (4xx, a malformed answer) is raised. The sync and
        async loops share it."""
        if failure is not None:
            return EvaluateError(0, f"{url}: {type(failure).__name__}: {failure}")
        if response.status_code == 200:
            return _Part(self._decode(response, rows, width),
                         response.headers.get("x-quality", ""))
        error = self._error(response)
        if response.status_code not in RETRY_STATUS:
            raise error
        return error

    @staticmethod
    def _unreachable(url: str, exc: Exception) -> EvaluateError:
        return EvaluateError(0, f"{url}: no server answers ({type(exc).__name__}: {exc})")

    def _materials(self, response: httpx.Response) -> list[dict]:
        if response.status_code != 200:
            raise self._error(response)
        return response.json()["materials"]

    @staticmethod
    def _params(material: str, quality: str | None, layout: str,
                max_error: float | None) -> dict[str, str]:
        params = {"material": material, "layout": layout}
        if quality:
            params["quality"] = quality
        if max_error is not None:  # the server says when quality is not "auto"
            params["max_error"] = repr(float(max_error))
        return params

    def _settle(self, attempt: int, url: str, rows: int, response: httpx.Response | None,
                failure: Exception | None, started: float,
                width: int = 3) -> tuple[_Part | None, float]:
        """One try, decided for the sync and async loops alike: (the rows, 0), or (None, the
        wait before the next try); the last try's error, saying how many tries over how long
        since `started` (time.monotonic), or one not worth retrying, is raised. Each retry is
        a warning: a client retrying a dead server was silent for 8-11 s."""
        outcome = self._outcome(url, rows, response, failure, width)
        if not isinstance(outcome, EvaluateError):
            return outcome, 0.0
        tries = attempt + 1
        if attempt >= self.retries:
            raise EvaluateError(outcome.status, f"{outcome.message} (gave up after {tries} "
                                f"attempts over {time.monotonic() - started:.1f} s)")
        delay = self._delay(attempt, response)
        logger.warning("attempt %d of %d failed, retrying %d rows in %.2f s: %s", tries,
                       self.retries + 1, rows, delay, outcome)
        return None, delay

    def _delay(self, attempt: int, response: httpx.Response | None) -> float:
        if response is not None and "retry-after" in response.headers:
            try:
                delay = float(response.headers["retry-after"])
            except ValueError:
                delay = math.nan
            if 0 <= delay:  # a date, a negative or NaN value: back off as if none was sent
                # the least wait the server asks for; clients it refused together come back
                # spread over the half after it, not all at once
                return min(delay, self.max_backoff_s) * random.uniform(1.0, 1.5)
        base = min(self.max_backoff_s, self.backoff_s * 2 ** attempt)
        return base * random.uniform(0.5, 1.0)  # jitter keeps retrying clients apart

    @staticmethod
    def _error(response: httpx.Response) -> EvaluateError:
        try:
            body = response.json()
        except ValueError:
            body = None
        message = body.get("error") if isinstance(body, dict) else None
        if not isinstance(message, str):
            message = response.text or response.reason_phrase
        return EvaluateError(response.status_code, message)

    @staticmethod
    def _decode(response: httpx.Response, rows: int, width: int) -> np.ndarray:
        out = np.frombuffer(response.content, "<f4")
        if out.size != width * rows:
            raise EvaluateError(response.status_code, f"answer has {out.size} floats for {rows} "
                                f"rows; expected {width} per row")
        return out.reshape(rows, width)

    @staticmethod
    def _assemble(plan: _Plan, n: int, parts: list[_Part],
                  with_quality: bool, width: int = 3) -> np.ndarray | tuple[np.ndarray, str]:
        out = np.zeros((n, width), np.float32) if plan.rows is not None else \
            np.empty((n, width), np.float32)
        dest = out if plan.rows is None else np.empty((plan.coords.shape[0], width), np.float32)
        for (start, stop), part in zip(plan.chunks, parts):
            dest[start:stop] = part.rgb
        if plan.rows is not None:
            out[plan.rows] = dest
        if not with_quality:
            return out
        return out, ",".join(sorted({p.quality for p in parts if p.quality}))


    # -- /evaluate?pdf=true and /sample, for both clients ----------------------------------------
    def _pdf_call(self, material, coords, quality, layout, mask, max_error):
        return (self._plan(coords, layout, mask),
                {**self._params(material, quality, layout, max_error), "pdf": "true"})

    def _pdf_answer(self, plan: _Plan, n: int, parts: list[_Part]):
        out = self._assemble(plan, n, parts, False, 4)
        return out[:, :3], out[:, 3]

    def _sample_call(self, material, rows, quality, layout, max_error):
        """The plan, parameters and answer width (direction, r, g, b, pdf) of /sample."""
        from mlvq.kernels.sampling import SAMPLE_WIDTH
        plan = self._plan(rows, layout, None, SAMPLE_WIDTH, "rows")
        return (plan, self._params(material, quality, layout, max_error),
                (2 if layout == "angles" else 3) + 4)

    def _sample_answer(self, plan: _Plan, parts: list[_Part], width: int) -> Sample:
        out = self._assemble(plan, len(plan.coords), parts, False, width)
        d = width - 4
        return Sample(out[:, :d], out[:, d:d + 3], out[:, d + 3])


class Client(_Base):
    """Blocking client; chunks of one call run on up to `concurrency` threads."""

    def __init__(self, url: str | Sequence[str], **options):
        super().__init__(url, **options)
        limits = httpx.Limits(max_connections=self.concurrency * len(self.urls),
                              max_keepalive_connections=self.concurrency * len(self.urls))
        self.http = httpx.Client(timeout=self.timeout, headers=self.headers, limits=limits,
                                 transport=self.transport)
        self._pool = ThreadPoolExecutor(self.concurrency, thread_name_prefix="mlvq-client")

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        self.http.close()

    def materials(self) -> list[dict]:
        url = self.urls[self._first_url()] + "/materials"
        try:
            return self._materials(self.http.get(url))
        except httpx.TransportError as exc:
            raise self._unreachable(url, exc) from None

    def evaluate(self, material: str, coords: np.ndarray, *, quality: str | None = None,
                 layout: str = "angles", mask: np.ndarray | None = None,
                 max_error: float | None = None,
                 with_quality: bool = False) -> np.ndarray | tuple[np.ndarray, str]:
        """float32 [N, 3] linear RGB, one row per input row, in order. `quality="auto"` takes
        an error budget `max_error`; `with_quality` also returns the preset the server decoded
        with (its X-Quality; comma-separated if the chunks' servers chose differently)."""
        n = np.asarray(coords).shape[0]
        plan = self._plan(coords, layout, mask)
        params = self._params(material, quality, layout, max_error)
        return self._assemble(plan, n, self._chunks(plan, params, EVALUATE, 3), with_quality)

    def evaluate_pdf(self, material: str, coords: np.ndarray, *, quality: str | None = None,
                     layout: str = "angles", mask: np.ndarray | None = None,
                     max_error: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(float32 [N, 3] as `evaluate`, float32 [N] the pdf per solid angle with which
        `sample` draws each row's light direction), in one request per chunk
        (/evaluate?pdf=true)."""
        plan, params = self._pdf_call(material, coords, quality, layout, mask, max_error)
        return self._pdf_answer(plan, np.asarray(coords).shape[0],
                                self._chunks(plan, params, EVALUATE, 4))

    def sample(self, material: str, rows: np.ndarray, *, quality: str | None = None,
               layout: str = "angles", max_error: float | None = None) -> Sample:
        """Light directions drawn by importance from the codebooks (POST /sample) for rows of
        `kernels.sampling.SAMPLE_COLUMNS[layout]`: the texel, the view, xi1 and xi2 in [0, 1)."""
        plan, params, width = self._sample_call(material, rows, quality, layout, max_error)
        return self._sample_answer(plan, self._chunks(plan, params, SAMPLE, width), width)

    def _chunks(self, plan: _Plan, params: dict[str, str], route: str,
                width: int) -> list[_Part]:
        if len(plan.chunks) <= 1:
            return [self._send(params, plan.coords[a:b], route, width) for a, b in plan.chunks]
        futures = [self._pool.submit(self._send, params, plan.coords[a:b], route, width)
                   for a, b in plan.chunks]
        return [f.result() for f in futures]

    def _send(self, params: dict[str, str], chunk: np.ndarray, route: str = EVALUATE,
              width: int = 3) -> _Part:
        body = chunk.tobytes()
        started = time.monotonic()
        for attempt, url in self._attempts(route):
            response = failure = None
            try:
                response = self.http.post(url, params=params, content=body, headers=RAW)
            except httpx.TransportError as exc:
                failure = exc
            part, delay = self._settle(attempt, url, chunk.shape[0], response, failure,
                                       started, width)
            if part is not None:
                return part
            time.sleep(delay)


class AsyncClient(_Base):
    """asyncio client; chunks of one call are in flight `concurrency` at a time."""

    def __init__(self, url: str | Sequence[str], **options):
        super().__init__(url, **options)
        limits = httpx.Limits(max_connections=self.concurrency * len(self.urls))
        self.http = httpx.AsyncClient(timeout=self.timeout, headers=self.headers, limits=limits,
                                      transport=self.transport)

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self.http.aclose()

    async def materials(self) -> list[dict]:
        url = self.urls[self._first_url()] + "/materials"
        try:
            return self._materials(await self.http.get(url))
        except httpx.TransportError as exc:
            raise self._unreachable(url, exc) from None

    async def evaluate(self, material: str, coords: np.ndarray, *, quality: str | None = None,
                       layout: str = "angles", mask: np.ndarray | None = None,
                       max_error: float | None = None,
                       with_quality: bool = False) -> np.ndarray | tuple[np.ndarray, str]:
        """As `Client.evaluate`."""
        n = np.asarray(coords).shape[0]
        plan = self._plan(coords, layout, mask)
        params = self._params(material, quality, layout, max_error)
        return self._assemble(plan, n, await self._chunks(plan, params, EVALUATE, 3),
                              with_quality)

    async def evaluate_pdf(self, material: str, coords: np.ndarray, *,
                           quality: str | None = None, layout: str = "angles",
                           mask: np.ndarray | None = None,
                           max_error: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """As `Client.evaluate_pdf`."""
        plan, params = self._pdf_call(material, coords, quality, layout, mask, max_error)
        return self._pdf_answer(plan, np.asarray(coords).shape[0],
                                await self._chunks(plan, params, EVALUATE, 4))

    async def sample(self, material: str, rows: np.ndarray, *, quality: str | None = None,
                     layout: str = "angles", max_error: float | None = None) -> Sample:
        """As `Client.sample`."""
        plan, params, width = self._sample_call(material, rows, quality, layout, max_error)
        return self._sample_answer(plan, await self._chunks(plan, params, SAMPLE, width), width)

    async def _chunks(self, plan: _Plan, params: dict[str, str], route: str,
                      width: int) -> list[_Part]:
        gate = asyncio.Semaphore(self.concurrency)

        async def one(a: int, b: int) -> _Part:
            async with gate:
                return await self._send(params, plan.coords[a:b], route, width)
        return list(await asyncio.gather(*(one(a, b) for a, b in plan.chunks)))

    async def _send(self, params: dict[str, str], chunk: np.ndarray, route: str = EVALUATE,
                    width: int = 3) -> _Part:
        body = chunk.tobytes()
        started = time.monotonic()
        for attempt, url in self._attempts(route):
            response = failure = None
            try:
                response = await self.http.post(url, params=params, content=body, headers=RAW)
            except httpx.TransportError as exc:
                failure = exc
            part, delay = self._settle(attempt, url, chunk.shape[0], response, failure,
                                       started, width)
            if part is not None:
                return part
            await asyncio.sleep(delay)

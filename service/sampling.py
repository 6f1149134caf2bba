"""Importance sampling through the service (docs/protocol.md, docs/specification.md section 8):
`POST /sample`, and the pdf beside the value with `POST /evaluate?pdf=true`.

Light directions and their pdf come from the float64 reference sampler (kernels/sampling.py),
on the CPU and off the event loop; the values at the drawn directions are decoded on the device
as /evaluate rows of the same preset, so /sample answers what /evaluate answers there. A local
`ReferenceEvaluator` on the same set (with the same float32 rows) draws the same directions.
"""

from __future__ import annotations

import asyncio
import threading
import weakref
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from mlvq.kernels import parametrization as pm
from mlvq.kernels.reference import ReferenceEvaluator
from mlvq.kernels.sampling import SAMPLE_COLUMNS, SAMPLE_WIDTH
from mlvq.service import wire
from mlvq.service.core import Core
from mlvq.service.errors import BadRequest
from mlvq.service.worker import LoadedSet

# the light direction's columns of a /sample answer, by layout; then r, g, b and the pdf
DIRECTION_COLUMNS = {pm.ANGLES: ("theta_i", "phi_i"), pm.VECTORS: ("wi.x", "wi.y", "wi.z")}


def wants_pdf(params: Mapping[str, str]) -> bool:
    """/evaluate's `pdf` query parameter: true or 1 adds the pdf column."""
    value = params.get("pdf")
    if value is None or value.lower() in ("false", "0"):
        return False
    if value.lower() in ("true", "1"):
        return True
    raise BadRequest(f"pdf {value!r} must be true or false")


@dataclass
class SampleQuery:
    """One /sample request, validated: rows float32 [N, SAMPLE_WIDTH[layout]]."""

    material: str | None
    rows: np.ndarray
    quality: str | None
    layout: str
    max_error: float | None


def validate_sample_rows(x: np.ndarray, layout: str) -> None:
    """BadRequest naming the first bad row and its first bad column: a value that is not
    finite, a view below the horizon (or a zero view vector), xi outside [0, 1)."""
    columns = SAMPLE_COLUMNS[layout]
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(x)
        xi = x[:, -2:]
        bad[:, -2:] |= ~((xi >= 0) & (xi < 1))
        if layout == pm.ANGLES:
            theta = x[:, 2].astype(np.float64)
            bad[:, 2] |= ~((theta >= 0) & (theta <= pm.horizon_limit(np.dtype(np.float64))))
        else:
            wv = x[:, 2:5].astype(np.float64)
            norm = pm.norm3(wv)
            bad[:, 4] |= ~((norm > 0) & (wv[:, 2] >= -pm.HORIZON_EPS * norm))
    if not bad.any():
        return
    r, c = (int(i) for i in np.argwhere(bad)[0])
    if not np.isfinite(x[r, c]):
        why = "sample rows must be finite"
    elif c >= len(columns) - 2:
        why = "xi must lie in [0, 1)"
    elif layout == pm.ANGLES:
        why = "theta_v must lie in [0, pi/2] (a view above the horizon)"
    else:
        why = "the view wv must be a nonzero vector above the horizon"
    raise BadRequest(f"row {r}, column {c} ({columns[c]}) is {x[r, c]}: {why}")


def sample_query(rows: np.ndarray, *, material: Any = None, quality: Any = None,
                 layout: Any = None, max_error: Any = None) -> SampleQuery:
    if material is not None and not isinstance(material, str):
        raise BadRequest("material must be a string")
    quality = wire.check_quality(quality)
    max_error = wire.parse_max_error(max_error, quality)
    layout = wire.check_layout(layout)
    width = SAMPLE_WIDTH[layout]
    if rows.ndim != 2 or rows.shape[1] != width:
        raise BadRequest(f"sample rows have shape {list(rows.shape)}; the {layout} layout "
                         f"takes [N, {width}] ({', '.join(SAMPLE_COLUMNS[layout])})")
    validate_sample_rows(rows, layout)
    return SampleQuery(material, rows, quality, layout, max_error)


def sample_query_from_rest(body: bytes | bytearray | memoryview, media: str,
                           params: Mapping[str, str]) -> SampleQuery:
    """POST /sample: float32 rows (raw or .npy) with the query parameters material, quality,
    layout, max_error; or `{"rows": [[...], ...], "material"?, ...}` (the URL's material wins,
    the body's quality and layout win over the URL's), as /evaluate reads its bodies."""
    if media == wire.JSON:
        obj = wire.parse_json(body)
        if not isinstance(obj, dict) or "rows" not in obj:
            raise BadRequest("JSON body must be an object with \"rows\" (a list of rows)")
        layout = wire.check_layout(obj.get("layout", params.get("layout")))
        rows = wire.json_float_rows(obj["rows"], "rows", SAMPLE_WIDTH[layout])
        return sample_query(rows, material=params.get("material") or obj.get("material"),
                            quality=obj.get("quality", params.get("quality")), layout=layout,
                            max_error=obj.get("max_error", params.get("max_error")))
    layout = wire.check_layout(params.get("layout"))
    if media == wire.NPY:
        rows = wire.coords_from_npy(body)
    else:
        row = 4 * SAMPLE_WIDTH[layout]
        if len(body) % row:
            raise BadRequest(f"body is {len(body)} bytes, not a multiple of {row}: expected "
                             f"rows of {SAMPLE_WIDTH[layout]} little-endian float32 values "
                             f"({', '.join(SAMPLE_COLUMNS[layout])})")
        rows = np.frombuffer(body, wire.F32).reshape(-1, SAMPLE_WIDTH[layout])
    return sample_query(rows, material=params.get("material"), quality=params.get("quality"),
                        layout=layout, max_error=params.get("max_error"))


def answer_parts(columns: np.ndarray, directions: int,
                 media: str) -> list[bytes | memoryview]:
    """float32 [N, directions + 4] answer columns (the direction's, then r, g, b, pdf) as body
    parts: raw or .npy rows, or JSON {"direction"?, "rgb", "pdf"}."""
    columns = np.ascontiguousarray(columns, wire.F32)
    if media == wire.JSON:
        d = directions
        obj = {"direction": columns[:, :d].tolist()} if d else {}
        obj.update(rgb=columns[:, d:d + 3].tolist(), pdf=columns[:, d + 3].tolist())
        return [wire.json_bytes(obj)]
    raw = memoryview(columns.reshape(-1).view(np.uint8))
    return [raw] if media == wire.OCTETS else [wire.npy_header(columns.shape), raw]


class Sampling:
    """The service's sampler: one reference evaluator per loaded set, dropped with the set."""

    def __init__(self, core: Core):
        self.core = core
        self._references: weakref.WeakKeyDictionary[LoadedSet, ReferenceEvaluator] = \
            weakref.WeakKeyDictionary()
        self._building = threading.Lock()

    def _reference(self, lset: LoadedSet) -> ReferenceEvaluator:
        """The set's float64 reference, built once (in an executor thread: building it copies
        the codebooks to float64, too long for the event loop)."""
        with self._building:
            ref = self._references.get(lset)
            if ref is None:
                ref = self._references[lset] = ReferenceEvaluator(lset.mset)
            return ref

    async def sample(self, q: SampleQuery) -> tuple[str, str, np.ndarray]:
        """(material, preset, float32 [N, d + 4]: direction, r, g, b, pdf)."""
        material, lset = self.core.registry.lookup(q.material)
        # the preset first ("auto" resolves on the device), then the directions for it
        empty = wire.query(np.zeros((0, pm.LAYOUT_WIDTH[q.layout]), wire.F32),
                           material=material, quality=q.quality, layout=q.layout,
                           max_error=q.max_error)
        preset = (await self.core.evaluate(empty)).quality
        loop = asyncio.get_running_loop()
        _, coords, pdf = await loop.run_in_executor(
            None, lambda: self._reference(lset).sample_coords(
                material, q.rows.astype(np.float64), preset, q.layout))
        answer = await self.core.evaluate(wire.query(coords.astype(wire.F32),
                                                     material=material, quality=preset,
                                                     layout=q.layout))
        d = len(DIRECTION_COLUMNS[q.layout])
        return material, preset, np.concatenate(
            [coords[:, 2:2 + d], answer.rgb, pdf[:, None]], axis=1).astype(wire.F32)

    async def pdf(self, query: wire.Query, answer: wire.Answer) -> np.ndarray:
        """float64 [N] pdf of an evaluated query's rows with the preset it decoded with; 0 for
        rows its mask leaves out."""
        _, lset = self.core.registry.lookup(answer.material)
        covered = await asyncio.get_running_loop().run_in_executor(
            None, lambda: self._reference(lset).pdf(
                answer.material, query.coords.astype(np.float64), answer.quality, query.layout))
        if query.mask is None:
            return covered
        full = np.zeros(query.rows)
        full[query.mask] = covered
        return full

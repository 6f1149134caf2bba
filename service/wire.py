"""All wire conversion of the service, in one place: request bodies (raw float32, .npy, JSON,
Open Inference Protocol JSON/binary/gRPC) to a validated `Query`, answers back to bytes, and
the one validation of a request (`query`). Arrays are views of the received buffers wherever
the bytes allow."""

from __future__ import annotations

import base64
import binascii
import io
import itertools
import json
import math
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple, Protocol

import numpy as np

from mlvq.kernels import parametrization as pm
from mlvq.errors import InvalidInput
from mlvq.kernels.calibration import AUTO, QUALITIES, check_max_error
from mlvq.materialset import NPY_MAX_HEADER, read_npy_header
from mlvq.service import json_process, open_inference_pb2 as pb
from mlvq.service.errors import BadRequest, UnsupportedMedia

F32 = np.dtype("<f4")
OCTETS = "application/octet-stream"
NPY = "application/x-npy"
JSON = "application/json"
MEDIA_TYPES = (OCTETS, NPY, JSON)
INPUT, MASK_INPUT, OUTPUT = "COORDS", "MASK", "RGB"


class Shared(NamedTuple):
    """A tensor in a registered shared-memory region (v2 parameters shared_memory_*)."""

    region: str
    byte_size: int
    offset: int


class Regions(Protocol):
    """What decoding needs of the shared-memory registry (shared_memory.py), for one request:
    `read` copies an input out (and accounts its bytes), `check` tests an output's range."""

    def read(self, name: str, offset: Any, byte_size: Any, what: str) -> memoryview: ...

    def check(self, name: str, offset: Any, byte_size: Any, what: str) -> None: ...


@dataclass(frozen=True)
class Query:
    """One evaluation request, decoded and validated (by `query`) but for its rows' values:
    the device answers an invalid row with NaN, and only then does the core look for the first
    bad row (`validate_coords`) to name it, so a valid frame is not scanned twice."""

    material: str | None            # None: the one material served
    coords: np.ndarray              # float32 [K, width]: the rows to evaluate
    rows: int                       # N, the rows of the request (K < N under a mask)
    quality: str | None = None      # a preset or "auto"; None: the server's default
    layout: str = pm.ANGLES
    mask: np.ndarray | None = None  # bool [N]: where `coords` go; False rows answer (0, 0, 0)
    id: str = ""                    # v2: echoed in the answer
    binary_output: bool = False     # v2: answer RGB in the binary extension
    output_region: Shared | None = None  # v2: write RGB into this shared memory instead
    max_error: float | None = None  # quality "auto": the error budget (a relative RMSE)


class Answer(NamedTuple):
    """What the core answers a Query: float32 [N, 3] in request order and the preset used."""

    material: str
    rgb: np.ndarray
    quality: str


SHOWN_CHARS = 80  # of a client's value echoed in an error


def shown(value: Any) -> str:
    """A client's value as an error message quotes it: repr, cut to SHOWN_CHARS (a 1 MB header
    must not come back in the answer, nor go into the log)."""
    text = repr(value)
    return text if len(text) <= SHOWN_CHARS else f"{text[:SHOWN_CHARS]}... ({len(text)} chars)"


def query(coords: np.ndarray, *, material: str | None = None, quality: Any = None,
          layout: Any = None, mask: np.ndarray | None = None, id: str = "",
          binary_output: bool = False, output_region: Shared | None = None,
          max_error: Any = None) -> Query:
    """The one validation of a request: parameters, shape, mask (under a mask only the covered
    rows are kept). Row values are checked after the decode, where it answered NaN
    (`Query`)."""
    if material is not None and not isinstance(material, str):
        raise BadRequest("material must be a string")
    quality = check_quality(quality)
    max_error = parse_max_error(max_error, quality)
    layout = check_layout(layout)
    width = pm.LAYOUT_WIDTH[layout]
    if coords.ndim != 2 or coords.shape[1] != width:
        raise BadRequest(f"coordinates have shape {list(coords.shape)}; the {layout} layout "
                         f"takes [N, {width}]")
    n = coords.shape[0]
    mask = check_mask(mask, n)
    covered = coords if mask is None else coords[mask]
    if output_region is not None and output_region.byte_size < n * 3 * F32.itemsize:
        raise BadRequest(f"output {OUTPUT}: shared_memory_byte_size {output_region.byte_size} "
                         f"cannot hold [{n}, 3] FP32 ({n * 3 * F32.itemsize} bytes)")
    return Query(material, covered, n, quality, layout, mask, id, binary_output, output_region,
                 max_error)


# -- parameters ---------------------------------------------------------------------------------

def check_quality(quality: Any) -> str | None:
    """A preset or "auto" (the fastest preset within max_error, see kernels.calibration)."""
    if quality is not None and (not isinstance(quality, str) or quality not in QUALITIES):
        raise BadRequest(f"unknown quality {shown(quality)} (one of: {', '.join(QUALITIES)})")
    return quality


def parse_max_error(value: Any, quality: str | None) -> float | None:
    """An error budget: a finite number >= 0 (a string in a URL), with quality=auto only."""
    if value is None:
        return None
    if quality != AUTO:
        raise BadRequest(f"max_error applies to quality 'auto' only, not {shown(quality)}")
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise BadRequest(f"max_error {shown(value)} is not a number") from None
    try:
        return check_max_error(value)
    except InvalidInput as exc:
        raise BadRequest(str(exc)) from None


def check_layout(layout: Any) -> str:
    layout = pm.ANGLES if layout is None or layout == "" else layout
    if not isinstance(layout, str) or layout not in pm.LAYOUT_WIDTH:
        raise BadRequest(f"unknown layout {shown(layout)} (one of: {', '.join(pm.LAYOUT_WIDTH)})")
    return layout


def _rows_desc(layout: str) -> str:
    return f"rows of {pm.LAYOUT_WIDTH[layout]} little-endian float32 values ({layout} layout)"


def _widths() -> str:
    return " or ".join(f"[N, {w}] ({name})" for name, w in pm.LAYOUT_WIDTH.items())


# -- validation ---------------------------------------------------------------------------------

_VALIDATE_ROWS = 1 << 14  # rows checked at a time: the temporaries stay in cache (2-3x faster)


def validate_coords(x: np.ndarray, layout: str, rows: np.ndarray | None = None) -> None:
    """Raise BadRequest naming the first bad row and column: non-finite values, theta outside
    [0, pi], a zero direction vector (the rows the decode answers with NaN). `rows` maps rows
    of `x` back to request rows (after a mask)."""
    for start in range(0, x.shape[0], _VALIDATE_ROWS):
        _validate_block(x[start:start + _VALIDATE_ROWS], layout, start, rows)


def _validate_block(x: np.ndarray, layout: str, start: int, rows: np.ndarray | None) -> None:
    columns = pm.LAYOUT_COLUMNS[layout]

    def where(r: int) -> int:
        return int(rows[start + r]) if rows is not None else start + r

    finite = np.isfinite(x)
    if not finite.all():
        r, c = np.argwhere(~finite)[0]
        raise BadRequest(f"row {where(r)}, column {c} ({columns[c]}) is {x[r, c]}: "
                         "coordinates must be finite")
    if layout == pm.ANGLES:
        theta_max = np.asarray(pm.THETA_MAX, x.dtype)
        for c in (2, 4):
            outside = (x[:, c] < 0) | (x[:, c] > theta_max)
            if outside.any():
                r = int(np.argmax(outside))
                raise BadRequest(f"row {where(r)}, column {c} ({columns[c]}) is "
                                 f"{x[r, c]}: theta must be in [0, pi]; angles are radians")
    else:
        # A row's 8 "nonzero" flags are the 8 bytes of one uint64: a vector is zero where its
        # three bytes are, one contiguous pass instead of six strided ones.
        flags = (np.ascontiguousarray(x) != 0).view("<u8").reshape(-1)
        for c, name in ((2, "wi"), (5, "wv")):
            zero = (flags & np.uint64(0xFFFFFF << (8 * c))) == 0
            if zero.any():
                r = int(np.argmax(zero))
                raise BadRequest(f"row {where(r)}, columns {c}-{c + 2} ({name}) are a zero "
                                 "vector: a direction needs a length")


def check_mask(mask: np.ndarray | None, n: int) -> np.ndarray | None:
    if mask is None:
        return None
    mask = np.asarray(mask)
    if mask.ndim != 1 or mask.shape[0] != n:
        raise BadRequest(f"mask has {mask.shape[0] if mask.ndim == 1 else list(mask.shape)} "
                         f"entries; it needs one per coordinate row ({n})")
    return mask.astype(bool, copy=False)


# -- REST /evaluate -----------------------------------------------------------------------------

def _media(value: str | None) -> str | None:
    """The media type of a Content-Type or Accept value that we speak, if any."""
    for part in (value or "").split(","):
        media = part.split(";")[0].strip().lower()
        if media in ("application/npy", "application/x-npy"):
            return NPY
        if media in MEDIA_TYPES:
            return media
    return None


def body_media(content_type: str | None) -> str:
    """The body type of /evaluate: octet-stream when unnamed, 415 for one we do not read
    (text/plain or a form is not float32 rows, whatever its length)."""
    if content_type is None or not content_type.strip():
        return OCTETS
    media = _media(content_type)
    if media is None:
        raise UnsupportedMedia(f"Content-Type {shown(content_type)} is not a body this route "
                               f"reads; send {OCTETS} (float32 rows), {NPY} or {JSON}")
    return media


def answer_media(accept: str | None, body: str) -> str:
    """The answer's type: the first one Accept names that we speak, else the body's."""
    return _media(accept) or body


def query_from_rest(body: bytearray, media: str, params: Mapping[str, str],
                    mask_length: str | None) -> Query:
    """POST /evaluate: a body of `media` with the query parameters material, quality, layout
    (a JSON body's own fields win) and, for binary bodies, the `Mask-Length` header."""
    if media == JSON:
        return query_from_json(body, params)
    layout = check_layout(params.get("layout"))
    mask, view = split_mask(memoryview(body), mask_length)
    coords = coords_from_npy(view) if media == NPY else coords_from_octets(view, layout)
    return query(coords, material=params.get("material"), quality=params.get("quality"),
                 layout=layout, mask=mask, max_error=params.get("max_error"))


def coords_from_octets(buf: bytes | bytearray | memoryview, layout: str) -> np.ndarray:
    width = pm.LAYOUT_WIDTH[layout]
    row = 4 * width
    if len(buf) % row:
        raise BadRequest(f"body is {len(buf)} bytes, not a multiple of {row}: expected "
                         f"{_rows_desc(layout)}; the last row has {len(buf) % row} bytes")
    return np.frombuffer(buf, F32).reshape(-1, width)


def coords_from_npy(buf: bytes | bytearray | memoryview) -> np.ndarray:
    """A .npy body, parsed without copying the data: header checks, then a view of its shape
    (which `query` checks against the layout)."""
    mv = memoryview(buf)
    head = io.BytesIO(bytes(mv[:12 + NPY_MAX_HEADER]))  # the header is never parsed past this
    try:
        shape, fortran, dtype, start = read_npy_header(head.read)
    except ValueError as exc:
        raise BadRequest(f"body: {exc}") from None
    if dtype != F32:
        raise BadRequest(f".npy dtype is {dtype.str}, expected little-endian float32 (<f4)")
    if fortran and len(shape) > 1 and shape[0] > 1:
        raise BadRequest(".npy array is Fortran-ordered; send a C-ordered array")
    data = mv[start:]
    need = math.prod(shape) * 4
    if len(data) != need:
        raise BadRequest(f".npy data is {len(data)} bytes; shape {list(shape)} needs {need}")
    return np.frombuffer(data, F32).reshape(shape)


def _json_float32(values: Any, what: str) -> np.ndarray:
    """JSON numbers (lists of any depth) to a float32 array of their shape. Strings, booleans,
    null and ragged lists are errors naming where; numbers past the float32 range (1e400, a
    400-digit integer) become +-inf, which validation then reports as not finite."""
    try:
        arr = np.array(values)
    except OverflowError:  # an integer past float64 among floats
        arr = None
    except (ValueError, TypeError):
        raise BadRequest(f"{what} must be lists of equal length holding only numbers") from None
    if arr is not None and arr.dtype.kind in "iuf":
        at = _bool_among_numbers(values, arr)
        if at is not None:
            raise BadRequest(f"{what} must hold only numbers; {what}{at[0]} is {json_text(at[1])}")
        with np.errstate(over="ignore"):
            return arr.astype(F32)
    if arr is not None and arr.size == 0:
        return arr.astype(F32)
    try:
        obj = np.array(values, dtype=object)
    except (ValueError, TypeError):
        raise BadRequest(f"{what} must be lists of equal length holding only numbers") from None
    flat = obj.reshape(-1)
    out = np.empty(flat.shape, np.float64)
    for k, v in enumerate(flat):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            at = [int(i) for i in np.unravel_index(k, obj.shape)] if obj.ndim else []
            raise BadRequest(f"{what} must hold only numbers; {what}{at} is {json_text(v)}")
        try:
            out[k] = float(v)
        except OverflowError:
            out[k] = math.inf if v > 0 else -math.inf
    with np.errstate(over="ignore"):
        return out.astype(F32).reshape(obj.shape)


def _bool_among_numbers(values: Any, arr: np.ndarray) -> tuple[list[int], bool] | None:
    """Where JSON true/false hid among numbers (NumPy reads them as 1 and 0). Only elements
    that read as 0 or 1 can be one; when there are many, one pass over the element types at C
    speed (~30 ns each) says first whether any is a boolean."""
    found = np.flatnonzero((arr == 0) | (arr == 1))
    if found.size > 64:
        leaves = values
        for _ in range(arr.ndim - 1):
            leaves = itertools.chain.from_iterable(leaves)
        if bool not in set(map(type, leaves)):
            return None
    for at in zip(*(w.tolist() for w in np.unravel_index(found, arr.shape))):
        v = values
        for i in at:
            v = v[i]
        if isinstance(v, bool):
            return list(at), v
    return None


def json_text(v: Any) -> str:
    text = json.dumps(v, default=str)
    return text if len(text) <= 40 else text[:37] + "..."


def json_float_rows(values: Any, what: str, width: int) -> np.ndarray:
    """JSON rows of numbers to float32 [N, width], with errors naming the first bad row."""
    if not isinstance(values, list):
        raise BadRequest(f"{what} must be a list, got {type(values).__name__}")
    for r, row in enumerate(values):
        if not isinstance(row, list) or len(row) != width:
            got = f"{len(row)} values" if isinstance(row, list) else type(row).__name__
            raise BadRequest(f"{what} row {r} has {got}, expected {width} numbers")
    arr = _json_float32(values, what)
    if arr.ndim > 2:  # rows of lists: [[[...], ...], ...]
        r, c = next((r, c) for r, row in enumerate(values) for c, v in enumerate(row)
                    if isinstance(v, list))
        raise BadRequest(f"{what} row {r}, column {c} is a list; each row holds {width} numbers")
    return arr.reshape(-1, width)


def query_from_json(body: bytes | bytearray, params: Mapping[str, str]) -> Query:
    """`{"material": NAME, "coords": [[...], ...], "quality"?, "layout"?, "mask"?}`; the URL's
    material wins, the body's quality and layout win over the URL's."""
    obj = parse_json(body)
    if not isinstance(obj, dict):
        raise BadRequest("JSON body must be an object with \"coords\"")
    if "coords" not in obj:
        raise BadRequest("JSON body has no \"coords\" (a list of rows)")
    layout = check_layout(obj.get("layout", params.get("layout")))
    quality = obj.get("quality", params.get("quality"))
    check_quality(quality)  # before the rows are parsed, which can take long
    coords = json_float_rows(obj["coords"], "coords", pm.LAYOUT_WIDTH[layout])
    mask = obj.get("mask")
    if mask is not None:
        if not isinstance(mask, list) or not all(isinstance(m, (bool, int)) for m in mask):
            raise BadRequest("mask must be a list of booleans, one per row")
        mask = np.array(mask, dtype=bool)
    return query(coords, material=params.get("material") or obj.get("material"),
                 quality=quality, layout=layout, mask=mask,
                 max_error=obj.get("max_error", params.get("max_error")))


def parse_json(body: bytes | bytearray | memoryview) -> Any:
    try:
        return json.loads(bytes(body))
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an over-long integer
        raise BadRequest(f"body is not valid JSON: {exc}") from None
    except RecursionError:
        raise BadRequest("body is not valid JSON: lists or objects nested too deeply") from None


def npy_header(shape: tuple[int, ...]) -> bytes:
    """A version 1.0 .npy header for a C-ordered little-endian float32 array."""
    head = "{'descr': '<f4', 'fortran_order': False, 'shape': %r, }" % (tuple(shape),)
    pad = 64 - (10 + len(head) + 1) % 64
    head = head + " " * pad + "\n"
    return b"\x93NUMPY\x01\x00" + len(head).to_bytes(2, "little") + head.encode("latin1")


def rest_answer(rgb: np.ndarray, media: str) -> list[bytes | memoryview]:
    """float32 [N, 3] as body parts of the given media type; raw data is a view, not a copy."""
    rgb = np.ascontiguousarray(rgb, F32)
    if media == JSON:
        return [json_process.with_rows({"rgb": None}, ("rgb",), rgb)]
    raw = memoryview(rgb.reshape(-1).view(np.uint8))
    return [raw] if media == OCTETS else [npy_header(rgb.shape), raw]


def split_mask(body: memoryview, mask_length: str | None) -> tuple[np.ndarray | None, memoryview]:
    """`Mask-Length: N`: the body's first N bytes are the coverage mask, one byte per row."""
    if mask_length is None:
        return None, body
    # more digits than any body has bytes: int() of 60 000 digits raises (and is slow)
    if not (mask_length.isascii() and mask_length.isdigit()) or len(mask_length) > 20 \
            or int(mask_length) > len(body):
        raise BadRequest(f"Mask-Length {shown(mask_length)} must be a byte count within the "
                         f"{len(body)}-byte body")
    n = int(mask_length)
    return np.frombuffer(body[:n], np.uint8), body[n:]


def json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


# -- Open Inference Protocol (KServe v2) --------------------------------------------------------

DATATYPES = {"FP32": F32, "BOOL": np.dtype(bool)}


def _param_value(p: Any) -> Any:
    """A v2 parameter: plain JSON value (REST) or an InferParameter message (gRPC)."""
    if hasattr(p, "WhichOneof"):
        which = p.WhichOneof("parameter_choice")
        return getattr(p, which) if which else None
    return p


def _str_param(params: Any, key: str) -> str | None:
    if key not in params:
        return None
    v = _param_value(params[key])
    if not isinstance(v, str):
        raise BadRequest(f"parameter {key!r} must be a string, got {shown(v)}")
    return v


def _shape(raw: Any, where: str) -> tuple[int, ...]:
    if not isinstance(raw, (list, tuple)) and not hasattr(raw, "__iter__"):
        raise BadRequest(f"{where}: shape must be a list of integers")
    shape = tuple(raw)
    if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise BadRequest(f"{where}: shape {list(shape)} must hold non-negative integers")
    return shape


def _tensor_array(name: str, datatype: str, shape: tuple[int, ...], data: Any,
                  raw: bytes | memoryview | None) -> np.ndarray:
    """One input tensor to a NumPy array of its shape, from raw bytes or JSON/contents data."""
    dtype = DATATYPES[datatype]
    count = math.prod(shape)  # exact: np.prod wraps around past 2**63
    if raw is not None:
        if len(raw) != count * dtype.itemsize:
            raise BadRequest(f"input {name}: binary data is {len(raw)} bytes; shape {list(shape)} "
                             f"of {datatype} needs {count * dtype.itemsize}")
        return np.frombuffer(raw, dtype).reshape(shape)
    if data is None:
        raise BadRequest(f"input {name} has no data (neither \"data\" nor binary_data_size)")
    if datatype == "FP32":
        flat = _json_float32(data, f"input {name} data").reshape(-1)
    else:
        try:
            flat = np.array(data).reshape(-1)
        except (ValueError, TypeError):
            raise BadRequest(f"input {name}: data must be a (nested) list of booleans") from None
        if flat.size and flat.dtype.kind != "b" and not (
                flat.dtype.kind in "iu" and ((flat == 0) | (flat == 1)).all()):
            raise BadRequest(f"input {name}: data must be a (nested) list of booleans")
        flat = flat.astype(bool)
    if flat.size != count:
        raise BadRequest(f"input {name}: data has {flat.size} elements; shape {list(shape)} needs "
                         f"{count}")
    return flat.reshape(shape)


def _shared(params: Any, what: str) -> Shared | None:
    """The shared_memory_* parameters of a tensor, if it names a region."""
    if "shared_memory_region" not in params:
        return None
    region = _param_value(params["shared_memory_region"])
    size = _param_value(params["shared_memory_byte_size"]) \
        if "shared_memory_byte_size" in params else None
    offset = _param_value(params["shared_memory_offset"]) \
        if "shared_memory_offset" in params else 0
    if not isinstance(region, str):
        raise BadRequest(f"{what}: shared_memory_region must be a string")
    for key, value in (("shared_memory_byte_size", size), ("shared_memory_offset", offset)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise BadRequest(f"{what}: {key} must be a non-negative integer, "
                             f"got {shown(value)}")
    return Shared(region, size, offset)


def query_from_v2(model: str, inputs: list[tuple[str, str, tuple[int, ...], Any, Any, Any]],
                  params: Any, outputs: list[tuple[str, Any]], binary_default: bool,
                  req_id: str, regions: Regions) -> Query:
    """Common v2 decoding: `inputs` as (name, datatype, shape, json data, raw bytes | None,
    tensor parameters); a tensor may name a shared-memory region instead of carrying data."""
    layout_param = _str_param(params, "layout")
    quality = check_quality(_str_param(params, "quality"))
    max_error = _param_value(params["max_error"]) if "max_error" in params else None
    parse_max_error(max_error, quality)  # before any data is read
    arrays: dict[str, np.ndarray] = {}
    for name, datatype, shape, data, raw, tparams in inputs:
        if name not in (INPUT, MASK_INPUT):
            raise BadRequest(f"unknown input {shown(name)} (this model takes {INPUT} FP32 "
                             f"{_widths()} and optionally {MASK_INPUT} BOOL [N])")
        want = "FP32" if name == INPUT else "BOOL"
        if datatype != want:
            raise BadRequest(f"input {name} has datatype {shown(datatype)}; "
                             f"this model takes {want}")
        if name == INPUT:  # before any data is read: the shape sizes what is allocated
            if len(shape) != 2 or shape[1] not in pm.LAYOUT_WIDTH.values():
                raise BadRequest(f"input {INPUT} has shape {list(shape)}; expected {_widths()}")
        elif len(shape) != 1:
            raise BadRequest(f"input {MASK_INPUT} has shape {list(shape)}; expected [N]")
        if name in arrays:
            raise BadRequest(f"input {name} is given twice")
        shared = _shared(tparams, f"input {name}")
        if shared is not None:
            need = math.prod(shape) * DATATYPES[datatype].itemsize
            if shared.byte_size != need:
                raise BadRequest(f"input {name}: shared_memory_byte_size is {shared.byte_size}; "
                                 f"shape {list(shape)} of {datatype} needs {need}")
            raw = regions.read(shared.region, shared.offset, shared.byte_size, f"input {name}")
        arrays[name] = _tensor_array(name, datatype, shape, data, raw)
    if INPUT not in arrays:
        raise BadRequest(f"request has no input {INPUT}")
    coords = arrays[INPUT]
    inferred = next(name for name, w in pm.LAYOUT_WIDTH.items() if w == coords.shape[1])
    binary, output_region = binary_default, None
    for name, oparams in outputs:
        if name != OUTPUT:
            raise BadRequest(f"unknown output {shown(name)} (this model answers {OUTPUT})")
        if "binary_data" in oparams:
            binary = bool(_param_value(oparams["binary_data"]))
        output_region = _shared(oparams, f"output {name}")
        if output_region is not None:  # registered and in range, before any work
            regions.check(output_region.region, output_region.offset, output_region.byte_size,
                          f"output {name}")
    return query(coords, material=model, quality=quality, layout=layout_param or inferred,
                 mask=arrays.get(MASK_INPUT), id=req_id, binary_output=binary,
                 output_region=output_region, max_error=max_error)


def query_from_v2_rest(model: str, body: bytes | bytearray, header_length: str | None,
                       regions: Regions) -> Query:
    """v2 REST: a JSON request, or JSON header + binary tensors (Inference-Header-Content-Length);
    tensors may name shared-memory regions instead."""
    mv = memoryview(body)
    if header_length is not None:
        try:
            hlen = int(header_length)
        except ValueError:
            raise BadRequest(f"Inference-Header-Content-Length {shown(header_length)} is not an "
                             "integer") from None
        if not 0 < hlen <= len(mv):
            raise BadRequest(f"Inference-Header-Content-Length {hlen} is outside the body "
                             f"({len(mv)} bytes)")
        head, binary = parse_json(mv[:hlen]), mv[hlen:]
    else:
        head, binary = parse_json(mv), mv[:0]
    if not isinstance(head, dict) or not isinstance(head.get("inputs"), list):
        raise BadRequest("v2 request must be a JSON object with an \"inputs\" list")
    params = head.get("parameters") or {}
    if not isinstance(params, dict):
        raise BadRequest("parameters must be an object")
    offset = 0
    inputs = []
    for k, t in enumerate(head["inputs"]):
        if not isinstance(t, dict):
            raise BadRequest(f"inputs[{k}] must be an object")
        name, datatype = t.get("name"), t.get("datatype")
        if not isinstance(name, str) or not isinstance(datatype, str):
            raise BadRequest(f"inputs[{k}] needs \"name\" and \"datatype\" strings")
        shape = _shape(t.get("shape"), f"input {name}")
        tparams = t.get("parameters") or {}
        if not isinstance(tparams, dict):
            raise BadRequest(f"input {name}: parameters must be an object")
        raw = None
        if "binary_data_size" in tparams:
            size = tparams["binary_data_size"]
            if not isinstance(size, int) or isinstance(size, bool) or size < 0 \
                    or offset + size > len(binary):
                raise BadRequest(f"input {name}: binary_data_size {shown(size)} runs past the "
                                 f"{len(binary)} binary bytes after the header")
            raw = binary[offset:offset + size]
            offset += size
        inputs.append((name, datatype, shape, t.get("data"), raw, tparams))
    if offset != len(binary):
        raise BadRequest(f"{len(binary) - offset} binary bytes after the header belong to no input")
    outputs = []
    for t in head.get("outputs") or []:
        if not isinstance(t, dict) or not isinstance(t.get("name"), str):
            raise BadRequest("outputs entries must be objects with a \"name\"")
        oparams = t.get("parameters") or {}
        if not isinstance(oparams, dict):
            raise BadRequest(f"output {t['name']}: parameters must be an object")
        outputs.append((t["name"], oparams))
    binary_default = bool(params.get("binary_data_output", False))
    req_id = head.get("id", "")
    return query_from_v2(model, inputs, params, outputs, binary_default,
                         req_id if isinstance(req_id, str) else str(req_id), regions)


def v2_rest_answer(query: Query, answer: Answer) -> tuple[list, int | None]:
    """(body parts, header length or None): RGB in shared memory, binary when asked for, or
    JSON data; the output's parameters say which preset decoded it."""
    rgb = answer.rgb
    params: dict[str, Any] = {"quality": answer.quality}
    out: dict[str, Any] = {"name": OUTPUT, "datatype": "FP32", "shape": list(rgb.shape),
                           "parameters": params}
    head: dict[str, Any] = {"model_name": answer.material, "model_version": "1",
                            "outputs": [out]}
    if query.id:
        head["id"] = query.id
    if query.output_region is not None:  # the dataplane wrote it there
        params.update(_shared_answer(query.output_region, rgb))
        return [json_bytes(head)], None
    if query.binary_output:
        raw = memoryview(np.ascontiguousarray(rgb, F32).reshape(-1).view(np.uint8))
        params["binary_data_size"] = raw.nbytes
        header = json_bytes(head)
        return [header, raw], len(header)
    return [json_process.with_rows(head, ("outputs", 0, "data"),
                                   np.asarray(rgb, F32).reshape(-1))], None


class SplitInfer(NamedTuple):
    """A received ModelInferRequest: its raw_input_contents as views of the received bytes,
    the rest of it parsed (raw_inputs None: they are in the message, parsed whole)."""

    message: Any
    raw_inputs: list[memoryview] | None
    nbytes: int  # as received


_RAW_INPUT_FIELD = 7  # ModelInferRequest's raw_input_contents
# Past this many top-level fields (parameters are one each) the walk, in Python, would cost more
# than protobuf's copies: such a message is parsed by protobuf whole.
_MAX_WALKED_FIELDS = 1024


def split_infer_request(data: bytes) -> SplitInfer:
    """Parse a serialized ModelInferRequest, leaving each raw_input_contents entry (a whole
    tensor) where it is in `data`: protobuf would copy it into the message, and again into
    the bytes it hands out. The other top-level fields go to protobuf as they are."""
    view = memoryview(data)
    rest, raws, pos = bytearray(), [], 0
    for _ in range(_MAX_WALKED_FIELDS):
        if pos >= len(view):
            return SplitInfer(pb.ModelInferRequest.FromString(bytes(rest)), raws, len(view))
        start = pos
        tag, pos = _read_varint(view, pos)
        kind = tag & 7
        if kind == 0:
            _, pos = _read_varint(view, pos)
        elif kind in (1, 5):
            pos += 8 if kind == 1 else 4
        elif kind == 2:
            length, pos = _read_varint(view, pos)
            pos += length
        else:
            raise ValueError(f"unexpected wire type {kind} at byte {start}")
        if pos > len(view):
            raise ValueError(f"the field at byte {start} runs past the message's end")
        if kind == 2 and tag >> 3 == _RAW_INPUT_FIELD:
            raws.append(view[pos - length:pos])
        else:
            rest += view[start:pos]
    return SplitInfer(pb.ModelInferRequest.FromString(data), None, len(view))


def _read_varint(view: memoryview, pos: int) -> tuple[int, int]:
    value = shift = 0
    while shift < 64:
        if pos >= len(view):
            raise ValueError("the message ends inside a varint")
        byte = view[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7
    raise ValueError("a varint longer than 10 bytes")


def query_from_grpc(model: str, request: Any, regions: Regions,
                    raws: list[memoryview] | None = None) -> Query:
    """v2 gRPC ModelInferRequest: raw_input_contents (one per input not in shared memory, in
    order; `raws` when split off on receipt), contents, or a shared-memory region."""
    raws = list(request.raw_input_contents) if raws is None else raws
    carried = [k for k, t in enumerate(request.inputs)
               if "shared_memory_region" not in t.parameters]
    if raws and len(raws) != len(carried):
        raise BadRequest(f"raw_input_contents has {len(raws)} entries for {len(carried)} "
                         "inputs not in shared memory")
    raw_of = dict(zip(carried, raws)) if raws else {}
    inputs = []
    for k, t in enumerate(request.inputs):
        shape = _shape(list(t.shape), f"input {t.name}")
        data = None
        if not raws:
            data = list(t.contents.bool_contents) if t.datatype == "BOOL" \
                else list(t.contents.fp32_contents)
        inputs.append((t.name, t.datatype, shape, data, raw_of.get(k), t.parameters))
    outputs = [(o.name, o.parameters) for o in request.outputs]
    return query_from_v2(model, inputs, request.parameters, outputs, True, request.id, regions)


def grpc_answer(query: Query, answer: Answer, rgb_bytes: bool = True) -> Any:
    """v2 gRPC ModelInferResponse: RGB as raw_output_contents (unless `rgb_bytes` is False)
    or in shared memory; the output's parameters say which preset decoded it."""
    rgb = answer.rgb
    out = pb.ModelInferResponse.InferOutputTensor(name=OUTPUT, datatype="FP32",
                                                  shape=list(rgb.shape))
    params: dict[str, Any] = {"quality": answer.quality}
    raws = []
    if query.output_region is not None:  # the dataplane wrote it there: no bytes to copy
        params.update(_shared_answer(query.output_region, rgb))
    elif rgb_bytes:
        raws = [np.ascontiguousarray(rgb, F32).tobytes()]
    for key, value in params.items():
        if isinstance(value, str):
            out.parameters[key].string_param = value
        else:
            out.parameters[key].int64_param = value
    return pb.ModelInferResponse(model_name=answer.material, model_version="1", id=query.id,
                                 outputs=[out], raw_output_contents=raws)


# ModelInferResponse's raw_output_contents: field 6, length-delimited (wire type 2)
_RAW_OUTPUT_TAG = bytes([6 << 3 | 2])


def grpc_answer_bytes(query: Query, answer: Answer) -> bytes:
    """`grpc_answer` serialized, the RGB bytes copied once, into the serialization (a message
    would take a copy of them and serialize a second one). A repeated field may follow the
    message's other fields, so they are appended to its serialization."""
    head = grpc_answer(query, answer, rgb_bytes=False).SerializeToString()
    if query.output_region is not None:
        return head
    rgb = np.ascontiguousarray(answer.rgb, F32)
    return b"".join((head, _RAW_OUTPUT_TAG, _varint(rgb.nbytes), rgb.reshape(-1).view(np.uint8)))


def _varint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _shared_answer(region: Shared, rgb: np.ndarray) -> dict[str, Any]:
    """An output's parameters when its data went to shared memory, as Triton answers."""
    return {"shared_memory_region": region.region, "shared_memory_byte_size": int(rgb.nbytes),
            **({"shared_memory_offset": region.offset} if region.offset else {})}


# -- repository load parameters -----------------------------------------------------------------

def load_params_from_json(params: Any) -> dict[str, Any]:
    """v2 REST load parameters; `"file:<name>"` values are base64 and come back as bytes."""
    if not isinstance(params, dict):
        raise BadRequest("load parameters must be an object")
    out: dict[str, Any] = {}
    for key, value in params.items():
        if key.startswith("file:"):
            if not isinstance(value, str):
                raise BadRequest(f"load parameter {key!r} must be the file as a base64 string, "
                                 f"got {type(value).__name__}")
            try:
                value = base64.b64decode(value, validate=True)
            except (binascii.Error, ValueError):
                raise BadRequest(f"load parameter {key!r} is not valid base64") from None
        out[key] = value
    return out


def load_params_from_grpc(params: Any) -> dict[str, Any]:
    """v2 gRPC load parameters; `"file:<name>"` values must be bytes_param."""
    out: dict[str, Any] = {}
    for key, value in params.items():
        if key.startswith("file:") and value.WhichOneof("parameter_choice") != "bytes_param":
            raise BadRequest(f"load parameter {key!r} must be the file as bytes_param")
        out[key] = value.bytes_param if key.startswith("file:") else _param_value(value)
    return out

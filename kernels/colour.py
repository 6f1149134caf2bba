"""Colour: the colour models of docs/specification.md section 4 (`to_rgb`, and `from_rgb` for the
encoder), as a registry, and the sRGB transfer curve.

A colour model is one `ColourModel` entry here (its NumPy decode and encode, and the constants
its kernel form needs) plus its function in cl/colour.h, named by `kernel_function`; the
material format, the reference, the kernel build and the encoder take the list from
`COLOUR_MODELS`. The constants live here once; the kernel receives them as build-time defines.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

# Zero-centred BT.601 on linear values (ycbcr, for LDR data).
KR_CR = 1.402
KG_CB, KG_CR = 0.344136, 0.714136
KB_CB = 1.772
YCBCR_TO_RGB = np.array([[1.0, 0.0, KR_CR], [1.0, -KG_CB, -KG_CR], [1.0, KB_CB, 0.0]])

# Linear Rec.709/sRGB from CIE XYZ (D65), for yuv (HDR data, LogLuv chromaticity u', v').
XYZ_TO_RGB = np.array([[3.2404542, -1.5371385, -0.4985314],
                       [-0.9692660, 1.8760108, 0.0415560],
                       [0.0556434, -0.2040259, 1.0572252]])
RGB_TO_XYZ = np.linalg.inv(XYZ_TO_RGB)
V_MIN = 1e-6  # v' at or below this (or Y <= 0) decodes to black


def _ycbcr_to_rgb(y: np.ndarray, cb: np.ndarray, cr: np.ndarray) -> np.ndarray:
    dt = np.result_type(y, cb, cr)
    return np.stack([y + dt.type(KR_CR) * cr,
                     y - dt.type(KG_CB) * cb - dt.type(KG_CR) * cr,
                     y + dt.type(KB_CB) * cb], axis=-1)


def _ycbcr_from_rgb(rgb: np.ndarray) -> np.ndarray:
    # Y follows from the inverse of the 3x3 matrix of to_rgb (exact inverse, not BT.601's
    # rounded forward weights, so decode(encode(x)) == x).
    return rgb @ np.linalg.inv(YCBCR_TO_RGB).T


def _yuv_to_rgb(y: np.ndarray, up: np.ndarray, vp: np.ndarray) -> np.ndarray:
    dt = np.result_type(y, up, vp)
    ok = (vp > V_MIN) & (y > 0)
    safe_v = np.where(ok, vp, dt.type(1))
    x = y * dt.type(9) * up / (dt.type(4) * safe_v)
    z = y * (dt.type(12) - dt.type(3) * up - dt.type(20) * vp) / (dt.type(4) * safe_v)
    rgb = np.stack([x, y, z], axis=-1) @ XYZ_TO_RGB.T.astype(dt)
    return np.where(ok[..., None], rgb, dt.type(0))


def _yuv_from_rgb(rgb: np.ndarray) -> np.ndarray:
    xyz = rgb @ RGB_TO_XYZ.T
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    den = x + 15 * y + 3 * z
    safe = np.where(den > 0, den, 1.0)
    up = np.where(den > 0, 4 * x / safe, 0.2105)  # D65 white for black pixels
    vp = np.where(den > 0, 9 * y / safe, 0.4737)
    return np.stack([y, up, vp], axis=-1)


# BTFbase's studio-swing BT.601 YCbCr on 8-bit values (Y offset 16, chroma offsets 128), as its
# CIELab.cpp converts it: RGB = Y' * YCC_Y + (Cb, Cr) * YCC_C - YCC_OFFSET / divisor
BT_YCC_Y = 1.1643828
BT_YCC_CR_R, BT_YCC_CB_G, BT_YCC_CR_G, BT_YCC_CB_B = 1.5960273, -0.39176172, -0.81296875, 2.0172344
BT_YCC_OFFSET = (-222.921, 135.576, -276.836)
BT_UNIT_DIVISOR = 256.0  # codeBtf folders hold values on 0..1: offsets and XYZ divided by 256
# BTFbase's HDR model: Mantiuk et al.'s luma (MPI-I-2005) and 410 u'v', through its own 4-digit
# XYZ -> RGB matrix, clamped at 0 and sRGB-encoded per node (as its LogLuv2Rgb does)
MANTIUK_L1, MANTIUK_L2 = 98.381, 1204.7
MANTIUK_A, MANTIUK_B, MANTIUK_C, MANTIUK_D, MANTIUK_E = 0.056968, 7.3014e-30, 884.17, 9.9872, 32.994
MANTIUK_F = 0.0047811
BT_XYZ_TO_RGB = np.array([[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415],
                          [0.0557, -0.2040, 1.0570]])


def _btfbase_ycbcr(divisor: float):
    offset = np.array(BT_YCC_OFFSET) / divisor

    def to_rgb(y, cb, cr):
        dt = np.result_type(y, cb, cr)
        k = lambda x: dt.type(x)  # noqa: E731
        return np.stack([y * k(BT_YCC_Y) + cr * k(BT_YCC_CR_R) + k(offset[0]),
                         y * k(BT_YCC_Y) + cb * k(BT_YCC_CB_G) + cr * k(BT_YCC_CR_G) + k(offset[1]),
                         y * k(BT_YCC_Y) + cb * k(BT_YCC_CB_B) + k(offset[2])], axis=-1)

    constants = {"BT_YCC_Y": BT_YCC_Y, "BT_YCC_CR_R": BT_YCC_CR_R, "BT_YCC_CB_G": BT_YCC_CB_G,
                 "BT_YCC_CR_G": BT_YCC_CR_G, "BT_YCC_CB_B": BT_YCC_CB_B,
                 **{f"BT_YCC_OFFSET_{c}": offset[k] for k, c in enumerate("RGB")}}
    return to_rgb, constants


def _mantiuk_luminance(luma: np.ndarray) -> np.ndarray:
    dt = luma.dtype
    k = lambda x: dt.type(x)  # noqa: E731
    mid = k(MANTIUK_B) * np.power(np.maximum(luma + k(MANTIUK_C), k(0)), k(MANTIUK_D))
    return np.where(luma < k(MANTIUK_L1), k(MANTIUK_A) * luma,
                    np.where(luma < k(MANTIUK_L2), mid, k(MANTIUK_E) * np.exp(k(MANTIUK_F) * luma)))


def _btfbase_logluv(divisor: float):
    def to_rgb(luma, up, vp):
        dt = np.result_type(luma, up, vp)
        k = lambda x: dt.type(x)  # noqa: E731
        y = _mantiuk_luminance(np.asarray(luma, dt))
        ok = vp > 0
        sv = np.where(ok, vp, k(1))
        x = np.where(ok, k(9.0 / 4.0) * up / sv * y, k(0))
        z = np.where(ok, y * (k(3.0 * 410.0) / sv - k(5)) - x / k(3), k(0))
        xyz = np.stack([x, y, z], axis=-1) / k(divisor)
        rgb = np.maximum(xyz @ BT_XYZ_TO_RGB.T.astype(dt), k(0))
        return srgb_encode(rgb)

    constants = {"MANTIUK_L1": MANTIUK_L1, "MANTIUK_L2": MANTIUK_L2, "MANTIUK_A": MANTIUK_A,
                 "MANTIUK_B": MANTIUK_B, "MANTIUK_C": MANTIUK_C, "MANTIUK_D": MANTIUK_D,
                 "MANTIUK_E": MANTIUK_E, "MANTIUK_F": MANTIUK_F, "BT_XYZ_DIVISOR": divisor,
                 **{f"BT_XYZ_{row}{k}": BT_XYZ_TO_RGB[r, k]
                    for r, row in enumerate("RGB") for k in range(3)}}
    return to_rgb, constants


def _btfbase_model(name: str, summary: str, factory, kernel_function: str,
                   divisor: float) -> "ColourModel":
    """An import-only model (no from_rgb): the encoder writes ycbcr or yuv."""
    to_rgb, constants = factory(divisor)
    return ColourModel(name, summary, to_rgb, None, kernel_function, constants)


@dataclass(frozen=True)
class ColourModel:
    name: str
    summary: str
    to_rgb: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]  # (Y, c1, c2) -> RGB
    from_rgb: Callable[[np.ndarray], np.ndarray] | None  # RGB -> (Y, c1, c2); None: import only
    kernel_function: str             # its function in cl/colour.h
    kernel_constants: dict[str, float]  # build-time defines that function reads

    def defines(self) -> dict[str, float]:
        return {"COLOUR_TO_RGB": self.kernel_function, **self.kernel_constants}


COLOUR_MODELS: dict[str, ColourModel] = {m.name: m for m in (
    ColourModel("ycbcr", "zero-centred BT.601 on linear values (LDR data)",
                _ycbcr_to_rgb, _ycbcr_from_rgb, "ycbcr_to_rgb",
                {"KR_CR": KR_CR, "KG_CB": KG_CB, "KG_CR": KG_CR, "KB_CB": KB_CB}),
    ColourModel("yuv", "luminance Y and LogLuv chromaticity u', v' (HDR data)",
                _yuv_to_rgb, _yuv_from_rgb, "yuv_to_rgb",
                {"YUV_V_MIN": V_MIN, **{f"XYZ_{row}{k}": XYZ_TO_RGB[r, k]
                                        for r, row in enumerate("RGB") for k in range(3)}}),
    _btfbase_model("btfbase_ycbcr", "BTFbase's studio-swing BT.601 YCbCr on 0..255 (LDR folders)",
                   _btfbase_ycbcr, "btfbase_ycbcr_to_rgb", 1.0),
    _btfbase_model("btfbase_ycbcr_unit", "btfbase_ycbcr on 0..1 (codeBtf folders)",
                   _btfbase_ycbcr, "btfbase_ycbcr_to_rgb", BT_UNIT_DIVISOR),
    _btfbase_model("btfbase_logluv", "BTFbase's HDR model: Mantiuk luma, 410 u'v', sRGB-encoded "
                   "per node (HDR folders)", _btfbase_logluv, "btfbase_logluv_to_rgb", 1.0),
    _btfbase_model("btfbase_logluv_unit", "btfbase_logluv with XYZ / 256 (codeBtf HDR folders)",
                   _btfbase_logluv, "btfbase_logluv_to_rgb", BT_UNIT_DIVISOR),
)}
COLOR_MODELS = tuple(COLOUR_MODELS)  # the names the .mlvq header may give
ENCODER_COLOR_MODELS = tuple(n for n, m in COLOUR_MODELS.items() if m.from_rgb is not None)


def colour_model(name: str) -> ColourModel:
    try:
        return COLOUR_MODELS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown colour model {name!r} (one of: {', '.join(COLOUR_MODELS)})") from None


def to_rgb(model: str, y: np.ndarray, c1: np.ndarray, c2: np.ndarray) -> np.ndarray:
    """(Y, c1, c2) -> linear RGB, stacked on a new last axis; computed in y's dtype."""
    return colour_model(model).to_rgb(y, c1, c2)


def from_rgb(model: str, rgb: np.ndarray) -> np.ndarray:
    """Linear RGB [..., 3] -> (Y, c1, c2) [..., 3]: the encoder's side of `to_rgb`."""
    m = colour_model(model)
    if m.from_rgb is None:
        raise ValueError(f"colour model {model!r} is read from BTFbase folders only; the encoder "
                         f"writes {' or '.join(ENCODER_COLOR_MODELS)}")
    return m.from_rgb(np.asarray(rgb, np.float64))


# -- the sRGB transfer curve (IEC 61966-2-1) ---------------------------------------------------

def srgb_decode(x: np.ndarray) -> np.ndarray:
    """The sRGB decoding in x's float dtype, unclipped (values past 1 follow the power law)."""
    dt = x.dtype
    return np.where(x <= dt.type(0.04045), x / dt.type(12.92),
                    np.power((np.maximum(x, dt.type(0)) + dt.type(0.055)) / dt.type(1.055),
                             dt.type(2.4)))


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """The sRGB encoding in x's float dtype, unclipped; x >= 0."""
    dt = x.dtype
    return np.where(x <= dt.type(0.0031308), dt.type(12.92) * x,
                    dt.type(1.055) * np.power(x, dt.type(1 / 2.4)) - dt.type(0.055))


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    return srgb_decode(np.asarray(x, np.float64))


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear values, clipped to [0, 1], to the sRGB-encoded [0, 1] range."""
    return srgb_encode(np.clip(np.asarray(x, np.float64), 0.0, 1.0))


# what the decode applies to its final RGB (docs/specification.md section 4): the kernel's
# OUTPUT_SRGB selects the sRGB decoding
OUTPUT_TRANSFERS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "linear": lambda x: x,
    "srgb": srgb_decode,
}

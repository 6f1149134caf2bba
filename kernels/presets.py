"""Quality presets: which axes of the decode interpolate and which take the nearest sample.

Every evaluator (reference and kernel) takes the same presets from this table; bench/ measures
each for speed and for error against the float64 `full` decode.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    name: str
    bilinear_texel: bool   # P6: four texels (True) or the one under (u, v)
    nearest_view: bool     # P4/P3 (phi_v, theta_v): nearest sample instead of linear
    nearest_light: bool    # P2/I2 and P1/I1 (alpha, beta): nearest sample instead of linear
    summary: str

    @property
    def texels(self) -> int:
        return 4 if self.bilinear_texel else 1

    def reads(self) -> dict[str, int]:
        """Index and float reads of one evaluation in the file's layout (DESIGN.md section 4)."""
        t = self.texels
        v = 1 if self.nearest_view else 2
        l = 1 if self.nearest_light else 2
        views = t * v * v        # (texel, phi_v, theta_v) combinations -> m entries
        alphas = views * l       # P2 and I2 rows touched
        betas = alphas * l       # P1 values and I1 indices
        index = t + t * v + views + 2 * views + alphas + alphas + betas
        floats = t + t * v + views + alphas + betas + 2 * betas
        return {"index": index, "float": floats}


PRESETS: dict[str, Preset] = {p.name: p for p in (
    Preset("standard", False, False, False,
           "nearest texel, linear on phi_v, theta_v, alpha, beta (the papers' decode)"),
    Preset("full", True, False, False, "bilinear texel, linear on all four angular axes"),
    Preset("fast", False, True, False,
           "nearest texel, nearest view sample, linear alpha and beta: one m entry per row"),
)}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown quality {name!r} (one of: {', '.join(PRESETS)})") from None

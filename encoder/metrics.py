"""Error of a compressed material against its source: RMSE, PSNR and CIE Delta E 2000 (on
sRGB-encoded values, so on what a display shows), at the measured directions and at directions
the encoder never saw (`generalisation`), by one of two methods with two names:

- **unseen pairs** (a synthetic source): the material shaded afresh at random (light, view)
  pairs, which no file's directions include (`unseen_pair_errors`);
- **held-out directions** (measured data): a seeded 10% of the directions left out of a second
  compress, and measured there."""

from __future__ import annotations

import numpy as np

from mlvq.encoder.btf import BTF
from mlvq.encoder.colourspace import linear_to_lab
from mlvq.errors import InvalidInput
from mlvq.kernels.reference import ReferenceEvaluator
from mlvq.materialset import MaterialSet

DEFAULT_SAMPLES = 400_000  # texel x direction pairs checked (a fixed random subset above this)


def sample_pairs(btf: BTF, max_samples: int | None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(direction index, texel index) of the pairs to check: all, or a seeded subset."""
    n_tex = btf.height * btf.width
    total = btf.n_directions * n_tex
    if max_samples is None or total <= max_samples:
        flat = np.arange(total)
    else:
        flat = np.sort(np.random.default_rng(seed).choice(total, max_samples, replace=False))
    return flat // n_tex, flat % n_tex


def coords_for(btf: BTF, d: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Angles-layout rows at texel centres for (direction, texel) pairs."""
    return texel_coords(t % btf.width, t // btf.width, btf.width, btf.height, btf.light[d],
                        btf.view[d])


def texel_coords(col: np.ndarray, row: np.ndarray, width: int, height: int, light: np.ndarray,
                 view: np.ndarray) -> np.ndarray:
    """Angles-layout rows at the centres of texels (col, row) of a width x height material, lit
    from `light` and seen from `view` ((theta, phi) [N, 2] each, or [2] for all rows)."""
    light, view = np.broadcast_to(light, (len(col), 2)), np.broadcast_to(view, (len(col), 2))
    return np.stack([(col + 0.5) / width, (row + 0.5) / height, light[:, 0], light[:, 1],
                     view[:, 0], view[:, 1]], axis=1).astype(np.float32)


def delta_e2000(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """CIEDE2000 colour difference of CIELAB arrays [..., 3] (Sharma, Wu, Dalal 2005)."""
    l1, a1, b1 = np.moveaxis(lab1, -1, 0)
    l2, a2, b2 = np.moveaxis(lab2, -1, 0)
    c_bar = (np.hypot(a1, b1) + np.hypot(a2, b2)) / 2
    g = 0.5 * (1 - np.sqrt(c_bar ** 7 / (c_bar ** 7 + 25.0 ** 7)))
    a1p, a2p = (1 + g) * a1, (1 + g) * a2
    c1p, c2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1p = np.degrees(np.arctan2(b1, a1p)) % 360
    h2p = np.degrees(np.arctan2(b2, a2p)) % 360
    dl, dc = l2 - l1, c2p - c1p
    dh = h2p - h1p
    dh = np.where(dh > 180, dh - 360, np.where(dh < -180, dh + 360, dh))
    dh = np.where(c1p * c2p == 0, 0, dh)
    d_hh = 2 * np.sqrt(c1p * c2p) * np.sin(np.radians(dh / 2))
    l_bar, c_bar_p = (l1 + l2) / 2, (c1p + c2p) / 2
    h_sum = h1p + h2p
    h_bar = np.where(np.abs(h1p - h2p) > 180,
                     np.where(h_sum < 360, (h_sum + 360) / 2, (h_sum - 360) / 2), h_sum / 2)
    h_bar = np.where(c1p * c2p == 0, h_sum, h_bar)
    t = (1 - 0.17 * np.cos(np.radians(h_bar - 30)) + 0.24 * np.cos(np.radians(2 * h_bar))
         + 0.32 * np.cos(np.radians(3 * h_bar + 6)) - 0.20 * np.cos(np.radians(4 * h_bar - 63)))
    d_theta = 30 * np.exp(-(((h_bar - 275) / 25) ** 2))
    r_c = 2 * np.sqrt(c_bar_p ** 7 / (c_bar_p ** 7 + 25.0 ** 7))
    s_l = 1 + 0.015 * (l_bar - 50) ** 2 / np.sqrt(20 + (l_bar - 50) ** 2)
    s_c = 1 + 0.045 * c_bar_p
    s_h = 1 + 0.015 * c_bar_p * t
    r_t = -np.sin(np.radians(2 * d_theta)) * r_c
    return np.sqrt((dl / s_l) ** 2 + (dc / s_c) ** 2 + (d_hh / s_h) ** 2
                   + r_t * (dc / s_c) * (d_hh / s_h))


def errors(reference: np.ndarray, decoded: np.ndarray, hdr: bool) -> dict[str, float]:
    """RMSE and PSNR on linear values; Delta E 2000 after sRGB encoding. The peak is 1 for LDR;
    for HDR both are divided by the reference's 99.9th percentile first (its display white)."""
    ref, dec = np.asarray(reference, np.float64), np.asarray(decoded, np.float64)
    peak = float(np.percentile(ref, 99.9)) if hdr else 1.0
    peak = peak if peak > 0 else 1.0
    rmse = float(np.sqrt(np.mean((ref - dec) ** 2)))
    de = delta_e2000(linear_to_lab(ref / peak), linear_to_lab(dec / peak))
    return {"rmse": rmse, "rel_rmse": rmse / max(float(np.sqrt(np.mean(ref ** 2))), 1e-30),
            "psnr_db": float(20 * np.log10(peak / rmse)) if rmse > 0 else float("inf"),
            "delta_e2000_mean": float(de.mean()), "delta_e2000_p95": float(np.percentile(de, 95)),
            "peak": peak}


def material_errors(mset: MaterialSet, material: str, btf: BTF,
                    max_samples: int | None = DEFAULT_SAMPLES, quality: str = "standard",
                    seed: int = 0) -> dict[str, float]:
    """Decode `material` at the measured directions of `btf` and compare."""
    mat = mset.material(material)
    if (mat.width, mat.height) != (btf.width, btf.height):
        raise InvalidInput(f"material {material!r} has {mat.width}x{mat.height} texels but its "
                           f"source {btf.info.get('source', btf.name)} has {btf.width}x"
                           f"{btf.height} (was it compressed with --crop?)")
    d, t = sample_pairs(btf, max_samples, seed)
    decoded = ReferenceEvaluator(mset, np.float32).evaluate(material, coords_for(btf, d, t),
                                                            quality=quality)
    ref = btf.samples(d, t)
    out = errors(ref, decoded, btf.hdr)
    out["samples"] = int(len(d))
    return out


UNSEEN_PAIRS = 2000        # random direction pairs a synthetic source is shaded at
UNSEEN_ROWS = 400_000      # texel x pair rows decoded at most


def random_pairs(n: int, max_theta: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n (light, view) pairs, each uniform in solid angle on the cap theta <= max_theta."""
    rng = np.random.default_rng(seed)
    cos_lo = np.cos(max_theta)

    def draw() -> np.ndarray:
        theta = np.arccos(rng.uniform(cos_lo, 1.0, n))
        return np.stack([theta, rng.uniform(0, 2 * np.pi, n)], axis=1)

    return draw(), draw()


def is_synthetic(btf: BTF) -> bool:
    return btf.info.get("source") == "mlvq synth"


def unseen_set(btf: BTF, pairs: int = UNSEEN_PAIRS,
                seed: int = 1) -> tuple[BTF, np.ndarray, np.ndarray]:
    """The synthetic source shaded afresh at random direction pairs within its measured cap
    (quantized like the source), and the (pair, texel) rows to compare at: at most
    UNSEEN_ROWS, so fewer pairs for big textures."""
    from mlvq.encoder.synth import shade

    texels = btf.height * btf.width
    pairs = max(1, min(pairs, UNSEEN_ROWS // texels or 1))
    light, view = random_pairs(pairs, float(max(btf.light[:, 0].max(), btf.view[:, 0].max())),
                               seed)
    fresh = shade(btf, light, view)                     # the same material at new directions
    d, t = np.divmod(np.arange(pairs * texels), texels)
    rows = np.random.default_rng(seed).choice(len(d), min(len(d), UNSEEN_ROWS), replace=False)
    return fresh, d[rows], t[rows]


def unseen_pair_errors(mset: MaterialSet, material: str, btf: BTF,
                       pairs: int = UNSEEN_PAIRS, seed: int = 1,
                       held: tuple[BTF, np.ndarray, np.ndarray] | None = None
                       ) -> dict[str, float]:
    """Compare the decode with `unseen_set` (made here unless given, so that several files of
    one source share it): how the fit generalises."""
    fresh, d, t = held if held is not None else unseen_set(btf, pairs, seed)
    decoded = ReferenceEvaluator(mset, np.float32).evaluate(material, coords_for(fresh, d, t))
    out = errors(fresh.samples(d, t), decoded, btf.hdr)
    out.update(samples=int(len(d)), pairs=int(fresh.n_directions))
    return out


def generalisation(mset: MaterialSet, material: str, btf: BTF, settings) -> dict[str, dict]:
    """Errors at the measured directions ("measured") and at directions the fit did not see: for
    a synthetic source at unseen pairs ("unseen"), for measured data at held-out directions
    ("heldout": a compress, same settings, of all but a seeded 10% of the directions, measured
    at those). `mset` itself is left as it is."""
    from dataclasses import replace

    from mlvq.encoder.compress import compress_btfs
    from mlvq.encoder.fit import holdout_mask

    measured = material_errors(mset, material, btf)
    measured["what"] = "the measured directions"
    if is_synthetic(btf):
        unseen = unseen_pair_errors(mset, material, btf)
        unseen["what"] = f"{unseen['pairs']} unseen direction pairs"
        # "heldout": this method's name before it was told apart from the one below
        # (deprecated; readers of older headers look there)
        return {"measured": measured, "unseen": unseen, "heldout": unseen}
    held = holdout_mask(btf.n_directions, seed=1)
    part = compress_btfs({material: btf.subset(~held)}, replace(settings, max_bytes=None))
    heldout = material_errors(part, material, btf.subset(held))
    heldout["what"] = f"{int(held.sum())} held-out directions"
    return {"measured": measured, "heldout": heldout}

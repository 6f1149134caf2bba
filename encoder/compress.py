"""The MLVQ compressor (Havran, Filip, Myszkowski 2010): a BTF on the grid -> a `MaterialSet`.

Insertion runs top-down, level by level, as in the paper: every texel's 4D function is looked up
in P4 up to scale; if no entry is similar enough it becomes a new entry and is split into its
phi_v slices, which are looked up in P3, and so on. From the 2D level down, luminance (P2, P1)
and chrominance (I2, I1, C) are separate. Similarity is SSIM on vectors normalized to unit RMS
(luminance and RGB levels, which reuse an entry with a scale) or RMS distance (chrominance,
reused as is). Each level is searched in chunks with one matrix product against the codebook
(P4 and P3, whose entries are long and many, against 128-float sketches of it: see `_Level`);
the vectors of a chunk that match nothing are clustered greedily (each leader takes every
unassigned vector within the threshold) and the leaders become entries.

Then the tree is built bottom-up: every entry's stored row refers to the entries its parts were
assigned to, with least-squares scales against the *reconstructed* parts, so the file decodes to
the best the chosen entries allow and errors do not compound through the levels.

Scales and colour: the decode multiplies s6 s4 s3 into the whole RGB. For `yuv` the chroma
(u', v') is scale-free. For `ycbcr` the chroma is linear in RGB, so a 2D slice stores its
chroma divided by the slice's luminance scale, like its luminance.

A material is inserted in blocks of texels (search, then store, per block): later blocks search
the reconstructions of the entries earlier ones made, and memory holds one block's grid values
(a 256^2-texel BTF's P4 and P3 entries are never held as vectors, only sketched and decoded
from the tree when a search tests them).
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Iterable

import numpy as np

from mlvq.encoder.btf import BTF
from mlvq.encoder.progress import bar
from mlvq.kernels.colour import from_rgb, to_rgb
from mlvq.materialset import Grid, Material, MaterialSet
from mlvq.ratio import file_bytes

log = logging.getLogger(__name__)

ZERO = -1            # assignment of an all-zero vector: any entry with scale 0
TINY = 1e-12         # RMS below this is a zero vector
SSIM_C1, SSIM_C2 = 1e-4, 9e-4   # SSIM's stabilizers for unit-RMS data, K1 = 0.01, K2 = 0.03
RESAMPLE_MODES = ("fit", "sample")   # see mlvq.encoder.resample
SKETCH = 128         # sketch width of the long levels (P4, P3); see _Level
CANDIDATES = 4       # entries a sketched search tests exactly
DEFAULT_QUALITY = 0.5
DEFAULT_GRID = Grid(n_phi=12, n_theta=7, n_alpha=11, n_beta=11, beta_spacing="angle")
# Significant bits kept of the stored scales (P6, P4, P3, P2) and P1 values: a relative error of
# at most 2^-11 each, far under 8-bit sources' steps and any level's tolerance, and float16's own
# mantissa, so the `half` preset's copy of them is exact (in its normal range, from 6.1e-5 on).
# The zeroed low bits deflate, which makes files about a third smaller. C (chroma) keeps
# float32: it is small, and the conversion to RGB amplifies u'v' errors in saturated colours.
# 23 keeps float32 everywhere.
MANTISSA_BITS = 10


@dataclass(frozen=True)
class Thresholds:
    """Per-level tolerances: 1 - SSIM for the scaled levels, RMS distance for chrominance."""

    p4: float
    p3: float
    p2: float
    p1: float
    chroma: float

    @classmethod
    def from_quality(cls, quality: float, color_model: str) -> "Thresholds":
        """One knob: quality 0 (coarse, small) to 1 (near lossless)."""
        if not 0 <= quality <= 1:
            raise ValueError(f"quality must be in [0, 1], got {quality}")
        eps = 10.0 ** (-1.5 - 2.5 * quality)
        # The lower levels get looser tolerances: their entries are many and short, and the
        # least-squares scales of the levels above absorb part of their error. Chroma is in the
        # model's units: ycbcr chroma relative to unit luminance; u'v' steps of ~0.004 are
        # just noticeable.
        low = min(0.05, 5 * eps)
        chroma = np.sqrt(low) * (0.3 if color_model == "ycbcr" else 0.05)
        return cls(p4=eps, p3=eps, p2=low, p1=low, chroma=float(chroma))


@dataclass
class Settings:
    grid: Grid = DEFAULT_GRID
    color_model: str = "ycbcr"
    thresholds: Thresholds = field(default_factory=lambda: Thresholds.from_quality(DEFAULT_QUALITY,
                                                                                   "ycbcr"))
    chunk: int = 1024
    progress: bool | str = False  # a mode of encoder/progress.py
    resample: str = "fit"          # or "sample" (barycentric, for comparison)
    penalty: float | None = None   # the fit's Laplacian weight; None: chosen on held-out directions
    block: int = 512               # texels resampled and inserted at a time
    max_bytes: int | None = None   # the file may not be larger (the source's size)
    mantissa_bits: int = MANTISSA_BITS


# -- one codebook level ---------------------------------------------------------------------

class _Grow:
    """A growable array [n, width] of one dtype: appends copy only the new rows (amortised),
    `data` is a view of the filled part. Grows by a quarter, so a big codebook needs at most
    2.25 times its size while it grows."""

    def __init__(self, width: int, dtype=np.float32):
        self._a = np.zeros((0, width), dtype)
        self.n = 0

    def __len__(self) -> int:
        return self.n

    @property
    def data(self) -> np.ndarray:
        return self._a[:self.n]

    def append(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows).reshape(-1, self._a.shape[1])
        need = self.n + len(rows)
        if need > len(self._a):
            bigger = np.empty((max(need, len(self._a) + len(self._a) // 4, 64), self._a.shape[1]),
                              self._a.dtype)
            bigger[:self.n] = self._a[:self.n]
            self._a = bigger
        self._a[self.n:need] = rows
        self.n = need

    def set(self, start: int, rows: np.ndarray) -> None:
        self._a[start:start + len(rows)] = rows.reshape(len(rows), self._a.shape[1])


class _Level:
    """The search side of one codebook: representative vectors (unit RMS for scaled levels).

    An entry is searched with what it decodes to once its block is stored, and with the vector
    that made it until then (`pending`). The long levels (P4, P3: 30492 and 2541 floats at the
    default grid, one entry per texel or phi_v slice of it) would need gigabytes at 256^2
    texels, so they keep only a `sketch`: the coordinates of each unit-RMS vector in a fixed
    orthonormal basis of `sketch` vectors (the first chunk's principal directions, filled up
    with seeded random ones). A search takes the entries with the `CANDIDATES`
    largest sketched dot products and tests each exactly, with the vector `reconstruct`
    decodes from the tree: a sketch can only miss a match (one more entry), never accept a
    vector beyond the tolerance."""

    def __init__(self, name: str, dim: int, scaled: bool, tolerance: float, sketch: int = 0,
                 reconstruct=None):
        self.name, self.dim, self.scaled = name, dim, scaled
        self.tolerance = tolerance
        self.sketched = bool(sketch) and dim > sketch
        self._width = sketch if self.sketched else dim
        self._reconstruct = reconstruct
        self._search = _Grow(self._width)              # full vectors, or their sketches
        self._norm = _Grow(1)                          # full: RMS of the decode (1 unscaled)
        self._pending = _Grow(dim)                     # sketched: vectors not stored yet
        self.done = 0                                  # entries whose decode is known
        self._basis: np.ndarray | None = None          # [dim, sketch]

    @property
    def size(self) -> int:
        return len(self._search)

    def _score(self, x: np.ndarray, e: np.ndarray, dot: np.ndarray) -> np.ndarray:
        """Similarity from the vectors and their dot products (all pairs, or row by row when
        x and e are aligned); a pair is similar when the score >= self.accept."""
        return self._score_from(x, e, dot, x.mean(1) if self.scaled else None,
                                e.mean(1) if self.scaled else None)

    def _score_from(self, x, e, dot, mx, me) -> np.ndarray:
        pairs = dot.ndim == 1
        if not self.scaled:  # minus the mean squared distance
            ex, ee = np.square(x).sum(1), np.square(e).sum(1)
            return -((ex + ee if pairs else ex[:, None] + ee[None]) - 2 * dot) / self.dim
        if not pairs:
            mx, me = mx[:, None], me[None]
        vx, ve = 1 - mx * mx, 1 - me * me       # unit RMS: variance = 1 - mean^2
        cov = dot / self.dim - mx * me
        return ((2 * mx * me + SSIM_C1) / (mx * mx + me * me + SSIM_C1)
                * (2 * cov + SSIM_C2) / (vx + ve + SSIM_C2))

    @property
    def accept(self) -> float:
        return 1 - self.tolerance if self.scaled else -self.tolerance ** 2

    def normalize(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vectors to search with, nonzero mask)."""
        if not self.scaled:
            return x, np.ones(len(x), bool)
        rms = np.sqrt(np.mean(np.square(x, dtype=np.float64), axis=1))
        nonzero = rms > TINY
        out = np.zeros_like(x)
        out[nonzero] = x[nonzero] / rms[nonzero, None].astype(np.float32)
        return out, nonzero

    def _add(self, xs: np.ndarray) -> None:
        """New entries searched with xs (normalized) until their block is stored."""
        if not self.sketched:
            self._search.append(xs)
            self._norm.append(np.ones(len(xs), np.float32))
            return
        if self._basis is None:
            self._basis = _sketch_basis(xs, self._width)
        self._search.append(xs @ self._basis)
        self._pending.append(xs)

    def assign(self, x: np.ndarray, chunk: int) -> tuple[np.ndarray, np.ndarray]:
        """Entry of every row of x (ZERO for zero rows) and the rows that became new entries."""
        x = np.ascontiguousarray(x, np.float32)
        xn, nonzero = self.normalize(x)
        entry = np.full(len(x), ZERO, np.int64)
        rows_all = np.flatnonzero(nonzero)
        leaders: list[int] = []
        accept = self.accept
        for start in range(0, len(rows_all), chunk):
            rows = rows_all[start:start + chunk]
            xs = xn[rows]
            if self.tolerance <= 0:
                entry[rows] = self.size + np.arange(len(rows))
                self._add(xs)
                leaders.extend(rows.tolist())
                continue
            if self.size:
                best, ok = self._best(xs)
                entry[rows[ok]] = best[ok]
                rows, xs = rows[~ok], xs[~ok]
            if not len(rows):
                continue
            sim = self._score(xs, xs, xs @ xs.T) >= accept
            owner = np.full(len(rows), -1, np.int64)
            new_here: list[int] = []
            for i in range(len(rows)):
                if owner[i] >= 0:
                    continue
                members = sim[i] & (owner < 0)
                members[i] = True          # a vector always matches itself, rounding aside
                owner[members] = self.size + len(new_here)
                new_here.append(i)
            entry[rows] = owner
            self._add(xs[new_here])
            leaders.extend(rows[new_here].tolist())
        return entry, np.array(leaders, np.int64)

    def _best(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest entry of each row (largest dot product for unit-RMS vectors, which is the
        smallest error after the least-squares scale; nearest in distance for chrominance),
        then the acceptance test on that pair only: one matrix product per block of entries."""
        if self.sketched:
            return self._best_sketched(xs)
        best = np.zeros(len(xs), np.int64)
        key = np.full(len(xs), -np.inf, np.float32)
        for s, e in self._blocks(len(xs)):
            dot = xs @ e.T
            if not self.scaled:
                dot -= 0.5 * np.square(e).sum(1)[None]
            k = np.argmax(dot, axis=1)
            v = dot[np.arange(len(xs)), k]
            better = v > key
            best[better], key[better] = k[better] + s, v[better]
        e = self._search.data[best]
        score = self._score(xs, e, np.einsum("ij,ij->i", xs, e))
        return best, score >= self.accept

    def _blocks(self, rows: int):
        """(first entry, search vectors) in blocks of about 64 MB of products."""
        block = max(1, (1 << 24) // max(rows, 1))
        for s in range(0, self.size, block):
            yield s, self._search.data[s:s + block]

    def _best_sketched(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The CANDIDATES entries of largest sketched dot product per row, each tested exactly;
        the best exact score wins."""
        sx = xs @ self._basis
        found = [_top(sx @ e.T, s) for s, e in self._blocks(len(xs))]
        top_v = np.concatenate([v for v, _ in found], 1)
        top_i = np.concatenate([i for _, i in found], 1)
        order = np.argsort(-top_v, axis=1)[:, :CANDIDATES]
        top_i = np.take_along_axis(top_i, order, 1)
        mx = xs.mean(1)
        best = top_i[:, 0].copy()
        score = np.full(len(xs), -np.inf)
        for j in range(top_i.shape[1]):
            e = self.vectors(top_i[:, j])
            sj = self._score_from(xs, e, np.einsum("ij,ij->i", xs, e), mx, e.mean(1))
            better = sj > score
            best[better], score[better] = top_i[better, j], sj[better]
        return best, score >= self.accept

    def vectors(self, entry: np.ndarray) -> np.ndarray:
        """The search vectors (unit RMS for scaled levels) of some entries."""
        if not self.sketched:
            return self._search.data[entry]
        out = np.empty((len(entry), self.dim), np.float32)
        pending = entry >= self.done
        out[pending] = self._pending.data[entry[pending] - self.done]
        if (~pending).any():
            out[~pending] = self.normalize(self._reconstruct(entry[~pending]))[0]
        return out

    def add_recon(self, recon: np.ndarray) -> None:
        """What the new entries decode to (in entry order): search with that from now on."""
        if not len(recon):
            return
        recon = recon.astype(np.float32)
        unit = self.normalize(recon)[0]
        if self.sketched:
            self._search.set(self.done, unit @ self._basis)
            self._pending = _Grow(self.dim)   # the tree decodes them from now on
        else:
            self._search.set(self.done, unit)
            if self.scaled:
                norm = np.sqrt(np.mean(np.square(recon, dtype=np.float64), axis=1))
                self._norm.set(self.done, norm.astype(np.float32))
        self.done += len(recon)

    def gather(self, entry: np.ndarray) -> np.ndarray:
        """Reconstructions for entries (zeros for ZERO)."""
        out = np.zeros((len(entry), self.dim), np.float32)
        ok = entry != ZERO
        if self.sketched:
            out[ok] = self._reconstruct(entry[ok])
        else:
            out[ok] = self._search.data[entry[ok]] * self._norm.data[entry[ok]]
        return out


def _top(value: np.ndarray, first: int) -> tuple[np.ndarray, np.ndarray]:
    """The CANDIDATES largest values of each row of `value` (overwritten) and their columns
    plus `first`: repeated argmax, which is ten times faster than argpartition here."""
    rows = np.arange(len(value))
    vs, ids = [], []
    for _ in range(min(CANDIDATES, value.shape[1])):
        k = np.argmax(value, axis=1)
        vs.append(value[rows, k])
        ids.append(k + first)
        value[rows, k] = -np.inf
    return np.stack(vs, 1), np.stack(ids, 1)


def _sketch_basis(xs: np.ndarray, k: int) -> np.ndarray:
    """An orthonormal [dim, k] basis: the principal directions of xs, then seeded random ones."""
    x = xs.astype(np.float64)
    ev, v = np.linalg.eigh(x @ x.T)                 # via the small Gram matrix: xs is wide
    order = np.argsort(ev)[::-1][:k]
    order = order[ev[order] > 1e-12 * max(float(ev.max(initial=0)), 1e-300)]
    lead = (x.T @ v[:, order]) / np.sqrt(ev[order])
    rand = np.random.default_rng(0).standard_normal((xs.shape[1], k - lead.shape[1]))
    q, _ = np.linalg.qr(np.concatenate([lead, rand], axis=1))
    return np.ascontiguousarray(q[:, :k], np.float32)


def _ls_scale(target: np.ndarray, recon: np.ndarray) -> np.ndarray:
    """Per-row least-squares scale of recon onto target (0 where recon is zero)."""
    t, r = target.astype(np.float64), recon.astype(np.float64)
    rr = np.einsum("ij,ij->i", r, r)
    tr = np.einsum("ij,ij->i", t, r)
    return np.where(rr > 0, tr / np.where(rr > 0, rr, 1), 0.0).astype(np.float32)


def _index(entry: np.ndarray) -> np.ndarray:
    return np.where(entry == ZERO, 0, entry).astype(np.uint32)


def round_mantissa(x: np.ndarray, bits: int) -> np.ndarray:
    """float32 x rounded to `bits` significant bits (after the leading one), to nearest: sign
    and magnitude are separate in IEEE 754, so adding half of the dropped unit to the bits and
    masking rounds both signs alike. 0 stays 0; bits >= 23 returns x unchanged."""
    x = np.asarray(x, np.float32)
    if bits >= 23:
        return x
    drop = 23 - bits
    u = x.view(np.uint32) + np.uint32(1 << (drop - 1))
    return (u & np.uint32((0xFFFFFFFF << drop) & 0xFFFFFFFF)).view(np.float32)


# -- the whole tree -------------------------------------------------------------------------

@dataclass
class _Found:
    """What the top-down search of one block found: per level, the entry of every vector (e*)
    and the vectors that became new entries (new*), and the vectors split off below (x*)."""

    e4: np.ndarray = None
    new4: np.ndarray = None
    x3: np.ndarray = None
    e3: np.ndarray = None
    new3: np.ndarray = None
    x2: np.ndarray = None
    e2: np.ndarray = None
    new2: np.ndarray = None
    ei2: np.ndarray = None
    newi2: np.ndarray = None
    x1: np.ndarray = None
    e1: np.ndarray = None
    new1: np.ndarray = None
    xi1: np.ndarray = None
    ei1: np.ndarray = None
    newi1: np.ndarray = None
    xc: np.ndarray = None
    ec: np.ndarray = None
    newc: np.ndarray = None

    def new_counts(self) -> dict[str, int]:
        return {"P4": len(self.new4), "P3": len(self.new3), "P2": len(self.new2),
                "P1": len(self.new1), "I2": len(self.newi2), "I1": len(self.newi1),
                "C": len(self.newc)}


class Compressor:
    """Shared codebooks; `add` inserts one material's grid values, `build` makes the set."""

    def __init__(self, settings: Settings):
        self.s = settings
        g, th = settings.grid, settings.thresholds
        p, q, a, b = g.n_phi, g.n_theta, g.n_alpha, g.n_beta
        self.p4 = _Level("P4", p * q * a * b * 3, True, th.p4, SKETCH, self._p4_recon)
        self.p3 = _Level("P3", q * a * b * 3, True, th.p3, SKETCH, self._p3_recon)
        self.p2 = _Level("P2", a * b, True, th.p2)
        self.p1 = _Level("P1", b, True, th.p1)
        self.i2 = _Level("I2", a * b * 2, False, th.chroma)
        self.i1 = _Level("I1", b * 2, False, th.chroma)
        self.c = _Level("C", 2, False, th.chroma)
        self.widths = {"p4_index": (p, np.uint32), "p4_scale": (p, np.float32),
                       "p3_index": (q, np.uint32), "p3_scale": (q, np.float32),
                       "p2_index": (a, np.uint32), "p2_scale": (a, np.float32),
                       "p1": (b, np.float32), "i2": (a, np.uint32), "i1": (b, np.uint32),
                       "c": (2, np.float32)}
        self.rows = {k: _Grow(cols, dtype) for k, (cols, dtype) in self.widths.items()}
        self.m_of: dict[tuple[int, int], int] = {}
        self.m_rgb = _Grow(a * b * 3)
        self.materials: dict[str, Material] = {}
        self.stats: dict[str, dict] = {}

    def add(self, name: str, values: np.ndarray | Iterable[np.ndarray], width: int, height: int,
            rgb_scale: float = 1.0) -> dict:
        """Insert one material. values: float32 [height*width, n_phi, n_theta, n_alpha, n_beta, 3]
        linear RGB already divided by rgb_scale, or an iterable of such blocks of texels in
        row-major order (so a big texture never needs all its grid values at once)."""
        blocks = [values] if isinstance(values, np.ndarray) else values
        t0 = time.perf_counter()
        new = dict.fromkeys(("P4", "P3", "P2", "P1", "I2", "I1", "C"), 0)
        index, scale = [], []
        search = bar("search", width * height, self.s.progress)
        scales = bar("scales", width * height, self.s.progress)
        for block in blocks:
            x4 = self._prepare(block)
            found = self._search(x4)
            search.update(len(x4))
            e4, s6 = self._store(x4, found)
            scales.update(len(x4))
            index.append(e4)
            scale.append(s6)
            for level, count in found.new_counts().items():
                new[level] += count
        search.close()
        scales.close()
        e4, s6 = np.concatenate(index), np.concatenate(scale)
        if len(e4) != width * height:
            raise ValueError(f"material {name!r}: {len(e4)} texels given for {width}x{height}")
        self.materials[name] = Material(name, _index(e4).reshape(height, width),
                                        s6.reshape(height, width), float(rgb_scale))
        # the file holds no timing, so the same sources and settings give the same bytes
        stats = {"texels": height * width, "new_entries": new}
        self.stats[name] = stats
        log.info("compressed %s: %d texels in %.1f s, new entries %s", name, height * width,
                 time.perf_counter() - t0, new)
        return stats

    def _prepare(self, values: np.ndarray) -> np.ndarray:
        """Texel rows [T, n_phi * n_theta * n_alpha * n_beta * 3]. yuv decodes Y <= 0 as black,
        so negative values (noise in measured HDR data) are clamped there, where the fit can
        account for it; ycbcr is linear and keeps them (a fitted grid's undershoots)."""
        x = np.asarray(values, np.float32)
        if self.s.color_model == "yuv":
            x = np.maximum(x, 0)
        g = self.s.grid
        return x.reshape(len(x), g.n_phi * g.n_theta * g.n_alpha * g.n_beta * 3)

    def _search(self, x4: np.ndarray) -> "_Found":
        """Top-down: look every texel up, and split what matches nothing into the next level."""
        g, chunk = self.s.grid, self.s.chunk
        p, q, a, b = g.n_phi, g.n_theta, g.n_alpha, g.n_beta
        f = _Found()
        f.e4, f.new4 = self.p4.assign(x4, chunk)
        f.x3 = self.p4.normalize(x4[f.new4])[0].reshape(len(f.new4) * p, q * a * b * 3)
        f.e3, f.new3 = self.p3.assign(f.x3, chunk)
        f.x2 = self.p3.normalize(f.x3[f.new3])[0].reshape(len(f.new3) * q, a * b, 3)
        lum, chroma = self._split_colour(f.x2)
        f.e2, f.new2 = self.p2.assign(lum, chunk)
        f.ei2, f.newi2 = self.i2.assign(chroma, chunk)
        f.x1 = self.p2.normalize(lum[f.new2])[0].reshape(len(f.new2) * a, b)
        f.e1, f.new1 = self.p1.assign(f.x1, chunk)
        f.xi1 = chroma[f.newi2].reshape(len(f.newi2) * a, b * 2)
        f.ei1, f.newi1 = self.i1.assign(f.xi1, chunk)
        f.xc = f.xi1[f.newi1].reshape(-1, 2)
        f.ec, f.newc = self.c.assign(f.xc, chunk)
        return f

    def _split_colour(self, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """2D slices [S, A*B, 3] RGB -> luminance [S, A*B] and chroma [S, A*B*2] as stored."""
        ycc = from_rgb(self.s.color_model, x2)
        chroma = ycc[..., 1:]
        if self.s.color_model == "ycbcr":  # chroma scales with the slice, like luminance
            s_lum = np.sqrt(np.mean(np.square(ycc[..., 0]), axis=1))
            chroma = np.where(s_lum[:, None, None] > TINY,
                              chroma / np.maximum(s_lum, TINY)[:, None, None], 0.0)
        return ycc[..., 0].astype(np.float32), chroma.astype(np.float32).reshape(len(x2), x2.shape[1] * 2)

    def _store(self, x4: np.ndarray, f: "_Found") -> tuple[np.ndarray, np.ndarray]:
        """Bottom-up: rows of the new entries, scales fitted to what their parts decode to.
        Scales and P1 values are rounded (`MANTISSA_BITS`) before the level above fits its
        scales to them, so the rounding does not compound either. Returns the texels' P4
        entries and P6 scales."""
        g = self.s.grid
        p, q, a, b = g.n_phi, g.n_theta, g.n_alpha, g.n_beta
        self._append("c", f.xc[f.newc])
        self.c.add_recon(f.xc[f.newc])
        self._append("i1", _index(f.ec).reshape(len(f.newi1), b))
        self.i1.add_recon(self.c.gather(f.ec).reshape(len(f.newi1), b * 2))
        self._append("i2", _index(f.ei1).reshape(len(f.newi2), a))
        self.i2.add_recon(self.i1.gather(f.ei1).reshape(len(f.newi2), a * b * 2))
        p1_rows = self._round(self.p1.normalize(f.x1[f.new1])[0])
        self._append("p1", p1_rows)
        self.p1.add_recon(p1_rows)
        r1 = self.p1.gather(f.e1)
        s2 = self._scale(f.x1, r1)
        self._append("p2_index", _index(f.e1).reshape(len(f.new2), a))
        self._append("p2_scale", s2.reshape(len(f.new2), a))
        self.p2.add_recon((s2[:, None] * r1).reshape(len(f.new2), a * b))
        m = self._m_entries(f.e2, f.ei2)
        r2 = self._m_gather(m)
        s3 = self._scale(f.x2.reshape(len(f.x2), a * b * 3), r2)
        self._append("p3_index", _index(m).reshape(len(f.new3), q))
        self._append("p3_scale", s3.reshape(len(f.new3), q))
        self.p3.add_recon((s3[:, None] * r2).reshape(len(f.new3), q * a * b * 3))
        r3 = self.p3.gather(f.e3)
        s4 = self._scale(f.x3, r3)
        self._append("p4_index", _index(f.e3).reshape(len(f.new4), p))
        self._append("p4_scale", s4.reshape(len(f.new4), p))
        self.p4.add_recon((s4[:, None] * r3).reshape(len(f.new4), p * q * a * b * 3))
        return f.e4, self._scale(x4, self.p4.gather(f.e4))

    def _round(self, x: np.ndarray) -> np.ndarray:
        return round_mantissa(x, self.s.mantissa_bits)

    def _scale(self, target: np.ndarray, recon: np.ndarray) -> np.ndarray:
        """Least-squares scales of `recon` onto `target`, rounded as stored."""
        return self._round(_ls_scale(target, recon))

    def _append(self, key: str, rows: np.ndarray) -> None:
        self.rows[key].append(rows)

    def _p3_recon(self, entry: np.ndarray) -> np.ndarray:
        """What stored P3 entries decode to: their scales times their m entries' RGB."""
        index, scale = self.rows["p3_index"].data[entry], self.rows["p3_scale"].data[entry]
        if not len(self.m_rgb):   # every slice black
            return np.zeros((len(entry), self.p3.dim), np.float32)
        return (scale[..., None] * self.m_rgb.data[index]).reshape(len(entry), self.p3.dim)

    def _p4_recon(self, entry: np.ndarray) -> np.ndarray:
        """What stored P4 entries decode to: their scales times their P3 entries' decode."""
        index, scale = self.rows["p4_index"].data[entry], self.rows["p4_scale"].data[entry]
        r3 = self._p3_recon(index.reshape(-1)).reshape(*index.shape, self.p3.dim)
        return (scale[..., None] * r3).reshape(len(entry), self.p4.dim)

    def _m_entries(self, e2: np.ndarray, ei2: np.ndarray) -> np.ndarray:
        """m entry of every 2D slice (ZERO for black ones); new pairs get their RGB decode."""
        out = np.full(len(e2), ZERO, np.int64)
        fresh: list[tuple[int, int]] = []
        for k, pair in enumerate(zip(e2.tolist(), ei2.tolist())):
            if pair[0] == ZERO:
                continue
            idx = self.m_of.get(pair)
            if idx is None:
                idx = self.m_of[pair] = len(self.m_of)
                fresh.append(pair)
            out[k] = idx
        if fresh:
            pairs = np.array(fresh, np.int64)
            lum = self.p2.gather(pairs[:, 0]).astype(np.float64)
            ch = self.i2.gather(pairs[:, 1]).reshape(len(fresh), -1, 2).astype(np.float64)
            rgb = np.maximum(to_rgb(self.s.color_model, lum, ch[..., 0], ch[..., 1]), 0)
            self.m_rgb.append(rgb.reshape(len(fresh), -1).astype(np.float32))
        return out

    def _m_gather(self, m: np.ndarray) -> np.ndarray:
        out = np.zeros((len(m), self.m_rgb.data.shape[1]), np.float32)
        ok = m != ZERO
        out[ok] = self.m_rgb.data[m[ok]]
        return out

    def build(self, info: dict | None = None) -> MaterialSet:
        g = self.s.grid
        arrays = {}
        for key, (cols, dtype) in self.widths.items():
            arr = self.rows[key].data.copy()
            # a level nothing refers to still needs a row (a file of black texels)
            arrays[key] = arr if len(arr) else np.zeros((1, cols), dtype)
        pairs = sorted(self.m_of.items(), key=lambda kv: kv[1])
        m = np.array([k for k, _ in pairs], np.uint32).reshape(-1, 2)
        arrays["m"] = m if len(m) else np.zeros((1, 2), np.uint32)
        head = {"encoder": {"thresholds": asdict(self.s.thresholds), "chunk": self.s.chunk,
                            "resample": self.s.resample, "sketch": SKETCH,
                            "mantissa_bits": self.s.mantissa_bits,
                            "candidates": CANDIDATES},
                "materials_info": self.stats}
        head.update(info or {})
        mset = MaterialSet(color_model=self.s.color_model, grid=g, materials=dict(self.materials),
                           info=head, **arrays)
        mset.validate()
        return mset


def default_color_model(btfs: list[BTF]) -> str:
    """`yuv` when any source is HDR (u'v' is scale-free), else `ycbcr`."""
    return "yuv" if any(b.hdr for b in btfs) else "ycbcr"


def rgb_scale_for(btf: BTF) -> float:
    """A power of two near the peak, so P6 scales stay near 1 for any exposure."""
    peak = btf.peak()
    return float(2.0 ** np.round(np.log2(peak))) if peak > 0 else 1.0


def compress_btfs(btfs: dict[str, BTF], settings: Settings, info: dict | None = None) -> MaterialSet:
    """Resample each BTF onto the grid, block by block, and insert it into one shared set of
    codebooks. With `settings.max_bytes`, a file that would be larger is made again with every
    threshold doubled, until it fits (so quality 1.0 never outgrows the 8-bit source)."""
    from mlvq.encoder import fit
    from mlvq.encoder.resample import Resampler

    # set up every fit first (textures at the same directions share one factorisation), then
    # free the factorisations: each fit keeps only its own K
    resamplers = {name: Resampler(btf, settings.grid, settings.resample, settings.penalty,
                                  settings.progress) for name, btf in btfs.items()}
    fit.release()
    previous = None
    while True:
        comp = Compressor(settings)
        sources = {}
        for name, btf in btfs.items():
            r = resamplers[name]
            scale = rgb_scale_for(btf)
            comp.add(name, r.blocks(btf, scale, settings.block, settings.progress), btf.width,
                     btf.height, scale)
            sources[name] = {"source": btf.info.get("source", btf.name), "hdr": btf.hdr,
                             "directions": btf.n_directions, "source_bytes": btf.source_bytes(),
                             **r.info}
        head = {"sources": sources}
        head.update(info or {})
        mset = comp.build(head)
        if settings.max_bytes is None:
            return mset
        size = file_bytes(mset)
        if size <= settings.max_bytes:
            return mset
        if previous is not None and size > 0.98 * previous:
            log.warning("%d bytes exceed the source's %d, and looser thresholds no longer "
                        "shrink the file: the source is smaller than the format's fixed cost",
                        size, settings.max_bytes)
            return mset
        log.warning("%d bytes would exceed the source's %d: again with every threshold doubled",
                    size, settings.max_bytes)
        previous = size
        th = settings.thresholds
        settings = replace(settings, thresholds=Thresholds(
            *(max(2 * v, 1e-4) for v in (th.p4, th.p3, th.p2, th.p1, th.chroma))))

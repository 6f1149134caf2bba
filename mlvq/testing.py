"""Random valid material sets and coordinate batches, for tests and benchmarks.

`random_material_set` builds codebook trees of any size with every index in range; the values
are smooth enough in each axis to look like a BTF and varied enough that a wrong index or weight
shows up as a large error.
"""

from __future__ import annotations

import numpy as np

from mlvq.materialset import Grid, Material, MaterialSet, row_bytes


def random_material_set(seed: int = 0, *, color_model: str = "ycbcr", grid: Grid | None = None,
                        sizes: dict[str, int] | None = None,
                        materials: dict[str, tuple[int, int]] | None = None) -> MaterialSet:
    """A valid MaterialSet. `sizes` gives rows per codebook (keys N4, N3, NM, N2, N1, NI2,
    NI1, NC); `materials` maps names to (width, height)."""
    rng = np.random.default_rng(seed)
    grid = grid or Grid(n_phi=8, n_theta=5, n_alpha=9, n_beta=9, beta_spacing="angle")
    n = {"N4": 20, "N3": 30, "NM": 40, "N2": 35, "N1": 25, "NI2": 30, "NI1": 25, "NC": 16}
    n.update(sizes or {})
    materials = materials or {"first": (16, 12), "second": (7, 9)}

    def index(rows: int, cols: int, target: str) -> np.ndarray:
        return rng.integers(0, n[target], size=(rows, cols), dtype=np.uint32)

    def scale(rows: int, cols: int) -> np.ndarray:
        return rng.uniform(0.25, 2.0, size=(rows, cols)).astype(np.float32)

    # P1 rows: smooth positive luminance curves over beta.
    b = np.linspace(-1, 1, grid.n_beta)
    p1 = (0.5 + 0.4 * np.cos(rng.uniform(0.5, 3, (n["N1"], 1)) * b
                             + rng.uniform(0, 6.3, (n["N1"], 1)))).astype(np.float32)
    if color_model == "ycbcr":
        c = rng.uniform(-0.25, 0.25, size=(n["NC"], 2)).astype(np.float32)
    else:  # u', v' around the white point, v' kept well above the black threshold
        c = np.stack([rng.uniform(0.17, 0.25, n["NC"]), rng.uniform(0.42, 0.52, n["NC"])],
                     axis=1).astype(np.float32)
    mats = {}
    for name, (w, h) in materials.items():
        mats[name] = Material(name=name, p6_index=index(h, w, "N4"), p6_scale=scale(h, w),
                              rgb_scale=float(rng.uniform(0.5, 2.0)))
    mset = MaterialSet(
        color_model=color_model, grid=grid,
        p4_index=index(n["N4"], grid.n_phi, "N3"), p4_scale=scale(n["N4"], grid.n_phi),
        p3_index=index(n["N3"], grid.n_theta, "NM"), p3_scale=scale(n["N3"], grid.n_theta),
        m=np.stack([rng.integers(0, n["N2"], n["NM"]), rng.integers(0, n["NI2"], n["NM"])],
                   axis=1).astype(np.uint32),
        p2_index=index(n["N2"], grid.n_alpha, "N1"), p2_scale=scale(n["N2"], grid.n_alpha),
        p1=p1, i2=index(n["NI2"], grid.n_alpha, "NI1"), i1=index(n["NI1"], grid.n_beta, "NC"),
        c=c, materials=mats, info={"source": "mlvq.testing.random_material_set", "seed": seed})
    mset.validate()
    return mset


# Share of a set's bytes per codebook, roughly as in compressed BTFs: the per-texel and view
# levels dominate, the chrominance tables are small.
BYTE_SHARES = {"N4": 0.25, "N3": 0.25, "NM": 0.05, "N2": 0.2, "N1": 0.15, "NI2": 0.04,
               "NI1": 0.04, "NC": 0.02}


def sizes_for_bytes(target_bytes: int, grid: Grid, max_rows: int = 1 << 16) -> dict[str, int]:
    """Codebook row counts whose arrays add up to about `target_bytes` (for benchmarks), at most
    `max_rows` rows each (so the compact presets can hold them)."""
    per_row = row_bytes(grid)
    return {k: int(min(max_rows, max(2, BYTE_SHARES[k] * target_bytes / per_row[k])))
            for k in per_row}


def random_coords(n: int, seed: int = 0, layout: str = "angles", *, below_horizon: float = 0.0,
                  dtype=np.float32) -> np.ndarray:
    """Uniform queries on the upper hemisphere; a fraction `below_horizon` of rows points under it."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(-2, 3, n), rng.uniform(-2, 3, n)
    ti = np.arccos(rng.uniform(0, 1, n))
    tv = np.arccos(rng.uniform(0, 1, n))
    pi_, pv = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 2 * np.pi, n)
    if below_horizon:
        under = rng.uniform(0, 1, n) < below_horizon
        ti = np.where(under, rng.uniform(np.pi / 2 + 1e-3, np.pi, n), ti)
    if layout == "angles":
        return np.stack([u, v, ti, pi_, tv, pv], axis=1).astype(dtype)
    return np.concatenate([np.stack([u, v], 1), direction(ti, pi_), direction(tv, pv)],
                          axis=1).astype(dtype)


def direction(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit vectors (docs/specification.md section 1) for polar angles, [N, 3]."""
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=1)


def hard_coords(grid: Grid, width: int, height: int, n: int = 64, seed: int = 0) -> dict[str, np.ndarray]:
    """Angles-layout rows for each hard input class, float32 [n, 6] per class: poles, exact
    grazing, the mirror and retro planes, beta at +-pi/2, phi_v on and next to grid samples and
    across the 0/2pi wrap, phi far outside [0, 2pi) and huge (to 3e38), u/v negative, huge and
    next to texel edges, and rows below the horizon."""
    rng = np.random.default_rng(seed)
    f32 = np.float32
    half_pi = f32(np.pi / 2)

    def base() -> np.ndarray:  # fresh random rows, edited per class in float64
        return random_coords(n, int(rng.integers(1 << 31))).astype(np.float64)

    def ulps(x: np.ndarray, k: np.ndarray) -> np.ndarray:
        x = np.asarray(x, f32)
        out = x.copy()
        for _ in range(int(np.abs(k).max(initial=0))):
            step = np.abs(k) > 0
            out = np.where(step & (k > 0), np.nextafter(out, f32(np.inf)), out)
            out = np.where(step & (k < 0), np.nextafter(out, f32(-np.inf)), out)
            k = np.where(k > 0, k - 1, np.where(k < 0, k + 1, k))
        return out

    cases: dict[str, np.ndarray] = {}
    c = base(); c[:, 2] = 0; cases["light at the pole"] = c
    c = base(); c[:, 4] = 0; cases["view at the pole"] = c
    c = base(); c[:, 2] = 0; c[:, 4] = 0; cases["both at the pole"] = c
    c = base(); c[:, 2] = half_pi; cases["light grazing float32(pi/2)"] = c
    c = base(); c[:, 4] = half_pi; cases["view grazing float32(pi/2)"] = c
    c = base(); c[:, 2] = half_pi; c[:, 4] = half_pi; cases["both grazing"] = c
    c = base(); c[:, 2] = np.pi / 2 + 5e-7; c[:, 4] = np.pi / 2 + 9e-7; cases["within the horizon epsilon"] = c
    c = base(); c[:, 3] = c[:, 5] + np.pi; cases["mirror plane (d = pi)"] = c
    c = base(); c[:, 3] = c[:, 5]; cases["retro plane (d = 0)"] = c
    c = base(); c[:, 2] = half_pi; c[:, 3] = c[:, 5] + rng.choice([-0.5, 0.5], n) * np.pi
    cases["beta at +-pi/2 (grazing, d = +-pi/2)"] = c
    k = rng.integers(0, grid.n_phi + 1, n)
    grid_phi = (k * (2 * np.pi / grid.n_phi)).astype(f32)
    c = base(); c[:, 5] = grid_phi; cases["phi_v on grid samples"] = c
    c = base(); c[:, 5] = ulps(grid_phi, rng.integers(-3, 4, n)); cases["phi_v next to grid samples"] = c
    c = base(); c[:, 5] = ulps(np.zeros(n, f32), rng.integers(-40, 41, n)) * rng.choice([1, 1e6], n)
    cases["phi_v across the 0/2pi wrap"] = c
    c = base(); c[:, 5] = ulps(np.full(n, 2 * np.pi, f32), rng.integers(-3, 4, n))
    cases["phi_v next to 2pi"] = c
    c = base(); c[:, 3] += rng.choice([-1, 1], n) * rng.uniform(50, 2000, n)
    c[:, 5] += rng.choice([-1, 1], n) * rng.uniform(50, 2000, n); cases["phi far outside [0, 2pi)"] = c
    c = base()
    for k in (3, 5):  # magnitudes from 1e3 to near float32's largest
        c[:, k] = rng.choice([-1, 1], n) * 10.0 ** rng.uniform(3, 38.5, n)
    cases["phi huge (1e3 to 3e38)"] = c
    kt = rng.integers(0, grid.n_theta, n)
    c = base(); c[:, 4] = (kt * (np.pi / 2 / (grid.n_theta - 1))).astype(f32); cases["theta_v on grid samples"] = c
    c = base(); c[:, 0] -= 7; c[:, 1] -= 11; cases["u, v negative"] = c
    c = base(); c[:, 0] += rng.choice([-1, 1], n) * 1e6; c[:, 1] += rng.choice([-1, 1], n) * 1e6
    cases["u, v huge (1e6)"] = c
    edge_u = (rng.integers(0, width + 1, n) / width).astype(f32)
    edge_v = (rng.integers(0, height + 1, n) / height).astype(f32)
    c = base()
    c[:, 0] = ulps(edge_u, rng.integers(-2, 3, n)) + rng.integers(-3, 4, n)
    c[:, 1] = ulps(edge_v, rng.integers(-2, 3, n)) + rng.integers(-3, 4, n)
    cases["u, v next to texel edges"] = c
    c = base(); c[:, 0] = ulps(np.zeros(n, f32), -rng.integers(1, 3, n)); cases["u a tiny negative"] = c
    # u, v in (-0.5, 0) next to -k/W: there 1 + u rounds in float32
    c = base()
    c[:, 0] = ulps(-(rng.integers(1, max(2, width // 2 + 1), n) / width).astype(f32), rng.integers(-2, 3, n))
    c[:, 1] = ulps(-(rng.integers(1, max(2, height // 2 + 1), n) / height).astype(f32), rng.integers(-2, 3, n))
    c[:, :2] = np.where(c[:, :2] <= -0.5, c[:, :2] + 0.25, c[:, :2])
    cases["u, v small negative next to texel edges"] = c
    c = base(); c[:, 2] = rng.uniform(np.pi / 2 + 2e-6, np.pi, n); cases["light below the horizon"] = c
    c = base(); c[:, 4] = rng.uniform(np.pi / 2 + 2e-6, np.pi, n); cases["view below the horizon"] = c
    return {name: np.asarray(v, np.float32) for name, v in cases.items()}


def to_vectors(coords: np.ndarray) -> np.ndarray:
    """Angles-layout rows [N, 6] to the vectors layout [N, 8], computed in float64."""
    c = np.asarray(coords, np.float64)
    return np.concatenate([c[:, :2], direction(c[:, 2], c[:, 3]), direction(c[:, 4], c[:, 5])],
                          axis=1).astype(np.float32)


def frame_coords(n: int, seed: int = 0, tiles: float = 8.0, dtype=np.float32) -> np.ndarray:
    """Angles-layout rows as a renderer asks for them: the pixels of a 16:9 frame, in scanline
    order, looking down at a textured plane (`tiles` repeats across the frame) lit by a point
    light. Neighbouring rows have neighbouring u, v and directions: the coherent counterpart
    of `random_coords` for benchmarks."""
    rng = np.random.default_rng(seed)
    width = max(1, int(round(np.sqrt(n * 16 / 9))))
    k = np.arange(n)
    px, py = (k % width) / width, (k // width) / max(1, n // width)
    # a plane z = 0 under a camera at height 1 tilted 40 degrees; points on a [0, 2] x [0, 1.2] patch
    x, y = 2 * px, 1.2 * py
    camera = np.array([1.0, -0.8, 1.0]) + rng.normal(0, 0.01, 3)
    light = np.array([0.3, 0.5, 1.5])
    to_view = camera - np.stack([x, y, np.zeros(n)], 1)
    to_light = light - np.stack([x, y, np.zeros(n)], 1)
    wv = to_view / np.linalg.norm(to_view, axis=1, keepdims=True)
    wi = to_light / np.linalg.norm(to_light, axis=1, keepdims=True)
    u, v = tiles * x / 2, tiles * y / 2
    return np.stack([u, v, np.arccos(wi[:, 2]), np.arctan2(wi[:, 1], wi[:, 0]),
                     np.arccos(wv[:, 2]), np.arctan2(wv[:, 1], wv[:, 0])], 1).astype(dtype)


def analytic_material_set(luminance, grid: Grid | None = None,
                          name: str = "analytic") -> MaterialSet:
    """A grey, isotropic, uniform material whose luminance at the grid samples is
    `luminance(theta_v, alpha, beta)` (float64 arrays broadcast over [n_theta, n_alpha, n_beta]):
    each (theta_v, alpha) sample gets its own P1 row, so the decode interpolates the function
    piecewise-linearly and nothing else. For sampling tests: a Lambertian tree is
    `rho / pi * cos(alpha) * cos(beta)` (that is cos(theta_i))."""
    from mlvq.kernels.parametrization import HALF_PI, beta_samples
    grid = grid or Grid(n_phi=1, n_theta=5, n_alpha=33, n_beta=33)
    tv = np.linspace(0, HALF_PI, grid.n_theta)[:, None, None]
    alpha = np.linspace(-HALF_PI, HALF_PI, grid.n_alpha)[None, :, None]
    beta = beta_samples(grid.n_beta, grid.beta_spacing)[None, None, :]
    y = np.broadcast_to(luminance(tv, alpha, beta), (grid.n_theta, grid.n_alpha, grid.n_beta))
    nq, na = grid.n_theta, grid.n_alpha
    one = np.ones((1, 1), np.float32)
    mset = MaterialSet(
        color_model="ycbcr", grid=grid,
        p4_index=np.zeros((1, grid.n_phi), np.uint32),
        p4_scale=np.ones((1, grid.n_phi), np.float32),
        p3_index=np.arange(nq, dtype=np.uint32)[None, :], p3_scale=np.ones((1, nq), np.float32),
        m=np.stack([np.arange(nq), np.zeros(nq)], axis=1).astype(np.uint32),
        p2_index=np.arange(nq * na, dtype=np.uint32).reshape(nq, na),
        p2_scale=np.ones((nq, na), np.float32),
        p1=y.reshape(nq * na, grid.n_beta).astype(np.float32),
        i2=np.zeros((1, na), np.uint32), i1=np.zeros((1, grid.n_beta), np.uint32),
        c=np.zeros((1, 2), np.float32),
        materials={name: Material(name=name, p6_index=np.zeros((1, 1), np.uint32), p6_scale=one)},
        info={"source": "mlvq.testing.analytic_material_set"})
    mset.validate()
    return mset

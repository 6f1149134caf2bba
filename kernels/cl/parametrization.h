/* Coordinates to grid positions (docs/specification.md sections 1-3), float32, VW rows at a time.
 *
 * The function of kernels/parametrization.py; see there for why each form is the stable one.
 * Build-time defines: N_PHI, N_THETA, N_ALPHA, N_BETA, BETA_SINE (the beta axis is sin beta),
 * BETA_SINE_NODES (and the weights are linear in the angle between BETA_NODES, the samples'
 * beta), AZIMUTH_SIGN (-1.0f: both azimuths negated first), LAYOUT_VECTORS,
 * HORIZON_THETA (largest float theta not below the horizon), THETA_MAX (largest valid theta:
 * float32(pi)), HORIZON_SLOPE2_HI/LO and
 * POLE_SLOPE2_HI/LO (the eps^2 / (1 - eps^2) of the vectors layout's horizon and pole rules as
 * float pairs), PHI_SCALE_HI + PHI_SCALE_LO (N_PHI / 2pi as a float pair).
 */
#ifndef MLVQ_PARAMETRIZATION_H
#define MLVQ_PARAMETRIZATION_H

/* The exact forms below (two-differences, fma residuals, compensated dot products) rest on
 * every product and sum being rounded as written: no contraction into fused multiply-adds. */
#pragma OPENCL FP_CONTRACT OFF

#include "simd.h"

#define MLVQ_HALF_PI_F 1.57079632679489661923f

typedef struct {
    floatV u, v;        /* as given; texel_index and wrap_unit reduce them */
    floatV phi_v;       /* any real angle; taps_cyclic reduces it */
    floatV theta_v;     /* [0, pi/2] */
    floatV alpha;       /* [-pi/2, pi/2] */
    floatV beta_axis;   /* beta ("angle" spacing) or sin(beta) ("sine", "sine_nodes") */
#if BETA_SINE_NODES
    floatV beta;        /* beta itself, for the weights of "sine_nodes" */
#endif
    intV valid;         /* finite, theta in [0, pi], non-zero vectors */
    intV visible;       /* valid and not below the horizon */
} onion_t;

/* x modulo 1 into [0, 1); a tiny negative x that rounds to 1 stands for the last texel. */
inline floatV wrap_unit(floatV x)
{
    const floatV f = x - floor(x);
    return select(f, (floatV)(0x1.fffffep-1f), f >= 1.0f);
}

/* An angle past 1e8 rad, where float pairs run out of digits (and a difference of two can
 * overflow), brought into [-pi, pi] through sincos, whose range reduction is exact at any
 * magnitude; smaller angles are left as they are, exact. */
inline floatV reduce_huge(floatV x)
{
    const intV huge = fabs(x) > 1e8f;
    if (ANY(huge)) {
        floatV c;
        const floatV s = sincos(x, &c);
        x = select(x, atan2(s, c), huge);
    }
    return x;
}

/* 2pi as TWO_PI_1 + TWO_PI_2 + TWO_PI_3 (the rest is below 5e-23), and 1 / 2pi */
#define TWO_PI_1 0x1.921fb6p+2f
#define TWO_PI_2 -0x1.777a5cp-23f
#define TWO_PI_3 -0x1.ee59dap-48f
#define INV_TWO_PI 0x1.45f306p-3f

/* *hi += term, returning the rounding error (TwoSum: exact at any magnitudes). */
inline floatV add_exactly(floatV *hi, floatV term)
{
    const floatV s = *hi + term, back = s - *hi;
    const floatV err = (*hi - (s - back)) + (term - back);
    *hi = s;
    return err;
}

/* The angle hi + lo (|hi| < 2^28) less the multiple k of 2pi nearest hi, as a new pair with
 * |hi| < 32 and |lo| < 1e-6, exact to about 1e-14: k * TWO_PI_1 and k * TWO_PI_2 are split
 * exactly by fma, hi - k * TWO_PI_1 is exact (Sterbenz), and the other terms are added by
 * TwoSum. A lane with k = 0 keeps its pair unchanged. */
inline void reduce_turns(floatV *hi, floatV *lo)
{
    const floatV k = rint(*hi * INV_TWO_PI);
    const floatV p1 = k * TWO_PI_1, p2 = k * TWO_PI_2;
    floatV r = *hi - p1;
    floatV small = add_exactly(&r, -p2);
    small += add_exactly(&r, -fma(k, (floatV)(TWO_PI_1), -p1));
    small += add_exactly(&r, *lo);
    small -= fma(k, (floatV)(TWO_PI_2), -p2) + k * TWO_PI_3;
    *hi = r + small;
    *lo = small - (*hi - r);
}

/* alpha and the beta axis from (a, b, c) with a^2 + b^2 + c^2 = 1 (up to rounding). */
inline void alpha_beta(floatV a, floatV b, floatV c, onion_t *q)
{
    const floatV h = sqrt(a * a + c * c);
    q->alpha = atan2(-a, c);
#if BETA_SINE
    const floatV norm = sqrt(h * h + b * b);
    q->beta_axis = select((floatV)(0.0f), b / norm, norm > 0.0f);
#else
    q->beta_axis = atan2(b, h);
#endif
#if BETA_SINE_NODES
    q->beta = atan2(b, h);
#endif
}

#if LAYOUT_VECTORS
#define ROW_WIDTH 8
/* a0 * b0 + a1 * b1 with one rounding at the end (exact products by fma, TwoSum of the two):
 * accurate relative to itself under cancellation, so its sign is right next to zero. */
inline floatV dot2(floatV a0, floatV b0, floatV a1, floatV b1)
{
    const floatV p = a0 * b0, q = a1 * b1;
    const floatV s = p + q;
    const floatV back = s - p;
    const floatV err = (p - (s - back)) + (q - back);
    return s + (fma(a0, b0, -p) + fma(a1, b1, -q) + err);
}

/* Values as hi + lo float pairs, for comparisons that must be decided exactly. */
typedef struct { floatV hi, lo; } pairV;

inline pairV square(floatV x)
{
    pairV r;
    r.hi = x * x;
    r.lo = fma(x, x, -r.hi);
    return r;
}

inline pairV sum_of_squares(floatV x, floatV y)
{
    const floatV p = x * x, q = y * y;
    const floatV s = p + q, back = s - p;
    pairV r;
    r.hi = s;
    r.lo = ((p - (s - back)) + (q - back)) + (fma(x, x, -p) + fma(y, y, -q));
    return r;
}

/* a <= (k_hi + k_lo) * b for pairs a, b >= 0, on the exact residual of k_hi * b.hi */
inline intV at_most(pairV a, float k_hi, float k_lo, pairV b)
{
    return fma((floatV)(k_hi), b.hi, -a.hi) + (k_hi * b.lo + k_lo * b.hi - a.lo) >= 0.0f;
}

/* w scaled by the power of two that brings |w| = n near 1: exact, unlike w / n. */
inline void scale_exactly(floatV *x, floatV *y, floatV *z, floatV n)
{
    const intV e = ilogb(select(n, (floatV)(1.0f), (n == 0.0f) | !isfinite(n)));
    *x = ldexp(*x, -e);
    *y = ldexp(*y, -e);
    *z = ldexp(*z, -e);
}

/* The two directions of a vectors row, each scaled exactly to near unit length. */
typedef struct { floatV ix, iy, iz, vx, vy, vz; intV valid; } dirs_t;

inline void scaled_dirs(const floatV *x, dirs_t *d)
{
    d->ix = x[2]; d->iy = x[3]; d->iz = x[4];
    d->vx = x[5]; d->vy = x[6]; d->vz = x[7];
    const floatV ni = hypot(hypot(d->ix, d->iy), d->iz);
    const floatV nv = hypot(hypot(d->vx, d->vy), d->vz);
    d->valid = isfinite(x[0]) & isfinite(x[1]) & isfinite(ni) & isfinite(nv) & (ni > 0.0f) & (nv > 0.0f);
    scale_exactly(&d->ix, &d->iy, &d->iz, ni);
    scale_exactly(&d->vx, &d->vy, &d->vz, nv);
}

/* z >= -1e-6 |w| is z^2 <= k |w_xy|^2 for z < 0, with k = 1e-12 / (1 - 1e-12): decided exactly
 * on float-pair squares, not with eps rounded to float or a rounded hypot */
inline intV dirs_visible(const dirs_t *d)
{
    return d->valid
        & ((d->iz >= 0.0f) | at_most(square(d->iz), HORIZON_SLOPE2_HI, HORIZON_SLOPE2_LO, sum_of_squares(d->ix, d->iy)))
        & ((d->vz >= 0.0f) | at_most(square(d->vz), HORIZON_SLOPE2_HI, HORIZON_SLOPE2_LO, sum_of_squares(d->vx, d->vy)));
}

/* Which rows are valid and which of them lie above the horizon: the rule of load_query, alone,
 * for the compaction pass (decode.cl's mlvq_decode_groups). */
inline void row_class(const floatV *x, intV *valid, intV *visible)
{
    dirs_t d;
    scaled_dirs(x, &d);
    *valid = d.valid;
    *visible = dirs_visible(&d);
}

/* (u, v, wi.xyz, wv.xyz); vectors need not be unit length. x[k] holds column k of VW rows.
 * a = wi.e and b = wi.e_perp are formed as rho * a and rho * b (rho = |wv.xy|) by dot2 on
 * exactly rescaled vectors, so alpha's sign next to the onion's pole (beta = +-pi/2, where it
 * flips between -pi/2 and +pi/2) is the exact one, as in the angles layout. */
inline void load_query(const floatV *x, onion_t *q)
{
    dirs_t d;
    scaled_dirs(x, &d);
    const floatV ix = d.ix, iy = AZIMUTH_SIGN * d.iy, iz = d.iz;
    const floatV vx = d.vx, vy = AZIMUTH_SIGN * d.vy, vz = d.vz;
    q->valid = d.valid;
    q->visible = dirs_visible(&d);
    q->u = x[0];
    q->v = x[1];
    const floatV rho = hypot(vx, vy);
    /* the pole rule |w_xy| <= 1e-7 |w| is |w_xy|^2 <= k' z^2, decided exactly as the horizon */
    const intV pole = at_most(sum_of_squares(vx, vy), POLE_SLOPE2_HI, POLE_SLOPE2_LO, square(vz));
    q->theta_v = fmin(atan2(rho, fmax(vz, 0.0f)), MLVQ_HALF_PI_F);
    q->phi_v = select(atan2(vy, vx), (floatV)(0.0f), pole);
    /* at the pole e = (1, 0): rho * a = wi.x, rho * b = wi.y with rho taken as 1 */
    const floatV ra = select(dot2(ix, vx, iy, vy), ix, pole);
    const floatV rb = select(dot2(iy, vx, -ix, vy), iy, pole);
    const floatV rc = fmax(iz, 0.0f) * select(rho, (floatV)(1.0f), pole);
    const floatV h = hypot(ra, rc);
    q->alpha = atan2(-ra, rc);
#if BETA_SINE
    const floatV norm = hypot(h, rb);
    q->beta_axis = select((floatV)(0.0f), rb / norm, norm > 0.0f);
#else
    q->beta_axis = atan2(rb, h);
#endif
#if BETA_SINE_NODES
    q->beta = atan2(rb, h);
#endif
}
#else
#define ROW_WIDTH 6
/* (u, v, theta_i, phi_i, theta_v, phi_v). d = phi_i - phi_v is kept exact as d_hi + d_lo
 * (two-difference) and its sine and cosine formed by angle addition, so they stay accurate
 * relative to themselves near their zeros (the onion's pole at beta = +-pi/2) and for huge phi. */
/* Which rows are valid and which of them lie above the horizon: the rule of load_query, alone,
 * for the compaction pass (decode.cl's mlvq_decode_groups). */
inline void row_class(const floatV *x, intV *valid, intV *visible)
{
    const floatV ti = x[2], tv = x[4];
    *valid = isfinite(x[0]) & isfinite(x[1]) & isfinite(ti) & isfinite(x[3]) & isfinite(tv)
             & isfinite(x[5]) & (ti >= 0.0f) & (tv >= 0.0f) & (ti <= THETA_MAX) & (tv <= THETA_MAX);
    *visible = *valid & (ti <= HORIZON_THETA) & (tv <= HORIZON_THETA);
}

inline void load_query(const floatV *x, onion_t *q)
{
    const floatV ti = x[2], tv = x[4];
    row_class(x, &q->valid, &q->visible);
    /* Every sincos argument is small and finite in every lane (invalid lanes take 0): a vector
     * math library may choose its range reduction for all lanes at once by the largest (Sleef
     * does), and a row's value must not depend on the rows beside it. */
    const floatV pi = select((floatV)(0.0f), reduce_huge(AZIMUTH_SIGN * x[3]), q->valid);
    const floatV pv = select((floatV)(0.0f), reduce_huge(AZIMUTH_SIGN * x[5]), q->valid);
    q->u = x[0];
    q->v = x[1];
    q->theta_v = fmin(tv, MLVQ_HALF_PI_F);
    q->phi_v = pv;
    floatV cos_ti, cos_dh;
    const floatV sin_ti = sincos(fmax(fmin(ti, MLVQ_HALF_PI_F), 0.0f), &cos_ti);
    floatV d_hi = pi - pv;
    const floatV back = d_hi - pi;
    floatV d_lo = (pi - (d_hi - back)) - (pv + back);
    reduce_turns(&d_hi, &d_lo);
    const floatV sin_dh = sincos(d_hi, &cos_dh);
    /* |d_lo| < 1e-6, where two Taylor terms are exact to 1e-19 */
    const floatV sin_dl = d_lo, cos_dl = 1.0f - 0.5f * d_lo * d_lo;
    alpha_beta(sin_ti * (cos_dh * cos_dl - sin_dh * sin_dl),
               sin_ti * (sin_dh * cos_dl + cos_dh * sin_dl), fmax(cos_ti, 0.0f), q);
}
#endif

/* -- positions on the grids ------------------------------------------------------------------ */

typedef struct {
    uintV i0, i1; /* sample indices (equal in nearest mode) */
    floatV w;     /* weight of i1; i0 gets 1 - w */
} taps_t;

/* t on an axis of n >= 2 samples, clamped; nearest: the closer sample, ties to the lower. */
inline taps_t taps_linear(floatV t, uint n, int nearest)
{
    t = clamp(t, 0.0f, (float)(n - 1));
    const floatV f = fmin(floor(t), (float)(n - 2));
    taps_t r;
    r.w = t - f;
    r.i0 = convert_uintV(f);
    r.i1 = r.i0 + 1;
    if (nearest) {
        r.i0 = r.i1 = select(r.i0, r.i1, convert_uintV(r.w > 0.5f));
        r.w = 0.0f;
    }
    return r;
}

/* An angle phi (|phi| <= 1e8: load_query has reduced larger ones) on the cyclic grid
 * k * 2pi / N_PHI. t = phi * N_PHI / 2pi is formed as an exact product plus its rounding error
 * (fma), so a large phi keeps its fraction. */
inline taps_t taps_cyclic(floatV phi, int nearest)
{
    const floatV p = phi * PHI_SCALE_HI;
    const floatV err = fma(phi, (floatV)(PHI_SCALE_HI), -p) + phi * PHI_SCALE_LO;
    const floatV f = floor(p);
    floatV w = (p - f) + err;                   /* p - f is exact */
    const floatV carry = floor(w);              /* err can pass 1 once p's ulp is 2 or more */
    w -= carry;
    /* the sample index: f (an integer-valued float, exact) modulo N_PHI, plus the carry, all
     * in small exact floats, so no conversion ever sees a huge value */
    floatV k = fmod(f, (float)N_PHI) + carry;
    k -= (float)N_PHI * floor(k / (float)N_PHI);
    taps_t r;
    r.i0 = min(convert_uintV(k), (uintV)(N_PHI - 1));
    r.i1 = select(r.i0 + 1, (uintV)(0u), convert_uintV(r.i0 + 1 == N_PHI));
    r.w = w;
    if (nearest) {
        r.i0 = r.i1 = select(r.i0, r.i1, convert_uintV(w > 0.5f));
        r.w = 0.0f;
    }
    return r;
}

inline floatV axis_position(floatV x, float lo, float hi, uint n)
{
    return (x - lo) * ((float)(n - 1) / (hi - lo));
}

#if BETA_SINE_NODES
__constant float beta_nodes[N_BETA] = {BETA_NODES};
#endif

inline floatV beta_position(const onion_t *q)
{
#if BETA_SINE_NODES
    /* the interval from sin beta, the weight linear in the angle between its samples */
    const floatV t = clamp(axis_position(q->beta_axis, -1.0f, 1.0f, N_BETA), 0.0f, (float)(N_BETA - 1));
    const floatV i = fmin(floor(t), (float)(N_BETA - 2));
    const uintV k = convert_uintV(i);
    floatV b0, b1;
#if VW == 1
    b0 = beta_nodes[k];
    b1 = beta_nodes[k + 1];
#else
#define NODE_LANE(l) b0.s##l = beta_nodes[k.s##l]; b1.s##l = beta_nodes[k.s##l + 1];
    LANES(NODE_LANE)
#undef NODE_LANE
#endif
    return i + (q->beta - b0) / (b1 - b0);
#elif BETA_SINE
    return axis_position(q->beta_axis, -1.0f, 1.0f, N_BETA);
#else
    return axis_position(q->beta_axis, -MLVQ_HALF_PI_F, MLVQ_HALF_PI_F, N_BETA);
#endif
}

/* BTFbase's cubic Hermite along beta (kernels/parametrization.py taps_hermite): the weights of
 * samples i0 - 1 (at i_prev), i0 and i0 + 1 of the linear taps t. */
typedef struct { uintV i_prev; floatV w_prev, w0, w1; } hermite_t;

inline hermite_t taps_hermite(taps_t t, uint n)
{
    const floatV w = t.w, t2 = w * w, t3 = t2 * w;
    const floatV h01 = -2.0f * t3 + 3.0f * t2, h00 = 1.0f - h01;
    const floatV h11 = t3 - t2, h10 = h11 - t2 + w;
    const intV first = convert_intV(t.i0 == 0), last = convert_intV(t.i0 == n - 2);
    const floatV m1 = select(0.5f * h11, h11, last);
    hermite_t r;
    r.i_prev = max(t.i0, (uintV)(1u)) - 1u;
    r.w_prev = select(-0.5f * h10, (floatV)(0.0f), first);
    r.w0 = h00 - select((floatV)(0.0f), h10, first) - m1;
    r.w1 = h01 + select(0.5f * h10, h10, first) + m1;
    return r;
}

/* The texel under u on an axis of `size` texels, floor((u mod 1) * size), exactly. u - floor(u)
 * is exact except for u in (-0.5, 0), where 1 + u rounds: there the texel is
 * size + floor(u * size). fma finds the products that rounded up to an integer. */
inline uintV texel_index(floatV u, uint size)
{
    const float s = (float)size;
    const intV small_negative = (u < 0.0f) & (u > -0.5f);
    const floatV x = select(u - floor(u), u, small_negative);
    floatV f = floor(x * s);
    f = select(f, f - 1.0f, fma(x, (floatV)(s), -f) < 0.0f);
    f = select(f, f + s, f < 0.0f);
    return min(convert_uintV(f), (uintV)(size - 1));
}

/* Bilinear texels: the lower texel of s = (u mod 1) * size - 0.5 and the weight of the upper,
 * with s formed exactly as in texel_index (fma residual, u itself in (-0.5, 0)), so the weights
 * keep their precision on wide textures. */
inline uintV bilinear_position(floatV u, uint size, floatV *w)
{
    const float n = (float)size;
    const intV small_negative = (u < 0.0f) & (u > -0.5f);
    const floatV x = select(u - floor(u), u, small_negative);
    const floatV p = x * n;
    const floatV s = p - 0.5f;                    /* exact for |p| < 2^23 */
    floatV s0 = floor(s);
    floatV f = (s - s0) + fma(x, (floatV)(n), -p);
    const floatV carry = floor(f);
    f -= carry;
    s0 += carry;
    *w = f;
    /* s0 >= -size / 2 - 2, so adding 2 * size keeps the modulo's argument non-negative */
    return convert_uintV(convert_intV(s0) + 2 * (int)size) % size;
}

#endif

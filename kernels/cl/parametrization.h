/* Coordinates to grid positions (DESIGN.md sections 1-3), float32.
 *
 * Line for line the function of kernels/parametrization.py; see there for why each form is the
 * stable one. Build-time defines: N_PHI, N_THETA, N_ALPHA, N_BETA, BETA_SINE, LAYOUT_VECTORS,
 * HORIZON_THETA (largest float theta not below the horizon), HORIZON_EPS, POLE_EPS.
 */
#ifndef MLVQ_PARAMETRIZATION_H
#define MLVQ_PARAMETRIZATION_H

#define MLVQ_PI_F 3.14159265358979323846f
#define MLVQ_HALF_PI_F 1.57079632679489661923f
#define MLVQ_TWO_PI_F 6.28318530717958647692f

enum row_status { ROW_VISIBLE = 0, ROW_BELOW_HORIZON = 1, ROW_INVALID = 2 };

typedef struct {
    float u, v;        /* wrapped to [0, 1) */
    float phi_v;       /* [0, 2 pi) */
    float theta_v;     /* [0, pi/2] */
    float alpha, beta; /* [-pi/2, pi/2] */
    float sin_beta;
} onion_t;

/* x modulo 1 into [0, 1); a tiny negative x that rounds to 1 stands for the last texel. */
inline float wrap_unit(float x)
{
    const float f = x - floor(x);
    return f >= 1.0f ? 0x1.fffffep-1f : f;
}

/* The angle with sine s and cosine c, in [0, 2 pi). */
inline float reduce_angle(float s, float c)
{
    float a = atan2(s, c);
    if (a < 0.0f) a += MLVQ_TWO_PI_F;
    return a >= MLVQ_TWO_PI_F ? 0.0f : a;
}

inline void alpha_beta(float a, float b, float c, onion_t *q)
{
    const float h = hypot(a, c);
    const float norm = hypot(h, b);
    q->alpha = atan2(-a, c);
    q->beta = atan2(b, h);
    q->sin_beta = norm > 0.0f ? b / norm : 0.0f;
}

#if LAYOUT_VECTORS
#define ROW_WIDTH 8
/* (u, v, wi.xyz, wv.xyz); vectors need not be unit length. */
inline int load_query(__global const float *x, onion_t *q)
{
    const float3 wi = (float3)(x[2], x[3], x[4]);
    const float3 wv = (float3)(x[5], x[6], x[7]);
    const float ni = hypot(hypot(wi.x, wi.y), wi.z);
    const float nv = hypot(hypot(wv.x, wv.y), wv.z);
    if (!(isfinite(x[0]) && isfinite(x[1]) && isfinite(ni) && isfinite(nv) && ni > 0.0f && nv > 0.0f))
        return ROW_INVALID;
    if (wi.z < -HORIZON_EPS * ni || wv.z < -HORIZON_EPS * nv) return ROW_BELOW_HORIZON;
    q->u = wrap_unit(x[0]);
    q->v = wrap_unit(x[1]);
    const float rho = hypot(wv.x, wv.y);
    const int pole = rho <= POLE_EPS * nv;
    const float cos_pv = pole ? 1.0f : wv.x / rho;
    const float sin_pv = pole ? 0.0f : wv.y / rho;
    q->theta_v = fmin(atan2(rho, fmax(wv.z, 0.0f)), MLVQ_HALF_PI_F);
    q->phi_v = reduce_angle(sin_pv, cos_pv);
    alpha_beta(wi.x * cos_pv + wi.y * sin_pv, wi.y * cos_pv - wi.x * sin_pv, fmax(wi.z, 0.0f), q);
    return ROW_VISIBLE;
}
#else
#define ROW_WIDTH 6
/* (u, v, theta_i, phi_i, theta_v, phi_v). d = phi_i - phi_v is kept exact as d_hi + d_lo
 * (two-difference), so cos d and sin d stay accurate relative to themselves near their zeros
 * (the onion's pole at beta = +-pi/2) and for huge phi. */
inline int load_query(__global const float *x, onion_t *q)
{
    const float ti = x[2], pi = x[3], tv = x[4], pv = x[5];
    if (!(isfinite(x[0]) && isfinite(x[1]) && isfinite(ti) && isfinite(pi) && isfinite(tv)
          && isfinite(pv) && ti >= 0.0f && tv >= 0.0f))
        return ROW_INVALID;
    if (ti > HORIZON_THETA || tv > HORIZON_THETA) return ROW_BELOW_HORIZON;
    q->u = wrap_unit(x[0]);
    q->v = wrap_unit(x[1]);
    q->theta_v = fmin(tv, MLVQ_HALF_PI_F);
    float cos_ti, cos_dh, cos_pv;
    const float sin_ti = sincos(fmin(ti, MLVQ_HALF_PI_F), &cos_ti);
    const float d_hi = pi - pv;
    const float back = d_hi - pi;
    const float d_lo = (pi - (d_hi - back)) - (pv + back);
    const float sin_dh = sincos(d_hi, &cos_dh);
    const float sin_pv = sincos(pv, &cos_pv);
    q->phi_v = reduce_angle(sin_pv, cos_pv);
    alpha_beta(sin_ti * (cos_dh - sin_dh * d_lo), sin_ti * (sin_dh + cos_dh * d_lo),
               fmax(cos_ti, 0.0f), q);
    return ROW_VISIBLE;
}
#endif

/* -- positions on the grids ------------------------------------------------------------------ */

typedef struct {
    uint i0, i1; /* sample indices (equal in nearest mode) */
    float w;     /* weight of i1; i0 gets 1 - w */
} taps_t;

/* t on an axis of n >= 2 samples, clamped; nearest: the closer sample, ties to the lower. */
inline taps_t taps_linear(float t, uint n, int nearest)
{
    t = clamp(t, 0.0f, (float)(n - 1));
    const float f = fmin(floor(t), (float)(n - 2));
    const float w = t - f;
    taps_t r;
    r.i0 = (uint)f;
    r.i1 = r.i0 + 1;
    r.w = w;
    if (nearest) { r.i0 = r.i1 = w > 0.5f ? r.i1 : r.i0; r.w = 0.0f; }
    return r;
}

/* phi in [0, 2 pi) on the cyclic grid k * 2 pi / n. */
inline taps_t taps_cyclic(float phi, uint n, int nearest)
{
    const float t = phi * ((float)n / MLVQ_TWO_PI_F);
    const float f = floor(t);
    taps_t r;
    r.i0 = f >= (float)n ? 0u : (uint)f;
    r.i1 = r.i0 + 1 == n ? 0u : r.i0 + 1;
    r.w = t - f;
    if (nearest) { r.i0 = r.i1 = r.w > 0.5f ? r.i1 : r.i0; r.w = 0.0f; }
    return r;
}

inline float axis_position(float x, float lo, float hi, uint n)
{
    return (x - lo) * ((float)(n - 1) / (hi - lo));
}

inline float beta_position(const onion_t *q)
{
#if BETA_SINE
    return axis_position(q->sin_beta, -1.0f, 1.0f, N_BETA);
#else
    return axis_position(q->beta, -MLVQ_HALF_PI_F, MLVQ_HALF_PI_F, N_BETA);
#endif
}

/* floor(x * size) exactly for x in [0, 1): fma finds the products that rounded up to an integer. */
inline uint texel_floor(float x, uint size)
{
    const float s = (float)size;
    float f = floor(x * s);
    if (fma(x, s, -f) < 0.0f) f -= 1.0f;
    return min((uint)f, size - 1);
}

#endif

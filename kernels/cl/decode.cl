/* The MLVQ decode (DESIGN.md section 4): one work-item per query row.
 *
 * Device layout (repacked at load by kernels/opencl.py; offsets are element offsets, so no
 * multiply by a row length happens here):
 *   p6   uint2 [texels of all materials]   (P4 row * N_PHI, bits of p6_scale)
 *   p4   uint2 [N4 * N_PHI]               (P3 row * N_THETA, bits of p4_scale)
 *   p3   uint4 [N3 * N_THETA]             (P2 row * N_ALPHA, I2 row * N_ALPHA, bits of p3_scale, 0)
 *                                          -- the M table folded in: one dependent read fewer
 *   p2   uint2 [N2 * N_ALPHA]             (P1 row * N_BETA, bits of p2_scale)
 *   p1   float [N1 * N_BETA]
 *   i2   uint  [NI2 * N_ALPHA]            (I1 row * N_BETA)
 *   i1c  float2 [NI1 * N_BETA]            (C[I1]) -- the C table folded in
 *
 * Build-time defines: the grid (N_PHI, N_THETA, N_ALPHA, N_BETA, BETA_SINE), COLOR_YUV, the
 * preset (BILINEAR_TEXEL, NEAREST_VIEW, NEAREST_LIGHT), LAYOUT_VECTORS and the horizon constants.
 */
#include "parametrization.h"

#define VIEW_TAPS (NEAREST_VIEW ? 1 : 2)
#define LIGHT_TAPS (NEAREST_LIGHT ? 1 : 2)

inline float tap_weight(taps_t t, int k) { return k == 0 ? 1.0f - t.w : t.w; }
inline uint tap_index(taps_t t, int k) { return k == 0 ? t.i0 : t.i1; }

inline float3 to_rgb(float y, float c1, float c2)
{
#if COLOR_YUV
    if (!(c2 > YUV_V_MIN && y > 0.0f)) return (float3)(0.0f);
    const float q = y / (4.0f * c2);
    const float X = 9.0f * c1 * q;
    const float Z = (12.0f - 3.0f * c1 - 20.0f * c2) * q;
    return (float3)(XYZ_R0 * X + XYZ_R1 * y + XYZ_R2 * Z,
                    XYZ_G0 * X + XYZ_G1 * y + XYZ_G2 * Z,
                    XYZ_B0 * X + XYZ_B1 * y + XYZ_B2 * Z);
#else
    return (float3)(y + KR_CR * c2, y - KG_CB * c1 - KG_CR * c2, y + KB_CB * c1);
#endif
}

/* One m entry: luminance over P2/P1, chrominance over I2/I1/C, to clamped linear RGB. */
inline float3 decode_entry(uint4 e, taps_t ta, taps_t tb,
                           __global const uint2 *restrict p2, __global const float *restrict p1,
                           __global const uint *restrict i2, __global const float2 *restrict i1c)
{
    float y = 0.0f;
    float2 c = (float2)(0.0f);
    for (int a = 0; a < LIGHT_TAPS; ++a) {
        const float wa = tap_weight(ta, a);
        const uint ia = tap_index(ta, a);
        const uint2 l = p2[e.x + ia];
        const uint ch = i2[e.y + ia];
        float ya = 0.0f;
        float2 ca = (float2)(0.0f);
        for (int b = 0; b < LIGHT_TAPS; ++b) {
            const float wb = tap_weight(tb, b);
            const uint ib = tap_index(tb, b);
            ya += wb * p1[l.x + ib];
            ca += wb * i1c[ch + ib];
        }
        y += wa * as_float(l.y) * ya;
        c += wa * ca;
    }
    return fmax(to_rgb(y, c.x, c.y), (float3)(0.0f));
}

__kernel void mlvq_decode(__global const float *restrict coords, __global float *restrict rgb,
                          const uint n_rows,
                          __global const uint2 *restrict p6, const uint p6_offset,
                          const uint width, const uint height, const float rgb_scale,
                          __global const uint2 *restrict p4, __global const uint4 *restrict p3,
                          __global const uint2 *restrict p2, __global const float *restrict p1,
                          __global const uint *restrict i2, __global const float2 *restrict i1c)
{
    const uint row = get_global_id(0);
    if (row >= n_rows) return;

    onion_t q;
    const int status = load_query(coords + (size_t)row * ROW_WIDTH, &q);
    float3 sum = (float3)(0.0f);
    if (status == ROW_INVALID) {
        sum = (float3)(NAN);
    } else if (status == ROW_VISIBLE) {  /* below the horizon: 0, and no codebook is read */
        const taps_t tp = taps_cyclic(q.phi_v, N_PHI, NEAREST_VIEW);
        const taps_t tq = taps_linear(axis_position(q.theta_v, 0.0f, MLVQ_HALF_PI_F, N_THETA),
                                      N_THETA, NEAREST_VIEW);
        const taps_t ta = taps_linear(axis_position(q.alpha, -MLVQ_HALF_PI_F, MLVQ_HALF_PI_F, N_ALPHA),
                                      N_ALPHA, NEAREST_LIGHT);
        const taps_t tb = taps_linear(beta_position(&q), N_BETA, NEAREST_LIGHT);

#if BILINEAR_TEXEL
        const float s = q.u * (float)width - 0.5f, t = q.v * (float)height - 0.5f;
        const float s0 = floor(s), t0 = floor(t);
        const float ws = s - s0, wt = t - t0;
        /* s0 >= -1, so adding the size before the modulo keeps it non-negative */
        const uint i0 = (uint)((int)s0 + (int)width) % width, i1 = (i0 + 1) % width;
        const uint j0 = (uint)((int)t0 + (int)height) % height, j1 = (j0 + 1) % height;
        const uint texel[4] = {j0 * width + i0, j0 * width + i1, j1 * width + i0, j1 * width + i1};
        const float texel_w[4] = {(1 - ws) * (1 - wt), ws * (1 - wt), (1 - ws) * wt, ws * wt};
        for (int k = 0; k < 4; ++k) {
#else
        const uint texel[1] = {texel_floor(q.v, height) * width + texel_floor(q.u, width)};
        const float texel_w[1] = {1.0f};
        {
            const int k = 0;
#endif
            const uint2 e6 = p6[p6_offset + texel[k]];
            const float w6 = texel_w[k] * as_float(e6.y);
            for (int p = 0; p < VIEW_TAPS; ++p) {
                const uint2 e4 = p4[e6.x + tap_index(tp, p)];
                const float w4 = w6 * tap_weight(tp, p) * as_float(e4.y);
                for (int r = 0; r < VIEW_TAPS; ++r) {
                    const uint4 e3 = p3[e4.x + tap_index(tq, r)];
                    const float w3 = w4 * tap_weight(tq, r) * as_float(e3.z);
                    sum += w3 * decode_entry(e3, ta, tb, p2, p1, i2, i1c);
                }
            }
        }
        sum *= rgb_scale;
    }
    __global float *out = rgb + (size_t)row * 3;
    out[0] = sum.x;
    out[1] = sum.y;
    out[2] = sum.z;
}

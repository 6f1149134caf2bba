/* The MLVQ decode (docs/specification.md section 4): each work-item decodes VW rows (simd.h).
 * The codebooks are read through the loaders of layout.h (float32 or the compact float16 form).
 *
 * Kernels: mlvq_decode decodes every row of a batch in place. With compaction, a batch goes
 * through mlvq_decode_groups, which decodes in place the work-groups whose rows are all live,
 * answers the skipped rows (below the horizon, invalid, masked off) of the others and lists
 * their live rows, and mlvq_decode_rows, which decodes the listed rows: the cost follows the
 * live rows, whatever their pattern, and a batch with no skipped row pays one barrier per
 * work-group. A row's value never depends on the rows decoded beside it, so every path gives
 * the same bits.
 *
 * Build-time defines: VW, GROUP_SIZE (the work-group size the kernels are launched with),
 * COMPACT, the grid (N_PHI, N_THETA, N_ALPHA, N_BETA, BETA_SINE, BETA_SINE_NODES, BETA_NODES,
 * HERMITE_BETA), AZIMUTH_SIGN, the colour model (COLOUR_TO_RGB and its constants, colour.h),
 * OUTPUT_SRGB (the final RGB sRGB-decoded), the preset (BILINEAR_TEXEL,
 * NEAREST_VIEW, NEAREST_LIGHT), LAYOUT_VECTORS and the constants of parametrization.h.
 */
#include "colour.h"
#include "layout.h"
#include "parametrization.h"

#define VIEW_TAPS (NEAREST_VIEW ? 1 : 2)
#define LIGHT_TAPS (NEAREST_LIGHT ? 1 : 2)
#define TEXELS (BILINEAR_TEXEL ? 4 : 1)
#define ENTRIES (TEXELS * VIEW_TAPS * VIEW_TAPS)  /* M entries per row */
#define LUMINANCE_HERMITE (HERMITE_BETA && !NEAREST_LIGHT)

inline floatV tap_weight(taps_t t, int k) { return k == 0 ? 1.0f - t.w : t.w; }
inline uintV tap_index(taps_t t, int k) { return k == 0 ? t.i0 : t.i1; }

/* The answer of a row that is not decoded: NaN where invalid, else 0 (below the horizon,
 * masked off). */
inline floatV skipped_value(intV valid) { return select((floatV)(0.0f), (floatV)(NAN), valid == 0); }

/* Column k of the VW rows starting at `first`; rows past the end read as NaN (invalid). */
inline void load_rows(__global const float *restrict coords, uint first, uint n_rows, floatV *x)
{
#if VW == 1
    for (int k = 0; k < ROW_WIDTH; ++k) x[k] = first < n_rows ? coords[(size_t)first * ROW_WIDTH + k] : NAN;
#else
    for (int k = 0; k < ROW_WIDTH; ++k) {
#define LOAD_LANE(l) x[k].s##l = first + 0x##l < n_rows \
        ? coords[(size_t)(first + 0x##l) * ROW_WIDTH + k] : NAN;
        LANES(LOAD_LANE)
#undef LOAD_LANE
    }
#endif
}

/* The row indices live[first .. first + VW) (entries past n_live read as 0, never stored). */
inline uintV load_listed(__global const uint *restrict live, uint first, uint n_live)
{
#if VW == 1
    return first < n_live ? live[first] : 0u;
#else
    uintV row;
#define ROW_LANE(l) row.s##l = first + 0x##l < n_live ? live[first + 0x##l] : 0u;
    LANES(ROW_LANE)
#undef ROW_LANE
    return row;
#endif
}

/* The VW values of entries first .. first + VW, stored at rows `row` (entries past n_live are
 * not stored). */
inline void store_at(__global float *restrict rgb, uint first, uint n_live, uintV row, rgbV o)
{
#if VW == 1
    if (first < n_live) {
        __global float *out = rgb + (size_t)row * 3;
        out[0] = o.r;
        out[1] = o.g;
        out[2] = o.b;
    }
#else
#define STORE_LANE(l) if (first + 0x##l < n_live) { \
        __global float *out = rgb + (size_t)row.s##l * 3; \
        out[0] = o.r.s##l; out[1] = o.g.s##l; out[2] = o.b.s##l; }
    LANES(STORE_LANE)
#undef STORE_LANE
#endif
}

#define CODEBOOK_PARAMS __global const p6_t *restrict p6, const uint p6_offset, \
    const uint width, const uint height, const float rgb_scale, \
    __global const p4_t *restrict p4, __global const p3_t *restrict p3, \
    __global const p2_t *restrict p2, __global const p1_t *restrict p1, \
    __global const i2_t *restrict i2, __global const i1c_t *restrict i1c
#define CODEBOOK_ARGS p6, p6_offset, width, height, rgb_scale, p4, p3, p2, p1, i2, i1c

/* VW rows' values; rows below the horizon or invalid read no codebook. */
inline rgbV decode(const floatV *x, CODEBOOK_PARAMS)
{
    onion_t q;
    load_query(x, &q);
    const intV seen = q.visible;  /* the lanes whose codebooks are read */
    rgbV sum = {0.0f, 0.0f, 0.0f};
    if (ANY(seen)) {
        const taps_t tp = taps_cyclic(q.phi_v, NEAREST_VIEW);
        const taps_t tq = taps_linear(axis_position(q.theta_v, 0.0f, MLVQ_HALF_PI_F, N_THETA),
                                      N_THETA, NEAREST_VIEW);
        const taps_t ta = taps_linear(axis_position(q.alpha, -MLVQ_HALF_PI_F, MLVQ_HALF_PI_F, N_ALPHA),
                                      N_ALPHA, NEAREST_LIGHT);
        const taps_t tb = taps_linear(beta_position(&q), N_BETA, NEAREST_LIGHT);
#if LUMINANCE_HERMITE
        const hermite_t th = taps_hermite(tb, N_BETA);
#endif

#if BILINEAR_TEXEL
        floatV ws, wt;
        const uintV i0 = bilinear_position(q.u, width, &ws), i1 = (i0 + 1) % width;
        const uintV j0 = bilinear_position(q.v, height, &wt), j1 = (j0 + 1) % height;
        const uintV texel[TEXELS] = {j0 * width + i0, j0 * width + i1, j1 * width + i0, j1 * width + i1};
        const floatV texel_w[TEXELS] = {(1.0f - ws) * (1.0f - wt), ws * (1.0f - wt), (1.0f - ws) * wt, ws * wt};
#else
        const uintV texel[TEXELS] = {texel_index(q.v, height) * width + texel_index(q.u, width)};
        const floatV texel_w[TEXELS] = {1.0f};
#endif
        /* Breadth first: every read of a level is issued before the next level needs them, so
         * the reads of a level (and of the VW rows) are independent and overlap in memory. */
        floatV scale;
        uintV p4_row[TEXELS];
        floatV w6[TEXELS];
        for (int k = 0; k < TEXELS; ++k) {
            load_p6(p6, p6_offset + texel[k], seen, &p4_row[k], &scale);
            w6[k] = texel_w[k] * scale;
        }
        uintV p3_row[TEXELS * VIEW_TAPS];
        floatV w4[TEXELS * VIEW_TAPS];
        for (int k = 0; k < TEXELS; ++k)
            for (int p = 0; p < VIEW_TAPS; ++p) {
                const int j = k * VIEW_TAPS + p;
                load_p4(p4, p4_row[k] + tap_index(tp, p), seen, &p3_row[j], &scale);
                w4[j] = w6[k] * tap_weight(tp, p) * scale;
            }
        uintV p2_row[ENTRIES], i2_row[ENTRIES];
        floatV w3[ENTRIES];
        for (int j = 0; j < TEXELS * VIEW_TAPS; ++j)
            for (int r = 0; r < VIEW_TAPS; ++r) {
                const int e = j * VIEW_TAPS + r;
                load_p3(p3, p3_row[j] + tap_index(tq, r), seen, &p2_row[e], &i2_row[e], &scale);
                w3[e] = w4[j] * tap_weight(tq, r) * scale;
            }
        uintV p1_row[ENTRIES * LIGHT_TAPS], i1_row[ENTRIES * LIGHT_TAPS];
        floatV s2[ENTRIES * LIGHT_TAPS];
        for (int e = 0; e < ENTRIES; ++e)
            for (int a = 0; a < LIGHT_TAPS; ++a) {
                const int j = e * LIGHT_TAPS + a;
                const uintV ia = tap_index(ta, a);
                load_p2(p2, p2_row[e] + ia, seen, &p1_row[j], &s2[j]);
                i1_row[j] = load_i2(i2, i2_row[e] + ia, seen);
            }
        /* the last level: luminance from P1, chrominance from C[I1], then colour per M entry */
        for (int e = 0; e < ENTRIES; ++e) {
            floatV y = 0.0f, c1 = 0.0f, c2 = 0.0f;
            for (int a = 0; a < LIGHT_TAPS; ++a) {
                const int j = e * LIGHT_TAPS + a;
                const floatV wa = tap_weight(ta, a);
                floatV ya = 0.0f;
                for (int b = 0; b < LIGHT_TAPS; ++b) {
                    const floatV wb = tap_weight(tb, b);
                    const uintV ib = tap_index(tb, b);
                    floatV cb, cr;
#if !LUMINANCE_HERMITE
                    ya += wb * load_p1(p1, p1_row[j] + ib, seen);
#endif
                    load_i1c(i1c, i1_row[j] + ib, seen, &cb, &cr);
                    c1 += wa * wb * cb;
                    c2 += wa * wb * cr;
                }
#if LUMINANCE_HERMITE
                ya = th.w_prev * load_p1(p1, p1_row[j] + th.i_prev, seen)
                     + th.w0 * load_p1(p1, p1_row[j] + tb.i0, seen)
                     + th.w1 * load_p1(p1, p1_row[j] + tb.i1, seen);
#endif
                y += wa * s2[j] * ya;
            }
            const rgbV c = to_rgb(y, c1, c2);
            sum.r += w3[e] * c.r;
            sum.g += w3[e] * c.g;
            sum.b += w3[e] * c.b;
        }
    }
    const floatV skipped = skipped_value(q.valid);
    sum.r = select(skipped, output_transfer(sum.r * rgb_scale), seen);
    sum.g = select(skipped, output_transfer(sum.g * rgb_scale), seen);
    sum.b = select(skipped, output_transfer(sum.b * rgb_scale), seen);
    return sum;
}

/* Every row of the batch. */
__kernel void mlvq_decode(__global const float *restrict coords, __global float *restrict rgb,
                          const uint n_rows, CODEBOOK_PARAMS)
{
    const uint first = get_global_id(0) * VW;
    if (first >= n_rows) return;
    floatV x[ROW_WIDTH];
    load_rows(coords, first, n_rows, x);
    store_at(rgb, first, n_rows, first + LANE_IDS, decode(x, CODEBOOK_ARGS));
}

/* The first pass over a batch: a work-group whose rows are all live (the whole batch, in a
 * batch with no skipped row) decodes them in place; any other answers its skipped rows (NaN
 * invalid, 0 below the horizon or where mask[row] == 0 if use_mask) and appends its live rows
 * to `live` (their indices) and `packed` (their coordinates, so the second pass reads them
 * contiguously), in row order; one atomic per such work-group claims its slots. */
__kernel __attribute__((reqd_work_group_size(GROUP_SIZE, 1, 1)))
void mlvq_decode_groups(__global const float *restrict coords, __global float *restrict rgb,
                        const uint n_rows, __global const uchar *restrict mask, const uint use_mask,
                        __global uint *restrict live, __global float *restrict packed,
                        __global uint *restrict n_live, CODEBOOK_PARAMS)
{
    __local uint slots[GROUP_SIZE];
    __local uint group_base;
    __local int group_live;
    const uint lid = get_local_id(0);
    const uint first = get_global_id(0) * VW;  /* items past the end take part with no rows */
    floatV x[ROW_WIDTH];
    load_rows(coords, first, n_rows, x);
    intV valid, visible;
    row_class(x, &valid, &visible);
#if VW == 1
    uint count = 0;
    if (first < n_rows) {
        const int on = !use_mask || mask[first];
        valid = valid || !on;
        visible = visible && on;
        count = visible != 0;
    }
#else
    uint count = 0;
#define MASK_LANE(l) if (first + 0x##l < n_rows) { \
        if (use_mask && !mask[first + 0x##l]) { valid.s##l = -1; visible.s##l = 0; } \
        count += visible.s##l != 0; }
    LANES(MASK_LANE)
#undef MASK_LANE
#endif
    slots[lid] = count;
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid == 0) {  /* exclusive prefix sum of the group's counts */
        uint total = 0;
        for (uint k = 0; k < GROUP_SIZE; ++k) {
            const uint c = slots[k];
            slots[k] = total;
            total += c;
        }
        const uint group_first = get_group_id(0) * GROUP_SIZE * VW;
        group_live = total == min(n_rows - group_first, (uint)(GROUP_SIZE * VW));
        group_base = total && !group_live ? atomic_add(n_live, total) : 0u;
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    if (group_live) {  /* uniform over the group */
        store_at(rgb, first, n_rows, first + LANE_IDS, decode(x, CODEBOOK_ARGS));
        return;
    }
    uint at = group_base + slots[lid];
    const floatV skipped = skipped_value(valid);
#if VW == 1
    if (first < n_rows) {
        if (visible) {
            live[at] = first;
            for (int k = 0; k < ROW_WIDTH; ++k) packed[(size_t)at * ROW_WIDTH + k] = x[k];
        } else {
            __global float *out = rgb + (size_t)first * 3;
            out[0] = out[1] = out[2] = skipped;
        }
    }
#else
#define PLACE_LANE(l) if (first + 0x##l < n_rows) { \
        if (visible.s##l) { \
            for (int k = 0; k < ROW_WIDTH; ++k) packed[(size_t)at * ROW_WIDTH + k] = x[k].s##l; \
            live[at++] = first + 0x##l; } else { \
            __global float *out = rgb + (size_t)(first + 0x##l) * 3; \
            out[0] = out[1] = out[2] = skipped.s##l; } }
    LANES(PLACE_LANE)
#undef PLACE_LANE
#endif
}

/* The second pass: the rows mlvq_decode_groups listed, packed[0 .. n_live), stored at rows
 * live[0 .. n_live). */
__kernel void mlvq_decode_rows(__global const float *restrict packed, __global float *restrict rgb,
                               __global const uint *restrict live, const uint n_live, CODEBOOK_PARAMS)
{
    const uint first = get_global_id(0) * VW;
    if (first >= n_live) return;
    floatV x[ROW_WIDTH];
    load_rows(packed, first, n_live, x);
    store_at(rgb, first, n_live, load_listed(live, first, n_live), decode(x, CODEBOOK_ARGS));
}

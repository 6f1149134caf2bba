/* Machine limits for the decode's memory traffic, measured in the decode's own form.
 *
 * tree_gather: the decode with its arithmetic taken out. It walks the evaluator's own resident
 * codebooks (the same buffers, the same chains of indices, through the loaders of
 * kernels/cl/layout.h, VW rows per work-item, each level's reads issued together), with the
 * texel and the grid positions drawn from a hash instead of computed from coordinates: 55 reads
 * a `standard` row over 5 dependent levels. Its rate is what memory allows the decode.
 *
 * stream: read 6 floats and write 3 per row, the decode's own input/output traffic.
 */
#include "layout.h"

inline uintV hash_u32(uintV x)
{
    x ^= x >> 16; x *= 0x7feb352dU; x ^= x >> 15; x *= 0x846ca68bU; x ^= x >> 16;
    return x;
}

/* a random sample index in [0, n) from a hash */
#define DRAW(h, n) mul_hi(h, (uint)(n))

__kernel void tree_gather(const uint n_rows, const uint n_texels, __global float *restrict out,
                          __global const p6_t *restrict p6, __global const p4_t *restrict p4,
                          __global const p3_t *restrict p3, __global const p2_t *restrict p2,
                          __global const p1_t *restrict p1, __global const i2_t *restrict i2,
                          __global const i1c_t *restrict i1c)
{
    const uint first = get_global_id(0) * VW;
    if (first >= n_rows) return;
    const uintV row = first + LANE_IDS;
    const intV m = row < n_rows;
    const uintV h = hash_u32(row);
    const uintV phi0 = DRAW(hash_u32(h + 1u), N_PHI);
    const uintV phi[2] = {phi0, select(phi0 + 1u, (uintV)(0u), phi0 + 1u == N_PHI)};
    const uintV theta = DRAW(hash_u32(h + 2u), N_THETA - 1);
    const uintV alpha = DRAW(hash_u32(h + 3u), N_ALPHA - 1);
    const uintV beta = DRAW(hash_u32(h + 4u), N_BETA - 1);
    floatV acc = 0.0f, s;

    uintV p4_row, p3_row[2], p2_row[4], i2_row[4], p1_row[8], i1_row[8];
    load_p6(p6, DRAW(h, n_texels), m, &p4_row, &s);
    acc += s;
    for (int p = 0; p < 2; ++p) {
        load_p4(p4, p4_row + phi[p], m, &p3_row[p], &s);
        acc += s;
    }
    for (int k = 0; k < 4; ++k) {
        load_p3(p3, p3_row[k >> 1] + theta + (k & 1), m, &p2_row[k], &i2_row[k], &s);
        acc += s;
    }
    for (int k = 0; k < 8; ++k) {
        load_p2(p2, p2_row[k >> 1] + alpha + (k & 1), m, &p1_row[k], &s);
        i1_row[k] = load_i2(i2, i2_row[k >> 1] + alpha + (k & 1), m);
        acc += s;
    }
    for (int k = 0; k < 16; ++k) {
        floatV c1, c2;
        acc += load_p1(p1, p1_row[k >> 1] + beta + (k & 1), m);
        load_i1c(i1c, i1_row[k >> 1] + beta + (k & 1), m, &c1, &c2);
        acc += c1 + c2;
    }
#if VW == 1
    out[first] = acc;
#else
#define STORE_LANE(l) if (first + 0x##l < n_rows) out[first + 0x##l] = acc.s##l;
    LANES(STORE_LANE)
#endif
}

__kernel void stream(__global const float *restrict coords, const uint n_rows,
                     __global float *restrict out)
{
    const uint row = get_global_id(0);
    if (row >= n_rows) return;
    __global const float *x = coords + (size_t)row * 6;
    __global float *o = out + (size_t)row * 3;
    o[0] = x[0] + x[1]; o[1] = x[2] + x[3]; o[2] = x[4] + x[5];
}

/* Machine limits for the decode's memory traffic, measured in the decode's own form (VW rows
 * per work-item, the gathers of kernels/cl/simd.h).
 *
 * tree_gather: per row the same tree of dependent reads as a `standard` decode in the device
 * layout (1 P6 -> 2 P4 -> 4 P3 -> 8 P2 + 8 I2 -> 16 P1 + 16 I1C: 55 reads over 5 dependent
 * levels, sample pairs adjacent as in a codebook row, each level's reads issued together as the
 * decode issues them) into a random table of the codebooks' size, with no arithmetic but address
 * hashing: what memory allows the decode.
 *
 * stream: read 6 floats and write 3 per row, the decode's own input/output traffic.
 */
#include "simd.h"

inline uintV hash_u32(uintV x)
{
    x ^= x >> 16; x *= 0x7feb352dU; x ^= x >> 15; x *= 0x846ca68bU; x ^= x >> 16;
    return x;
}

/* a random word r to a place in [0, last) and its neighbour k after it */
#define AT(r, k) (mul_hi((r), last) + (k))

__kernel void tree_gather(__global const uint *restrict table, const uint last,
                          const uint n_rows, __global float *restrict out)
{
    const uint first = get_global_id(0) * VW;
    if (first >= n_rows) return;
    const uintV row = first + LANE_IDS;
    const intV m = row < n_rows;
    /* breadth first, as the decode: each level's reads are issued together */
    const uintV e6 = gather_u(table, AT(hash_u32(row), 0), m);
    uintV e4[2], e3[4], l[8], ch[8];
    for (uint p = 0; p < 2; ++p) e4[p] = gather_u(table, AT(e6, p), m);
    for (uint k = 0; k < 4; ++k) e3[k] = gather_u(table, AT(e4[k >> 1], k & 1), m);
    for (uint k = 0; k < 8; ++k) {
        l[k] = gather_u(table, AT(e3[k >> 1], k & 1), m);
        ch[k] = gather_u(table, AT(e3[k >> 1] ^ 0x5bd1e995U, k & 1), m);
    }
    uintV acc = 0u;
    for (uint k = 0; k < 16; ++k)
        acc += gather_u(table, AT(l[k >> 1], k & 1), m) + gather_u(table, AT(ch[k >> 1], k & 1), m);
    const floatV v = convert_floatV(acc);
#if VW == 1
    out[first] = v;
#else
#define STORE_LANE(l) if (first + 0x##l < n_rows) out[first + 0x##l] = v.s##l;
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

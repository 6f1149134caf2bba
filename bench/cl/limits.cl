/* Machine limits for the decode's memory traffic, measured in the decode's own form (VW rows
 * per work-item, the gathers of kernels/cl/simd.h).
 *
 * tree_gather: per row the same tree of dependent reads as a `standard` decode in the device
 * layout (1 P6 -> 2 P4 -> 4 P3 -> 8 P2 + 8 I2 -> 16 P1 + 16 I1C: 55 reads over 5 dependent
 * levels, sample pairs adjacent as in a codebook row) into a random table of the codebooks'
 * size, with no arithmetic but address hashing: what memory allows the decode.
 *
 * stream: read 6 floats and write 3 per row, the decode's own input/output traffic.
 */
#include "simd.h"

inline uintV hash_u32(uintV x)
{
    x ^= x >> 16; x *= 0x7feb352dU; x ^= x >> 15; x *= 0x846ca68bU; x ^= x >> 16;
    return x;
}

__kernel void tree_gather(__global const uint *restrict table, const uint mask,
                          const uint n_rows, __global float *restrict out)
{
    const uint first = get_global_id(0) * VW;
    if (first >= n_rows) return;
    const uintV row = first + LANE_IDS;
    const intV m = row < n_rows;
    const uintV e6 = gather_u(table, hash_u32(row) & mask, m);
    uintV acc = 0u;
    for (uint p = 0; p < 2; ++p) {
        const uintV e4 = gather_u(table, (e6 + p) & mask, m);
        for (uint q = 0; q < 2; ++q) {
            const uintV e3 = gather_u(table, (e4 + q) & mask, m);
            for (uint a = 0; a < 2; ++a) {
                const uintV l = gather_u(table, (e3 + a) & mask, m);
                const uintV ch = gather_u(table, ((e3 ^ 0x5bd1e995U) + a) & mask, m);
                for (uint b = 0; b < 2; ++b)
                    acc += gather_u(table, (l + b) & mask, m) + gather_u(table, (ch + b) & mask, m);
            }
        }
    }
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

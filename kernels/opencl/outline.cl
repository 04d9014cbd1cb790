/* The face mask's scanline data (reference.grid_mask): even-odd crossings of each grid row with
 * the face outline, read by evaluate_grid. */
#include "common.h"

/* Even-odd scanline data of the face outlines: for outline o and row i (v = 1 - (i + 0.5) / H),
 * the u of every edge that straddles v, computed as reference's inside_polygon does, padded with
 * -inf. outline (O, B, 2); out_crossings (O, H, B), out_counts (O, H) crossings per row. */
__kernel void cross_outline(const int outlines, const int height, const int vertices,
                            __global const real *outline, __global real *out_crossings,
                            __global int *out_counts)
{
#pragma OPENCL FP_CONTRACT OFF
    const int gid = get_global_id(0);
    if (gid >= outlines * height)
        return;
    const int o = gid / height, i = gid - o * height;
    const real v = (real)1 - ((real)i + (real)0.5) / (real)height;
    __global const real *poly = outline + (size_t)o * vertices * 2;
    __global real *out = out_crossings + (size_t)gid * vertices;
    int n = 0;
    for (int b = 0; b < vertices; ++b) {
        const int e = b + 1 == vertices ? 0 : b + 1;
        const real x0 = poly[2 * b], y0 = poly[2 * b + 1], x1 = poly[2 * e], y1 = poly[2 * e + 1];
        if ((y0 > v) != (y1 > v))
            out[n++] = x0 + (v - y0) * (x1 - x0) / (y1 - y0);
    }
    out_counts[gid] = n;
    for (int e = n; e < vertices; ++e)
        out[e] = -INFINITY;
}

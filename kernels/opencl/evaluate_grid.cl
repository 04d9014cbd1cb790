/* Blended surfaces on an H x W grid (reference.evaluate), using separability: a pixel's
 * surface is S(i, j) = sum_c sum_ii U_c[j, ii] M_c[i, ii] with U_c = (a_c / sum a) * Bernstein_u
 * tabulated per column on the host, and M_c[i] = sum_r (b_r / sum b) * Bernstein_v(i) . P_rc
 * contracted per row by contract_rows; derivatives use the tabulated d/du (U) and d/dv (M)
 * parts, so no pixel divides by the blend's total weight.
 *
 * Build options besides common.h's: -DNCH=C (stacked channels) and -DOFF_<CHANNEL>=offset for
 * each channel asked (DEPTH, POSITION, NORMAL, MASK). */
#include "common.h"

#if defined(OFF_DEPTH) || defined(OFF_POSITION) || defined(OFF_NORMAL)
#define WANT_SURFACE
#endif
#if defined(OFF_POSITION) || defined(OFF_NORMAL)
#define DIMS 3              /* x, y, z */
#else
#define DIMS 1              /* z only */
#endif
#ifdef OFF_NORMAL
#define NDER 2              /* value and d/dv rows */
#else
#define NDER 1
#endif

/* One work-item per (face f, row i, patch column c), c fastest.
 * vrow (NSV, H) patch row of each slot, vtab (NSV, 2, NV, H) the slot's normalised weight times
 * Bernstein_v and its d/dv, nets (F, R * cols, NU, NV, 3); out_rows (F, H, cols, NDER, NU, DIMS). */
__kernel void contract_rows(const int faces, const int height, const int rows, const int cols,
                            const int nsv, __global const int *vrow, __global const float *vtab,
                            __global const float *nets, __global float *out_rows)
{
    const int gid = get_global_id(0);
    if (gid >= faces * height * cols)
        return;
    const int c = gid % cols, i = (gid / cols) % height, f = gid / (cols * height);
    float m[NDER][NU][DIMS];
    for (int e = 0; e < NDER; ++e)
        for (int ii = 0; ii < NU; ++ii)
            for (int d = 0; d < DIMS; ++d)
                m[e][ii][d] = 0.0f;
    for (int slot = 0; slot < nsv; ++slot) {
        const int r = vrow[slot * height + i];
        __global const float *p = nets + ((size_t)f * rows * cols + r * cols + c) * NC * 3;
        for (int e = 0; e < NDER; ++e)
            for (int jj = 0; jj < NV; ++jj) {
                const float b = vtab[((slot * 2 + e) * NV + jj) * height + i];
                for (int ii = 0; ii < NU; ++ii)
                    for (int d = 0; d < DIMS; ++d)
                        m[e][ii][d] += b * p[(ii * NV + jj) * 3 + 3 - DIMS + d];
            }
    }
    __global float *out = out_rows + (size_t)gid * NDER * NU * DIMS;
    for (int e = 0; e < NDER; ++e)
        for (int ii = 0; ii < NU; ++ii)
            for (int d = 0; d < DIMS; ++d)
                out[(e * NU + ii) * DIMS + d] = m[e][ii][d];
}

/* Even-odd scanline data of the face outlines: for outline o and row i (v = 1 - (i + 0.5) / H),
 * the u of every edge that straddles v, computed as reference's inside_polygon does.
 * outline (O, B, 2); out_crossings (O, H, B), out_counts (O, H). */
__kernel void outline_crossings(const int outlines, const int height, const int vertices,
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
}

/* One work-item per pixel (column j, row i, face f): write its NCH stacked channels.
 * ucol (NSU, W) patch column of each slot, utab (NSU, 2, NU, W) the slot's normalised weight
 * times Bernstein_u and its d/du, rows (F, H, cols, NDER, NU, DIMS) from contract_rows;
 * crossings (O, H, B) and counts (O, H) from outline_crossings, outline o = f * outline_step;
 * out (F, H, W, NCH). */
__kernel void evaluate_grid(const int faces, const int height, const int width, const int cols,
                            const int nsu, __global const int *ucol, __global const float *utab,
                            __global const float *rows, __global const real *crossings,
                            __global const int *counts, const int outline_step,
                            const int vertices, __global float *out)
{
    const int j = get_global_id(0), i = get_global_id(1), f = get_global_id(2);
    if (j >= width)
        return;
    __global float *px = out + (((size_t)f * height + i) * width + j) * NCH;
#ifdef WANT_SURFACE
    float s[DIMS], su[DIMS], sv[DIMS];
    for (int d = 0; d < DIMS; ++d)
        s[d] = su[d] = sv[d] = 0.0f;
    __global const float *row = rows + ((size_t)f * height + i) * cols * NDER * NU * DIMS;
    for (int slot = 0; slot < nsu; ++slot) {
        __global const float *m = row + ucol[slot * width + j] * NDER * NU * DIMS;
        for (int ii = 0; ii < NU; ++ii) {
            const float b = utab[(slot * 2 * NU + ii) * width + j];
            for (int d = 0; d < DIMS; ++d)
                s[d] += b * m[ii * DIMS + d];
#ifdef OFF_NORMAL
            const float db = utab[((slot * 2 + 1) * NU + ii) * width + j];
            for (int d = 0; d < DIMS; ++d) {
                su[d] += db * m[ii * DIMS + d];
                sv[d] += b * m[(NU + ii) * DIMS + d];
            }
#endif
        }
    }
#endif
#ifdef OFF_DEPTH
    px[OFF_DEPTH] = s[DIMS - 1];
#endif
#ifdef OFF_POSITION
    px[OFF_POSITION] = s[0];
    px[OFF_POSITION + 1] = s[1];
    px[OFF_POSITION + 2] = s[2];
#endif
#ifdef OFF_NORMAL
    const float3 n = cross((float3)(su[0], su[1], su[2]), (float3)(sv[0], sv[1], sv[2]));
    const float len = length(n);
    const float3 unit = len > 0.0f ? n / len : (float3)(0.0f, 0.0f, 1.0f);
    px[OFF_NORMAL] = unit.x;
    px[OFF_NORMAL + 1] = unit.y;
    px[OFF_NORMAL + 2] = unit.z;
#endif
#ifdef OFF_MASK
    const int at = f * outline_step * height + i;
    const real u = ((real)j + (real)0.5) / (real)width;
    __global const real *x = crossings + (size_t)at * vertices;
    int inside = 0;
    for (int e = 0; e < counts[at]; ++e)
        inside ^= u < x[e];
    px[OFF_MASK] = (float)inside;
#endif
}

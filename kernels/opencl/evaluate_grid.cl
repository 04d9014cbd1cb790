/* Blended surfaces on an H x W grid (reference.evaluate), using separability: a pixel's
 * surface is S(i, j) = sum_c sum_ii U_c[j, ii] M_c[i, ii] with U_c = (a_c / sum a) * Bernstein_u
 * tabulated per column on the host, and M_c[i] = sum_r (b_r / sum b) * Bernstein_v(i) . P_rc
 * contracted per row by blend_rows; derivatives use the tabulated d/du (U) and d/dv (M)
 * parts, so no pixel divides by the blend's total weight.
 *
 * Build options besides common.h's: -DNCH=C (stacked channels), -DOFF_<CHANNEL>=offset for each
 * channel asked (DEPTH, POSITION, NORMAL, MASK), -DNSU=S (u slots per column) and -DNCROSS=X
 * (edge crossings read per row). Loop bounds are compile-time constants and the body has no
 * early exit, so CPU implementations can vectorise across work-items. */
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
__kernel void blend_rows(const int faces, const int height, const int rows, const int cols,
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

/* One work-item per pixel (column j < stride, row i, face f): write its NCH stacked channels
 * if j < W. ucol (NSU, stride) patch column of each slot, utab (NSU, 2, NU, stride) the slot's
 * normalised weight times Bernstein_u and its d/du (zero past W), rows (F, H, cols, NDER, NU,
 * DIMS) from blend_rows; crossings (O, H, B) from cross_outline (the first NCROSS of each
 * row are read), outline o = f * outline_step; out (F, H, W, NCH). */
__kernel void evaluate_grid(const int height, const int width, const int stride, const int cols,
                            __global const int *ucol, __global const float *utab,
                            __global const float *rows, __global const real *crossings,
                            const int vertices, const int outline_step,
                            __global float *out)
{
    const int j = get_global_id(0), i = get_global_id(1), f = get_global_id(2);
    float value[NCH];
#ifdef WANT_SURFACE
    float s[DIMS], su[DIMS], sv[DIMS];
    for (int d = 0; d < DIMS; ++d)
        s[d] = su[d] = sv[d] = 0.0f;
    __global const float *row = rows + ((size_t)f * height + i) * cols * NDER * NU * DIMS;
    for (int slot = 0; slot < NSU; ++slot) {
        __global const float *m = row + ucol[slot * stride + j] * NDER * NU * DIMS;
        for (int ii = 0; ii < NU; ++ii) {
            const float b = utab[(slot * 2 * NU + ii) * stride + j];
            for (int d = 0; d < DIMS; ++d)
                s[d] += b * m[ii * DIMS + d];
#ifdef OFF_NORMAL
            const float db = utab[((slot * 2 + 1) * NU + ii) * stride + j];
            for (int d = 0; d < DIMS; ++d) {
                su[d] += db * m[ii * DIMS + d];
                sv[d] += b * m[(NU + ii) * DIMS + d];
            }
#endif
        }
    }
#endif
#ifdef OFF_DEPTH
    value[OFF_DEPTH] = s[DIMS - 1];
#endif
#ifdef OFF_POSITION
    value[OFF_POSITION] = s[0];
    value[OFF_POSITION + 1] = s[1];
    value[OFF_POSITION + 2] = s[2];
#endif
#ifdef OFF_NORMAL
    const float nx = su[1] * sv[2] - su[2] * sv[1];
    const float ny = su[2] * sv[0] - su[0] * sv[2];
    const float nz = su[0] * sv[1] - su[1] * sv[0];
    const float len = sqrt(nx * nx + ny * ny + nz * nz);
    const int regular = len > 0.0f;
    const float scale = regular ? 1.0f / len : 0.0f;
    value[OFF_NORMAL] = nx * scale;
    value[OFF_NORMAL + 1] = ny * scale;
    value[OFF_NORMAL + 2] = regular ? nz * scale : 1.0f;
#endif
#ifdef OFF_MASK
    const real u = ((real)j + (real)0.5) / (real)width;
    __global const real *x = crossings + ((size_t)f * outline_step * height + i) * vertices;
    int inside = 0;
    for (int e = 0; e < NCROSS; ++e)
        inside ^= u < x[e];
    value[OFF_MASK] = (float)inside;
#endif
    if (j < width) {
        __global float *px = out + (((size_t)f * height + i) * width + j) * NCH;
        for (int c = 0; c < NCH; ++c)
            px[c] = value[c];
    }
}

#ifdef KC
#define DENSE_ROWS 8 /* rows a work-item of evaluate_dense computes */
/* Depth, or depth and mask (NCH 2: depth at 0, mask at 1), as a dense product (the twin of
 * Warp's evaluate_tiles_1_*): one work-item per (group g of 4 columns, tile t of DENSE_ROWS rows,
 * face f). col4 (KC, groups) the column tables by patch column, 4 columns each (zero where a
 * patch does not cover), KC = cols * NU; rows (F, H, KC) from blend_rows (NDER = DIMS = 1);
 * crossings and outline_step as in evaluate_grid; out (F, H, W, NCH), W = 4 groups, written
 * 4 pixels at a time (vstore4, or vstore8 of interleaved depth and mask). */
__kernel void evaluate_dense(const int height, const int groups, __global const float4 *col4,
                             __global const float *rows, __global const real *crossings,
                             const int vertices, const int outline_step, __global float *out)
{
    const int g = get_global_id(0), t = get_global_id(1), f = get_global_id(2);
    if (g >= groups)
        return;
    const int i0 = t * DENSE_ROWS, width = 4 * groups;
    float4 acc[DENSE_ROWS];
    __global const float *row[DENSE_ROWS];
    for (int r = 0; r < DENSE_ROWS; ++r) {
        acc[r] = (float4)(0.0f);
        row[r] = rows + ((size_t)f * height + min(i0 + r, height - 1)) * KC;
    }
    for (int k = 0; k < KC; ++k) {
        const float4 u = col4[k * groups + g];
        for (int r = 0; r < DENSE_ROWS; ++r)
            acc[r] += row[r][k] * u;
    }
    for (int r = 0; r < DENSE_ROWS; ++r) {
        const int i = i0 + r;
        if (i >= height)
            break;
        __global float *px = out + (((size_t)f * height + i) * width + 4 * g) * NCH;
#ifdef OFF_MASK
        __global const real *x = crossings + ((size_t)f * outline_step * height + i) * vertices;
        int inside[4] = {0, 0, 0, 0};
        for (int e = 0; e < NCROSS; ++e)
            for (int l = 0; l < 4; ++l)
                inside[l] ^= ((real)(4 * g + l) + (real)0.5) / (real)width < x[e];
        const float4 d = acc[r];
        vstore8((float8)(d.x, (float)inside[0], d.y, (float)inside[1], d.z, (float)inside[2], d.w,
                         (float)inside[3]),
                0, px);
#else
        vstore4(acc[r], 0, px);
#endif
    }
}
#endif

/* Fit kernels: per-face normal equations and their solves (fit_patches), and the product of a
 * shared least-squares operator with every face's landmarks (fit_shared). */
#include "common.h"

#define NPACK (NC * (NC + 1) / 2)           /* packed lower triangle of a (NC, NC) system */
#define PACK(r, c) ((r) * ((r) + 1) / 2 + (c)) /* element (r, c), c <= r, row-major */

/* Cholesky factor L (L L^T = a) of the packed SPD matrix a, in place. */
void cholesky(real *a)
{
    for (int j = 0; j < NC; ++j) {
        real d = a[PACK(j, j)];
        for (int k = 0; k < j; ++k)
            d -= a[PACK(j, k)] * a[PACK(j, k)];
        const real ljj = sqrt(d);
        a[PACK(j, j)] = ljj;
        for (int i = j + 1; i < NC; ++i) {
            real x = a[PACK(i, j)];
            for (int k = 0; k < j; ++k)
                x -= a[PACK(i, k)] * a[PACK(j, k)];
            a[PACK(i, j)] = x / ljj;
        }
    }
}

/* Solve L L^T x = b for three right-hand sides b (NC, 3), in place. */
void cholesky_solve(const real *l, real x[NC][3])
{
    for (int i = 0; i < NC; ++i)
        for (int d = 0; d < 3; ++d) {
            real y = x[i][d];
            for (int k = 0; k < i; ++k)
                y -= l[PACK(i, k)] * x[k][d];
            x[i][d] = y / l[PACK(i, i)];
        }
    for (int i = NC - 1; i >= 0; --i)
        for (int d = 0; d < 3; ++d) {
            real y = x[i][d];
            for (int k = i + 1; k < NC; ++k)
                y -= l[PACK(k, i)] * x[k][d];
            x[i][d] = y / l[PACK(i, i)];
        }
}

#ifdef BB_FP64
typedef double sum_t;                       /* an accumulator */
#define SUM_ADD(acc, a, b) ((acc) + (a) * (b))
#define SUM_VALUE(acc) (acc)
#else
/* Without float64, sums are double-float pairs (hi + lo): error-free products and sums keep the
 * assembled system and the refinement's residual accurate to about float32 epsilon squared. */
typedef float2 sum_t;
float2 sum_add(const float2 acc, const float a, const float b)
{
#pragma OPENCL FP_CONTRACT OFF
    const float p = a * b, pe = fma(a, b, -p);
    const float s = acc.x + p, v = s - acc.x;
    const float e = (acc.x - (s - v)) + (p - v) + pe + acc.y;
    const float hi = s + e;
    return (float2)(hi, e - (hi - s));
}
#define SUM_ADD(acc, a, b) sum_add(acc, a, b)
#define SUM_VALUE(acc) ((acc).x + (acc).y)
#endif

#define COND_ITERATIONS 12  /* power and inverse iterations of the condition estimate */

/* y = L L^T x for the packed lower-triangular L. */
void factor_multiply(const real *l, const real *x, real *y)
{
    real t[NC];
    for (int i = 0; i < NC; ++i) {
        real sum = 0;
        for (int k = i; k < NC; ++k)
            sum += l[PACK(k, i)] * x[k];
        t[i] = sum;
    }
    for (int i = 0; i < NC; ++i) {
        real sum = 0;
        for (int k = 0; k <= i; ++k)
            sum += l[PACK(i, k)] * t[k];
        y[i] = sum;
    }
}

/* Solve L L^T x = b for one right-hand side, in place. */
void cholesky_solve1(const real *l, real *x)
{
    for (int i = 0; i < NC; ++i) {
        real y = x[i];
        for (int k = 0; k < i; ++k)
            y -= l[PACK(i, k)] * x[k];
        x[i] = y / l[PACK(i, i)];
    }
    for (int i = NC - 1; i >= 0; --i) {
        real y = x[i];
        for (int k = i + 1; k < NC; ++k)
            y -= l[PACK(k, i)] * x[k];
        x[i] = y / l[PACK(i, i)];
    }
}

/* Estimate of the 2-norm condition number of A = L L^T: Rayleigh quotients of COND_ITERATIONS
 * power iterations on A and on A^-1, so 0 < estimate <= cond(A). */
real condition_estimate(const real *l)
{
    real x[NC], z[NC], y[NC], w[NC];
    for (int c = 0; c < NC; ++c)
        x[c] = z[c] = (real)1 + (real)0.5 * sin((real)1.7 * c + (real)0.3);
    real largest = 0, inverse = 0;
    for (int it = 0; it < COND_ITERATIONS; ++it) {
        factor_multiply(l, x, y);
        for (int c = 0; c < NC; ++c)
            w[c] = z[c];
        cholesky_solve1(l, w);
        real xx = 0, xy = 0, yy = 0, zz = 0, zw = 0, ww = 0;
        for (int c = 0; c < NC; ++c) {
            xx += x[c] * x[c];
            xy += x[c] * y[c];
            yy += y[c] * y[c];
            zz += z[c] * z[c];
            zw += z[c] * w[c];
            ww += w[c] * w[c];
        }
        largest = xy / xx;
        inverse = zw / zz;
        const real ny = rsqrt(yy), nw = rsqrt(ww);
        for (int c = 0; c < NC; ++c) {
            x[c] = y[c] * ny;
            z[c] = w[c] * nw;
        }
    }
    return largest * inverse;
}

/* One work-item per (face f, patch k), k fastest: assemble the regularised normal equations
 * A = sum_m w_m b(s_m, t_m) b^T + n_k penalty over the landmarks inside window k and solve
 * A P = sum_m w_m b X_m by Cholesky (float32: plus one step of iterative refinement).
 * uv (F, L, 2), points (F, L, 3), weights (F, L), windows (K, 4) u0 u1 v0 v1, penalty (NPACK,)
 * ridge I + smoothness D2^T D2, scale (F, K) n_k; out_nets (F, K, NC, 3), out_cond (F, K) an
 * estimate of cond(A), out_counts (F, K) landmarks inside with weight > 0. */
__kernel void fit_patches(const int faces, const int landmarks, const int patches,
                          __global const real *uv, __global const real *points,
                          __global const real *weights, __global const real *windows,
                          __global const real *penalty, __global const real *scale,
                          __global real *out_nets, __global real *out_cond,
                          __global int *out_counts)
{
    const int gid = get_global_id(0);
    if (gid >= faces * patches)
        return;
    const int f = gid / patches, k = gid - f * patches;
    const real u0 = windows[4 * k], du = windows[4 * k + 1] - u0;
    const real v0 = windows[4 * k + 2], dv = windows[4 * k + 3] - v0;

    sum_t a[NPACK], rhs[NC][3];
    for (int e = 0; e < NPACK; ++e)
        a[e] = 0;
    for (int c = 0; c < NC; ++c)
        rhs[c][0] = rhs[c][1] = rhs[c][2] = 0;
    int count = 0;
    for (int m = 0; m < landmarks; ++m) {
        const size_t at = (size_t)f * landmarks + m;
        const real w = weights[at];
        const real s = (uv[2 * at] - u0) / du, t = (uv[2 * at + 1] - v0) / dv;
        if (w == 0 || s < 0 || s > 1 || t < 0 || t > 1)
            continue;
        count += w > 0;
        real bu[NU], bv[NV], b[NC];
        bernstein_real(DEG_U, s, bu);
        bernstein_real(DEG_V, t, bv);
        for (int i = 0; i < NU; ++i)
            for (int j = 0; j < NV; ++j)
                b[i * NV + j] = bu[i] * bv[j];
        const real x[3] = {points[3 * at], points[3 * at + 1], points[3 * at + 2]};
        for (int r = 0; r < NC; ++r) {
            const real wr = w * b[r];
            for (int d = 0; d < 3; ++d)
                rhs[r][d] = SUM_ADD(rhs[r][d], wr, x[d]);
            for (int c = 0; c <= r; ++c)
                a[PACK(r, c)] = SUM_ADD(a[PACK(r, c)], wr, b[c]);
        }
    }
    const real n = scale[gid];
    real l[NPACK], p[NC][3];
    for (int e = 0; e < NPACK; ++e) {
        a[e] = SUM_ADD(a[e], n, penalty[e]);
        l[e] = SUM_VALUE(a[e]);
    }
    out_counts[gid] = count;
    for (int c = 0; c < NC; ++c)
        for (int d = 0; d < 3; ++d)
            p[c][d] = SUM_VALUE(rhs[c][d]);
    cholesky(l);
    out_cond[gid] = condition_estimate(l);
    cholesky_solve(l, p);
#ifndef BB_FP64
    /* refinement: P += A^-1 (B - A P), the residual in double-float */
    real correction[NC][3];
    for (int r = 0; r < NC; ++r)
        for (int d = 0; d < 3; ++d) {
            sum_t residual = rhs[r][d];
            for (int c = 0; c < NC; ++c) {
                const sum_t arc = a[c <= r ? PACK(r, c) : PACK(c, r)];
                residual = SUM_ADD(residual, -arc.x, p[c][d]);
                residual = SUM_ADD(residual, -arc.y, p[c][d]);
            }
            correction[r][d] = SUM_VALUE(residual);
        }
    cholesky_solve(l, correction);
    for (int c = 0; c < NC; ++c)
        for (int d = 0; d < 3; ++d)
            p[c][d] += correction[c][d];
#endif
    for (int c = 0; c < NC; ++c)
        for (int d = 0; d < 3; ++d)
            out_nets[((size_t)gid * NC + c) * 3 + d] = p[c][d];
}

/* out_nets[f, r, d] = sum_l operator_t[l, r] points[f, l, d] for rows r of the (K * NC) shared
 * operator. operator_t (L, K * NC), points (F, L, 3), out_nets (F, K * NC, 3); one work-item per
 * (face, row), row fastest. */
__kernel void fit_shared(const int faces, const int rows, const int landmarks,
                         __global const real *operator_t, __global const real *points,
                         __global real *out_nets)
{
    const int gid = get_global_id(0);
    if (gid >= faces * rows)
        return;
    const int f = gid / rows, r = gid - f * rows;
    __global const real *x = points + (size_t)f * landmarks * 3;
    real sx = 0, sy = 0, sz = 0;
    for (int l = 0; l < landmarks; ++l) {
        const real o = operator_t[(size_t)l * rows + r];
        sx += o * x[3 * l];
        sy += o * x[3 * l + 1];
        sz += o * x[3 * l + 2];
    }
    out_nets[3 * (size_t)gid] = sx;
    out_nets[3 * (size_t)gid + 1] = sy;
    out_nets[3 * (size_t)gid + 2] = sz;
}

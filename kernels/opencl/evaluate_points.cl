/* The blended surface at scattered points (reference.evaluate_points), for landmark errors.
 * Build options besides common.h's: -DBLEND_GAUSSIAN for the truncated Gaussian weight, else
 * the smooth weight 16 s^2 (1 - s)^2. Local coordinates and blend weights are `real`, the
 * Bezier sums float. */
#include "common.h"

#define MAX_COVER 4  /* windows covering a point along one axis: overlap <= 1 gives at most 4 */

/* One factor a(s) of the blend weight; the caller keeps s inside [0, 1]. */
real blend_factor(const real s, const real sigma)
{
#ifdef BLEND_GAUSSIAN
    const real d = s - (real)0.5;
    return exp(-(d * d) / ((real)2 * sigma * sigma));
#else
    const real r = s * ((real)1 - s);
    return (real)16 * r * r;
#endif
}

/* The windows covering x along one axis: n of `patches` windows (lo, hi) at windows[4 p + at],
 * with their index and local coordinate. */
int covering(const real x, const int patches, const int stride,
                    __global const real *windows, int index[MAX_COVER], real coord[MAX_COVER])
{
    int n = 0;
    for (int p = 0; p < patches && n < MAX_COVER; ++p) {
        const real lo = windows[4 * p * stride], hi = windows[4 * p * stride + 1];
        const real s = (x - lo) / (hi - lo);
        if (s >= 0 && s <= 1) {
            index[n] = p;
            coord[n++] = s;
        }
    }
    return n;
}

/* One work-item per (point n, face f), n fastest. uv (N, 2) shared (uv_step 0) or (F, N, 2)
 * (uv_step 1); windows (K, 4); nets (F, K, NU, NV, 3); out (F, N, 3). */
__kernel void evaluate_points(const int faces, const int count, const int uv_step,
                              const int rows, const int cols, const real sigma,
                              __global const real *uv, __global const real *windows,
                              __global const float *nets, __global float *out)
{
    const int n = get_global_id(0), f = get_global_id(1);
    if (n >= count)
        return;
    const size_t at = (size_t)f * uv_step * count + n;
    int ci[MAX_COVER], ri[MAX_COVER];
    real s[MAX_COVER], t[MAX_COVER];
    const int nu = covering(uv[2 * at], cols, 1, windows, ci, s);
    /* the v window of patch row r is in columns 2, 3 of patch r * cols */
    const int nv = covering(uv[2 * at + 1], rows, cols, windows + 2, ri, t);
    real total = 0;
    real w[MAX_COVER][MAX_COVER];
    for (int a = 0; a < nu; ++a)
        for (int b = 0; b < nv; ++b) {
            w[a][b] = blend_factor(s[a], sigma) * blend_factor(t[b], sigma);
            total += w[a][b];
        }
    float bv[MAX_COVER][NV];
    for (int b = 0; b < nv; ++b)
        bernstein_float(DEG_V, (float)t[b], bv[b]);
    float x = 0.0f, y = 0.0f, z = 0.0f;
    for (int a = 0; a < nu; ++a) {
        float bu[NU];
        bernstein_float(DEG_U, (float)s[a], bu);
        for (int b = 0; b < nv; ++b) {
            __global const float *p = nets + ((size_t)f * rows * cols + ri[b] * cols + ci[a]) * NC * 3;
            const float weight = (float)(w[a][b] / total);
            for (int i = 0; i < NU; ++i)
                for (int j = 0; j < NV; ++j) {
                    const float c = weight * bu[i] * bv[b][j];
                    x += c * p[(i * NV + j) * 3];
                    y += c * p[(i * NV + j) * 3 + 1];
                    z += c * p[(i * NV + j) * 3 + 2];
                }
        }
    }
    out[3 * ((size_t)f * count + n)] = x;
    out[3 * ((size_t)f * count + n) + 1] = y;
    out[3 * ((size_t)f * count + n) + 2] = z;
}

/* Shared definitions of the bezier-batch OpenCL kernels; bezier_batch/reference.py is the
 * specification. Build options: -DDEG_U=p -DDEG_V=q (the Bezier degrees, 1..8), and -DBB_FP64
 * where the device has cl_khr_fp64: then `real` (the fit, local coordinates, blend weights of
 * scattered points and the mask's edge crossings) is double, otherwise float. Grid evaluation
 * is float32 throughout. */
#ifndef BB_COMMON_H
#define BB_COMMON_H

#ifdef BB_FP64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real;
#else
typedef float real;
#endif

#define NU (DEG_U + 1)      /* control points along u */
#define NV (DEG_V + 1)      /* control points along v */
#define NC (NU * NV)        /* coefficients per patch and coordinate: c = i * NV + j */

/* Bernstein basis of degree n at t by de Casteljau's recurrence: b[0..n]. */
#define DEFINE_BERNSTEIN(T)                                                    \
    void bernstein_##T(const int n, const T t, T *b)                           \
    {                                                                          \
        const T s = (T)1 - t;                                                  \
        b[0] = (T)1;                                                           \
        for (int k = 1; k <= n; ++k) {                                         \
            b[k] = t * b[k - 1];                                               \
            for (int i = k - 1; i > 0; --i)                                    \
                b[i] = s * b[i] + t * b[i - 1];                                \
            b[0] = s * b[0];                                                   \
        }                                                                      \
    }

DEFINE_BERNSTEIN(float)
#ifdef BB_FP64
DEFINE_BERNSTEIN(double)
#define bernstein_real bernstein_double
#else
#define bernstein_real bernstein_float
#endif

#endif /* BB_COMMON_H */

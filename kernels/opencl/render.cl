/* The z-buffer rasteriser (bezier_batch.render.rasterise; kernels/warp_render.py is its Warp
 * twin): one work-item per (triangle, face) visits the pixel centres of its box, in three
 * passes: NEAREST keeps each pixel's largest z (atomic_max on z's bits mapped to an ordered
 * int), CLAIM lets the triangles that reach it claim the pixel (the largest triangle index
 * wins, so ties on shared edges resolve the same way every run), WEIGH has the winner write its
 * barycentric weights. Float32, the barycentrics by the reference's formulas. */

#define NEAREST 0
#define CLAIM 1
#define WEIGH 2
#define EDGE 1e-6f /* float32 barycentric tolerance: centres on a shared edge count twice */

/* z's bits as an int whose order is z's (negative floats' bits count down). */
int ordered(const float z)
{
    const int bits = as_int(z);
    return bits >= 0 ? bits : bits ^ 0x7fffffff;
}

/* points (F, V, 3): column, row (pixel units) and z of each vertex; tris (N, 3); depth (F, H, W)
 * ordered keys, filled with INT_MIN; winner (F, H, W) filled with -1; weight (F, H, W, 3). */
__kernel void rasterise_pass(const int count, const int vertices, const int height,
                             const int width, const int stage, __global const float *points,
                             __global const int *tris, __global int *depth,
                             __global int *winner, __global float *weight)
{
#pragma OPENCL FP_CONTRACT OFF
    const int n = get_global_id(0), f = get_global_id(1);
    if (n >= count)
        return;
    __global const float *face = points + (size_t)f * vertices * 3;
    const int ia = tris[3 * n], ib = tris[3 * n + 1], ic = tris[3 * n + 2];
    const float ax = face[3 * ia], ay = face[3 * ia + 1], az = face[3 * ia + 2];
    const float bx = face[3 * ib], by = face[3 * ib + 1], bz = face[3 * ib + 2];
    const float cx = face[3 * ic], cy = face[3 * ic + 1], cz = face[3 * ic + 2];
    const float e1x = bx - ax, e1y = by - ay, e2x = cx - ax, e2y = cy - ay;
    const float area = e1x * e2y - e1y * e2x;
    if (fabs(area) <= 1e-12f)
        return;
    const int x0 = max((int)ceil(fmin(fmin(ax, bx), cx)), 0);
    const int x1 = min((int)floor(fmax(fmax(ax, bx), cx)), width - 1);
    const int y0 = max((int)ceil(fmin(fmin(ay, by), cy)), 0);
    const int y1 = min((int)floor(fmax(fmax(ay, by), cy)), height - 1);
    for (int y = y0; y <= y1; ++y) {
        for (int x = x0; x <= x1; ++x) {
            const size_t pixel = ((size_t)f * height + y) * width + x;
            const float dx = (float)x - ax, dy = (float)y - ay;
            const float w1 = (dx * e2y - dy * e2x) / area;
            const float w2 = (dy * e1x - dx * e1y) / area;
            const float w0 = 1.0f - w1 - w2;
            if (stage == WEIGH) {
                if (winner[pixel] == n) {
                    weight[3 * pixel] = w0;
                    weight[3 * pixel + 1] = w1;
                    weight[3 * pixel + 2] = w2;
                }
            } else if (w0 >= -EDGE && w1 >= -EDGE && w2 >= -EDGE) {
                const int key = ordered(w0 * az + w1 * bz + w2 * cz);
                if (stage == NEAREST)
                    atomic_max(depth + pixel, key);
                else if (key == depth[pixel])
                    atomic_max(winner + pixel, n);
            }
        }
    }
}

"""Warp kernels of the z-buffer rasteriser (``bezier_batch.render.rasterise``).

One thread per (face, triangle) visits the pixel centres of its box, in three passes of
``rasterise_pass``: NEAREST keeps each pixel's largest z (``atomic_max``), CLAIM lets the
triangles that reach it claim the pixel (the largest triangle index wins, so ties on shared
edges resolve the same way every run), and WEIGH has the winner write its barycentric
weights. Float32, the barycentrics by the reference's formulas (edge tolerance ``EDGE``).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

EDGE = wp.constant(1e-6)  # float32 barycentric tolerance: centres on a shared edge count twice


@wp.func
def pixel_box(a: wp.vec3, b: wp.vec3, c: wp.vec3, width: int, height: int) -> wp.vec4i:
    """The pixel centres' columns x0..x1 and rows y0..y1 inside the triangle's bounding box."""
    x0 = wp.max(int(wp.ceil(wp.min(wp.min(a[0], b[0]), c[0]))), 0)
    x1 = wp.min(int(wp.floor(wp.max(wp.max(a[0], b[0]), c[0]))), width - 1)
    y0 = wp.max(int(wp.ceil(wp.min(wp.min(a[1], b[1]), c[1]))), 0)
    y1 = wp.min(int(wp.floor(wp.max(wp.max(a[1], b[1]), c[1]))), height - 1)
    return wp.vec4i(x0, x1, y0, y1)


@wp.func
def barycentric(a: wp.vec3, b: wp.vec3, c: wp.vec3, x: float, y: float) -> wp.vec3:
    """(w0, w1, w2) of pixel centre (x, y); w0 = 2 marks a degenerate triangle (never inside)."""
    e1x = b[0] - a[0]
    e1y = b[1] - a[1]
    e2x = c[0] - a[0]
    e2y = c[1] - a[1]
    area = e1x * e2y - e1y * e2x
    if wp.abs(area) <= 1e-12:
        return wp.vec3(2.0, -1.0, -1.0)
    dx = x - a[0]
    dy = y - a[1]
    w1 = (dx * e2y - dy * e2x) / area
    w2 = (dy * e1x - dx * e1y) / area
    return wp.vec3(1.0 - w1 - w2, w1, w2)


@wp.func
def inside(w: wp.vec3) -> bool:
    return w[0] >= -EDGE and w[1] >= -EDGE and w[2] >= -EDGE


@wp.func
def depth_at(a: wp.vec3, b: wp.vec3, c: wp.vec3, w: wp.vec3) -> float:
    """z at barycentric w: one function for both passes, so they compute the same float."""
    return w[0] * a[2] + w[1] * b[2] + w[2] * c[2]


#: the passes of ``rasterise_pass``, launched in this order
NEAREST, CLAIM, WEIGH = wp.constant(0), wp.constant(1), wp.constant(2)


@wp.kernel
def rasterise_pass(
    points: wp.array2d(dtype=wp.vec3),
    tris: wp.array(dtype=wp.vec3i),
    stage: int,
    depth: wp.array3d(dtype=float),
    winner: wp.array3d(dtype=wp.int32),
    weight: wp.array3d(dtype=wp.vec3),
):
    """One pass over the pixel centres of triangle n of face f. points (F, V): column, row
    (pixel units) and z of each vertex; tris (N,) vertex indices; depth (F, H, W) filled with
    -inf, winner (F, H, W) with -1. NEAREST: depth = the largest z at each pixel; CLAIM:
    winner = the largest triangle index whose z there is the depth; WEIGH: the winner's
    barycentric weights into weight (F, H, W)."""
    f, n = wp.tid()
    tri = tris[n]
    a = points[f, tri[0]]
    b = points[f, tri[1]]
    c = points[f, tri[2]]
    box = pixel_box(a, b, c, depth.shape[2], depth.shape[1])
    for y in range(box[2], box[3] + 1):
        for x in range(box[0], box[1] + 1):
            w = barycentric(a, b, c, float(x), float(y))
            if stage == WEIGH:
                if winner[f, y, x] == n:
                    weight[f, y, x] = w
            elif inside(w):
                z = depth_at(a, b, c, w)
                if stage == NEAREST:
                    wp.atomic_max(depth, f, y, x, z)
                elif z == depth[f, y, x]:
                    wp.atomic_max(winner, f, y, x, n)


@wp.kernel
def project(
    displacement: wp.array4d(dtype=float),
    base: wp.array(dtype=wp.vec3),
    rotation: wp.array(dtype=wp.mat33),
    scale: wp.array(dtype=float),
    shift: wp.array(dtype=wp.vec3),
    box: wp.array(dtype=wp.vec4),
    width: int,
    height: int,
    surface: wp.array2d(dtype=wp.vec3),
    points: wp.array2d(dtype=wp.vec3),
):
    """surface (F, V): the surface R (s B + D) + t at each tessellation vertex v = i * T + j,
    and points (F, V) its column, row (pixel units of a width x height grid) and z.
    displacement (F, T, T, 3) D as the backend evaluates it; base (V,) B; rotation (F,) R,
    scale (F,) s and shift (F,) t of the alignment; box (F,) lo_x, lo_y, hi_x, hi_y."""
    f, v = wp.tid()
    size = displacement.shape[2]
    i = v // size
    j = v - i * size
    d = wp.vec3(displacement[f, i, j, 0], displacement[f, i, j, 1], displacement[f, i, j, 2])
    s = rotation[f] * (scale[f] * base[v] + d) + shift[f]
    surface[f, v] = s
    b = box[f]
    u = (s[0] - b[0]) / (b[2] - b[0])
    w = (s[1] - b[1]) / (b[3] - b[1])
    points[f, v] = wp.vec3(u * float(width) - 0.5, (1.0 - w) * float(height) - 0.5, s[2])


@wp.func
def difference(
    surface: wp.array2d(dtype=wp.vec3), f: int, at: int, step: int, first: bool, last: bool
):
    """The surface's difference across vertex ``at`` along a grid axis (``step`` apart):
    central inside, one-sided at the grid's borders (``render.vertex_normals``' np.gradient,
    up to a positive factor)."""
    ahead = wp.where(last, at, at + step)
    behind = wp.where(first, at, at - step)
    return surface[f, ahead] - surface[f, behind]


@wp.kernel
def vertex_normals(
    surface: wp.array2d(dtype=wp.vec3), size: int, normals: wp.array2d(dtype=wp.vec3)
):
    """normals (F, V): unit S_u x S_v at each vertex of the T x T tessellation (row i at
    v = 1 - (i + 1/2) / T) by differences, as ``render.vertex_normals``; 0 where degenerate."""
    f, v = wp.tid()
    i = v // size
    j = v - i * size
    along_columns = difference(surface, f, v, 1, j == 0, j == size - 1)
    along_rows = difference(surface, f, v, size, i == 0, i == size - 1)
    n = wp.cross(along_columns, -along_rows)
    length = wp.length(n)
    normals[f, v] = wp.where(length > 0.0, n / length, wp.vec3(0.0))


@wp.kernel
def shade(
    points: wp.array2d(dtype=wp.vec3),
    tris: wp.array(dtype=wp.vec3i),
    winner: wp.array3d(dtype=wp.int32),
    weight: wp.array3d(dtype=wp.vec3),
    inside: wp.array4d(dtype=float),
    box: wp.array(dtype=wp.vec4),
    normals: wp.array2d(dtype=wp.vec3),
    out_depth: wp.array3d(dtype=float),
    out_mask: wp.array3d(dtype=float),
    out_position: wp.array4d(dtype=float),
    out_normal: wp.array4d(dtype=float),
):
    """Each pixel's maps from its winning triangle (zeros where none covers it): depth = the
    interpolated z, position = the pixel centre's x, y and that z, normal = the interpolated
    vertex normals (``normals`` (F, V)), renormalised, mask = covered and inside the outline
    (``inside`` (F, H, W, 1), the backend's mask). Outputs of size 0 are skipped."""
    f, y, x = wp.tid()
    n = winner[f, y, x]
    z = float(0.0)  # noqa: UP018 (a dynamic variable)
    covered = n >= 0
    if covered:
        tri = tris[n]
        w = weight[f, y, x]
        z = w[0] * points[f, tri[0]][2] + w[1] * points[f, tri[1]][2] + w[2] * points[f, tri[2]][2]
    if out_depth.shape[0] > 0:
        out_depth[f, y, x] = z
    if out_mask.shape[0] > 0:
        out_mask[f, y, x] = wp.where(covered and inside[f, y, x, 0] > 0.5, 1.0, 0.0)
    if out_position.shape[0] > 0:
        b = box[f]
        u = (float(x) + 0.5) / float(winner.shape[2])
        v = 1.0 - (float(y) + 0.5) / float(winner.shape[1])
        out_position[f, y, x, 0] = wp.where(covered, b[0] + u * (b[2] - b[0]), 0.0)
        out_position[f, y, x, 1] = wp.where(covered, b[1] + v * (b[3] - b[1]), 0.0)
        out_position[f, y, x, 2] = z
    if out_normal.shape[0] > 0:
        normal = wp.vec3(0.0)
        if covered:
            tri = tris[n]
            w = weight[f, y, x]
            normal = (
                w[0] * normals[f, tri[0]] + w[1] * normals[f, tri[1]] + w[2] * normals[f, tri[2]]
            )
            length = wp.length(normal)
            normal = wp.where(length > 0.0, normal / length, wp.vec3(0.0))
        for k in range(3):
            out_normal[f, y, x, k] = normal[k]

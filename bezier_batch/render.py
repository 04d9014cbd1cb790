"""Image-aligned maps of a surface fitted over another parameter: a z-buffer rasteriser.

``FitConfig(param="bbox", base="canonical")`` fits each face as the canonical-base surface (over
MediaPipe's canonical UV, where it is most accurate) and writes its maps over the face's x-y
bounding box, like ``param="bbox"``: the surface is sampled on a T x T grid of its own
parameter, each grid quad is split into two triangles, and the triangles are projected onto
the box and rasterised at the output grid's pixel centres. A pixel takes the front-most
triangle (the largest z: the prepared frame's z points toward the viewer) and the linear
interpolation of that triangle's vertex values. With T = the output grid's larger side the
tessellation is finer than the output's pixels on the face, and a pixel's value departs from
the surface's own by about its curvature times the squared tessellation step (linear
interpolation). This module is the NumPy reference; ``kernels/warp_render.py`` and
``kernels/opencl/render.cl`` are its device twins (``Backend.rasterise``).
"""

from __future__ import annotations

import numpy as np

from .config import GridSpec

EDGE = 1e-9  # barycentric tolerance: pixel centres on a shared edge count for both triangles
SPANS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64)  # pixel-box sides rasterised as one batch


def tessellation(grid: GridSpec) -> GridSpec:
    """The T x T grid of the surface's parameter that is rasterised onto ``grid``."""
    return GridSpec(max(grid.shape))


def triangles(valid: np.ndarray) -> np.ndarray:
    """(N, 3) flat vertex indices of a (T, T) vertex grid's triangles: each quad whose four
    vertices are ``valid`` splits into (a, b, d) and (a, d, c), a = (i, j), b = (i, j + 1),
    c = (i + 1, j), d = (i + 1, j + 1)."""
    width = valid.shape[1]
    quads = valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, :-1] & valid[1:, 1:]
    i, j = np.nonzero(quads)
    a = i * width + j
    b, c = a + 1, a + width
    d = c + 1
    return np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)])


def vertex_normals(vertices: np.ndarray) -> np.ndarray:
    """(F, T, T, 3) unit normals of (F, T, T, 3) surface points on a T x T parameter grid (row
    i at v = 1 - (i + 1/2) / T, as ``GridSpec``): S_u x S_v by central differences inside
    (an O(1/T^2) approximation of the analytic normal) and one-sided ones at the grid's
    borders, needing no derivatives of the surface."""
    along_rows, along_columns = np.gradient(vertices, axis=(1, 2))
    normal = np.cross(along_columns, -along_rows)  # S_u x S_v: v grows up the rows
    length = np.linalg.norm(normal, axis=-1, keepdims=True)
    return np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)


def pixel_coordinates(points: np.ndarray, box: np.ndarray, grid: GridSpec) -> np.ndarray:
    """(N, 2) column and row coordinates on ``grid`` (pixel centres at integers) of (N, >= 2)
    prepared-frame points in the (4,) box lo_x, lo_y, hi_x, hi_y (u = (x - lo) / (hi - lo),
    v likewise; row 0 is v = 1, as ``GridSpec``)."""
    u = (points[:, 0] - box[0]) / (box[2] - box[0])
    v = (points[:, 1] - box[1]) / (box[3] - box[1])
    return np.stack([u * grid.width - 0.5, (1.0 - v) * grid.height - 0.5], axis=-1)


def rasterise(
    vertices: np.ndarray, valid: np.ndarray, box: np.ndarray, grid: GridSpec
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Front-most triangle at each pixel centre of ``grid``, for F faces.

    vertices (F, T, T, 3) prepared-frame points of a surface on a T x T parameter grid; valid
    (T, T) vertices that belong to the surface; box (F, 4) each face's lo_x, lo_y, hi_x, hi_y.
    Returns covered (F, H, W) bool, and for covered pixels the vertex indices (F, H, W, 3) into
    the flat (T * T) grid and barycentric weights (F, H, W, 3) of the pixel's point (zeros
    elsewhere): ``interpolate`` turns them into values.
    """
    faces = vertices.shape[0]
    tris = triangles(valid)
    covered = np.zeros((faces, *grid.shape), bool)
    index = np.zeros((faces, *grid.shape, 3), np.int64)
    weight = np.zeros((faces, *grid.shape, 3))
    for f in range(faces):
        flat = vertices[f].reshape(-1, 3)
        xy = pixel_coordinates(flat, box[f], grid)
        pixel, tri, bary = _candidates(xy[tris], flat[tris, 2], grid)
        if pixel.size == 0:
            continue
        depth = np.einsum("nk,nk->n", bary, flat[tris[tri], 2])
        order = np.lexsort((-depth, pixel))  # by pixel, the largest z first
        first = np.unique(pixel[order], return_index=True)[1]
        win = order[first]
        rows, cols = np.divmod(pixel[win], grid.width)
        covered[f, rows, cols] = True
        index[f, rows, cols] = tris[tri[win]]
        weight[f, rows, cols] = bary[win]
    return covered, index, weight


def interpolate(values: np.ndarray, index: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(F, H, W, A) barycentric interpolation of (F, T * T, A) vertex values by ``rasterise``'s
    (F, H, W, 3) indices and weights, a face and a corner at a time."""
    out = np.zeros(index.shape[:3] + values.shape[-1:])
    for f in range(len(values)):
        for k in range(3):
            out[f] += weight[f, ..., k, None] * values[f][index[f, ..., k]]
    return out


def _candidates(corners: np.ndarray, depth: np.ndarray, grid: GridSpec):
    """Every (pixel, triangle) pair whose pixel centre lies in the triangle: flat pixel index
    (M,), triangle (M,) and barycentric weights (M, 3), from (N, 3, 2) projected corners.
    Triangles are batched by the side of their pixel box, so each batch tests a fixed
    k x k block of pixel centres per triangle (small on a fine tessellation)."""
    lo = np.ceil(corners.min(axis=1)).astype(np.int64)
    hi = np.floor(corners.max(axis=1)).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [grid.width - 1, grid.height - 1])
    spans = (hi - lo + 1).max(axis=1)
    x0, y0 = corners[:, 0, 0], corners[:, 0, 1]
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    keep = (spans > 0) & (np.abs(area) > 1e-12) & np.isfinite(depth).all(axis=1)
    pixels, tris, barys = [], [], []
    previous = 0
    for span in (*SPANS, int(spans.max(initial=0))):
        batch = np.flatnonzero(keep & (spans > previous) & (spans <= span))
        previous = max(previous, span)
        if batch.size == 0:
            continue
        offsets = np.arange(span)
        cx = lo[batch, 0, None, None] + offsets[None, None, :]  # (n, 1, k): columns
        cy = lo[batch, 1, None, None] + offsets[None, :, None]  # (n, k, 1): rows
        dx = cx - x0[batch, None, None]
        dy = cy - y0[batch, None, None]
        inv = 1.0 / area[batch, None, None]
        w1 = (dx * e2[batch, 1, None, None] - dy * e2[batch, 0, None, None]) * inv
        w2 = (dy * e1[batch, 0, None, None] - dx * e1[batch, 1, None, None]) * inv
        w0 = 1.0 - w1 - w2
        inside = (w0 >= -EDGE) & (w1 >= -EDGE) & (w2 >= -EDGE)
        inside &= (cx <= hi[batch, 0, None, None]) & (cy <= hi[batch, 1, None, None])
        n, r, c = np.nonzero(inside)
        pixels.append((cy[n, r, 0]) * grid.width + cx[n, 0, c])
        tris.append(batch[n])
        barys.append(np.stack([w0[n, r, c], w1[n, r, c], w2[n, r, c]], axis=-1))
    if not pixels:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(pixels), np.concatenate(tris), np.concatenate(barys)

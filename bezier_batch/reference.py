"""NumPy float64 reference of the method: the executable specification (DESIGN steps 3-7).

Every backend is tested against these functions. Conventions shared by all backends:

- Patch k = r * cols + c has window ``u0, u1, v0, v1`` (``PatchLayout.windows``) and local
  coordinates s = (u - u0) / (u1 - u0), t = (v - v0) / (v1 - v0).
- Its surface is S_k(s, t) = sum_ij P[i, j] b_i^p(s) b_j^q(t), control points
  ``nets[f, k, i, j, :]`` (i along u, j along v); coefficient c = i * (q + 1) + j.
- Each patch and coordinate minimises
  sum_m w_m (S_k(s_m, t_m) - X_m)^2 + n_k (ridge |P|^2 + smoothness |D2 P|^2)
  over the landmarks inside the window, with n_k = (sum_m w_m) * window area and D2 the second
  differences of the net along u and along v. ``ridge`` > 0 keeps every system positive
  definite, so patches with few or no landmarks stay finite.
- The blended surface is S = sum_k w_k S_k / sum_k w_k with separable weights w_k = a(s) a(t):
  ``smooth`` a(s) = 16 s^2 (1 - s)^2, ``gaussian`` a(s) = exp(-(s - 1/2)^2 / (2 sigma^2)),
  both zero outside [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .config import CHANNELS, FitConfig, GridSpec
from .params import inside_polygon

FACE_CHUNK = 64  # faces per vectorised step: bounds memory at (chunk, K, L, coefficients)


@dataclass(frozen=True)
class ControlNets:
    """Fitted patches of F faces.

    ``nets`` (F, K, p+1, q+1, 3); ``counts`` (F, K) landmarks inside each window; ``cond``
    (F, K) 2-norm condition number of each regularised normal matrix; ``outline`` (F or 1, B, 2)
    the face region's polygon in (u, v), for the mask channel; ``alignment`` (F, 4, 4) the
    similarity from the canonical face onto each face when ``config.base == "canonical"``: the
    nets then hold the displacement and ``bezier_batch.surface`` composes the surface;
    ``smoothness`` (F,) each face's smoothness when ``config.smoothness`` is "auto" or "cv";
    ``box``
    (F, 4) each face's x-y box lo_x, lo_y, hi_x, hi_y (prepared frame) when the maps are
    rendered over it (``config.rendered``; ``outline`` is then the face's in the box's uv).
    """

    config: FitConfig
    nets: np.ndarray
    counts: np.ndarray
    cond: np.ndarray
    outline: np.ndarray | None = field(default=None)
    alignment: np.ndarray | None = field(default=None)
    smoothness: np.ndarray | None = field(default=None)
    box: np.ndarray | None = field(default=None)

    @property
    def faces(self) -> int:
        return self.nets.shape[0]


def bernstein(n: int, t: np.ndarray) -> np.ndarray:
    """Bernstein basis of degree n at t: (..., n + 1), b_i = C(n, i) t^i (1 - t)^(n - i)."""
    t = np.asarray(t, np.float64)[..., None]
    binomial = np.array([math.comb(n, k) for k in range(n + 1)], np.float64)
    ones = np.ones(t.shape[:-1] + (1,))
    powers = np.cumprod(np.concatenate([ones, np.repeat(t, n, -1)], -1), -1)  # t^0 .. t^n
    complements = np.cumprod(np.concatenate([ones, np.repeat(1.0 - t, n, -1)], -1), -1)
    return binomial * powers * complements[..., ::-1]


def bernstein_derivative(n: int, t: np.ndarray) -> np.ndarray:
    """d/dt of the degree-n Bernstein basis: (..., n + 1), n (b_{i-1}^{n-1} - b_i^{n-1})."""
    low = bernstein(n - 1, t)
    zero = np.zeros(low.shape[:-1] + (1,))
    return n * (np.concatenate([zero, low], -1) - np.concatenate([low, zero], -1))


def blend_factor(s: np.ndarray, config: FitConfig) -> tuple[np.ndarray, np.ndarray]:
    """One separable factor a(s) of the blend weight and da/ds, zero outside [0, 1]."""
    inside = (s >= 0.0) & (s <= 1.0)
    if config.blend == "smooth":
        value = 16.0 * s**2 * (1.0 - s) ** 2
        slope = 32.0 * s * (1.0 - s) * (1.0 - 2.0 * s)
    else:
        d = s - 0.5
        value = np.exp(-(d**2) / (2.0 * config.sigma**2))
        slope = -d / config.sigma**2 * value
    return np.where(inside, value, 0.0), np.where(inside, slope, 0.0)


def local(uv: np.ndarray, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local coordinates of (..., N, 2) points in every window: s, t of shape (..., K, N)."""
    u = uv[..., None, :, 0]
    v = uv[..., None, :, 1]
    u0, u1, v0, v1 = (windows[:, i, None] for i in range(4))
    return (u - u0) / (u1 - u0), (v - v0) / (v1 - v0)


def smoothness_matrix(p: int, q: int) -> np.ndarray:
    """(C, C) Gram matrix D2^T D2 of second differences of a (p+1, q+1) net along u and v."""

    def second_differences(n: int) -> np.ndarray:
        return np.diff(np.eye(n + 1), n=2, axis=0) if n >= 2 else np.zeros((0, n + 1))

    du = np.kron(second_differences(p), np.eye(q + 1))
    dv = np.kron(np.eye(p + 1), second_differences(q))
    return du.T @ du + dv.T @ dv


def tensor_basis(s: np.ndarray, t: np.ndarray, p: int, q: int) -> np.ndarray:
    """Tensor-product basis (..., C) at local (s, t) of shape (...); c = i * (q + 1) + j."""
    return _tensor(bernstein(p, s), bernstein(q, t))


def normal_matrices(
    uv: np.ndarray, weights: np.ndarray, config: FitConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Regularised normal equations of every patch for (..., L, 2) uv and (..., L) weights.

    Returns (A (..., K, C, C), weighted design Bw (..., K, L, C) so that A P = Bw^T X, counts
    (..., K)).
    """
    windows = config.layout.windows()
    p, q = config.degree
    s, t = local(uv, windows)
    inside = (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    basis = tensor_basis(s, t, p, q)  # (..., K, L, C)
    w = np.where(inside, weights[..., None, :], 0.0)
    weighted = basis * w[..., None]
    gram = np.swapaxes(weighted, -1, -2) @ basis
    area = (windows[:, 1] - windows[:, 0]) * (windows[:, 3] - windows[:, 2])
    n_ref = weights.sum(-1)[..., None] * area  # (..., K)
    penalty = config.ridge * np.eye(config.coefficients) + config.smoothness * smoothness_matrix(
        p, q
    )
    system = gram + n_ref[..., None, None] * penalty
    counts = np.count_nonzero(inside & (weights[..., None, :] > 0), axis=-1)
    return system, weighted, counts


def fit(
    uv: np.ndarray, points: np.ndarray, config: FitConfig, weights: np.ndarray | None = None
) -> ControlNets:
    """Fit every face's patches.

    uv: (F, L, 2) per face or (L, 2) shared by all faces; points: (F, L, 3) prepared landmarks;
    weights: (F, L) or (L,) landmark weights (1 = use, 0 = leave out), default all 1.
    """
    if config.fit != "patch":
        raise ValueError("reference.fit is the per-patch fit: bezier_batch.systems.fit couples")
    faces, count = points.shape[:2]
    if weights is None:
        weights = np.ones(uv.shape[:-1])
    p, q = config.degree
    k = config.layout.count
    if uv.ndim == 2 and weights.ndim == 1:
        system, weighted, counts = normal_matrices(uv, weights, config)
        operator = np.linalg.solve(system, np.swapaxes(weighted, -1, -2))  # (K, C, L)
        coefficients = np.einsum("kcl,fld->fkcd", operator, points)
        counts = np.broadcast_to(counts, (faces, k))
        cond = np.broadcast_to(np.linalg.cond(system), (faces, k))
    else:
        uv = np.broadcast_to(uv, (faces, count, 2))
        weights = np.broadcast_to(weights, (faces, count))
        parts = []
        for lo in range(0, faces, FACE_CHUNK):
            sl = slice(lo, lo + FACE_CHUNK)
            system, weighted, n = normal_matrices(uv[sl], weights[sl], config)
            rhs = np.swapaxes(weighted, -1, -2) @ points[sl, None]
            parts.append((np.linalg.solve(system, rhs), n, np.linalg.cond(system)))
        coefficients, counts, cond = (np.concatenate(x) for x in zip(*parts, strict=True))
    nets = coefficients.reshape(faces, k, p + 1, q + 1, 3)
    return ControlNets(config, nets, np.ascontiguousarray(counts), np.ascontiguousarray(cond))


def evaluate_points(nets: ControlNets, uv: np.ndarray, derivatives: bool = False):
    """Blended surface at (F, N, 2) or (N, 2) points in [0, 1]^2.

    Returns S (F, N, 3), and with ``derivatives`` also (S_u, S_v), each (F, N, 3).
    """
    config = nets.config
    p, q = config.degree
    windows = config.layout.windows()
    s, t = local(uv, windows)  # (F?, K, N)
    shape = (nets.faces,) + s.shape[-1:] + (3,)
    parts = 3 if derivatives else 1
    total = [np.zeros(shape) for _ in range(parts)]
    weight = [np.zeros(shape[:-1]) for _ in range(parts)]
    flat = nets.nets.reshape(nets.faces, config.layout.count, -1, 3)  # (F, K, C, 3)
    for k in range(config.layout.count):
        sk, tk = s[..., k, :], t[..., k, :]
        bu, bv = bernstein(p, sk), bernstein(q, tk)
        value = _tensor(bu, bv) @ flat[:, k]  # (F, N, 3)
        a, da = blend_factor(sk, config)
        b, db = blend_factor(tk, config)
        total[0] += (a * b)[..., None] * value
        weight[0] += a * b
        if derivatives:
            scale_u = 1.0 / (windows[k, 1] - windows[k, 0])
            scale_v = 1.0 / (windows[k, 3] - windows[k, 2])
            d_s = _tensor(bernstein_derivative(p, sk), bv) @ flat[:, k]
            d_t = _tensor(bu, bernstein_derivative(q, tk)) @ flat[:, k]
            w_u, w_v = da * b * scale_u, a * db * scale_v
            total[1] += w_u[..., None] * value + (a * b)[..., None] * d_s * scale_u
            total[2] += w_v[..., None] * value + (a * b)[..., None] * d_t * scale_v
            weight[1] += w_u
            weight[2] += w_v
    return _quotient(total, weight, derivatives)


def _tensor(bu: np.ndarray, bv: np.ndarray) -> np.ndarray:
    """(..., p+1) x (..., q+1) -> (..., C) tensor-product basis, c = i * (q + 1) + j."""
    return (bu[..., :, None] * bv[..., None, :]).reshape(bu.shape[:-1] + (-1,))


def _quotient(total, weight, derivatives: bool):
    """S = N / W and, with derivatives, S_u = (N_u - S W_u) / W (same for v)."""
    w = weight[0][..., None]
    surface = total[0] / w
    if not derivatives:
        return surface
    s_u = (total[1] - surface * weight[1][..., None]) / w
    s_v = (total[2] - surface * weight[2][..., None]) / w
    return surface, (s_u, s_v)


def unit_normals(s_u: np.ndarray, s_v: np.ndarray) -> np.ndarray:
    """Unit S_u x S_v (..., 3); (0, 0, 1) where the cross product vanishes."""
    n = np.cross(s_u, s_v)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    fallback = np.broadcast_to(np.array([0.0, 0.0, 1.0]), n.shape)
    return np.where(length > 1e-300, n / np.where(length > 0, length, 1.0), fallback)


def evaluate(nets: ControlNets, grid: GridSpec, channels: tuple[str, ...]) -> np.ndarray:
    """Blended surfaces on the grid: (F, H, W, C) float64, channels stacked in the given order.

    depth (1: z), position (3: x, y, z), normal (3: unit, from analytic derivatives), mask (1:
    1.0 inside the face outline, else 0.0). Uses separability: basis and weights factor into
    per-column (u) and per-row (v) parts.
    """
    config = nets.config
    p, q = config.degree
    windows = config.layout.windows()
    u, v = grid.axes()
    if "uncertainty" in channels:
        raise ValueError("backends do not evaluate uncertainty: use FitResult.evaluate")
    need_derivatives = "normal" in channels
    need_surface = need_derivatives or "depth" in channels or "position" in channels
    # depth alone needs z only; position and normals need all three coordinates.
    coords = slice(0, 3) if need_derivatives or "position" in channels else slice(2, 3)
    out = []
    step = max(1, FACE_CHUNK // 8)
    for lo in range(0, nets.faces, step):
        part = nets.nets[lo : lo + step, ..., coords]
        f = part.shape[0]
        shape = (f, grid.height, grid.width, part.shape[-1])
        total = [np.zeros(shape) for _ in range(3 if need_derivatives else 1)]
        weight = [np.zeros(shape[1:3]) for _ in range(3 if need_derivatives else 1)]
        for k in range(config.layout.count if need_surface else 0):
            u0, u1, v0, v1 = windows[k]
            s, t = (u - u0) / (u1 - u0), (v - v0) / (v1 - v0)
            a, da = blend_factor(s, config)
            b, db = blend_factor(t, config)
            cols, rows = np.flatnonzero(a > 0), np.flatnonzero(b > 0)
            if cols.size == 0 or rows.size == 0:
                continue
            region = np.ix_(rows, cols)
            bu, bv = bernstein(p, s[cols]), bernstein(q, t[rows])
            value = _separable(bu, part[:, k], bv)
            w = b[rows, None] * a[None, cols]
            total[0][:, rows[:, None], cols[None, :]] += w[..., None] * value
            weight[0][region] += w
            if need_derivatives:
                su, sv = 1.0 / (u1 - u0), 1.0 / (v1 - v0)
                d_s = _separable(bernstein_derivative(p, s[cols]), part[:, k], bv)
                d_t = _separable(bu, part[:, k], bernstein_derivative(q, t[rows]))
                w_u = b[rows, None] * da[None, cols] * su
                w_v = db[rows, None] * a[None, cols] * sv
                total[1][:, rows[:, None], cols[None, :]] += (
                    w_u[..., None] * value + w[..., None] * d_s * su
                )
                total[2][:, rows[:, None], cols[None, :]] += (
                    w_v[..., None] * value + w[..., None] * d_t * sv
                )
                weight[1][region] += w_u
                weight[2][region] += w_v
        if need_surface:
            result = _quotient(total, [x[None] for x in weight], need_derivatives)
            surface, (s_u, s_v) = result if need_derivatives else (result, (None, None))
        maps = {}
        for name in channels:
            if name == "depth":
                maps[name] = surface[..., -1:]
            elif name == "position":
                maps[name] = surface
            elif name == "normal":
                maps[name] = unit_normals(s_u, s_v)
            else:
                maps[name] = grid_mask(nets.outline, lo, f, grid)[..., None]
        out.append(np.concatenate([maps[name] for name in channels], axis=-1))
    return np.concatenate(out) if out else np.zeros((0, *grid.shape, channel_width(channels)))


def _separable(bu: np.ndarray, nets_k: np.ndarray, bv: np.ndarray) -> np.ndarray:
    """(W, p+1), (F, p+1, q+1, D), (H, q+1) -> (F, H, W, D): sum_ij bv[h, j] bu[w, i] P[f, i, j]."""
    return np.einsum("hj,fijd,wi->fhwd", bv, nets_k, bu, optimize=True)


def channel_width(channels: tuple[str, ...]) -> int:
    """C, the number of stacked components for ``channels``."""
    return sum(CHANNELS[name] for name in channels)


def grid_mask(outline: np.ndarray | None, lo: int, count: int, grid: GridSpec) -> np.ndarray:
    """(count, H, W) float64: 1.0 at pixel centres inside faces lo..lo+count's outlines."""
    if outline is None:
        raise ValueError("the mask channel needs the face outline: fit through bezier_batch.fit")
    u, v = grid.axes()
    polygons = outline if outline.shape[0] == 1 else outline[lo : lo + count]
    masks = np.stack([inside_polygon(u, v, poly) for poly in polygons]).astype(np.float64)
    return np.broadcast_to(masks, (count,) + grid.shape)


def landmark_errors(nets: ControlNets, uv: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(F, L) Euclidean distance |S(u_m, v_m) - X_m| at each landmark (the paper's eq. 4 terms)."""
    return np.linalg.norm(evaluate_points(nets, uv) - points, axis=-1)

"""The full surface: MediaPipe's canonical face as a base, aligned to each face, plus the fitted
displacement (``FitConfig.base = "canonical"``, the default of ``param="canonical"``). With
``param="bbox"`` the same surface's maps are rendered over each face's x-y box (``_rendered``,
``bezier_batch.render``).

Frame. Each face gets a weighted similarity ``alignment`` M (4, 4) (Umeyama, weights = the
fit's landmark weights) that maps the canonical model (cm, x right, y up, z toward the viewer)
onto the prepared landmarks: X ~ s R C + t. The nets fit the displacement in the *aligned
frame*: the face's own units (prepared landmark units, like every other map), turned into the
canonical orientation and centred on t:

    D_m = R^T (X_m - t) - s C_m                    (the fit's targets)
    S(u) = R (s B(u) + D(u)) + t                    (the surface, prepared frame)

with B(u) the canonical mesh's C1 interpolation in its UV triangles (``base_points``). So ``depth``
is the displacement along the canonical face's depth axis (pose-free: the same pixel and the
same direction on every face), ``position`` and ``normal`` are the full surface in the prepared
frame, and nets + config + alignment reproduce every channel exactly. The fit is linear and acts
on each coordinate alike, so fitting in the aligned frame gives the same surface as fitting
X - (s R C + t) in the prepared frame.

B is a reduced Hsieh-Clough-Tocher interpolant of the canonical mesh (matplotlib's
``CubicTriInterpolator``, ``kind="min_E"``: cubic on each third of each UV triangle, vertex
gradients that minimise its bending energy): it passes through the mesh's vertices (B(u_m) = C_m
up to rounding, so the canonical face's own displacement is 0) and its gradient is continuous
across triangle edges, so position = base + displacement is C1 wherever the displacement is
(a piecewise-linear base left a gradient seam along every edge). B outside the mesh (past the
face oval) is continued along rays from the oval's centre: constant along each ray, so B stays
continuous on all of [0, 1]^2 (C1 inside the oval, where the mask is). Base derivatives (for
normals) are the interpolant's analytic gradient inside the mesh, central differences at a fixed
step ``STEP`` outside it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from functools import lru_cache

import numpy as np

from . import reference, render
from .config import HOST_CHANNELS, FitConfig, GridSpec
from .params import canonical_face, inside_polygon, outline_indices
from .reference import ControlNets

STEP = 1e-4  # uv step of the base's central differences
#: the rendered channels (``nets.box``) that a backend's ``render_maps`` may keep on its device
DEVICE_RENDERED = ("depth", "mask", "position", "normal")
RENDER_FACES = 4  # faces a host rendering step holds (~100 MB a face at 512^2)


def umeyama(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None):
    """Weighted similarity M (F, 4, 4) with target ~ M source: s R source + t.

    source (L, 3); target (F, L, 3); weights (L,) or (F, L), default 1. Minimises
    sum_m w_m |target_m - (s R source_m + t)|^2 (Umeyama 1991, reflections excluded).
    """
    faces = target.shape[0]
    if weights is None or np.ndim(weights) == 1:  # shared weights: one centred source
        w = np.ones(target.shape[1]) if weights is None else np.asarray(weights, np.float64)
        w = w / w.sum()
        mu_s = w @ source  # (3,)
        src = source - mu_s
        # one pass over the targets: mu_t and the covariance sum_m w_m (t_m - mu_t) src_m^T,
        # which is sum_m w_m t_m src_m^T as sum_m w_m src_m = 0
        moments = np.tensordot(target, w[:, None] * np.c_[np.ones(len(w)), src], axes=(1, 0))
        mu_t, cov = moments[..., 0], moments[..., 1:]  # (F, 3), (F, 3, 3)
        variance = np.full(faces, w @ (src * src).sum(axis=-1))
        mu_s = np.broadcast_to(mu_s, (faces, 3))
    else:
        w = np.asarray(weights, np.float64)
        w = w / w.sum(axis=1, keepdims=True)
        mu_s = w @ source  # (F, 3)
        mu_t = (w[:, None, :] @ target)[:, 0]
        src = source[None] - mu_s[:, None]
        cov = np.swapaxes((target - mu_t[:, None]) * w[..., None], 1, 2) @ src  # (F, 3, 3)
        variance = (w * (src * src).sum(axis=-1)).sum(axis=-1)
    u, d, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    fix = np.ones((faces, 3))
    fix[:, 2] = np.where(sign == 0, 1.0, sign)
    rotation = (u * fix[:, None, :]) @ vt
    scale = (d * fix).sum(axis=1) / variance
    out = np.zeros((faces, 4, 4))
    out[:, :3, :3] = scale[:, None, None] * rotation
    out[:, :3, 3] = mu_t - scale[:, None] * (rotation @ mu_s[..., None])[..., 0]
    out[:, 3, 3] = 1.0
    return out


def decompose(alignment: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F, 4, 4) similarities -> scale (F,), rotation (F, 3, 3), translation (F, 3)."""
    linear = alignment[:, :3, :3]
    scale = np.cbrt(np.linalg.det(linear))
    return scale, linear / scale[:, None, None], alignment[:, :3, 3]


def canonical_points(count: int) -> np.ndarray:
    """The canonical model's first ``count`` vertices (count, 3), cm."""
    return canonical_face().xyz[:count]


def displacement_targets(points: np.ndarray, alignment: np.ndarray) -> np.ndarray:
    """D = R^T (X - t) - s C (F, L, 3): the fit's targets in the aligned frame."""
    scale, rotation, shift = decompose(alignment)
    local = points @ rotation  # R^T (X - t) = R^T X - R^T t
    local -= shift[:, None] @ rotation
    local -= scale[:, None, None] * canonical_points(points.shape[1])
    return local


def compose(alignment: np.ndarray, base: np.ndarray, displacement: np.ndarray) -> np.ndarray:
    """S = R (s B + D) + t (F, N, 3) from base (N, 3) and displacement (F, N, 3)."""
    scale, rotation, shift = decompose(alignment)
    aligned = scale[:, None, None] * base + displacement
    aligned = aligned @ np.swapaxes(rotation, 1, 2)  # R (s B + D)
    aligned += shift[:, None]
    return aligned


@lru_cache(maxsize=1)
def _mesh():
    """The canonical UV mesh's triangle finder, its C1 interpolants of x, y and z, vertices
    (468, 3) and the oval's ray table."""
    from matplotlib.tri import CubicTriInterpolator, Triangulation

    face = canonical_face()
    triangulation = Triangulation(face.uv[:, 0], face.uv[:, 1], face.triangles)
    finder = triangulation.get_trifinder()
    interpolants = tuple(
        CubicTriInterpolator(triangulation, face.xyz[:, i].copy(), kind="min_E", trifinder=finder)
        for i in range(3)
    )
    oval = outline_indices()
    centre = face.uv[oval].mean(axis=0)
    angle = np.arctan2(*(face.uv[oval] - centre).T[::-1])
    turns = np.sign(np.diff(np.unwrap(np.append(angle, angle[0]))))
    if not (np.all(turns > 0) or np.all(turns < 0)):
        raise AssertionError("the canonical face oval is not star-shaped about its centre")
    order = np.argsort(angle)
    return finder, interpolants, face, oval[order], centre, angle[order]


INWARD = 1e-9  # fraction of the way to the oval's centre that its crossing points are moved


def _interpolate(uv: np.ndarray, gradient: bool = False) -> np.ndarray:
    """(N, 3) values, or with ``gradient`` (N, 3, 2) d/du, d/dv, of the mesh's interpolants at
    (N, 2) uv inside the mesh (NaN outside)."""
    interpolants = _mesh()[1]
    x, y = uv[:, 0], uv[:, 1]
    if not gradient:
        return np.stack([np.ma.filled(f(x, y), np.nan) for f in interpolants], axis=-1)
    parts = [
        np.stack([np.ma.filled(g, np.nan) for g in f.gradient(x, y)], -1) for f in interpolants
    ]
    return np.stack(parts, axis=-2)


def _crossings(uv: np.ndarray) -> np.ndarray:
    """(N, 2) where the rays from the oval's centre through (N, 2) uv outside the mesh cross
    the oval, moved ``INWARD`` toward the centre so that they lie inside the mesh."""
    _, _, face, oval, centre, angles = _mesh()
    ray = uv - centre
    theta = np.arctan2(ray[:, 1], ray[:, 0])
    first = (np.searchsorted(angles, theta) - 1) % len(oval)  # edge first -> first + 1
    p0, p1 = face.uv[oval[first]], face.uv[oval[(first + 1) % len(oval)]]
    # the ray centre + r * ray meets p0 + f (p1 - p0): solve for f
    e, g = p1 - p0, p0 - centre
    cross = ray[:, 0] * e[:, 1] - ray[:, 1] * e[:, 0]
    f = np.clip((g[:, 0] * ray[:, 1] - g[:, 1] * ray[:, 0]) / cross, 0.0, 1.0)
    crossing = p0 + f[:, None] * e
    return crossing + INWARD * (centre - crossing)


def base_points(uv: np.ndarray) -> np.ndarray:
    """B(u) (..., 3): the canonical mesh's C1 interpolant at (..., 2) uv (through its
    vertices), continued past the face oval along rays from its centre."""
    flat = np.asarray(uv, np.float64).reshape(-1, 2)
    out = _interpolate(flat)
    outside = np.isnan(out).any(axis=-1)
    if outside.any():
        out[outside] = _interpolate(_crossings(flat[outside]))
    return out.reshape(np.shape(uv)[:-1] + (3,))


def base_derivatives(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B_u, B_v), each (..., 3): the interpolant's gradient inside the mesh; outside it, central
    differences of ``base_points`` at step ``STEP``."""
    flat = np.asarray(uv, np.float64).reshape(-1, 2)
    gradient = _interpolate(flat, gradient=True)  # (N, 3, 2)
    outside = np.isnan(gradient).any(axis=(-1, -2))
    if outside.any():
        rest = flat[outside]
        du, dv = np.array([STEP, 0.0]), np.array([0.0, STEP])
        gradient[outside, :, 0] = (base_points(rest + du) - base_points(rest - du)) / (2 * STEP)
        gradient[outside, :, 1] = (base_points(rest + dv) - base_points(rest - dv)) / (2 * STEP)
    shape = np.shape(uv)[:-1] + (3,)
    return gradient[..., 0].reshape(shape), gradient[..., 1].reshape(shape)


def grid_points(grid: GridSpec) -> np.ndarray:
    """(H, W, 2) uv of the grid's pixel centres."""
    u, v = grid.axes()
    return np.stack(np.broadcast_arrays(u[None, :], v[:, None]), axis=-1)


@lru_cache(maxsize=8)
def base_grid(grid: GridSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B, B_u, B_v) on the grid, each (H, W, 3), read-only; computed once per grid."""
    uv = grid_points(grid)
    arrays = (base_points(uv), *base_derivatives(uv))
    for array in arrays:
        array.setflags(write=False)
    return arrays


def align(points: np.ndarray, config: FitConfig, weights: np.ndarray | None):
    """(targets (F, L, 3), alignment (F, 4, 4) or None): what the backend fits, per base."""
    if config.base == "none":
        return points, None
    alignment = umeyama(canonical_points(points.shape[1]), points, weights)
    return displacement_targets(points, alignment), alignment


def evaluate_points(engine, nets: ControlNets, uv: np.ndarray) -> np.ndarray:
    """The full surface (F, N, 3) at (N, 2) or (F, N, 2) uv: the backend's displacement plus
    the aligned base (the backend's surface alone when there is no base)."""
    displacement = engine.evaluate_points(nets, uv)
    if nets.alignment is None:
        return displacement
    return compose(nets.alignment, base_points(uv), displacement)


def landmark_residuals(
    engine, nets: ControlNets, uv: np.ndarray, points: np.ndarray, targets: np.ndarray
) -> np.ndarray:
    """(F, L, 3) surface minus (F, L, 3) prepared ``points`` at their (L, 2) or (F, L, 2) uv;
    with a base, in the aligned frame (R^T (S - X) = D(u) + s (B(u) - C) - ``targets``, the
    same lengths without composing the surface)."""
    displacement = engine.evaluate_points(nets, uv)
    if nets.alignment is None:
        return displacement - points
    scale = decompose(nets.alignment)[0]
    offset = base_points(uv) - canonical_points(points.shape[1])  # B(u_m) - C_m, 0 at vertices
    residual = displacement - targets
    residual += scale[:, None, None] * offset
    return residual


def display_nets(nets: ControlNets) -> np.ndarray:
    """(F, K, p+1, q+1, 3) control nets to draw over the surface: as they are without a base;
    with one, each displacement control point added to the aligned base at its Greville point
    (u0 + i/p (u1 - u0), v0 + j/q (v1 - v0), clipped to [0, 1]^2)."""
    if nets.alignment is None:
        return nets.nets
    p, q = nets.config.degree
    windows = nets.config.layout.windows()
    u = windows[:, None, 0] + np.arange(p + 1) / p * (windows[:, None, 1] - windows[:, None, 0])
    v = windows[:, None, 2] + np.arange(q + 1) / q * (windows[:, None, 3] - windows[:, None, 2])
    at = np.stack(np.broadcast_arrays(u[:, :, None], v[:, None, :]), axis=-1)  # (K, p+1, q+1, 2)
    base = base_points(np.clip(at, 0.0, 1.0)).reshape(-1, 3)
    flat = nets.nets.reshape(nets.faces, -1, 3)
    return compose(nets.alignment, base, flat).reshape(nets.nets.shape)


def needs_host(nets: ControlNets, channels: tuple[str, ...]) -> bool:
    """Whether ``channels`` need ``evaluate`` (host work) rather than the backend's maps as they
    are: uncertainty, position and normal of a surface with a base (depth and mask of a
    surface with a base are the backend's: the displacement's z and the outline), and every
    channel of a rendered surface (``nets.box``)."""
    composed = nets.alignment is not None and bool({"position", "normal"} & set(channels))
    return composed or "uncertainty" in channels or nets.box is not None


def evaluate(
    engine,
    nets: ControlNets,
    grid: GridSpec,
    channels: tuple[str, ...],
    uncertainty: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """Maps (F, H, W, C) of the full surface, channels stacked as ``reference.evaluate``.

    The backend evaluates the displacement; with a base, position adds the aligned base, and
    normal comes from the derivatives of displacement (NumPy reference, host) and base.
    ``uncertainty``: (N, 2) uv -> (F, N) (``FitResult.uncertainty_points``), for that channel.
    """
    if not needs_host(nets, channels):
        return engine.evaluate(nets, grid, channels)
    if nets.box is not None:
        return _rendered(engine, nets, grid, channels, uncertainty)
    composed = nets.alignment is not None
    device = tuple(
        c for c in channels if c not in HOST_CHANNELS and (c != "normal" or not composed)
    )
    maps = dict(zip(device, _split(engine.evaluate(nets, grid, device), device), strict=True))
    if "uncertainty" in channels:
        if uncertainty is None:
            raise ValueError("the uncertainty channel needs the fit: use FitResult.evaluate")
        sigma = uncertainty(grid_points(grid).reshape(-1, 2))
        maps["uncertainty"] = sigma.reshape(nets.faces, *grid.shape, 1)
    if not composed:
        return _stack(maps, channels)
    base, base_u, base_v = base_grid(grid)
    if "position" in maps:
        maps["position"] = compose(
            nets.alignment, base.reshape(-1, 3), maps["position"].reshape(nets.faces, -1, 3)
        ).reshape(maps["position"].shape)
    if "normal" in channels:
        uv = grid_points(grid).reshape(-1, 2)
        normal = _normals(nets, uv, base_u.reshape(-1, 3), base_v.reshape(-1, 3))
        maps["normal"] = normal.reshape(nets.faces, *grid.shape, 3)
    return _stack(maps, channels)


def normal_points(nets: ControlNets, uv: np.ndarray) -> np.ndarray:
    """(F, N, 3) unit normals of the full surface (prepared frame) at (N, 2) or (F, N, 2) uv
    of a fit with a base (NumPy reference)."""
    return _normals(nets, uv, *base_derivatives(uv))


def _normals(nets: ControlNets, uv: np.ndarray, base_u, base_v) -> np.ndarray:
    """``normal_points`` from the base's derivatives (N or F, N, 3) at ``uv``: the rotated
    unit normal of s B_u + D_u and s B_v + D_v."""
    scale, rotation, _ = decompose(nets.alignment)
    _, (d_u, d_v) = reference.evaluate_points(nets, uv, derivatives=True)
    s = scale[:, None, None]
    normal = reference.unit_normals(s * base_u + d_u, s * base_v + d_v)
    return np.einsum("fij,fnj->fni", rotation, normal)


def _rendered(
    engine,
    nets: ControlNets,
    grid: GridSpec,
    channels: tuple[str, ...],
    uncertainty: Callable[[np.ndarray], np.ndarray] | None,
) -> np.ndarray:
    """``evaluate`` of a surface over the canonical UV rendered over each face's x-y box
    (``nets.box``; ``bezier_batch.render``): depth is the surface's z at the pixel's x, y,
    position the surface point there, normal and uncertainty interpolated from those at the
    tessellation's vertices (normals by ``render.vertex_normals``); mask is inside the face's
    outline and covered by the surface. Zeros where no triangle covers a pixel."""
    if device_rendered(engine, nets, channels) == channels:
        maps = engine.render_maps(nets, grid, channels)
        host = {c: engine.to_host(a).reshape(nets.faces, *grid.shape, -1) for c, a in maps.items()}
        return _stack(host, channels)
    tess = render.tessellation(grid)
    sigma = None
    if "uncertainty" in channels:
        if uncertainty is None:
            raise ValueError("the uncertainty channel needs the fit: use FitResult.evaluate")
        sigma = uncertainty(grid_points(tess).reshape(-1, 2))  # (F, T * T)
    out = None
    for lo in range(0, nets.faces, RENDER_FACES):  # a few faces at a time: bounded memory
        hi = min(lo + RENDER_FACES, nets.faces)
        part = _render_host(engine, _faces(nets, lo, hi), grid, channels, sigma, lo)
        if out is None:
            out = np.empty((nets.faces, *part.shape[1:]), part.dtype)
        out[lo:hi] = part
    return out


def _render_host(engine, nets, grid, channels, sigma, lo: int) -> np.ndarray:
    """``_rendered`` of a few faces on the host (``sigma``: every face's (F, T * T)
    uncertainty at the tessellation, these faces from row ``lo``)."""
    faces, tess = nets.faces, render.tessellation(grid)
    inner = replace(nets, outline=None, box=None)
    position = evaluate(engine, inner, tess, ("position",))
    dtype = np.result_type(position.dtype, np.float32)
    position = position.astype(np.float64)
    rasterise = getattr(engine, "rasterise", render.rasterise)  # Warp's kernels, else NumPy
    covered, index, weight = rasterise(position, tessellation_vertices(tess), nets.box, grid)
    values = [position.reshape(faces, -1, 3)]
    if "normal" in channels:
        values.append(render.vertex_normals(position).reshape(faces, -1, 3))
    if sigma is not None:
        values.append(sigma[lo : lo + faces, :, None])
    pixel = render.interpolate(np.concatenate(values, axis=-1), index, weight)
    maps = {"depth": pixel[..., 2:3], "position": pixel[..., :3]}
    if "normal" in channels:
        normal = pixel[..., 3:6]
        length = np.linalg.norm(normal, axis=-1, keepdims=True)
        maps["normal"] = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    if "uncertainty" in channels:
        maps["uncertainty"] = pixel[..., -1:]
    if "mask" in channels:
        inside = reference.grid_mask(nets.outline, 0, faces, grid) > 0
        maps["mask"] = (inside & covered)[..., None].astype(np.float64)
    return _stack({c: maps[c] for c in channels}, channels).astype(dtype, copy=False)


def _faces(nets: ControlNets, lo: int, hi: int) -> ControlNets:
    """Faces lo..hi of ``nets`` (a shared outline stays shared)."""

    def part(array):
        return None if array is None else array[lo:hi]

    outline = nets.outline
    return replace(
        nets,
        nets=nets.nets[lo:hi],
        counts=nets.counts[lo:hi],
        cond=nets.cond[lo:hi],
        outline=outline if outline is None or len(outline) == 1 else outline[lo:hi],
        alignment=part(nets.alignment),
        smoothness=part(nets.smoothness),
        box=part(nets.box),
    )


def device_rendered(engine, nets: ControlNets, channels: tuple[str, ...]) -> tuple[str, ...]:
    """``channels`` if ``engine`` renders them all on its device (``render_maps``: Warp's depth,
    mask, position and normal of rendered nets), else () (all of them are rendered on the host, so
    every channel of one evaluation comes from the same rasterisation)."""
    if nets.box is None or not hasattr(engine, "render_maps"):
        return ()
    return channels if set(channels) <= set(DEVICE_RENDERED) else ()


@lru_cache(maxsize=8)
def tessellation_vertices(tess: GridSpec) -> np.ndarray:
    """(T, T) bool: the tessellation's vertices inside the canonical face oval or next to it
    (a one-vertex band past the oval, so the rendered surface reaches the face's outline)."""
    u, v = tess.axes()
    inside = inside_polygon(u, v, canonical_face().uv[outline_indices()])
    band = inside.copy()
    band[1:] |= inside[:-1]
    band[:-1] |= inside[1:]
    band[:, 1:] |= band[:, :-1].copy()
    band[:, :-1] |= band[:, 1:].copy()
    band.setflags(write=False)
    return band


def _stack(maps: dict[str, np.ndarray], channels: tuple[str, ...]) -> np.ndarray:
    """channel -> (F, H, W, width) maps -> (F, H, W, C) in ``channels``' order, in the
    dtype of the backend's maps (float64 when the backend evaluated none)."""
    dtype = np.result_type(*(maps[c].dtype for c in channels if c not in HOST_CHANNELS), np.float32)
    if all(c in HOST_CHANNELS for c in channels):
        dtype = np.float64
    first = maps[channels[0]]
    out = np.empty((*first.shape[:-1], sum(maps[c].shape[-1] for c in channels)), dtype)
    at = 0
    for name in channels:  # each map written once, converted as it is copied
        width = maps[name].shape[-1]
        out[..., at : at + width] = maps[name]
        at += width
    return out


def _split(stacked: np.ndarray, channels: tuple[str, ...]) -> list[np.ndarray]:
    """(F, H, W, C) -> one (F, H, W, width) array per channel."""
    widths = np.cumsum([reference.channel_width((c,)) for c in channels])[:-1]
    return np.split(stacked, widths, axis=-1)

"""A face's fit as one least-squares system (NumPy float64, host): the coupled fit, smoothing
chosen by generalised cross-validation, and the surface's predictive uncertainty.

Unknowns: all control points of a face, P (K C, 3), c = k C + i (q + 1) + j. With the blended
basis phi(u) (K C,) (patch k's tensor basis times its normalised blend weight, so that
S(u) = phi(u)^T P) and the data basis psi:

- ``fit="patch"`` (the reference's per-patch fit): psi_k(u) = b_k(u) inside patch k's window,
  and only the diagonal (patch) blocks of psi^T W psi are kept: K separate systems.
- ``fit="coupled"``: psi = phi, so the blended surface itself is fitted to the landmarks, and a
  coupling penalty COUPLING * integral over each pair of overlapping windows (inside [0, 1]^2) of
  |S_k - S_j|^2 makes neighbouring patches agree: sparse patches borrow strength from their
  neighbours. One SPD system per face whose sparsity pattern (patch k couples with the patches
  whose windows meet its own) is fixed by the layout.

Both minimise sum_m w_m |psi_m^T P - X_m|^2 + n P^T R(lambda) P, with n = sum_m w_m and
R(lambda) = blockdiag(area_k (ridge I + lambda D2^T D2)) (+ COUPLING R_C), which is the
reference's per-patch penalty n_k = n area_k (ridge |P_k|^2 + lambda |D2 P_k|^2). With
``penalty="bending"`` (coupled only) lambda weighs each patch's thin-plate bending energy over
its window inside [0, 1]^2 instead (``bending_matrix``, closed form), searched over
``BENDING_LAMBDAS``, with the overlap penalty weighted ``BENDING_COUPLING``. The system
matrix A = psi^T W psi + n R gives the hat matrix's trace tr(A^-1 psi^T W phi) for GCV and the
fit's sampling variance phi(u)^T A^-1 psi^T W psi A^-1 phi(u) (per unit noise) for the
uncertainty.
"""

from __future__ import annotations

import dataclasses
import hashlib
import threading
from functools import lru_cache

import numpy as np

from . import reference
from .config import FitConfig, PatchLayout
from .reference import ControlNets

COUPLING = 0.01  # weight of the overlap-agreement penalty (tuned on held-out error, bench/)
BENDING_COUPLING = 0.3  # the same with ``penalty="bending"`` (tuned on held-out error, bench/)
LAMBDAS = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2)  # the smoothness grid of ``smoothness="auto"``
BENDING_LAMBDAS = (1e-9, 1e-8, 1e-7, 1e-6, 1e-5)  # the same for ``penalty="bending"``
FACE_CHUNK = 16  # faces per vectorised step: bounds memory at (chunk, K C, K C)


def require_fixed(config: FitConfig) -> None:
    """Raise ValueError for ``smoothness="auto"`` or ``"cv"``: a backend fits one given
    smoothness; ``bezier_batch.fit`` chooses one per face (``choose_smoothness``) and fits each
    group."""
    if isinstance(config.smoothness, str):
        raise ValueError(
            f"backends fit one smoothness; smoothness={config.smoothness!r} is chosen per face "
            "by bezier_batch.fit (bezier_batch.api.fit_nets)"
        )


def designs(uv: np.ndarray, config: FitConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(phi, psi, inside), each (..., L, K C) (inside (..., K, L) bool) at (..., L, 2) uv."""
    windows = config.layout.windows()
    p, q = config.degree
    s, t = reference.local(uv, windows)  # (..., K, L)
    inside = (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    basis = reference.tensor_basis(s, t, p, q)  # (..., K, L, C)
    blend = reference.blend_factor(s, config)[0] * reference.blend_factor(t, config)[0]
    blend = blend / blend.sum(axis=-2, keepdims=True)

    def stack(weight):  # (..., K, L) weight -> (..., L, K C)
        out = np.moveaxis(weight[..., None] * basis, -3, -2)
        return out.reshape(out.shape[:-2] + (-1,))

    phi = stack(blend)
    psi = phi if config.fit == "coupled" else stack(inside.astype(np.float64))
    return phi, psi, inside


def eigenvalues(a: np.ndarray) -> np.ndarray:
    """``np.linalg.eigvalsh`` of symmetric (..., n, n) ``a`` on one BLAS thread: its
    tridiagonal reduction gains nothing from threads at these sizes (0.12-0.16 s at n = 1,600 on
    the idle 2-core machine either way), while OpenBLAS's threads, spinning on a busy machine,
    made one take 0.2-11 s there, and the first canonical fit of a process 8-16 s (4.3 s with
    this; 1.4 s with OPENBLAS_NUM_THREADS=1, which slows the idle machine's by 1.4x)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return np.linalg.eigvalsh(a)


def lambdas(config: FitConfig) -> tuple[float, ...]:
    """The smoothness grid that ``smoothness="auto"`` searches for ``config.penalty``."""
    return BENDING_LAMBDAS if config.penalty == "bending" else LAMBDAS


@lru_cache(maxsize=32)
def _penalties(
    layout: PatchLayout, degree: tuple[int, int], kind: str = "differences"
) -> tuple[np.ndarray, ...]:
    """(ridge part, smoothness part, coupling part), each (K C, K C), per unit of n; ``kind``:
    the smoothness part's penalty (``FitConfig.penalty``)."""
    windows = layout.windows()
    p, q = degree
    area = (windows[:, 1] - windows[:, 0]) * (windows[:, 3] - windows[:, 2])
    c = (p + 1) * (q + 1)
    ridge = np.kron(np.diag(area), np.eye(c))
    if kind == "bending":
        smooth = np.zeros_like(ridge)
        for k in range(layout.count):
            sl = slice(k * c, (k + 1) * c)
            smooth[sl, sl] = bending_matrix(windows[k], degree)
    else:
        smooth = np.kron(np.diag(area), reference.smoothness_matrix(p, q))
    coupling = np.zeros_like(ridge)
    k = layout.count
    overlaps = {}  # (window, window, degree) -> _overlap_grams: patches share their 1-D windows

    def grams(first, second, degree):
        key = (*first, *second, degree)
        if key not in overlaps:
            overlaps[key] = _overlap_grams(first, second, degree)
        return overlaps[key]

    for a in range(k):
        for b in range(a + 1, k):
            gu = grams(windows[a, :2], windows[b, :2], p)
            gv = grams(windows[a, 2:], windows[b, 2:], q)
            if gu is None or gv is None:
                continue
            blocks = [[np.kron(gu[i][j], gv[i][j]) for j in range(2)] for i in range(2)]
            sa, sb = slice(a * c, (a + 1) * c), slice(b * c, (b + 1) * c)
            coupling[sa, sa] += blocks[0][0]
            coupling[sb, sb] += blocks[1][1]
            coupling[sa, sb] -= blocks[0][1]
            coupling[sb, sa] -= blocks[1][0]
    return ridge, smooth, coupling


def _overlap_grams(first: np.ndarray, second: np.ndarray, degree: int):
    """Integrals over the two 1-D windows' overlap inside [0, 1] of products of their Bernstein
    bases: [[G_aa, G_ab], [G_ba, G_bb]], each (d+1, d+1); None when they do not overlap."""
    lo, hi = max(first[0], second[0], 0.0), min(first[1], second[1], 1.0)
    if hi <= lo:
        return None
    nodes, weights = np.polynomial.legendre.leggauss(degree + 1)  # exact for degree 2d
    x = lo + (hi - lo) * (nodes + 1) / 2
    weights = weights * (hi - lo) / 2
    bases = [reference.bernstein(degree, (x - w[0]) / (w[1] - w[0])) for w in (first, second)]
    return [[(bi * weights[:, None]).T @ bj for bj in bases] for bi in bases]


def _derivative_grams(lo: float, hi: float, window, degree: int) -> list[np.ndarray]:
    """[G0, G1, G2], each (d+1, d+1): G_r = integral over [lo, hi] (in u) of the r-th
    s-derivatives of the Bernstein basis of the window [window[0], window[1]], outer products."""
    d = degree
    nodes, weights = np.polynomial.legendre.leggauss(d + 1)  # exact for degree 2d
    x = lo + (hi - lo) * (nodes + 1) / 2
    weights = weights * (hi - lo) / 2
    s = (x - window[0]) / (window[1] - window[0])
    bases = [reference.bernstein(d, s), reference.bernstein_derivative(d, s)]
    second = np.zeros_like(bases[0])
    if d >= 2:  # d (d - 1) (b_{i-2} - 2 b_{i-1} + b_i) of degree d - 2
        low = reference.bernstein(d - 2, s)
        pad = np.zeros(low.shape[:-1] + (2,))
        shifted = [np.concatenate([pad[..., : 2 - i], low, pad[..., :i]], -1) for i in range(3)]
        second = d * (d - 1) * (shifted[0] - 2 * shifted[1] + shifted[2])
    bases.append(second)
    return [(b * weights[:, None]).T @ b for b in bases]


def bending_matrix(window: np.ndarray, degree: tuple[int, int]) -> np.ndarray:
    """(C, C) M with P^T M P = the integral of S_uu^2 + 2 S_uv^2 + S_vv^2 (one coordinate) over
    the window ``u0, u1, v0, v1`` inside [0, 1]^2: the thin-plate bending energy of the patch's
    polynomial in global uv, in closed form (Gauss-Legendre, exact for these degrees)."""
    u0, u1, v0, v1 = window
    wu, wv = u1 - u0, v1 - v0
    gu = _derivative_grams(max(u0, 0.0), min(u1, 1.0), (u0, u1), degree[0])
    gv = _derivative_grams(max(v0, 0.0), min(v1, 1.0), (v0, v1), degree[1])
    return (
        np.kron(gu[2], gv[0]) / wu**4
        + 2.0 * np.kron(gu[1], gv[1]) / (wu * wv) ** 2
        + np.kron(gu[0], gv[2]) / wv**4
    )


def penalty(config: FitConfig, smoothness) -> np.ndarray:
    """R (..., K C, K C) per unit of n for scalar or (F,) smoothness."""
    ridge, smooth, coupling = _penalties(config.layout, config.degree, config.penalty)
    lam = np.asarray(smoothness, np.float64)[..., None, None]
    weight = BENDING_COUPLING if config.penalty == "bending" else COUPLING
    base = config.ridge * ridge + (weight * coupling if config.fit == "coupled" else 0.0)
    return base + lam * smooth


@dataclasses.dataclass(frozen=True)
class Normal:
    """Penalty-free normal equations of F faces: ``gram`` psi^T W psi (F or 1, K C, K C),
    ``rhs`` psi^T W X (F, K C, 3), ``n`` (F or 1,) = sum w, ``counts`` (F or 1, K) landmarks
    inside each window."""

    gram: np.ndarray
    rhs: np.ndarray
    n: np.ndarray
    counts: np.ndarray


def normal(uv: np.ndarray, points: np.ndarray, config: FitConfig, weights: np.ndarray) -> Normal:
    """``Normal`` of (F, L, 3) points at (L, 2) or (F, L, 2) uv with (L,) or (F, L) weights;
    shared uv and weights give shared (1, ...) matrices."""
    _, psi, inside = designs(uv, config)
    psi_w = np.swapaxes(psi * weights[..., None], -1, -2)  # (..., K C, L)
    gram = psi_w @ psi
    if config.fit == "patch":  # K separate systems: keep the diagonal blocks
        k, c = config.layout.count, config.coefficients
        blocks = np.kron(np.eye(k), np.ones((c, c)))
        gram = gram * blocks
    counts = np.count_nonzero(inside & (weights[..., None, :] > 0), axis=-1)
    rhs = psi_w @ points if psi_w.ndim == 3 else apply(psi_w, points)
    shared = psi_w.ndim == 2
    expand = (lambda a: a[None]) if shared else (lambda a: a)
    n = np.atleast_1d(weights.sum(axis=-1))
    return Normal(expand(gram), rhs, n, expand(counts))


def solve(system: Normal, config: FitConfig, smoothness) -> tuple[np.ndarray, np.ndarray]:
    """(A (F, K C, K C), P (F, K C, 3)) of per-face systems for scalar or (F,) smoothness."""
    a = system.gram + system.n[:, None, None] * penalty(config, smoothness)
    return a, np.linalg.solve(a, system.rhs)


def apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """matrix (M, L) applied to every face of (F, L, 3) points: (F, M, 3), as one GEMM."""
    faces, count = points.shape[:2]
    stacked = np.moveaxis(points, 0, 1).reshape(count, -1)  # (L, F 3)
    return np.moveaxis((matrix @ stacked).reshape(-1, faces, 3), 1, 0)


def _chunks(uv, points, weights):
    """(uv (f, L, 2), points (f, L, 3), weights (f, L)) slices of FACE_CHUNK faces."""
    for lo in range(0, points.shape[0], FACE_CHUNK):
        sl = slice(lo, lo + FACE_CHUNK)
        yield (
            np.broadcast_to(uv, points.shape[:2] + (2,))[sl],
            points[sl],
            np.broadcast_to(weights, points.shape[:2])[sl],
        )


def fit(
    uv: np.ndarray,
    points: np.ndarray,
    config: FitConfig,
    weights: np.ndarray | None = None,
    smoothness: np.ndarray | float | None = None,
) -> ControlNets:
    """Fit (F, L, 3) points as one system per face (``config.fit`` chooses the system): nets
    (F, K, p+1, q+1, 3); ``cond`` (F, K) is each face's system's 2-norm condition number.
    ``smoothness``: (F,) or scalar, default ``config.smoothness``."""
    weights = np.ones(uv.shape[:-1]) if weights is None else np.asarray(weights, np.float64)
    lam = np.broadcast_to(config.smoothness if smoothness is None else smoothness, points.shape[:1])
    p, q = config.degree
    shape = (points.shape[0], config.layout.count, p + 1, q + 1, 3)
    if uv.ndim == 2 and weights.ndim == 1:  # one cached operator per smoothness
        coefficients = np.empty((points.shape[0], config.layout.count * config.coefficients, 3))
        counts, cond = np.empty(shape[:2], np.int64), np.empty(shape[:2])
        for value, chosen in _groups(lam):
            shared = shared_system(uv, weights, config, value)
            coefficients[chosen] = apply(shared.operator, points[chosen])
            counts[chosen] = shared.counts
            cond[chosen] = shared_condition(uv, weights, config, value)
        return ControlNets(config, coefficients.reshape(shape), counts, cond)
    nets, counts, cond, done = [], [], [], 0
    for part_uv, part, part_w in _chunks(uv, points, weights):
        f = part.shape[0]
        system = normal(part_uv, part, config, part_w)
        values = np.unique(lam[done : done + f])
        coefficients = np.empty((f, config.layout.count * config.coefficients, 3))
        condition = np.empty(f)
        for value in values:
            chosen = lam[done : done + f] == value
            a, coefficients[chosen] = solve(_select(system, chosen), config, value)
            eig = eigenvalues(a)
            condition[chosen] = eig[..., -1] / eig[..., 0]
        nets.append(coefficients)
        counts.append(np.broadcast_to(system.counts, (f, config.layout.count)))
        cond.append(condition)
        done += f
    cond = np.repeat(np.concatenate(cond)[:, None], config.layout.count, axis=1)
    return ControlNets(config, np.concatenate(nets).reshape(shape), np.concatenate(counts), cond)


def shared_operator(
    uv: np.ndarray, weights: np.ndarray, config: FitConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fit of a shared (L, 2) parameterisation and (L,) weights as one linear map:
    (operator (K, C, L) with nets[f, k] = operator[k] @ points[f], counts (K,), cond (K,)).
    ``patch``: the reference's per-patch pseudo-inverses (zero columns outside each window);
    ``coupled``: the rows of the face's one system (every landmark informs every patch)."""
    if config.fit == "patch":
        system, weighted, counts = reference.normal_matrices(uv, weights, config)
        operator = np.linalg.solve(system, np.swapaxes(weighted, -1, -2))
        return operator, counts, np.linalg.cond(system)
    k = config.layout.count
    shared = shared_system(uv, weights, config, config.smoothness)
    cond = shared_condition(uv, weights, config, config.smoothness)
    return shared.operator.reshape(k, config.coefficients, -1), shared.counts, cond


@dataclasses.dataclass(frozen=True)
class Shared:
    """One smoothness's fit of a shared (L, 2) uv with (L,) weights: ``operator`` (K C, L)
    A^-1 psi^T W (coefficients = operator @ points), ``trace`` tr H, ``n`` sum w, ``counts``
    (K,) landmarks inside each window (A's condition number: ``shared_condition``); for
    GCV's RSS, whichever form is cheaper: ``quadratic`` (K C, K C) Q = A^-1 + n A^-1 R A^-1
    (``coupled`` with K C < L), so that with b = phi^T W y, RSS = y^T W y - b^T Q b (as A P = b
    and G = A - n R: no residuals needed), else ``residual`` (L, L) H - I = phi operator - I,
    the residuals' map, and ``residual_single``, the same in float32 (GCV's screening pass)."""

    operator: np.ndarray
    trace: float
    n: float
    counts: np.ndarray
    quadratic: np.ndarray | None
    residual: np.ndarray | None
    residual_single: np.ndarray | None


_SHARED: dict[tuple, Shared] = {}
_LOCK = threading.Lock()
SHARED_CACHE = 64  # entries of ``shared_system``'s cache (about K C L 8 bytes each)


def _cache_key(uv: np.ndarray, weights: np.ndarray, config: FitConfig, smoothness) -> tuple:
    """The key of one smoothness's shared matrices (``shared_system``, ``cv_map``)."""
    digest = hashlib.sha1(np.ascontiguousarray(uv, np.float64).tobytes())
    digest.update(np.ascontiguousarray(weights, np.float64).tobytes())
    return (dataclasses.replace(config, smoothness=float(smoothness)), uv.shape, digest.digest())


def _remember(cache: dict, key: tuple, value):
    """``value`` stored in ``cache`` under ``key``, the oldest entries dropped past
    ``SHARED_CACHE``; returns ``value``."""
    with _LOCK:  # dispatcher threads share the caches
        while len(cache) >= SHARED_CACHE:
            cache.pop(next(iter(cache)))
        cache[key] = value
    return value


_NORMAL: dict[tuple, Normal] = {}


def _shared_normal(uv: np.ndarray, weights: np.ndarray, config: FitConfig) -> Normal:
    """``normal`` of a shared (L, 2) uv with (L,) weights and no points (its gram, n and
    counts), cached: every smoothness of ``shared_system`` shares it (a K C x L x K C GEMM)."""
    key = _cache_key(uv, weights, config, 0.0)
    found = _NORMAL.get(key)
    if found is None:
        found = normal(uv, np.zeros((1, uv.shape[0], 3)), config, weights)
        found.gram.flags.writeable = False
        found = _remember(_NORMAL, key, found)
    return found


def _shared_matrix(uv, weights, config: FitConfig, smoothness):
    """(the shared ``Normal``, R, A = psi^T W psi + n R) at ``smoothness``."""
    system = _shared_normal(uv, weights, config)
    r = penalty(config, smoothness)
    return system, r, system.gram[0] + system.n[0] * r


def shared_system(uv: np.ndarray, weights: np.ndarray, config: FitConfig, smoothness) -> Shared:
    """``Shared`` of ``config.fit`` at ``smoothness``, cached per (uv, weights, config, value)."""
    key = _cache_key(uv, weights, config, smoothness)
    found = _SHARED.get(key)
    if found is not None:
        return found
    system, r, a = _shared_matrix(uv, weights, config, smoothness)
    n = system.n[0]
    phi, psi, _ = designs(uv, config)
    operator = np.linalg.solve(a, (psi * weights[:, None]).T)  # (K C, L)
    trace = float(np.einsum("lc,cl->", phi, operator))  # tr H, H = phi operator
    quadratic = residual = single = None
    if config.fit == "coupled" and phi.shape[1] < phi.shape[0]:
        inverse = np.linalg.inv(a)
        quadratic = inverse + n * (inverse @ r @ inverse)
    else:
        residual = phi @ operator - np.eye(phi.shape[0])
        single = residual.astype(np.float32)
    for array in (operator, system.counts[0], quadratic, residual, single):
        if array is not None:
            array.flags.writeable = False
    found = Shared(operator, trace, float(n), system.counts[0], quadratic, residual, single)
    return _remember(_SHARED, key, found)


_COND: dict[tuple, np.ndarray] = {}


def shared_condition(uv: np.ndarray, weights: np.ndarray, config: FitConfig, smoothness):
    """(K,) the 2-norm condition number of ``shared_system``'s A at ``smoothness`` (the face's,
    for each patch), cached apart from it: only the values a fit uses pay for the eigenvalues
    (smoothness selection builds every value's system)."""
    key = _cache_key(uv, weights, config, smoothness)
    found = _COND.get(key)
    if found is None:
        eig = eigenvalues(_shared_matrix(uv, weights, config, smoothness)[2])
        found = np.full(config.layout.count, eig[-1] / eig[0])
        found.flags.writeable = False
        found = _remember(_COND, key, found)
    return found


def _select(system: Normal, chosen: np.ndarray) -> Normal:
    """The faces ``chosen`` (F,) bool of a per-face ``Normal``."""
    return Normal(
        system.gram[chosen],
        system.rhs[chosen],
        system.n[chosen],
        system.counts[chosen],
    )


def _groups(smoothness: np.ndarray):
    """(value, faces (F,) bool) for each distinct smoothness."""
    return [(value, smoothness == value) for value in np.unique(smoothness)]


def choose_smoothness(
    uv: np.ndarray, points: np.ndarray, config: FitConfig, weights: np.ndarray | None = None
) -> np.ndarray:
    """(F,) smoothness from ``lambdas(config)`` minimising each face's score: for
    ``smoothness="auto"`` the generalised cross-validation score n RSS / (n - tr H)^2, with H
    the hat matrix phi A^-1 psi^T W of ``config.fit``; for ``"cv"`` the k-fold cross-validation
    error, sum_m w_m |y_m - S_-f(m)(u_m)|^2 with S_-f the fit without the landmarks of inner
    fold f (``CV_FOLDS`` folds of a seeded permutation, ``inner_folds``) and with the full
    fit's penalty n R (n = sum w of all landmarks: the penalty the chosen fit is made with, and
    what makes the coupled fit's fold errors exact from its hat matrix). Shared (L, 2) uv and
    (L,) weights: cached maps per value for all faces (``shared_system``, ``cv_map``);
    otherwise systems per face."""
    weights = np.ones(uv.shape[:-1]) if weights is None else np.asarray(weights, np.float64)
    if uv.ndim == 2 and weights.ndim == 1:
        return _choose_shared(uv, points, config, weights)
    out = []
    for part_uv, part, part_w in _chunks(uv, points, weights):
        if config.smoothness == "cv":
            scores = _cv_per_face(part_uv, part, config, part_w)
        else:
            scores = _gcv_per_face(part_uv, part, config, part_w)
        out.append(np.asarray(lambdas(config))[np.argmin(scores, axis=0)])
    return np.concatenate(out)


def _hats(designed, weights, system: Normal, config: FitConfig, value) -> np.ndarray:
    """(f, L, L) hat matrices H = phi A^-1 psi^T W of f faces' own systems (``system``, with
    ``designed`` = ``designs(uv, config)``) at smoothness ``value``: fitted values = H y."""
    phi, psi, _ = designed
    a = system.gram + system.n[:, None, None] * penalty(config, value)
    return phi @ np.linalg.solve(a, np.swapaxes(psi * weights[..., None], -1, -2))


def _gcv_per_face(uv, points, config, weights) -> np.ndarray:
    """(values, f) GCV scores of f faces' own systems."""
    system, designed = normal(uv, points, config, weights), designs(uv, config)
    scores = []
    for value in lambdas(config):
        hat = _hats(designed, weights, system, config, value)
        rss = (np.sum((hat @ points - points) ** 2, axis=-1) * weights).sum(axis=-1)
        scores.append(_gcv(system.n, rss, np.einsum("fll->f", hat)))
    return np.stack(scores)


CV_FOLDS, CV_SEED = 5, 1  # ``smoothness="cv"``'s inner folds (seed 0 is holdout_rmse's)


def inner_folds(count: int) -> np.ndarray:
    """(count,) inner fold of each landmark for ``smoothness="cv"``."""
    return np.random.default_rng(CV_SEED).permutation(count) % CV_FOLDS


def _cv_per_face(uv, points, config, weights) -> np.ndarray:
    """(values, f) k-fold CV errors of f faces' own systems (``coupled``: from each face's hat
    matrix, as ``cv_map``; ``patch``: each fold's systems solved)."""
    scores = np.zeros((len(lambdas(config)), points.shape[0]))
    inner = inner_folds(points.shape[1])
    if config.fit == "coupled":
        system, designed = normal(uv, points, config, weights), designs(uv, config)
        for i, value in enumerate(lambdas(config)):
            hat = _hats(designed, weights, system, config, value)
            residual = hat @ points - points  # (f, L, 3)
            for k in range(CV_FOLDS):
                held = np.flatnonzero(inner == k)
                own = np.eye(held.size) - hat[:, held][:, :, held]  # (f, h, h): I - H_ff
                error = np.linalg.solve(own, residual[:, held])  # S_-f(u) - y at f's landmarks
                scores[i] += (np.sum(error**2, axis=-1) * weights[:, held]).sum(axis=-1)
        return scores
    phi = designs(uv, config)[0]  # (f, L, K C)
    n = weights.sum(axis=-1)
    for k in range(CV_FOLDS):
        held = inner == k
        kept = normal(uv, points, config, weights * ~held)
        system = dataclasses.replace(kept, n=n)  # the full fit's penalty (``choose_smoothness``)
        for i, value in enumerate(lambdas(config)):
            predicted = phi[:, held] @ solve(system, config, value)[1]  # (f, held, 3)
            error = np.sum((predicted - points[:, held]) ** 2, axis=-1)
            scores[i] += (error * weights[:, held]).sum(axis=-1)
    return scores


@dataclasses.dataclass(frozen=True)
class CrossValidation:
    """One smoothness's k-fold CV map of a shared (L, 2) uv with (L,) weights: ``error`` (L, L),
    row m maps a face's targets y to S_-f(m)(u_m) - y_m (0 where w_m = 0), so the CV error is
    sum_m w_m |(error y)_m|^2; ``error_single`` the same in float32 (the screening pass)."""

    error: np.ndarray
    error_single: np.ndarray


_CV: dict[tuple, CrossValidation] = {}


def cv_map(uv: np.ndarray, weights: np.ndarray, config: FitConfig, smoothness) -> CrossValidation:
    """``CrossValidation`` of ``config.fit`` at ``smoothness``, cached as ``shared_system``.
    ``coupled`` (psi = phi): from the full fit's hat matrix H alone, as the errors of a fold f
    refitted with the same penalty are exactly (I - H_ff)^-1 ((H - I) y)_f (H_ff: H's rows and
    columns of f's landmarks), one small solve a fold; ``patch``: each fold's system solved."""
    key = _cache_key(uv, weights, config, smoothness)
    found = _CV.get(key)
    if found is not None:
        return found
    phi, psi, _ = designs(uv, config)
    inner = inner_folds(uv.shape[0])
    error = np.zeros((uv.shape[0], uv.shape[0]))
    if config.fit == "coupled":
        operator = shared_system(uv, weights, config, smoothness).operator
    else:
        r = weights.sum() * penalty(config, smoothness)
    for k in range(CV_FOLDS):
        held = (inner == k) & (weights > 0)
        index = np.flatnonzero(held)
        if config.fit == "coupled":
            rows = phi[held] @ operator  # (h, L): H's rows of the fold
            own = np.eye(index.size) - rows[:, index]  # I - H_ff
            rows[np.arange(index.size), index] -= 1.0  # (H - I)'s rows
            error[held] = np.linalg.solve(own, rows)
        else:
            kept = weights * (inner != k)
            system = normal(uv, np.zeros((1, uv.shape[0], 3)), config, kept)
            fold = np.linalg.solve(system.gram[0] + r, (psi * kept[:, None]).T)
            error[held] = phi[held] @ fold
            error[held, index] -= 1.0
    single = error.astype(np.float32)
    error.flags.writeable = single.flags.writeable = False
    return _remember(_CV, key, CrossValidation(error, single))


def _gcv(n, rss, trace):
    """n RSS / (n - tr H)^2, infinite where n <= tr H."""
    free = n - trace
    return np.where(free > 0, n * rss / np.maximum(free, 1e-300) ** 2, np.inf)


def _choose_shared(uv, points, config, weights) -> np.ndarray:
    """``choose_smoothness`` of (F, L, 3) points at shared (L, 2) uv with (L,) weights, all
    faces at once in chunks. GCV by the cheaper of two exact forms of each value's RSS
    (``Shared``): y^T W y - b^T Q b from one projection b = phi^T W y (one (K C)^2 GEMM per
    value), or the residuals (H - I) y (one L^2 GEMM per value: 4.8x fewer operations than the
    projection at 8 x 8 bicubic, K C = 1024 against 468 landmarks); CV by its error map (one
    L^2 GEMM per value, ``cv_map``). Residuals and CV errors are screened in float32 (half the
    float64 GEMM's time) and rescored in float64 for the faces whose two best scores are within
    ``SCREEN_MARGIN``: the choice is float64's."""
    values = lambdas(config)
    if config.smoothness == "cv":
        maps = [cv_map(uv, weights, config, value) for value in values]

        def scores_of(part, dtype):
            return _cv_scores(maps, part, weights, dtype)
    else:
        shared = [shared_system(uv, weights, config, value) for value in values]
        phi = designs(uv, config)[0]  # (L, K C)

        def scores_of(part, dtype):
            return _residual_scores(shared, part, weights, dtype)

    projected = config.smoothness != "cv" and shared[0].quadratic is not None
    out = np.empty(points.shape[0])
    step = 512
    for lo in range(0, points.shape[0], step):
        part = points[lo : lo + step]
        if projected:  # float64 only: (K C)^2 is small here
            scores = _projected_scores(shared, phi, part, weights)
        else:
            scores = scores_of(part, np.float32)
            ordered = np.sort(scores, axis=0)
            close = ordered[1] - ordered[0] <= SCREEN_MARGIN * ordered[0]
            if close.any():
                scores[:, close] = scores_of(part[close], np.float64)
        out[lo : lo + step] = np.asarray(values)[np.argmin(scores, axis=0)]
    return out


#: GCV scores of the float32 screening decide where the best two differ by more than this
#: share of the best (their RSS differs from float64's by at most 5e-7 relative on 2,000
#: synthetic faces at 8 x 8; the closest best two there differ by 3.6e-5): the rest are
#: rescored in float64
SCREEN_MARGIN = 1e-4


def _projected_scores(shared: list[Shared], phi, part, weights) -> np.ndarray:
    """(values, f) GCV scores of (f, L, 3) points from the projection b = phi^T W y."""
    count = part.shape[1]
    stacked = np.moveaxis(part, 0, 1).reshape(count, -1)  # (L, f 3)
    total = weights @ (stacked * stacked).reshape(count, -1, 3).sum(axis=-1)  # (f,)
    projected = (phi * weights[:, None]).T @ stacked  # (K C, f 3)
    scores = []
    for one in shared:
        explained = (one.quadratic @ projected) * projected
        rss = total - explained.reshape(-1, part.shape[0], 3).sum(axis=(0, 2))
        scores.append(_gcv(one.n, rss, one.trace))
    return np.stack(scores)


def _weighted_rss(matrices: list[np.ndarray], part, weights, dtype) -> np.ndarray:
    """(values, f) sum_m w_m |(M y)_m|^2 of (f, L, 3) points for each (L, L) M, in ``dtype``."""
    count = part.shape[1]
    stacked = np.moveaxis(part, 0, 1).reshape(count, -1).astype(dtype)  # (L, f 3)
    w = weights.astype(dtype)
    out = []
    for matrix in matrices:
        mapped = matrix @ stacked
        out.append(w @ (mapped * mapped).reshape(count, -1, 3).sum(axis=-1))
    return np.stack(out).astype(np.float64)


def _residual_scores(shared: list[Shared], part, weights, dtype) -> np.ndarray:
    """(values, f) GCV scores of (f, L, 3) points from their residuals (H - I) y, in ``dtype``
    (float32 or float64)."""
    single = dtype == np.float32
    matrices = [one.residual_single if single else one.residual for one in shared]
    rss = _weighted_rss(matrices, part, weights, dtype)
    return np.stack([_gcv(one.n, r, one.trace) for one, r in zip(shared, rss, strict=True)])


def _cv_scores(maps: list[CrossValidation], part, weights, dtype) -> np.ndarray:
    """(values, f) k-fold CV errors of (f, L, 3) points, in ``dtype``."""
    matrices = [m.error_single if dtype == np.float32 else m.error for m in maps]
    return _weighted_rss(matrices, part, weights, dtype)


def uncertainty(
    uv: np.ndarray,
    weights: np.ndarray,
    config: FitConfig,
    smoothness: np.ndarray,
    residuals: np.ndarray,
    query: np.ndarray,
    predictive: bool = False,
) -> np.ndarray:
    """(F, N) standard deviation sigma(u) sqrt(phi(u)^T V phi(u)) of one coordinate of the
    surface at (N, 2) or (F, N, 2) query uv, for faces fitted at (L, 2) or (F, L, 2) uv with
    (L,) or (F, L) weights, (F,) smoothness and (F, L) residuals of that coordinate.

    sigma(u)^2, the landmark noise, is local: a Gaussian kernel average (bandwidth
    ``BANDWIDTH`` in uv) of the leverage-corrected squared residuals r_m^2 / (1 - h_m), with
    ``PRIOR`` landmarks' worth of the global estimate sum w r^2 / (n - tr H) mixed in, so that
    it falls back to the global one far from landmarks. V = A^-1 psi^T W psi A^-1 is the
    estimator's sampling covariance per unit noise (the full psi^T W psi, also for ``patch``),
    not the Bayesian posterior A^-1 = V + A^-1 n R A^-1: the extra term is a prior-shaped
    allowance for the penalty's bias, largest where landmarks are sparse, while the local
    sigma(u)^2 already carries the bias where it is (its residuals include the local misfit).
    ``predictive`` adds the landmark noise: sigma(u) sqrt(1 + phi^T V phi), the spread of a new
    landmark about the surface."""
    faces = residuals.shape[0]
    out = np.empty((faces, query.shape[-2]))
    shared = uv.ndim == 2 and weights.ndim == 1
    zeros = np.zeros((faces if not shared else 1, uv.shape[-2], 3))
    if shared:
        system = normal(uv, zeros, config, weights)
    for value, chosen in _groups(np.broadcast_to(smoothness, (faces,))):
        f_uv = uv if shared else np.broadcast_to(uv, (faces,) + uv.shape[-2:])[chosen]
        f_w = weights if shared else np.broadcast_to(weights, (faces, uv.shape[-2]))[chosen]
        sub = system if shared else normal(f_uv, zeros[chosen], config, f_w)
        a = sub.gram + sub.n[:, None, None] * penalty(config, value)
        inverse = np.linalg.inv(a)  # (F or 1, K C, K C)
        phi, psi, _ = designs(f_uv, config)
        # the estimator's sampling covariance A^-1 psi^T W psi A^-1 (per unit noise), with the
        # full psi^T W psi (``patch`` keeps only its diagonal blocks in A, but neighbouring
        # patches share landmarks, so their estimates are correlated)
        gram = np.swapaxes(psi * f_w[..., None], -1, -2) @ psi
        covariance = inverse @ gram @ inverse
        leverage = f_w * np.sum((phi @ inverse) * psi, axis=-1)  # w_m phi_m A^-1 psi_m^T
        trace = leverage.sum(axis=-1)
        squared = residuals[chosen] ** 2
        overall = (squared * f_w).sum(axis=-1) / np.maximum(sub.n - trace, 1e-12)  # (F,)
        corrected = squared / np.maximum(1.0 - leverage, 0.1)
        q = query if query.ndim == 2 else query[chosen]
        noise = _local_variance(f_uv, f_w, corrected, overall, q)
        variance = np.maximum(_quadratic(covariance, q, config), 0.0) + float(predictive)
        out[chosen] = np.sqrt(noise * variance)
    return out


BANDWIDTH = 0.06  # uv width of the local noise estimate (tuned on held-out calibration)
PRIOR = 1.0  # landmarks' worth of the global noise estimate in the local one


def _local_variance(uv, weights, squared, overall, query) -> np.ndarray:
    """(F, N) kernel average of (F, L) ``squared`` at (..., L, 2) uv with (..., L) weights, at
    (..., N, 2) query, shrunk toward (F,) ``overall`` by ``PRIOR`` landmarks."""
    step = 4096
    parts = []
    for lo in range(0, query.shape[-2], step):
        part = query[..., lo : lo + step, :]
        distance = np.linalg.norm(part[..., :, None, :] - uv[..., None, :, :], axis=-1)
        kernel = np.exp(-0.5 * (distance / BANDWIDTH) ** 2) * weights[..., None, :]  # (..., n, L)
        total = np.einsum("nl,fl->fn" if kernel.ndim == 2 else "fnl,fl->fn", kernel, squared)
        mass = kernel.sum(axis=-1)
        parts.append((total + PRIOR * overall[:, None]) / (mass + PRIOR))
    return np.concatenate(parts, axis=-1)


def _quadratic(matrix: np.ndarray, query: np.ndarray, config: FitConfig) -> np.ndarray:
    """phi(u)^T M phi(u) (F or 1, N) at (N, 2) or (F, N, 2) query uv for (F or 1, K C, K C)
    ``matrix`` M, in chunks of points. phi(u) is zero off the patches whose windows hold u, so
    the points that share those patches (a few dozen groups) use M's block of their
    coefficients alone: (4 C)^2 operations a point instead of (K C)^2."""
    if query.ndim == 3:  # per-face points: each face's own groups
        rows = [
            _quadratic(matrix[min(f, len(matrix) - 1)][None], query[f], config)
            for f in range(len(query))
        ]
        return np.concatenate(rows)
    c, step = config.coefficients, 8192
    out = np.empty((matrix.shape[0], query.shape[0]))
    for lo in range(0, query.shape[0], step):
        phi, _, inside = designs(query[lo : lo + step], config)  # (n, K C), (K, n)
        keys = np.ascontiguousarray(np.packbits(inside, axis=0).T)  # (n, K / 8): the patch set
        keys = keys.view(np.dtype((np.void, keys.shape[1]))).ravel()
        _, first, group = np.unique(keys, return_index=True, return_inverse=True)
        for g, at in enumerate(first):
            points = np.flatnonzero(group.ravel() == g)
            cols = (np.flatnonzero(inside[:, at])[:, None] * c + np.arange(c)).ravel()
            block = matrix[:, cols[:, None], cols]  # (F or 1, m, m)
            part = phi[points[:, None], cols]  # (n_g, m)
            out[:, lo + points] = np.einsum("fnc,nc->fn", part @ block, part)
    return out

"""Warp kernels that fit the patches' control nets (reference.fit).

``fit_patches`` (per-face parameterisation, v3: one thread per (patch, face) over all
landmarks) and ``fit_shared`` (one parameterisation for all faces: a precomputed float64
operator applied to each face) are specialised per degree (p, q): their loops unroll and their
accumulators stay in registers. The staged per-face fit (v9, the default) runs
``mark_candidates`` / ``list_candidates`` / ``order_patches`` (each patch's candidate landmarks
for the batch), ``assemble_patches`` (float64 moments from shared-memory tiles of a block's
faces), ``solve_patches`` (float32 Cholesky, Lanczos condition estimate), ``refine_patches``
(solve plus one float64-residual refinement) and ``solve_fallback`` (float64, condition
estimates >= FLOAT32_CONDITION). Shapes: F faces, L landmarks, K patches, C = (p + 1) * (q + 1)
coefficients, c = i * (q + 1) + j.
"""

import functools
import math
from types import SimpleNamespace
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})
# the named modules of this file's module-level kernels: no adjoints either
for _module in ("bezier_batch_warp_fit_shared", "bezier_batch_warp_fit_candidates"):
    wp.set_module_options({"enable_backward": False}, module=_module)

#: condition numbers below this are estimated in float32 (relative error ~1e-7 x cond)
FLOAT32_CONDITION = 1e4
#: Lanczos steps of the staged fit's condition estimate: of A (its largest eigenvalue) and of
#: A^-1 (its smallest); on the test systems >= 0.8 of numpy's cond (power + inverse iteration
#: at 6 + 10 steps: >= 0.7)
LANCZOS_TOP, LANCZOS_LOW = 4, 6
#: faces of a thread group (a warp) of ``fit_shared32`` and the transposed ``fit_patches``,
#: whose patches run together
SHARED_GROUP = 32


def _solver(p: int, q: int, module: str) -> SimpleNamespace:
    """The float64 (C, C) and float32 packed-triangle Cholesky helpers of degree (p, q) as
    functions of ``module``: multiply, solve, condition (float64) and their *32 twins."""
    P, Q = p + 1, q + 1
    C = P * Q
    LAST = C - 1
    Coeffs = wp.types.vector(length=C, dtype=wp.float64)
    System = wp.types.matrix(shape=(C, C), dtype=wp.float64)
    Coeffs32 = wp.types.vector(length=C, dtype=float)
    Packed32 = wp.types.vector(length=C * (C + 1) // 2, dtype=float)

    @wp.func(module=module, inline=True)
    def multiply(chol: System, x: Coeffs) -> Coeffs:
        """L L^T x for the lower Cholesky factor ``chol`` (C, C)."""
        y = Coeffs()
        for i in range(C):
            acc = wp.float64(0.0)
            for k in range(i, C):
                acc += chol[k, i] * x[k]
            y[i] = acc
        z = Coeffs()
        for i in range(C):
            acc = wp.float64(0.0)
            for k in range(i):
                acc += chol[i, k] * y[k]
            z[i] = acc + chol[i, i] * y[i]
        return z

    @wp.func(module=module, inline=True)
    def solve(chol: System, inverse: Coeffs, b: Coeffs) -> Coeffs:
        """(L L^T)^-1 b for the lower Cholesky factor ``chol`` (C, C), ``inverse`` 1 / diag L."""
        y = Coeffs()
        for i in range(C):
            acc = b[i]
            for k in range(i):
                acc -= chol[i, k] * y[k]
            y[i] = acc * inverse[i]
        x = Coeffs()
        for i in range(LAST, -1, -1):
            acc = y[i]
            for k in range(i, C):
                if k > i:
                    acc -= chol[k, i] * x[k]
            x[i] = acc * inverse[i]
        return x

    @wp.func(module=module, inline=True)
    def condition(chol: System, inverse: Coeffs, iterations: int) -> wp.float64:
        """lambda_max / lambda_min of L L^T: ``iterations`` inverse and iterations / 2 + 1 power
        iterations from mixed smooth and oscillating starts (no eigenvector of an empty
        patch's system), then Rayleigh quotients: a lower bound of the condition number."""
        top = Coeffs()
        low = Coeffs()
        for i in range(P):
            for j in range(Q):
                top[i * Q + j] = wp.float64(1.5) if (i + j) % 2 == 0 else wp.float64(0.5)
                low[i * Q + j] = wp.float64(1.5) if (i + j) % 2 == 0 else wp.float64(-0.5)
        top = wp.normalize(top)
        low = wp.normalize(low)
        for _ in range(iterations // 2 + 1):
            top = wp.normalize(multiply(chol, top))
        for _ in range(iterations):
            low = wp.normalize(solve(chol, inverse, low))
        largest = wp.dot(top, multiply(chol, top))
        return largest * wp.dot(low, solve(chol, inverse, low))

    @wp.func(module=module, inline=True)
    def multiply32(tri: Packed32, x: Coeffs32) -> Coeffs32:
        """``multiply`` in float32 on the packed factor tri[i (i + 1) / 2 + k] = L[i, k]."""
        y = Coeffs32()
        for i in range(C):
            acc = float(0.0)  # noqa: UP018 (a dynamic variable)
            for k in range(i, C):
                acc += tri[k * (k + 1) // 2 + i] * x[k]
            y[i] = acc
        z = Coeffs32()
        for i in range(C):
            acc = float(0.0)  # noqa: UP018 (a dynamic variable)
            for k in range(i):
                acc += tri[i * (i + 1) // 2 + k] * y[k]
            z[i] = acc + tri[i * (i + 1) // 2 + i] * y[i]
        return z

    @wp.func(module=module, inline=True)
    def solve32(tri: Packed32, inverse: Coeffs32, b: Coeffs32) -> Coeffs32:
        """``solve`` in float32 on the packed factor ``tri``."""
        y = Coeffs32()
        for i in range(C):
            acc = b[i]
            for k in range(i):
                acc -= tri[i * (i + 1) // 2 + k] * y[k]
            y[i] = acc * inverse[i]
        x = Coeffs32()
        for i in range(LAST, -1, -1):
            acc = y[i]
            for k in range(i, C):
                if k > i:
                    acc -= tri[k * (k + 1) // 2 + i] * x[k]
            x[i] = acc * inverse[i]
        return x

    @wp.func(module=module, inline=True)
    def condition32(tri: Packed32, inverse: Coeffs32, iterations: int) -> float:
        """``condition`` in float32 on the packed factor: small enough for registers, and
        within ~1e-7 cond relative of the float64 estimate."""
        top = Coeffs32()
        low = Coeffs32()
        for i in range(P):
            for j in range(Q):
                top[i * Q + j] = 1.5 if (i + j) % 2 == 0 else 0.5
                low[i * Q + j] = 1.5 if (i + j) % 2 == 0 else -0.5
        top = wp.normalize(top)
        low = wp.normalize(low)
        for _ in range(iterations // 2 + 1):
            top = wp.normalize(multiply32(tri, top))
        for _ in range(iterations):
            low = wp.normalize(solve32(tri, inverse, low))
        return wp.dot(top, multiply32(tri, top)) * wp.dot(low, solve32(tri, inverse, low))

    def largest_ritz(apply, steps: int):
        """The largest Ritz value of ``steps`` Lanczos steps of ``apply`` (product32 or
        solve32) from a start vector, float32: the largest eigenvalue of the tridiagonal
        (alpha, beta) by bisection on Sturm counts, its lower end returned (a lower bound of
        the operator's largest eigenvalue). A step whose new direction is under 1e-5 of its
        alpha ends the recurrence (an invariant subspace: nets smaller than ``steps``)."""
        Tri = wp.types.vector(length=steps, dtype=float)

        @wp.func(module=module, inline=True)
        def ritz(tri: Packed32, inverse: Coeffs32, start: Coeffs32) -> float:
            alpha = Tri()
            beta = Tri()
            v = wp.normalize(start)
            prev = Coeffs32()
            b = float(0.0)  # noqa: UP018 (a dynamic variable)
            live = float(1.0)  # noqa: UP018 (a dynamic variable)
            for j in range(steps):
                w = apply(tri, inverse, v)
                a = wp.dot(w, v)
                w = w - a * v - b * prev
                alpha[j] = a * live
                b = wp.length(w)
                if not (b > 1e-5 * wp.abs(a)):
                    live = 0.0
                b = b * live
                beta[j] = b
                if live > 0.0:
                    prev = v
                    v = w / b
            lo = alpha[0]
            hi = alpha[0] + beta[0]
            for j in range(1, steps):
                lo = wp.max(lo, alpha[j])
                hi = wp.max(hi, alpha[j] + beta[j - 1] + beta[j])
            for _ in range(24):  # the interval halves: 24 steps reach float32's resolution
                mid = 0.5 * (lo + hi)
                d = alpha[0] - mid
                below = int(0)  # noqa: UP018 (a dynamic variable)
                if d < 0.0:
                    below += 1
                for j in range(1, steps):
                    if d == 0.0:
                        d = -1e-30
                    d = alpha[j] - mid - beta[j - 1] * beta[j - 1] / d
                    if d < 0.0:
                        below += 1
                if below == steps:  # every eigenvalue of T under mid
                    hi = mid
                else:
                    lo = mid
            return lo

        return ritz

    @wp.func(module=module, inline=True)
    def product32(tri: Packed32, inverse: Coeffs32, x: Coeffs32) -> Coeffs32:
        """``multiply32`` with ``solve32``'s arguments."""
        return multiply32(tri, x)

    top_ritz = largest_ritz(product32, LANCZOS_TOP)
    low_ritz = largest_ritz(solve32, LANCZOS_LOW)

    @wp.func(module=module, inline=True)
    def lanczos32(tri: Packed32, inverse: Coeffs32) -> float:
        """lambda_max / lambda_min of L L^T from LANCZOS_TOP Lanczos steps of L L^T and
        LANCZOS_LOW of its inverse, float32, from ``condition``'s smooth and oscillating
        starts: a lower bound of the condition number, at 8-10 products instead of 18."""
        top = Coeffs32()
        low = Coeffs32()
        for i in range(P):
            for j in range(Q):
                top[i * Q + j] = 1.5 if (i + j) % 2 == 0 else 0.5
                low[i * Q + j] = 1.5 if (i + j) % 2 == 0 else -0.5
        return top_ritz(tri, inverse, top) * low_ritz(tri, inverse, low)

    return SimpleNamespace(
        multiply=multiply,
        solve=solve,
        condition=condition,
        multiply32=multiply32,
        solve32=solve32,
        condition32=condition32,
        lanczos32=lanczos32,
    )


@functools.cache
def fit_kernels(p: int, q: int, transposed: bool = False) -> SimpleNamespace:
    """``fit_patches``, ``fit_shared`` and the latter's ``Column`` type (C float64) for degree
    (p, q), compiled once per process in one module per degree. ``transposed`` (v12):
    ``fit_patches`` reads uv, points and weights as (L, F) and runs a warp's faces' patches
    together (``SHARED_GROUP`` faces, then k), so its loads coalesce and a face's landmarks
    come from DRAM once, not once a patch."""
    P, Q = p + 1, q + 1
    C = P * Q
    # the triangular loops take constant bounds (an unrolled loop's variable is one, i + 1 is
    # not), so that they unroll too and their vectors stay in registers
    LAST = C - 1
    NS, NT = 2 * p + 1, 2 * q + 1  # moments: Bernstein degree 2p x 2q
    Moments = wp.types.vector(length=NS * NT, dtype=wp.float64)
    PowS = wp.types.vector(length=NS, dtype=wp.float64)
    PowT = wp.types.vector(length=NT, dtype=wp.float64)
    Coeffs = wp.types.vector(length=C, dtype=wp.float64)
    Rhs = wp.types.matrix(shape=(C, 3), dtype=wp.float64)
    System = wp.types.matrix(shape=(C, C), dtype=wp.float64)
    Column = wp.types.vector(length=C, dtype=wp.float64)
    Coeffs32 = wp.types.vector(length=C, dtype=float)
    Packed32 = wp.types.vector(length=C * (C + 1) // 2, dtype=float)
    TRANSPOSED = transposed
    module = f"bezier_batch_warp_fit_p{p}_q{q}" + ("_t" if transposed else "")
    # unroll the moment loops (2p + 1 <= 17) and the system up to bicubic size; larger nets loop
    UNROLLED = 17
    wp.set_module_options({"enable_backward": False, "max_unroll": UNROLLED}, module=module)

    # binomials and Gram factors as closure constants, not wp.static() of a loop variable:
    # a static that needs an unrolled loop's index is resolved by running the whole code
    # generation whenever the module's hash is computed, i.e. on every process start
    def binomials(n: int):
        return wp.types.vector(length=n + 1, dtype=wp.float64)(
            *[float(math.comb(n, a)) for a in range(n + 1)]
        )

    BINOMIAL_P, BINOMIAL_Q = binomials(p), binomials(q)
    BINOMIAL_2P, BINOMIAL_2Q = binomials(2 * p), binomials(2 * q)
    # A's moment factor c_ik c_jl = C(p, i) C(p, k) C(q, j) C(q, l) / (C(2p, i + k) C(2q, j + l))
    GRAM_FACTOR = System(
        *[
            math.comb(p, r // Q)
            * math.comb(p, c // Q)
            * math.comb(q, r % Q)
            * math.comb(q, c % Q)
            / (math.comb(2 * p, r // Q + c // Q) * math.comb(2 * q, r % Q + c % Q))
            for r in range(C)
            for c in range(C)
        ]
    )

    solver = _solver(p, q, module)
    condition, condition32 = solver.condition, solver.condition32

    @wp.kernel(name="fit_patches", module=module)
    def fit_patches(
        uv: wp.array2d(dtype=wp.vec2),
        points: wp.array2d(dtype=wp.vec3),
        weights: wp.array2d(dtype=float),
        windows: wp.array(dtype=wp.vec4d),
        gram: wp.array(dtype=wp.vec3d),
        iterations: int,
        out_nets: wp.array3d(dtype=wp.vec3),
        out_counts: wp.array2d(dtype=wp.int32),
        out_cond: wp.array2d(dtype=float),
    ):
        """Regularised least squares of patch k of face f; one thread per (k, f), f fastest.

        uv (F, L) in [0, 1]^2, points (F, L) prepared, weights (F, L), windows (K,) u0 u1 v0 v1,
        gram (C, C) flat: the moment factor c_ik c_jl, the moment index and the penalty
        ridge I + smoothness D2^T D2 of each entry of A. Writes nets (F, K, C), counts (F, K) and
        the system's 2-norm condition number (F, K), estimated by ``iterations`` inverse and
        half as many power iterations (a lower bound). Gram entries come from moments of the
        landmarks in the degree-2p x 2q Bernstein basis; all arithmetic in float64.
        """
        tid = wp.tid()
        if wp.static(TRANSPOSED):  # (L, F) inputs; a warp's faces' patches together
            faces = uv.shape[1]
            landmarks = uv.shape[0]
            group = SHARED_GROUP
            rest = tid // group
            k = rest % windows.shape[0]
            f = (rest // windows.shape[0]) * group + tid % group
            if f >= faces:
                return
        else:
            faces = uv.shape[0]
            landmarks = uv.shape[1]
            k = tid // faces
            f = tid - k * faces
        win = windows[k]
        scale_u = wp.float64(1.0) / (win[1] - win[0])
        scale_v = wp.float64(1.0) / (win[3] - win[2])
        one = wp.float64(1.0)
        moments = Moments()
        rhs = Rhs()
        total = wp.float64(0.0)
        count = int(0)  # noqa: UP018 (a dynamic variable)
        for m in range(landmarks):
            if wp.static(TRANSPOSED):
                w = wp.float64(weights[m, f])
                x = uv[m, f]
            else:
                w = wp.float64(weights[f, m])
                x = uv[f, m]
            total += w
            s = (wp.float64(x[0]) - win[0]) * scale_u
            t = (wp.float64(x[1]) - win[2]) * scale_v
            zero = wp.float64(0.0)
            if s >= zero and s <= one and t >= zero and t <= one and w != zero:
                if w > zero:
                    count += 1
                # powers s^a, (1 - s)^a, t^b, (1 - t)^b up to 2p, 2q
                ps = PowS()
                qs = PowS()
                pt = PowT()
                qt = PowT()
                ps[0] = one
                qs[0] = one
                pt[0] = one
                qt[0] = one
                for a in range(1, NS):
                    ps[a] = ps[a - 1] * s
                    qs[a] = qs[a - 1] * (one - s)
                for b in range(1, NT):
                    pt[b] = pt[b - 1] * t
                    qt[b] = qt[b - 1] * (one - t)
                # moments[a, b] += w B^{2p}_a(s) B^{2q}_b(t)
                for a in range(NS):
                    wu = w * BINOMIAL_2P[a] * ps[a] * qs[NS - 1 - a]
                    for b in range(NT):
                        wv = BINOMIAL_2Q[b] * pt[b] * qt[NT - 1 - b]
                        moments[a * NT + b] += wu * wv
                # rhs[c] += w b^p_i(s) b^q_j(t) X
                if wp.static(TRANSPOSED):
                    y = points[m, f]
                else:
                    y = points[f, m]
                wx = w * wp.vec3d(wp.float64(y[0]), wp.float64(y[1]), wp.float64(y[2]))
                for i in range(P):
                    wxi = BINOMIAL_P[i] * ps[i] * qs[p - i] * wx
                    for j in range(Q):
                        bj = BINOMIAL_Q[j] * pt[j] * qt[q - j]
                        for d in range(3):
                            rhs[i * Q + j, d] += bj * wxi[d]
        # A[(i, j), (k, l)] = c_ik c_jl M[i + k, j + l] + n_k penalty
        n_ref = total * (win[1] - win[0]) * (win[3] - win[2])
        system = System()
        if wp.static(C <= UNROLLED):
            for i in range(P):
                for j in range(Q):
                    for kk in range(P):
                        for ll in range(Q):
                            row = i * Q + j
                            col = kk * Q + ll
                            system[row, col] = (
                                GRAM_FACTOR[row, col] * moments[(i + kk) * NT + j + ll]
                                + n_ref * gram[row * C + col][2]
                            )
        else:  # large nets: a loop over the table, quick to compile
            for row in range(C):
                for col in range(C):
                    g = gram[row * C + col]
                    system[row, col] = g[0] * moments[int(g[1])] + n_ref * g[2]
        # in-place lower Cholesky factor and the reciprocal of its diagonal
        tiny = wp.float64(1e-300)
        inverse = Coeffs()
        for j in range(C):
            diag = system[j, j]
            for kk in range(j):
                diag -= system[j, kk] * system[j, kk]
            diag = wp.sqrt(wp.max(diag, tiny))
            system[j, j] = diag
            inverse[j] = one / diag
            for i in range(j, C):
                if i > j:
                    acc = system[i, j]
                    for kk in range(j):
                        acc -= system[i, kk] * system[j, kk]
                    system[i, j] = acc * inverse[j]
        # the three coordinates at once: L y = rhs, then L^T x = y
        for i in range(C):
            xyz = rhs[i]
            for kk in range(i):
                xyz -= system[i, kk] * rhs[kk]
            rhs[i] = xyz * inverse[i]
        for i in range(LAST, -1, -1):
            xyz = rhs[i]
            for kk in range(i, C):
                if kk > i:
                    xyz -= system[kk, i] * rhs[kk]
            xyz = xyz * inverse[i]
            rhs[i] = xyz
            out_nets[f, k, i] = wp.vec3(float(xyz[0]), float(xyz[1]), float(xyz[2]))
        # 2-norm condition number, in float32 registers; in float64 where that is too coarse
        tri = Packed32()
        inverse32 = Coeffs32()
        for i in range(C):
            inverse32[i] = float(inverse[i])
            for kk in range(i):
                tri[i * (i + 1) // 2 + kk] = float(system[i, kk])
            tri[i * (i + 1) // 2 + i] = float(system[i, i])
        cond = wp.float64(condition32(tri, inverse32, iterations))
        if not (cond < wp.float64(wp.static(FLOAT32_CONDITION))):
            cond = condition(system, inverse, iterations)
        out_counts[f, k] = count
        out_cond[f, k] = float(cond)

    @wp.kernel(name="fit_shared", module=module)
    def fit_shared(
        pseudo_inverse: wp.array(dtype=Column),
        members: wp.array(dtype=wp.int32),
        member_count: wp.array(dtype=wp.int32),
        points: wp.array2d(dtype=wp.vec3),
        out_nets: wp.array3d(dtype=wp.vec3),
    ):
        """Nets (F, K, C) = pseudo_inverse (K, M) of Column . points (F, L); thread per (k, f),
        f fastest.

        ``members`` (K, M) lists the landmarks of patch k (``member_count`` (K,) of them) and
        ``pseudo_inverse`` the matching columns of the regularised pseudo-inverse, float64, M =
        the largest count. Accumulates in float64.
        """
        tid = wp.tid()
        faces = points.shape[0]
        k = tid // faces
        f = tid - k * faces
        width = members.shape[0] // out_nets.shape[1]
        acc = Rhs()
        for n in range(member_count[k]):
            x = points[f, members[k * width + n]]
            xyz = wp.vec3d(wp.float64(x[0]), wp.float64(x[1]), wp.float64(x[2]))
            column = pseudo_inverse[k * width + n]
            for c in range(C):
                for d in range(3):
                    acc[c, d] += column[c] * xyz[d]
        for c in range(C):
            out_nets[f, k, c] = wp.vec3(float(acc[c, 0]), float(acc[c, 1]), float(acc[c, 2]))

    return SimpleNamespace(fit_patches=fit_patches, fit_shared=fit_shared, Column=Column)


@functools.cache
def shared32_kernels(p: int, q: int, per_thread: int = 1) -> SimpleNamespace:
    """``fit_shared32`` and its ``Column32`` type (C float32) for degree (p, q) and
    ``per_thread`` faces a thread (1 or 2: each operator column loaded serves 3 or 6 x C
    multiply-adds), in a module of their own (compiled only where they run: GPUs; the CPU fits
    a shared uv by BLAS)."""
    C = (p + 1) * (q + 1)
    Column32 = wp.types.vector(length=C, dtype=float)
    Rhs32 = wp.types.matrix(shape=(C, 3), dtype=float)
    PAIR = per_thread == 2
    module = f"bezier_batch_warp_fit_shared32_p{p}_q{q}_t{per_thread}"
    wp.set_module_options({"enable_backward": False, "max_unroll": 36}, module=module)

    @wp.kernel(name="fit_shared32", module=module)
    def fit_shared32(
        pseudo_inverse: wp.array(dtype=Column32),
        members: wp.array(dtype=wp.int32),
        member_count: wp.array(dtype=wp.int32),
        points_t: wp.array2d(dtype=wp.vec3),
        out_nets: wp.array3d(dtype=wp.vec3),
    ):
        """``fit_shared`` in float32 on transposed points: nets (F, K, C) = pseudo_inverse (K, M)
        of C float32 . points_t (L, F). Thread per (k, f) (and f + SHARED_GROUP with PAIR) in
        groups of SHARED_GROUP x per_thread faces, f fastest, then k, then the group: a warp
        reads one landmark of 32 faces (coalesced) and the same operator column (a
        broadcast), and a group's patches run together, so its faces' points come from DRAM
        once. Accumulates in float32 (for operators whose row sums of |entries| keep the
        rounding small: ``SHARED_FLOAT32_ROWSUM``)."""
        tid = wp.tid()
        faces = points_t.shape[1]
        patches = out_nets.shape[1]
        group = SHARED_GROUP
        lane = tid % group
        rest = tid // group
        k = rest % patches
        f = (rest // patches) * group * per_thread + lane
        if f >= faces:
            return
        g = wp.min(f + group, faces - 1)  # PAIR's second face (itself again past the end)
        width = members.shape[0] // patches
        acc = Rhs32()
        acc2 = Rhs32()
        for n in range(member_count[k]):
            m = members[k * width + n]
            x = points_t[m, f]
            column = pseudo_inverse[k * width + n]
            for c in range(C):
                acc[c, 0] += column[c] * x[0]
                acc[c, 1] += column[c] * x[1]
                acc[c, 2] += column[c] * x[2]
            if wp.static(PAIR):
                y = points_t[m, g]
                for c in range(C):
                    acc2[c, 0] += column[c] * y[0]
                    acc2[c, 1] += column[c] * y[1]
                    acc2[c, 2] += column[c] * y[2]
        for c in range(C):
            out_nets[f, k, c] = wp.vec3(acc[c, 0], acc[c, 1], acc[c, 2])
        if wp.static(PAIR):
            if f + group < faces:
                for c in range(C):
                    out_nets[f + group, k, c] = wp.vec3(acc2[c, 0], acc2[c, 1], acc2[c, 2])

    return SimpleNamespace(fit_shared32=fit_shared32, Column32=Column32)


@wp.kernel(module="bezier_batch_warp_fit_shared")
def transpose_points(points: wp.array2d(dtype=Any), out: wp.array2d(dtype=Any)):
    """out (L, F) = points (F, L) transposed (vec3, vec2 or float); thread per (l, f), f
    fastest (coalesced writes)."""
    i, f = wp.tid()
    out[i, f] = points[f, i]


for _dtype in (wp.vec3, wp.vec2, float):  # declared up front: the module builds once
    wp.overload(transpose_points, [wp.array2d(dtype=_dtype), wp.array2d(dtype=_dtype)])


# -- v9 per-face fit: candidates per batch, assembly in shared-memory tiles, float32 solve ------

#: faces a ``mark_candidates`` thread scans for one landmark (their uv's bounding box is tested)
CANDIDATE_RUN = 64
#: target threads of an ``assemble_patches`` block: faces_per_block = max(1, this // K)
ASSEMBLE_THREADS = 64
#: shared-memory bytes of one block's landmarks (uv 8 + weight 4 + xyz 12 bytes a landmark)
ASSEMBLE_SHARED = 48 * 1024
LANDMARK_BYTES = 24


@wp.kernel(module="bezier_batch_warp_fit_candidates")
def mark_candidates(
    uv: wp.array2d(dtype=wp.vec2),
    weights: wp.array2d(dtype=float),
    windows: wp.array(dtype=wp.vec4d),
    run: int,
    out_flags: wp.array2d(dtype=wp.int32),
):
    """Flag (K, L) = 1 where landmark m may fall in patch k's window on some face of the batch:
    thread (r, m) takes faces [r run, (r + 1) run), the bounding box of their (u, v) of landmark
    m (nonzero weights only), and flags every window that box meets (a superset of the windows
    that hold the point on some face; ``assemble_patches`` tests each face exactly)."""
    r, m = wp.tid()
    faces = uv.shape[0]
    lo = r * run
    hi = wp.min(lo + run, faces)
    u_lo = float(2.0)  # noqa: UP018 (dynamic variables)
    u_hi = float(-1.0)  # noqa: UP018
    v_lo = float(2.0)  # noqa: UP018
    v_hi = float(-1.0)  # noqa: UP018
    for f in range(lo, hi):
        if weights[f, m] != 0.0:
            x = uv[f, m]
            u_lo = wp.min(u_lo, x[0])
            u_hi = wp.max(u_hi, x[0])
            v_lo = wp.min(v_lo, x[1])
            v_hi = wp.max(v_hi, x[1])
    if u_lo <= u_hi:
        margin = wp.float64(1e-9)
        for k in range(windows.shape[0]):
            win = windows[k]
            if (
                wp.float64(u_hi) >= win[0] - margin
                and wp.float64(u_lo) <= win[1] + margin
                and wp.float64(v_hi) >= win[2] - margin
                and wp.float64(v_lo) <= win[3] + margin
            ):
                out_flags[k, m] = 1


@wp.kernel(module="bezier_batch_warp_fit_candidates")
def list_candidates(
    flags: wp.array2d(dtype=wp.int32),
    out_members: wp.array2d(dtype=wp.int32),
    out_count: wp.array(dtype=wp.int32),
):
    """Patch k's candidates (K, L): the flagged landmarks in ascending order, and their count."""
    k = wp.tid()
    n = int(0)  # noqa: UP018 (a dynamic variable)
    for m in range(flags.shape[1]):
        if flags[k, m] != 0:
            out_members[k, n] = m
            n += 1
    out_count[k] = n


@wp.kernel(module="bezier_batch_warp_fit_candidates")
def order_patches(count: wp.array(dtype=wp.int32), out_order: wp.array(dtype=wp.int32)):
    """The patches by descending candidate count (one thread; stable): ``assemble_patches``
    gives a warp's lanes patches of similar loop lengths."""
    patches = count.shape[0]
    for slot in range(patches):
        out_order[slot] = slot
    for slot in range(1, patches):
        k = out_order[slot]
        at = slot
        for _ in range(slot):
            if count[out_order[at - 1]] < count[k]:
                out_order[at] = out_order[at - 1]
                at -= 1
        out_order[at] = k


@functools.cache
def assemble_kernel(p: int, q: int, faces_per_block: int, landmarks: int):
    """``assemble_patches`` for degree (p, q), blocks of ``faces_per_block`` faces of at most
    ``landmarks`` landmarks (tile shapes are compile-time constants), one module each."""
    P, Q = p + 1, q + 1
    C = P * Q
    NS, NT = 2 * p + 1, 2 * q + 1
    FB, LT = faces_per_block, landmarks
    Moments = wp.types.vector(length=NS * NT, dtype=wp.float64)
    Rhs = wp.types.matrix(shape=(C, 3), dtype=wp.float64)
    PowS = wp.types.vector(length=NS, dtype=wp.float64)
    PowT = wp.types.vector(length=NT, dtype=wp.float64)
    module = f"bezier_batch_warp_fit_assemble_p{p}_q{q}_b{FB}_l{LT}"
    wp.set_module_options({"enable_backward": False, "max_unroll": 17}, module=module)

    def binomials(n: int):
        return wp.types.vector(length=n + 1, dtype=wp.float64)(
            *[float(math.comb(n, a)) for a in range(n + 1)]
        )

    BINOMIAL_P, BINOMIAL_Q = binomials(p), binomials(q)
    BINOMIAL_2P, BINOMIAL_2Q = binomials(2 * p), binomials(2 * q)

    @wp.kernel(name="assemble_patches", module=module)
    def assemble_patches(
        uv: wp.array2d(dtype=wp.vec2),
        points: wp.array2d(dtype=wp.vec3),
        weights: wp.array2d(dtype=float),
        windows: wp.array(dtype=wp.vec4d),
        members: wp.array2d(dtype=wp.int32),
        member_count: wp.array(dtype=wp.int32),
        order: wp.array(dtype=wp.int32),
        out_inside: wp.array2d(dtype=wp.int32),
        out_moments: wp.array2d(dtype=wp.float64),
        out_rhs: wp.array2d(dtype=wp.float64),
        out_total: wp.array(dtype=wp.float64),
        out_counts: wp.array2d(dtype=wp.int32),
    ):
        """Float64 moments and right-hand sides of every (face, patch) of a block of FB faces.

        The block loads its faces' uv, weights and points (FB, LT) once into shared memory
        (``wp.tile_load``); then item (face fi, patch k = order[slot]) = slot FB + fi of the
        block (a warp's lanes: a few patches of similar candidate counts, ``order_patches``),
        one a thread on GPUs (block_dim = FB K) and all of them in turn on the CPU (block_dim
        1), tests patch k's candidates (``list_candidates``) on its face and keeps those in the
        window in out_inside (F K, L), then runs over them twice: the moments
        w B^2p_a(s) B^2q_b(t) (NS NT of them), then the right-hand sides w b^p_i(s) b^q_j(t) X
        (C x 3), so that only one set of accumulators is live and a warp's lanes loop over
        their face's own points, not the batch's union. Writes, for n = f K + k, out_moments
        (NS NT, F K), out_rhs (3 C, F K) with row 3 c + d, out_total (F,) the face's weight
        sum, out_counts (F, K) the landmarks of positive weight in the window.
        """
        block, lane = wp.tid()
        faces = uv.shape[0]
        patches = windows.shape[0]
        f0 = block * FB
        tile_uv = wp.tile_load(uv, shape=(FB, LT), offset=(f0, 0), storage="shared")
        tile_w = wp.tile_load(weights, shape=(FB, LT), offset=(f0, 0), storage="shared")
        tile_x = wp.tile_load(points, shape=(FB, LT), offset=(f0, 0), storage="shared")
        one = wp.float64(1.0)
        zero = wp.float64(0.0)
        for item in range(lane, FB * patches, wp.block_dim()):
            slot = item // FB
            fi = item - slot * FB
            k = order[slot]
            f = f0 + fi
            if f < faces:
                n_out = f * patches + k
                win = windows[k]
                scale_u = one / (win[1] - win[0])
                scale_v = one / (win[3] - win[2])
                candidates = member_count[k]
                if k == 0:
                    total = wp.float64(0.0)
                    for m in range(uv.shape[1]):
                        total += wp.float64(tile_w[fi, m])
                    out_total[f] = total
                # pass 0: this face's candidates inside the window, to out_inside[n_out]
                inside = int(0)  # noqa: UP018 (a dynamic variable)
                count = int(0)  # noqa: UP018 (a dynamic variable)
                for n in range(candidates):
                    m = members[k, n]
                    w = wp.float64(tile_w[fi, m])
                    x = tile_uv[fi, m]
                    s = (wp.float64(x[0]) - win[0]) * scale_u
                    t = (wp.float64(x[1]) - win[2]) * scale_v
                    if s >= zero and s <= one and t >= zero and t <= one and w != zero:
                        if w > zero:
                            count += 1
                        out_inside[n_out, inside] = m
                        inside += 1
                # pass 1: moments
                moments = Moments()
                for n in range(inside):
                    m = out_inside[n_out, n]
                    w = wp.float64(tile_w[fi, m])
                    x = tile_uv[fi, m]
                    s = (wp.float64(x[0]) - win[0]) * scale_u
                    t = (wp.float64(x[1]) - win[2]) * scale_v
                    ps = PowS()
                    qs = PowS()
                    pt = PowT()
                    qt = PowT()
                    ps[0] = one
                    qs[0] = one
                    pt[0] = one
                    qt[0] = one
                    for a in range(1, NS):
                        ps[a] = ps[a - 1] * s
                        qs[a] = qs[a - 1] * (one - s)
                    for b in range(1, NT):
                        pt[b] = pt[b - 1] * t
                        qt[b] = qt[b - 1] * (one - t)
                    for a in range(NS):
                        wu = w * BINOMIAL_2P[a] * ps[a] * qs[NS - 1 - a]
                        for b in range(NT):
                            wv = BINOMIAL_2Q[b] * pt[b] * qt[NT - 1 - b]
                            moments[a * NT + b] += wu * wv
                for j in range(NS * NT):
                    out_moments[j, n_out] = moments[j]
                out_counts[f, k] = count
                # pass 2: right-hand sides
                rhs = Rhs()
                for n in range(inside):
                    m = out_inside[n_out, n]
                    w = wp.float64(tile_w[fi, m])
                    x = tile_uv[fi, m]
                    s = (wp.float64(x[0]) - win[0]) * scale_u
                    t = (wp.float64(x[1]) - win[2]) * scale_v
                    ps = PowS()
                    qs = PowS()
                    pt = PowT()
                    qt = PowT()
                    ps[0] = one
                    qs[0] = one
                    pt[0] = one
                    qt[0] = one
                    for a in range(1, P):
                        ps[a] = ps[a - 1] * s
                        qs[a] = qs[a - 1] * (one - s)
                    for b in range(1, Q):
                        pt[b] = pt[b - 1] * t
                        qt[b] = qt[b - 1] * (one - t)
                    y = tile_x[fi, m]
                    wx = w * wp.vec3d(wp.float64(y[0]), wp.float64(y[1]), wp.float64(y[2]))
                    for i in range(P):
                        wxi = BINOMIAL_P[i] * ps[i] * qs[p - i] * wx
                        for j in range(Q):
                            bj = BINOMIAL_Q[j] * pt[j] * qt[q - j]
                            for d in range(3):
                                rhs[i * Q + j, d] += bj * wxi[d]
                for c in range(C):
                    for d in range(3):
                        out_rhs[c * 3 + d, n_out] = rhs[c, d]

    return assemble_patches


@functools.cache
def solve_kernels(p: int, q: int) -> SimpleNamespace:
    """``solve_patches`` (float32 packed Cholesky and condition estimate), ``refine_patches``
    (the solves, one refinement step with a float64 residual) and ``solve_fallback`` (float64,
    for the patches the first one flags) for degree (p, q), from the moments of
    ``assemble_patches``; one module per degree."""
    P, Q = p + 1, q + 1
    C = P * Q
    NT = 2 * q + 1
    Coeffs = wp.types.vector(length=C, dtype=wp.float64)
    Rhs = wp.types.matrix(shape=(C, 3), dtype=wp.float64)
    System = wp.types.matrix(shape=(C, C), dtype=wp.float64)
    Coeffs32 = wp.types.vector(length=C, dtype=float)
    Packed32 = wp.types.vector(length=C * (C + 1) // 2, dtype=float)
    LAST = C - 1
    TRIANGLE = C * (C + 1) // 2
    module = f"bezier_batch_warp_fit_solve_p{p}_q{q}"
    UNROLLED = 17
    wp.set_module_options({"enable_backward": False, "max_unroll": UNROLLED}, module=module)
    solver = _solver(p, q, module)
    condition, lanczos32 = solver.condition, solver.lanczos32
    # A's moment factor c_ik c_jl per axis, FACTOR_U[i P + k] FACTOR_V[j Q + l]: two small
    # constant vectors fold into the unrolled code; one (C, C) matrix stayed a 2 KB local array
    FACTOR_U = wp.types.vector(length=P * P, dtype=wp.float64)(
        *[
            math.comb(p, i) * math.comb(p, k) / math.comb(2 * p, i + k)
            for i in range(P)
            for k in range(P)
        ]
    )
    FACTOR_V = wp.types.vector(length=Q * Q, dtype=wp.float64)(
        *[
            math.comb(q, j) * math.comb(q, m) / math.comb(2 * q, j + m)
            for j in range(Q)
            for m in range(Q)
        ]
    )

    @wp.func(module=module, inline=True)
    def entry(
        moments: wp.array2d(dtype=wp.float64),
        gram: wp.array(dtype=wp.vec3d),
        n: int,
        n_ref: wp.float64,
        row: int,
        col: int,
    ) -> wp.float64:
        """A[row, col] of item n from the table (the large nets' path)."""
        g = gram[row * C + col]
        return g[0] * moments[int(g[1]), n] + n_ref * g[2]

    @wp.kernel(name="solve_patches", module=module)
    def solve_patches(
        moments: wp.array2d(dtype=wp.float64),
        rhs: wp.array2d(dtype=wp.float64),
        totals: wp.array(dtype=wp.float64),
        windows: wp.array(dtype=wp.vec4d),
        gram: wp.array(dtype=wp.vec3d),
        iterations: int,
        out_factor: wp.array2d(dtype=float),
        out_cond: wp.array2d(dtype=float),
        out_fallback: wp.array2d(dtype=wp.int32),
    ):
        """Nets of item n = f K + k from its moments: A (float64 sums, ``fit_patches``'s
        formula) rounded to a float32 packed triangle, its Cholesky factor in float32, the
        condition estimate ``lanczos32``; where that is < FLOAT32_CONDITION, writes the factor
        to out_factor (TRIANGLE + C, N): the packed triangle, then 1 / its diagonal, for
        ``refine_patches``. Otherwise (or a pivot <= 0) flags out_fallback[f, k] = 1 for
        ``solve_fallback``."""
        n = wp.tid()
        patches = windows.shape[0]
        f = n // patches
        k = n - f * patches
        win = windows[k]
        n_ref = totals[f] * (win[1] - win[0]) * (win[3] - win[2])
        tri = Packed32()
        if wp.static(C <= UNROLLED):
            for i in range(P):
                for j in range(Q):
                    for kk in range(P):
                        for ll in range(Q):
                            row = i * Q + j
                            col = kk * Q + ll
                            if col <= row:
                                tri[row * (row + 1) // 2 + col] = float(
                                    FACTOR_U[i * P + kk]
                                    * FACTOR_V[j * Q + ll]
                                    * moments[(i + kk) * NT + j + ll, n]
                                    + n_ref * gram[row * C + col][2]
                                )
        else:
            for row in range(C):
                for col in range(row + 1):
                    tri[row * (row + 1) // 2 + col] = float(
                        entry(moments, gram, n, n_ref, row, col)
                    )
        # in-place float32 Cholesky factor and the reciprocal of its diagonal
        tiny = 1e-30
        bad = int(0)  # noqa: UP018 (a dynamic variable)
        inverse = Coeffs32()
        for j in range(C):
            jj = j * (j + 1) // 2
            diag = tri[jj + j]
            for kk in range(j):
                diag -= tri[jj + kk] * tri[jj + kk]
            if not (diag > tiny):
                bad = 1
            diag = wp.sqrt(wp.max(diag, tiny))
            tri[jj + j] = diag
            inverse[j] = 1.0 / diag
            for i in range(j, C):
                if i > j:
                    ii = i * (i + 1) // 2
                    acc = tri[ii + j]
                    for kk in range(j):
                        acc -= tri[ii + kk] * tri[jj + kk]
                    tri[ii + j] = acc * inverse[j]
        cond = lanczos32(tri, inverse)
        if bad != 0 or not (cond < wp.static(FLOAT32_CONDITION)):
            out_fallback[f, k] = 1
            return
        out_fallback[f, k] = 0
        out_cond[f, k] = cond
        for e in range(TRIANGLE):
            out_factor[e, n] = tri[e]
        for c in range(C):
            out_factor[TRIANGLE + c, n] = inverse[c]

    @wp.func(module=module, inline=True)
    def solve_stored(factor: wp.array2d(dtype=float), n: int, b: Coeffs32) -> Coeffs32:
        """``solve32`` on item n's factor in ``factor`` (TRIANGLE + C, N), read as it goes."""
        y = Coeffs32()
        for i in range(C):
            acc = b[i]
            for k in range(i):
                acc -= factor[i * (i + 1) // 2 + k, n] * y[k]
            y[i] = acc * factor[TRIANGLE + i, n]
        x = Coeffs32()
        for i in range(LAST, -1, -1):
            acc = y[i]
            for k in range(i, C):
                if k > i:
                    acc -= factor[k * (k + 1) // 2 + i, n] * x[k]
            x[i] = acc * factor[TRIANGLE + i, n]
        return x

    @wp.kernel(name="refine_patches", module=module)
    def refine_patches(
        moments: wp.array2d(dtype=wp.float64),
        rhs: wp.array2d(dtype=wp.float64),
        totals: wp.array(dtype=wp.float64),
        windows: wp.array(dtype=wp.vec4d),
        gram: wp.array(dtype=wp.vec3d),
        factor: wp.array2d(dtype=float),
        fallback: wp.array2d(dtype=wp.int32),
        out_nets: wp.array3d(dtype=float),
    ):
        """Coordinate d of item n (thread 3 n + d: a warp's lanes share their items' factor
        reads) of the items ``solve_patches`` factored:
        x = A32^-1 b, then x += A32^-1 (b - A x) with the residual in float64 from the float64
        moments; the factor is read from ``factor`` as the substitutions go."""
        tid = wp.tid()
        n = tid // 3
        d = tid - n * 3
        patches = windows.shape[0]
        f = n // patches
        k = n - f * patches
        if fallback[f, k] != 0:
            return
        win = windows[k]
        n_ref = totals[f] * (win[1] - win[0]) * (win[3] - win[2])
        b = Coeffs32()
        for c in range(C):
            b[c] = float(rhs[c * 3 + d, n])
        x = solve_stored(factor, n, b)
        residual = Coeffs32()
        # rows in a rolled loop (a runtime bound): unrolled, the compiler hoisted the 256
        # entries' loads and spilled (255 registers, 3 KB of stack on sm_90; rolled: 320 B)
        rows = factor.shape[0] * 0 + C
        for row in range(rows):
            i = row // Q
            j = row - i * Q
            res = wp.float64(rhs[row * 3 + d, n])
            if wp.static(C <= UNROLLED):
                for kk in range(P):
                    for ll in range(Q):
                        a = (
                            FACTOR_U[i * P + kk]
                            * FACTOR_V[j * Q + ll]
                            * moments[(i + kk) * NT + j + ll, n]
                            + n_ref * gram[row * C + kk * Q + ll][2]
                        )
                        res -= a * wp.float64(x[kk * Q + ll])
            else:
                for col in range(C):
                    res -= entry(moments, gram, n, n_ref, row, col) * wp.float64(x[col])
            residual[row] = float(res)
        x = x + solve_stored(factor, n, residual)
        for c in range(C):
            out_nets[f, k, c * 3 + d] = x[c]

    @wp.kernel(name="solve_fallback", module=module)
    def solve_fallback(
        moments: wp.array2d(dtype=wp.float64),
        rhs: wp.array2d(dtype=wp.float64),
        totals: wp.array(dtype=wp.float64),
        windows: wp.array(dtype=wp.vec4d),
        gram: wp.array(dtype=wp.vec3d),
        iterations: int,
        fallback: wp.array2d(dtype=wp.int32),
        out_nets: wp.array3d(dtype=float),
        out_cond: wp.array2d(dtype=float),
    ):
        """The flagged items of ``solve_patches`` in float64: A, its Cholesky factor, the
        three solves and the float64 ``condition`` estimate (``fit_patches``'s arithmetic);
        every other item returns at once."""
        n = wp.tid()
        patches = windows.shape[0]
        f = n // patches
        k = n - f * patches
        if fallback[f, k] == 0:
            return
        win = windows[k]
        n_ref = totals[f] * (win[1] - win[0]) * (win[3] - win[2])
        one = wp.float64(1.0)
        system = System()
        if wp.static(C <= UNROLLED):
            for i in range(P):
                for j in range(Q):
                    for kk in range(P):
                        for ll in range(Q):
                            row = i * Q + j
                            col = kk * Q + ll
                            system[row, col] = (
                                FACTOR_U[i * P + kk]
                                * FACTOR_V[j * Q + ll]
                                * moments[(i + kk) * NT + j + ll, n]
                                + n_ref * gram[row * C + col][2]
                            )
        else:
            for row in range(C):
                for col in range(C):
                    system[row, col] = entry(moments, gram, n, n_ref, row, col)
        b = Rhs()
        for c in range(C):
            for d in range(3):
                b[c, d] = rhs[c * 3 + d, n]
        tiny = wp.float64(1e-300)
        inverse = Coeffs()
        for j in range(C):
            diag = system[j, j]
            for kk in range(j):
                diag -= system[j, kk] * system[j, kk]
            diag = wp.sqrt(wp.max(diag, tiny))
            system[j, j] = diag
            inverse[j] = one / diag
            for i in range(j, C):
                if i > j:
                    acc = system[i, j]
                    for kk in range(j):
                        acc -= system[i, kk] * system[j, kk]
                    system[i, j] = acc * inverse[j]
        for i in range(C):
            xyz = b[i]
            for kk in range(i):
                xyz -= system[i, kk] * b[kk]
            b[i] = xyz * inverse[i]
        for i in range(LAST, -1, -1):
            xyz = b[i]
            for kk in range(i, C):
                if kk > i:
                    xyz -= system[kk, i] * b[kk]
            xyz = xyz * inverse[i]
            b[i] = xyz
            for d in range(3):
                out_nets[f, k, i * 3 + d] = float(xyz[d])
        out_cond[f, k] = float(condition(system, inverse, iterations))

    return SimpleNamespace(
        solve_patches=solve_patches,
        refine_patches=refine_patches,
        solve_fallback=solve_fallback,
        factor_size=TRIANGLE + C,
    )

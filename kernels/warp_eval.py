"""Warp kernels that evaluate blended surfaces (reference.evaluate and evaluate_points).

Dense grids use separability. With column tables (per grid column j and covering patch column
e: a_c(u) b_i^p(s) / A(u) and its u-derivative, A = sum_c a_c) and row tables (the same in v),
``blend_rows*`` folds each face's nets into per-row coefficients (F, H, cols, p + 1) once, and
``evaluate_grid_*`` forms each pixel as a short dot product of its column's table with its
row's coefficients: S = sum U V, S_u = sum U' V - S A'/A, S_v = sum U V' - S B'/B. Every output
element is written once, by one thread, in float32. On the CPU, depth and mask maps skip
``blend_rows_depth`` and ``evaluate_grid_*``: the backend forms depth by BLAS, the same sums as
two matrix products with dense tables (zero where a patch does not cover), row table (H, rows
(q + 1)) @ net z (rows (q + 1), cols (p + 1)) @ column table (cols (p + 1), W), and
``mask_rows_cpu`` fills the mask's runs a row at a time. Kernels specialised per degree (p, q)
live in one module per degree (the point kernels in another: a fit measures its landmarks and
needs no grid kernel); F faces, K patches, E covering patches per column or row.

``evaluate_tiles_<mode>`` (v4, the default) forms the same sums as dense products of the row
coefficients and column tables grouped by patch column (zero where a patch does not cover),
for every degree in one module; ``evaluate_grid_<mode>`` (v3) is the previous kernel, kept for
the benchmark's side-by-side figures. ``evaluate_product`` (v9, depth alone) is the whole
depth map as one tiled FP32 product per block, rows pass included: a block loads its rows of
the dense row table V, the face's dense z net Z_f and its columns of the dense column table U
into shared memory and forms (V Z_f) U with two ``wp.tile_matmul``; only the maps are written.
"""

import functools
from types import SimpleNamespace

import warp as wp

wp.set_module_options({"enable_backward": False})

#: what ``evaluate_grid_<mode>`` computes: the mask only, depth, positions, positions + normals.
MODES = {"mask": 0, "depth": 1, "position": 2, "normal": 3}
#: most patch columns (or rows) that cover one grid column: windows span at most 3 cells
MAX_SLOTS = 4


@wp.kernel
def cross_outline(
    outline: wp.array2d(dtype=wp.vec2),
    v_axis: wp.array(dtype=float),
    out_crossings: wp.array3d(dtype=float),
    out_count: wp.array2d(dtype=wp.int32),
):
    """u of each crossing of outline (O, B) with row line v = v_axis[i] (H,), ascending:
    (O, H, B), count (O, H); an edge crosses where exactly one end lies above v (reference's
    even-odd test)."""
    o, i = wp.tid()
    v = v_axis[i]
    size = outline.shape[1]
    n = int(0)  # noqa: UP018 (a dynamic variable)
    a = outline[o, size - 1]
    for b in range(size):  # edge (a, c) = (b - 1, b), the closing edge first
        c = outline[o, b]
        if (a[1] > v) != (c[1] > v):
            x = a[0] + (v - a[1]) * (c[0] - a[0]) / (c[1] - a[1])
            m = n  # insertion: shift larger crossings up by one
            for _ in range(n):
                if m > 0:
                    if out_crossings[o, i, m - 1] > x:
                        out_crossings[o, i, m] = out_crossings[o, i, m - 1]
                        m -= 1
            out_crossings[o, i, m] = x
            n += 1
        a = c
    out_count[o, i] = n


@wp.func
def blend_weight(s: float, blend: int, sigma: float) -> float:
    """a(s): 16 s^2 (1 - s)^2 (blend 0, smooth) or exp(-(s - 1/2)^2 / 2 sigma^2), 0 off [0, 1]."""
    if s < 0.0 or s > 1.0:
        return 0.0
    if blend == 0:
        r = s * (1.0 - s)
        return 16.0 * r * r
    d = s - 0.5
    return wp.exp(-d * d / (2.0 * sigma * sigma))


#: rows a ``evaluate_tiles_<mode>`` thread computes, per mode: its accumulators stay in registers
TILE_ROWS = {0: 8, 1: 8, 2: 4, 3: 2}
TILES_MODULE = "bezier_batch_warp_tiles"
#: ``wide`` codes of evaluate_tiles: the channel layouts it writes as 16-byte stores
WIDE = {"scalar": 0, "one": 1, "depth_mask": 2, "all": 8}


#: the (mode, wide) pairs that evaluate_tiles is built for: a layout's stores are fixed at
#: compile time (with every layout behind runtime tests, the depth kernel took 156 registers;
#: with its own, 64)
TILE_LAYOUTS = ((0, 1), (0, 0), (1, 1), (1, 2), (1, 0), (2, 0), (3, 8), (3, 0))


@wp.func
def row_mask(
    crossings: wp.array(dtype=float),
    crossing_count: wp.array(dtype=wp.int32),
    line: int,
    stride: int,
    u: wp.vec4,
) -> wp.vec4:
    """The mask at columns u (4 of them) on outline row ``line``: 1 where an odd number of the
    row's crossings (stride a row) lie right of u, as the reference's even-odd test."""
    mask = wp.vec4()
    for n in range(crossing_count[line]):
        cross = crossings[line * stride + n]
        for t in range(4):
            if u[t] < cross:
                mask[t] = 1.0 - mask[t]
    return mask


def tiles_kernel(mode: int, wide: int):
    """``evaluate_tiles_<mode>_<wide>``: maps of any degree from dense row coefficients and
    column tables, 4 columns x TILE_ROWS[mode] rows a thread, stored as layout ``wide`` (WIDE;
    see the kernel's docstring)."""
    ROWS = TILE_ROWS[mode]
    Acc = wp.types.matrix(shape=(ROWS, 4), dtype=float)
    Starts = wp.types.vector(length=ROWS, dtype=wp.int32)

    @wp.kernel(name=f"evaluate_tiles_{mode}_{wide}", module=TILES_MODULE)
    def evaluate_tiles(
        rows: wp.array(dtype=float),
        rows_xyz: wp.array(dtype=wp.vec3),
        drows_xyz: wp.array(dtype=wp.vec3),
        col4: wp.array(dtype=wp.vec4),
        dcol4: wp.array(dtype=wp.vec4),
        alpha4: wp.array(dtype=wp.vec4),
        u4: wp.array(dtype=wp.vec4),
        k_span: wp.array(dtype=wp.vec2i),
        row_beta: wp.array(dtype=float),
        crossings: wp.array(dtype=float),
        crossing_count: wp.array(dtype=wp.int32),
        outlines: int,
        face0: int,
        height: int,
        width: int,
        kc: int,
        stride: int,
        channels: int,
        at_depth: int,
        at_position: int,
        at_normal: int,
        at_mask: int,
        out_maps: wp.array(dtype=float),
        out_lanes: wp.array(dtype=wp.vec4),
    ):
        """Maps (F, H, W, channels), flat, as dense products: S[i, j] = sum_k R[i, k] U[k, j].

        rows (F, H, kc) z row coefficients, or rows_xyz / drows_xyz (F, H, kc) xyz and their
        v-derivatives (kc = patch columns x (p + 1), from blend_rows*); col4 / dcol4 (kc, G) the
        column tables U, dU/du of 4 columns each (G = W / 4 rounded up, zero past W), alpha4
        (G,) A'/A, u4 (G,) u of the columns, k_span (G,) the range of k where U may be nonzero
        for the group's columns (the patch columns that cover them: the sums skip only
        zeros), row_beta (H,) B'/B; crossings (O, H, stride) and
        counts (O, H) of the outline(s), flat. Thread (f, t, g): rows t ROWS .. + ROWS - 1 of
        face f, columns 4 g .. 4 g + 3: the column tables are read once for all its rows, the
        row coefficients are the same for the whole warp (one broadcast load), every output
        is a multiply-add chain in registers. Stores are 16 bytes (vec4 into ``out_lanes``, the
        same memory as ``out_maps``) for the layouts of WIDE (W a multiple of 4), else one float
        at a time ("scalar": any channels at slots at_*, any W).
        """
        f, tile, g = wp.tid()
        groups = u4.shape[0]
        i0 = tile * ROWS
        acc = Acc()
        vx = Acc()
        vy = Acc()
        vz = Acc()
        ux = Acc()
        uy = Acc()
        uz = Acc()
        wx = Acc()
        wy = Acc()
        wz = Acc()
        if wp.static(mode >= 1):
            start = Starts()  # each row's coefficients (past the last row: the last row's)
            for r in range(ROWS):
                start[r] = (f * height + wp.min(i0 + r, height - 1)) * kc
            span = k_span[g]
            for k in range(span[0], span[1]):
                u = col4[k * groups + g]
                du = wp.vec4()
                if wp.static(mode == 3):
                    du = dcol4[k * groups + g]
                for r in range(ROWS):
                    at = start[r] + k
                    if wp.static(mode == 1):
                        acc[r] = acc[r] + rows[at] * u
                    if wp.static(mode >= 2):
                        x = rows_xyz[at]
                        vx[r] = vx[r] + x[0] * u
                        vy[r] = vy[r] + x[1] * u
                        vz[r] = vz[r] + x[2] * u
                        if wp.static(mode == 3):
                            ux[r] = ux[r] + x[0] * du
                            uy[r] = uy[r] + x[1] * du
                            uz[r] = uz[r] + x[2] * du
                            y = drows_xyz[at]
                            wx[r] = wx[r] + y[0] * u
                            wy[r] = wy[r] + y[1] * u
                            wz[r] = wz[r] + y[2] * u
        ucol = u4[g]
        alpha = wp.vec4()
        if wp.static(mode == 3):
            alpha = alpha4[g]
        outline = int(0)  # noqa: UP018 (a dynamic variable)
        if outlines > 1:
            outline = face0 + f
        lanes = wp.min(width - 4 * g, 4)
        for r in range(ROWS):
            i = i0 + r
            if i < height:
                fi = f * height + i
                line = outline * height + i
                mask = wp.vec4()
                if wp.static(wide == 0):
                    if at_mask >= 0:
                        mask = row_mask(crossings, crossing_count, line, stride, ucol)
                if wp.static(wide != 0 and (mode == 0 or wide >= 2)):
                    mask = row_mask(crossings, crossing_count, line, stride, ucol)
                depth = acc[r]
                if wp.static(mode >= 2):
                    depth = vz[r]
                nx = wp.vec4()
                ny = wp.vec4()
                nz = wp.vec4()
                if wp.static(mode == 3):
                    beta = row_beta[i]
                    for t in range(4):
                        value = wp.vec3(vx[r, t], vy[r, t], vz[r, t])
                        d_u = wp.vec3(ux[r, t], uy[r, t], uz[r, t]) - value * alpha[t]
                        d_v = wp.vec3(wx[r, t], wy[r, t], wz[r, t]) - value * beta
                        normal = wp.cross(d_u, d_v)
                        length = wp.length(normal)
                        if length > 0.0:
                            normal = normal / length
                        else:
                            normal = wp.vec3(0.0, 0.0, 1.0)
                        nx[t] = normal[0]
                        ny[t] = normal[1]
                        nz[t] = normal[2]
                if wp.static(wide == 1 and mode == 0):
                    out_lanes[fi * groups + g] = mask
                if wp.static(wide == 1 and mode == 1):
                    out_lanes[fi * groups + g] = depth
                if wp.static(wide == 2):
                    at = (fi * groups + g) * 2
                    out_lanes[at] = wp.vec4(depth[0], mask[0], depth[1], mask[1])
                    out_lanes[at + 1] = wp.vec4(depth[2], mask[2], depth[3], mask[3])
                if wp.static(wide == 8):
                    at = (fi * groups + g) * 8
                    for t in range(4):
                        out_lanes[at + 2 * t] = wp.vec4(depth[t], vx[r, t], vy[r, t], vz[r, t])
                        out_lanes[at + 2 * t + 1] = wp.vec4(nx[t], ny[t], nz[t], mask[t])
                if wp.static(wide == 0):
                    for t in range(4):
                        if t < lanes:
                            at = (fi * width + 4 * g + t) * channels
                            if at_depth >= 0:
                                out_maps[at + at_depth] = depth[t]
                            if at_position >= 0:
                                out_maps[at + at_position] = vx[r, t]
                                out_maps[at + at_position + 1] = vy[r, t]
                                out_maps[at + at_position + 2] = vz[r, t]
                            if at_normal >= 0:
                                out_maps[at + at_normal] = nx[t]
                                out_maps[at + at_normal + 1] = ny[t]
                                out_maps[at + at_normal + 2] = nz[t]
                            if at_mask >= 0:
                                out_maps[at + at_mask] = mask[t]

    return evaluate_tiles


@functools.cache
def tiles_kernels() -> dict:
    """(mode, wide) -> ``evaluate_tiles_<mode>_<wide>`` (v4) for TILE_LAYOUTS, one module for
    all degrees, made on first use (a process that evaluates no grid never builds them)."""
    wp.set_module_options({"enable_backward": False}, module=TILES_MODULE)
    return {layout: tiles_kernel(*layout) for layout in TILE_LAYOUTS}


#: rows x columns of a depth map that one ``evaluate_product`` block forms, and its threads
PRODUCT_TILE = (32, 64)
PRODUCT_BLOCK = 128


@functools.cache
def product_kernel(kv: int, ku: int, tm: int = PRODUCT_TILE[0], tn: int = PRODUCT_TILE[1]):
    """``evaluate_product``: depth maps S (F, H, W) = V (H, kv) Z_f (kv, ku) U (ku, W) for dense
    nets Z (F, kv, ku), float32; launch_tiled over (F, ceil(H / tm), ceil(W / tn)), each block
    one tm x tn tile of one face (tiles past H or W are cut at the edge)."""
    module = f"bezier_batch_warp_product_{kv}_{ku}_{tm}_{tn}"
    wp.set_module_options({"enable_backward": False}, module=module)

    @wp.kernel(name="evaluate_product", module=module)
    def evaluate_product(
        V: wp.array2d(dtype=float),
        Z: wp.array3d(dtype=float),
        U: wp.array2d(dtype=float),
        S: wp.array3d(dtype=float),
    ):
        f, i, j = wp.tid()
        v = wp.tile_load(V, shape=(tm, kv), offset=(i * tm, 0))
        z = wp.tile_reshape(wp.tile_load(Z, shape=(1, kv, ku), offset=(f, 0, 0)), shape=(kv, ku))
        rows = wp.tile_zeros(shape=(tm, ku), dtype=float)
        wp.tile_matmul(v, z, rows)
        u = wp.tile_load(U, shape=(ku, tn), offset=(0, j * tn))
        depth = wp.tile_zeros(shape=(tm, tn), dtype=float)
        wp.tile_matmul(rows, u, depth)
        wp.tile_store(S, wp.tile_reshape(depth, shape=(1, tm, tn)), offset=(f, i * tm, j * tn))

    return evaluate_product


#: rows x columns of the stacked depth maps (F H x W) that one ``multiply_rows`` block forms
SPLIT_TILE = (64, 64)


@functools.cache
def rows_product_kernel(kc: int, tm: int = SPLIT_TILE[0], tn: int = SPLIT_TILE[1]):
    """``multiply_rows``: stacked depth maps S (F H, W) = R (F H, kc) U (kc, W), R the rows
    pass's z coefficients (``blend_rows_depth``), U the dense column table, float32;
    launch_tiled over (ceil(F H / tm), ceil(W / tn)), tiles past the edges cut."""
    module = f"bezier_batch_warp_rows_product_{kc}_{tm}_{tn}"
    wp.set_module_options({"enable_backward": False}, module=module)

    @wp.kernel(name="multiply_rows", module=module)
    def multiply_rows(
        R: wp.array2d(dtype=float), U: wp.array2d(dtype=float), S: wp.array2d(dtype=float)
    ):
        i, j = wp.tid()
        rows = wp.tile_load(R, shape=(tm, kc), offset=(i * tm, 0))
        cols = wp.tile_load(U, shape=(kc, tn), offset=(0, j * tn))
        depth = wp.tile_zeros(shape=(tm, tn), dtype=float)
        wp.tile_matmul(rows, cols, depth)
        wp.tile_store(S, depth, offset=(i * tm, j * tn))

    return multiply_rows


@functools.cache
def eval_kernels(p: int, q: int) -> SimpleNamespace:
    """Kernels for degree (p, q), compiled once per process in one module:
    ``blend_rows_depth``, ``blend_rows``, ``blend_rows_derivative``, ``dense_z``,
    ``evaluate_grid_<mode>`` for each of MODES, ``mask_rows_cpu``, ``evaluate_points``,
    ``measure_landmarks``; the types ``Coeffs`` (p + 1 floats), ``CoeffsXYZ`` ((p + 1) x 3)
    and ``Lanes`` (8 floats)."""
    P, Q = p + 1, q + 1
    Coeffs = wp.types.vector(length=P, dtype=float)
    CoeffsXYZ = wp.types.matrix(shape=(P, 3), dtype=float)
    SlotCoeffs = wp.types.matrix(shape=(MAX_SLOTS, P), dtype=float)
    Lanes = wp.types.vector(length=8, dtype=float)
    module = f"bezier_batch_warp_eval_p{p}_q{q}"
    wp.set_module_options({"enable_backward": False}, module=module)

    @wp.kernel(name="blend_rows_depth", module=module)
    def blend_rows_depth(
        nets: wp.array3d(dtype=wp.vec3),
        row_patch: wp.array2d(dtype=wp.int32),
        row_v: wp.array3d(dtype=float),
        cols: int,
        out_rows: wp.array(dtype=Coeffs),
    ):
        """z row coefficients (F, H, cols) of Coeffs: sum_e sum_j row_v[e, j, i] z[f, r_e cols + c,
        :, j] with nets (F, K, C), row_patch (E, H) patch row r_e or -1, row_v (E, Q, H); thread
        per (f, i, c)."""
        tid = wp.tid()
        c = tid % cols
        fi = tid // cols
        height = row_patch.shape[1]
        i = fi % height
        f = fi // height
        acc = Coeffs()
        for e in range(row_patch.shape[0]):
            r = row_patch[e, i]
            if r >= 0:
                k = r * cols + c
                for jj in range(Q):
                    b = row_v[e, jj, i]
                    for ii in range(P):
                        acc[ii] += b * nets[f, k, ii * Q + jj][2]
        out_rows[tid] = acc

    @wp.kernel(name="dense_z", module=module)
    def dense_z(nets: wp.array3d(dtype=wp.vec3), cols: int, out: wp.array3d(dtype=float)):
        """The nets' z (F, K, C) as dense nets (F, rows Q, cols P): out[f, r Q + jj, c P + ii]
        = z of control point (ii, jj) of patch r cols + c; thread per (f, k, ii Q + jj)."""
        f, k, n = wp.tid()
        r = k // cols
        c = k % cols
        out[f, r * Q + n % Q, c * P + n // Q] = nets[f, k, n][2]

    def rows_kernel(derivative: bool):
        @wp.kernel(name="blend_rows_derivative" if derivative else "blend_rows", module=module)
        def blend_rows(
            nets: wp.array3d(dtype=wp.vec3),
            row_patch: wp.array2d(dtype=wp.int32),
            row_v: wp.array3d(dtype=float),
            row_dv: wp.array3d(dtype=float),
            cols: int,
            out_rows: wp.array(dtype=CoeffsXYZ),
            out_drows: wp.array(dtype=CoeffsXYZ),
        ):
            """xyz row coefficients (F, H, cols) of CoeffsXYZ as in blend_rows_depth; the
            derivative variant also writes their v-derivatives from row_dv (E, Q, H)."""
            tid = wp.tid()
            c = tid % cols
            fi = tid // cols
            height = row_patch.shape[1]
            i = fi % height
            f = fi // height
            acc = CoeffsXYZ()
            dacc = CoeffsXYZ()
            for e in range(row_patch.shape[0]):
                r = row_patch[e, i]
                if r >= 0:
                    k = r * cols + c
                    for jj in range(Q):
                        b = row_v[e, jj, i]
                        db = float(0.0)  # noqa: UP018 (a dynamic variable)
                        if wp.static(derivative):
                            db = row_dv[e, jj, i]
                        for ii in range(P):
                            x = nets[f, k, ii * Q + jj]
                            for d in range(3):
                                acc[ii, d] += b * x[d]
                                if wp.static(derivative):
                                    dacc[ii, d] += db * x[d]
            out_rows[tid] = acc
            if wp.static(derivative):
                out_drows[tid] = dacc

        return blend_rows

    @wp.kernel(name="mask_rows_cpu", module=module)
    def mask_rows_cpu(
        u_axis: wp.array(dtype=float),
        crossings: wp.array(dtype=float),
        crossing_count: wp.array(dtype=wp.int32),
        outlines: int,
        face0: int,
        height: int,
        channels: int,
        at_mask: int,
        out_maps: wp.array(dtype=float),
        out_lanes: wp.array(dtype=Lanes),
    ):
        """The mask channel at_mask of maps (F, H, W, channels), channels 1 or 2, on the CPU:
        a thread per (f, i) row of face face0 + f.

        Fills the runs between the row's ascending crossings (O, H, B), flat: a pixel is inside
        when an odd number of crossings lie right of it. The runs' ends are guessed from the
        grid's uniform columns, then settled by comparing with u_axis (W,). out_maps is the
        maps, flat, and out_lanes the same memory as Lanes: a run is stored 8 floats at a time
        where it covers them (a Warp store costs about the same for 1 or 8 floats), and the
        other channel's floats in it as 0 (the depth matmul writes them afterwards).
        """
        fi = wp.tid()
        f = fi // height
        i = fi - f * height
        width = u_axis.shape[0]
        base = fi * width * channels
        inside = Lanes()  # a run of 1: 1 in the mask channel's lanes
        for lane in range(8):
            if lane % channels == at_mask:
                inside[lane] = 1.0
        outline = int(0)  # noqa: UP018 (a dynamic variable)
        if outlines > 1:
            outline = face0 + f
        line = outline * height + i
        first = line * (crossings.shape[0] // (outlines * height))
        count = crossing_count[line]
        j = int(0)  # noqa: UP018 (a dynamic variable)
        for n in range(count + 1):
            # columns left of crossing n have n crossings left of them
            end = int(width)
            if n < count:
                x = crossings[first + n]
                end = wp.clamp(int(wp.ceil(x * float(width) - 0.5)), j, width)
                while end > j and u_axis[end - 1] >= x:  # exact: u < x, as the reference
                    end -= 1
                while end < width and u_axis[end] < x:
                    end += 1
            value = float((count - n) % 2)
            at = base + j * channels  # the run's floats [at, stop)
            stop = base + end * channels
            while at < stop and at % 8 != 0:
                out_maps[at] = value * inside[at % 8]
                at += 1
            while at + 8 <= stop:
                out_lanes[at // 8] = value * inside
                at += 8
            while at < stop:
                out_maps[at] = value * inside[at % 8]
                at += 1
            j = end

    def grid_kernel(mode: int):
        @wp.kernel(name=f"evaluate_grid_{mode}", module=module)
        def evaluate_grid(
            rows_depth: wp.array(dtype=Coeffs),
            rows: wp.array(dtype=CoeffsXYZ),
            drows: wp.array(dtype=CoeffsXYZ),
            col_patch: wp.array(dtype=wp.int32),
            col_u: wp.array(dtype=Coeffs),
            col_du: wp.array(dtype=Coeffs),
            col_alpha: wp.array(dtype=float),
            row_beta: wp.array(dtype=float),
            u_axis: wp.array(dtype=float),
            crossings: wp.array(dtype=float),
            crossing_count: wp.array(dtype=wp.int32),
            outlines: int,
            face0: int,
            height: int,
            cols: int,
            span: int,
            rows_per_thread: int,
            channels: int,
            at_depth: int,
            at_position: int,
            at_normal: int,
            at_mask: int,
            out_maps: wp.array(dtype=float),
        ):
            """Maps (F, H, W, channels), flat, channel slots at_* (-1 = absent).

            rows* (F, H, cols) from blend_rows*; col_patch (E, W) patch column or -1 and
            col_u / col_du (E, W) of Coeffs, flat, E <= MAX_SLOTS; col_alpha A'/A (W,),
            row_beta B'/B (H,), u_axis (W,); crossings (O, H, B) and crossing_count (O, H),
            flat, of the ``outlines`` O outlines (1: shared, else face face0 + f). Thread per
            (f, group of ``rows_per_thread`` rows, t) for columns j = t, t + T, ... (T threads a
            row, each with ``span`` columns): whole rows with T = 1 on the CPU; one column
            of several rows on a GPU, coalesced, with the column's tables loaded once.
            """
            tid = wp.tid()
            width = u_axis.shape[0]
            slots = col_patch.shape[0] // width
            per_row = (width + span - 1) // span
            groups = (height + rows_per_thread - 1) // rows_per_thread
            jt = tid % per_row
            fg = tid // per_row
            f = fg // groups
            i0 = (fg % groups) * rows_per_thread
            i1 = wp.min(i0 + rows_per_thread, height)
            outline = int(0)  # noqa: UP018 (a dynamic variable)
            if outlines > 1:
                outline = face0 + f
            stride = crossings.shape[0] // (outlines * height)
            for j in range(jt, width, per_row):
                # the column's covering patches and tables, for every row of the thread
                patch = wp.vec4i(-1)
                u = SlotCoeffs()
                du = SlotCoeffs()
                for e in range(wp.static(MAX_SLOTS)):
                    if e < slots:
                        patch[e] = col_patch[e * width + j]
                        u[e] = col_u[e * width + j]
                        if wp.static(mode == 3):
                            du[e] = col_du[e * width + j]
                alpha = float(0.0)  # noqa: UP018 (a dynamic variable)
                if wp.static(mode == 3):
                    alpha = col_alpha[j]
                for i in range(i0, i1):
                    fi = f * height + i
                    at = (fi * width + j) * channels
                    if wp.static(mode == 1):
                        acc = Coeffs()  # p + 1 independent partial sums
                        for e in range(wp.static(MAX_SLOTS)):
                            if patch[e] >= 0:
                                acc += wp.cw_mul(u[e], rows_depth[fi * cols + patch[e]])
                        out_maps[at + at_depth] = wp.dot(acc, Coeffs(1.0))
                    if wp.static(mode >= 2):
                        value = wp.vec3()
                        d_u = wp.vec3()
                        d_v = wp.vec3()
                        for e in range(wp.static(MAX_SLOTS)):
                            if patch[e] >= 0:
                                row = rows[fi * cols + patch[e]]
                                value += u[e] * row
                                if wp.static(mode == 3):
                                    d_u += du[e] * row
                                    d_v += u[e] * drows[fi * cols + patch[e]]
                        if at_depth >= 0:
                            out_maps[at + at_depth] = value[2]
                        if at_position >= 0:
                            out_maps[at + at_position] = value[0]
                            out_maps[at + at_position + 1] = value[1]
                            out_maps[at + at_position + 2] = value[2]
                        if wp.static(mode == 3):
                            normal = wp.cross(d_u - value * alpha, d_v - value * row_beta[i])
                            length = wp.length(normal)
                            if length > 0.0:
                                normal = normal / length
                            else:
                                normal = wp.vec3(0.0, 0.0, 1.0)
                            out_maps[at + at_normal] = normal[0]
                            out_maps[at + at_normal + 1] = normal[1]
                            out_maps[at + at_normal + 2] = normal[2]
                    if at_mask >= 0:
                        line = outline * height + i
                        inside = int(0)  # noqa: UP018 (a dynamic variable)
                        for n in range(crossing_count[line]):
                            if u_axis[j] < crossings[line * stride + n]:
                                inside = 1 - inside
                        out_maps[at + at_mask] = float(inside)

        return evaluate_grid

    kernels = {"blend_rows_depth": blend_rows_depth, "blend_rows": rows_kernel(False)}
    kernels["dense_z"] = dense_z
    kernels["mask_rows_cpu"] = mask_rows_cpu
    kernels["blend_rows_derivative"] = rows_kernel(True)
    kernels.update({f"evaluate_grid_{mode}": grid_kernel(mode) for mode in MODES.values()})
    kernels.update(vars(point_kernels(p, q)))
    kernels.update(Coeffs=Coeffs, CoeffsXYZ=CoeffsXYZ, Lanes=Lanes)
    return SimpleNamespace(**kernels)


@functools.cache
def point_kernels(p: int, q: int) -> SimpleNamespace:
    """``evaluate_points`` and ``measure_landmarks`` for degree (p, q), in a module of their own:
    every fit measures its landmarks, and needs none of the grid kernels."""
    P, Q = p + 1, q + 1
    module = f"bezier_batch_warp_points_p{p}_q{q}"
    wp.set_module_options({"enable_backward": False}, module=module)

    BasisU = wp.types.vector(length=P, dtype=float)
    BasisV = wp.types.vector(length=Q, dtype=float)

    def bernstein(n: int, Basis, name: str):
        """The Warp function ``name``(s) -> Basis: the Bernstein basis of degree n at s,
        C(n, i) s^i (1 - s)^(n - i), by running products."""
        size = n + 1  # a constant bound: the loops unroll (range(n + 1) would not)

        def basis(s: float) -> Basis:
            out = Basis()
            power = float(1.0)  # noqa: UP018 (a dynamic variable)
            binomial = float(1.0)  # noqa: UP018 (a dynamic variable)
            for i in range(size):
                out[i] = binomial * power
                power = power * s
                binomial = binomial * float(n - i) / float(i + 1)
            power = float(1.0)  # noqa: UP018 (a dynamic variable)
            for i in range(size):
                out[n - i] = out[n - i] * power
                power = power * (1.0 - s)
            return out

        return wp.func(basis, name=name, module=module)

    basis_u = bernstein(p, BasisU, "basis_u")
    basis_v = bernstein(q, BasisV, "basis_v")

    @wp.func(module=module)
    def blend_point(
        nets: wp.array3d(dtype=wp.vec3),
        f: int,
        x: wp.vec2,
        windows: wp.array(dtype=wp.vec4),
        cols: int,
        blend: int,
        sigma: float,
    ) -> wp.vec3:
        """S = sum_k w_k S_k / sum_k w_k of face f at x in [0, 1]^2; windows (K,) of patches
        k = r cols + c. The weights are separable, w_k = a_c(s) b_r(t): only the patch rows
        with b_r > 0 test their columns."""
        total = wp.vec3()
        weight = float(0.0)  # noqa: UP018 (a dynamic variable)
        for r in range(windows.shape[0] // cols):
            win = windows[r * cols]
            t = (x[1] - win[2]) / (win[3] - win[2])
            b = blend_weight(t, blend, sigma)
            if b > 0.0:
                bt = basis_v(t)
                for c in range(cols):
                    k = r * cols + c
                    win = windows[k]
                    s = (x[0] - win[0]) / (win[1] - win[0])
                    w = blend_weight(s, blend, sigma) * b
                    if w > 0.0:
                        bs = basis_u(s)
                        value = wp.vec3()
                        for ii in range(P):
                            row = wp.vec3()
                            for j in range(Q):
                                row += bt[j] * nets[f, k, ii * Q + j]
                            value += bs[ii] * row
                        total += w * value
                        weight += w
        return total / weight

    @wp.kernel(name="evaluate_points", module=module)
    def evaluate_points(
        nets: wp.array3d(dtype=wp.vec3),
        uv: wp.array2d(dtype=wp.vec2),
        windows: wp.array(dtype=wp.vec4),
        cols: int,
        blend: int,
        sigma: float,
        out_points: wp.array2d(dtype=wp.vec3),
    ):
        """Surface points (F, N) at uv (F or 1, N); thread per (f, n)."""
        f, n = wp.tid()
        row = wp.min(f, uv.shape[0] - 1)
        out_points[f, n] = blend_point(nets, f, uv[row, n], windows, cols, blend, sigma)

    @wp.kernel(name="measure_landmarks", module=module)
    def measure_landmarks(
        nets: wp.array3d(dtype=wp.vec3),
        uv: wp.array2d(dtype=wp.vec2),
        points: wp.array2d(dtype=wp.vec3),
        windows: wp.array(dtype=wp.vec4),
        cols: int,
        blend: int,
        sigma: float,
        out_errors: wp.array2d(dtype=float),
        out_rmse: wp.array(dtype=float),
        out_max: wp.array(dtype=float),
    ):
        """|S(uv) - X| (F, L) at landmarks uv (F or 1, L), points (F, L), and per face the RMSE
        and the maximum (F,); thread per face."""
        f = wp.tid()
        row = wp.min(f, uv.shape[0] - 1)
        total = float(0.0)  # noqa: UP018 (a dynamic variable)
        largest = float(0.0)  # noqa: UP018 (a dynamic variable)
        for m in range(points.shape[1]):
            error = wp.length(
                blend_point(nets, f, uv[row, m], windows, cols, blend, sigma) - points[f, m]
            )
            out_errors[f, m] = error
            total += error * error
            largest = wp.max(largest, error)
        out_rmse[f] = wp.sqrt(total / float(points.shape[1]))
        out_max[f] = largest

    return SimpleNamespace(evaluate_points=evaluate_points, measure_landmarks=measure_landmarks)

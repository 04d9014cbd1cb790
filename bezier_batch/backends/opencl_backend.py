"""OpenCL backend: the kernels of ``kernels/opencl`` through pyopencl, on any OpenCL device.

Device names: ``opencl[:<platform substring>[:<device index>]]``, e.g. ``opencl:Portable:0``
(PoCL on the CPU) or ``opencl:NVIDIA``; the platform substring is matched case-insensitively and
the index counts that platform's devices. Without one, ``BEZIER_BATCH_OPENCL_DEVICE`` (the same
syntax, with or without the ``opencl:`` prefix) chooses; without that, the first GPU, else the
first device, that can build kernels (PoCL built with an LLVM older than the CPU cannot).

Precision: grid evaluation is float32. The fit (normal equations, Cholesky solve), the shared
operator product, local coordinates and the mask's edge crossings run in float64 where the device
has cl_khr_fp64 (the mask then matches the reference bit for bit). Elsewhere they are float32:
the fit then sums its normal equations in double-float pairs, factors them by a float32
Cholesky and takes one step of iterative refinement with a double-float residual, which keeps
fit + evaluate within 1e-4 of the reference for condition numbers up to about 1e6 (the paper's
ridge of 1e-9 gives 1e7..1e8 and needs float64). Per-face fits report ``cond`` as an estimate
from below (power iterations on A and A^-1 with the Cholesky factor, within a factor 2).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .. import reference, render, systems
from ..config import CHANNELS, FitConfig, GridSpec
from ..kernel_sources import kernel_dir
from ..reference import ControlNets
from . import BackendUnavailable, check_maps_buffer, no_wait

ENV_DEVICE = "BEZIER_BATCH_OPENCL_DEVICE"
INSTALL_HINT = (
    "install an OpenCL platform: pip install pocl-binary-distribution (PoCL, CPU), or "
    "apt-get install pocl-opencl-icd, or your GPU vendor's OpenCL driver"
)
LOCAL_SIZE = 64  # work-items per work-group along the fastest axis (one compile per size)
DENSE_ROWS = 8  # rows a work-item of evaluate_dense computes (as in evaluate_grid.cl)
CHUNK_BYTES = 256 << 20  # device memory per chunk of faces; buffers are reused across chunks


def _pyopencl():
    try:
        import pyopencl
    except ImportError as exc:
        raise BackendUnavailable(
            f"the opencl backend needs pyopencl: pip install pyopencl, then {INSTALL_HINT}"
        ) from exc
    return pyopencl


def _devices(cl) -> list[tuple[str, list]]:
    """(platform name, its devices) for every platform that has devices; raises if none."""
    try:
        platforms = cl.get_platforms()
    except cl.Error:  # no ICD loader entry: CL_PLATFORM_NOT_FOUND_KHR
        platforms = []
    found = []
    for platform in platforms:
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        if devices:
            found.append((platform.name.strip(), devices))
    if not found:
        raise BackendUnavailable(f"no OpenCL platform with a device was found: {INSTALL_HINT}")
    return found


def _token(name: str, names: list[str]) -> str:
    """The platform's first word when it names no other platform, else its whole name."""
    word = name.split()[0] if name.split() else name
    clash = {n for n in names if word.lower() in n.lower()}
    return word if len(clash) == 1 else name


def _named(found: list[tuple[str, list]]) -> list[tuple[str, object]]:
    """(backend name, device) for every device. The index counts devices over all platforms of
    one name, so two installed copies of one driver (two PoCL ICDs) give distinct names."""
    names = [name for name, _ in found]
    seen: dict[str, int] = {}
    named = []
    for name, devices in found:
        token = _token(name, names)
        for device in devices:
            index = seen.get(token, 0)
            seen[token] = index + 1
            named.append((f"opencl:{token}:{index}", device))
    return named


def device_names() -> list[str]:
    """One backend name per available OpenCL device, e.g. ``opencl:Portable:0``; [] if none."""
    try:
        found = _devices(_pyopencl())
    except BackendUnavailable:
        return []
    return [name for name, _ in _named(found)]


def select_device(cl, spec: str | None):
    """(device, backend name) for ``<platform substring>[:<index>]``, else the environment's.

    The index counts the devices of every platform whose name holds the substring (default 0);
    without a spec: the first GPU, else the first device, that builds kernels (``_compiles``);
    a named device that cannot is refused (BackendUnavailable)."""
    named = _named(_devices(cl))
    spec = spec or os.environ.get(ENV_DEVICE, "")
    if spec.lower().startswith("opencl:"):
        spec = spec[len("opencl:") :]
    listing = ", ".join(name for name, _ in named)
    if not spec:  # GPUs first, then the rest; the first that can build kernels
        ordered = sorted(named, key=lambda item: not item[1].type & cl.device_type.GPU)
        for name, device in ordered:
            if _compiles(cl, device):
                return device, name
        raise BackendUnavailable(unknown_cpu_message(ordered[0][1]))
    wanted, _, index_text = spec.partition(":")
    try:
        index = int(index_text) if index_text else 0
    except ValueError:
        raise BackendUnavailable(
            f"OpenCL device index must be an integer, got {index_text!r} in {spec!r}"
        ) from None
    matches = [(name, d) for name, d in named if wanted.lower() in d.platform.name.strip().lower()]
    if not matches:
        raise BackendUnavailable(f"no OpenCL platform matches {wanted!r}; devices here: {listing}")
    if not 0 <= index < len(matches):
        raise BackendUnavailable(
            f"OpenCL platform {wanted!r} has {len(matches)} device(s), no index {index}; "
            f"devices here: {listing}"
        )
    name, device = matches[index]
    if not _compiles(cl, device):  # refused now, not face by face once the run is going
        raise BackendUnavailable(unknown_cpu_message(device))
    return device, name


def unknown_cpu_message(device) -> str:
    """Why ``device`` (PoCL on a CPU newer than its LLVM) cannot build, and the way out."""
    platform = device.platform.version.strip()
    return (
        f"OpenCL device {device.name.strip()!r} cannot compile kernels: its PoCL ({platform}) "
        "was built with an LLVM that does not know this CPU and asks for target CPU 'generic'. "
        "Install a PoCL whose LLVM does (Debian's: apt-get install pocl-opencl-icd), then choose "
        "it by platform name, e.g. --backend opencl:Portable:N (bezier-batch info lists the "
        f"devices), or set {ENV_DEVICE}"
    )


def _compiles(cl, device) -> bool:
    """Whether ``device`` builds a trivial kernel (False only for PoCL's unknown-CPU error)."""
    try:
        program(cl, _context(cl, device), device, None, ())
    except BackendUnavailable:
        return False
    return True


@dataclass
class Program:
    """A built program with each kernel's work-group size (``local``: name -> size)."""

    program: object
    local: dict


_CONTEXTS: dict = {}  # device -> context, shared by every backend on the device
_PROGRAMS: dict = {}  # (context, file, options) -> Program: built once per context


def _context(cl, device):
    if device not in _CONTEXTS:
        _CONTEXTS[device] = cl.Context([device])
    return _CONTEXTS[device]


PROBE = "__kernel void probe(__global int *out) { out[get_global_id(0)] = 1; }"


def program(cl, context, device, file: str | None, options: tuple[str, ...]) -> Program:
    """``kernels/opencl/<file>`` built with ``options`` (plus -I for its headers), memoised;
    ``file`` None builds ``PROBE``."""
    key = (context, file, options)
    if key not in _PROGRAMS:
        folder = kernel_dir() / "opencl"
        source = PROBE if file is None else (folder / file).read_text()
        try:
            built = cl.Program(context, source).build(options=[f"-I{folder}", *options])
        except cl.RuntimeError as exc:
            if "unknown target CPU" in str(exc):  # PoCL's LLVM predates this CPU
                raise BackendUnavailable(unknown_cpu_message(device)) from None
            raise
        info = cl.kernel_work_group_info.WORK_GROUP_SIZE
        local = {
            k.function_name: 1
            << (min(LOCAL_SIZE, k.get_work_group_info(info, device)).bit_length() - 1)
            for k in built.all_kernels()
        }
        _PROGRAMS[key] = Program(built, local)
    return _PROGRAMS[key]


def _axis_table(config: FitConfig, axis: str, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-point slots of the patch columns (u) or rows (v) whose blend factor is > 0.

    Returns index (S, N) int32, the patch column/row of each slot, and table (S, 2, n+1, N)
    float32: (a / sum a) * Bernstein and its derivative along the axis, in float64 before
    rounding; unused slots have index 0 and a zero table.
    """
    layout, degree = config.layout, config.degree[0 if axis == "u" else 1]
    windows = config.layout.windows()
    bounds = windows[: layout.cols, 0:2] if axis == "u" else windows[:: layout.cols, 2:4]
    lo, hi = bounds[:, :1], bounds[:, 1:]
    s = (x[None] - lo) / (hi - lo)  # (P, N), as reference.local
    a, da = reference.blend_factor(s, config)
    da = da / (hi - lo)
    total, slope = a.sum(0), da.sum(0)
    share = a / total
    dshare = (da - share * slope) / total
    basis = reference.bernstein(degree, s)
    dbasis = reference.bernstein_derivative(degree, s) / (hi - lo)[..., None]
    used = a > 0
    slot = np.cumsum(used, axis=0) - 1
    patch, point = np.nonzero(used)
    at = slot[patch, point]
    index = np.zeros((int(used.sum(0).max()), x.size), np.int32)
    table = np.zeros((index.shape[0], 2, degree + 1, x.size), np.float32)
    index[at, point] = patch
    table[at, 0, :, point] = (share[..., None] * basis)[patch, point]
    table[at, 1, :, point] = (dshare[..., None] * basis + share[..., None] * dbasis)[patch, point]
    return index, table


class OpenCLBackend:
    """Fit and evaluate with OpenCL kernels on one device (see the module docstring).

    ``device``: ``<platform substring>[:<index>]`` or None; ``fp64``: None uses float64 where
    the device has it, False forces the float32 path; ``chunk_bytes``: device memory per chunk.
    Backends on one device share its context and built programs; each has its own queue,
    kernel handles and buffers, so several can run in parallel threads (one instance is not
    thread-safe). ``evaluation``: "auto" evaluates depth and depth + mask maps (W a multiple of
    4) as a dense product (``evaluate_dense``), the rest with ``evaluate_grid``; "grid" uses
    ``evaluate_grid`` for all (the previous kernel, for the benchmark).
    """

    evaluation = "auto"

    def __init__(
        self, device: str | None = None, *, fp64: bool | None = None, chunk_bytes: int = CHUNK_BYTES
    ):
        self._cl = cl = _pyopencl()
        self.device, self.name = select_device(cl, device)
        has_fp64 = "cl_khr_fp64" in self.device.extensions.split()
        if fp64 and not has_fp64:
            raise BackendUnavailable(f"{self.device.name} has no cl_khr_fp64 (float64)")
        self.fp64 = has_fp64 if fp64 is None else fp64
        self.real = np.float64 if self.fp64 else np.float32
        self.context = _context(cl, self.device)
        self.queue = cl.CommandQueue(self.context, self.device)
        self.chunk_bytes = chunk_bytes
        self._buffers: dict = {}
        self._kernels: dict = {}  # (program, name) -> kernel handle

    # -- device plumbing ---------------------------------------------------------------------

    def _program(self, file: str, degree: tuple[int, int] | None, *defines: str) -> Program:
        options = (f"-DDEG_U={degree[0]}", f"-DDEG_V={degree[1]}") if degree else ()
        options += (*defines, "-DBB_FP64") if self.fp64 else defines
        return program(self._cl, self.context, self.device, file, options)

    def _buffer(self, key: str, nbytes: int):
        """The reusable device buffer ``key`` of at least ``nbytes``."""
        buffer = self._buffers.get(key)
        if buffer is None or buffer.size < nbytes:
            buffer = self._cl.Buffer(self.context, self._cl.mem_flags.READ_WRITE, max(nbytes, 4))
            self._buffers[key] = buffer
        return buffer

    def _upload(self, key: str, array: np.ndarray, dtype):
        array = np.ascontiguousarray(array, dtype)
        buffer = self._buffer(key, array.nbytes)
        self._cl.enqueue_copy(self.queue, buffer, array, is_blocking=True)
        return buffer

    def _download(self, buffer, out: np.ndarray) -> None:
        self._cl.enqueue_copy(self.queue, out, buffer, is_blocking=True)

    def _launch(self, prog: Program, name: str, shape: tuple[int, ...], *args) -> None:
        """Run kernel ``name`` over ``shape`` (fastest axis first, padded to the group size)."""
        local = (prog.local[name],) + (1,) * (len(shape) - 1)
        padded = (-(-shape[0] // local[0]) * local[0],) + tuple(shape[1:])
        args = [np.int32(a) if isinstance(a, int) else a for a in args]
        key = (id(prog), name)  # programs live as long as the process
        if key not in self._kernels:
            self._kernels[key] = self._cl.Kernel(prog.program, name)
        self._kernels[key](self.queue, padded, local, *args)

    def _chunk(self, per_face: int) -> int:
        return max(1, self.chunk_bytes // max(per_face, 1))

    # -- fit ---------------------------------------------------------------------------------

    def fit(
        self,
        uv: np.ndarray,
        points: np.ndarray,
        config: FitConfig,
        weights: np.ndarray | None = None,
    ) -> ControlNets:
        """Control nets (F, K, p+1, q+1, 3) of (F, L, 3) points at (F, L, 2) or (L, 2) uv."""
        systems.require_fixed(config)
        uv, points = np.asarray(uv, np.float64), np.asarray(points, np.float64)
        weights = np.ones(uv.shape[:-1]) if weights is None else np.asarray(weights, np.float64)
        if config.fit == "coupled" and not (uv.ndim == 2 and weights.ndim == 1):
            return systems.fit(uv, points, config, weights)  # per face: float64 on the host
        faces, k = points.shape[0], config.layout.count
        p, q = config.degree
        if uv.ndim == 2 and weights.ndim == 1:
            nets, counts, cond = self._fit_shared(uv, points, config, weights)
        else:
            uv = np.broadcast_to(uv, points.shape[:2] + (2,))
            weights = np.broadcast_to(weights, points.shape[:2])
            nets, counts, cond = self._fit_faces(uv, points, config, weights)
        return ControlNets(config, nets.reshape(faces, k, p + 1, q + 1, 3), counts, cond)

    def _fit_shared(self, uv, points, config, weights):
        """One float64 operator (K, C, L) on the host, one product per face on the device."""
        operator, counts, cond = systems.shared_operator(uv, weights, config)  # (K, C, L)
        rows = operator.shape[0] * operator.shape[1]
        faces, landmarks = points.shape[:2]
        prog = self._program("fit.cl", config.degree)
        op = self._upload("operator", operator.reshape(rows, landmarks).T, self.real)
        size = np.dtype(self.real).itemsize
        chunk = self._chunk((landmarks + rows) * 3 * size)
        nets = np.empty((faces, rows, 3), self.real)
        for lo in range(0, faces, chunk):
            part = points[lo : lo + chunk]
            n = part.shape[0]
            x = self._upload("points", part, self.real)
            out = self._buffer("nets", n * rows * 3 * size)
            self._launch(prog, "fit_shared", (n * rows,), n, rows, landmarks, op, x, out)
            self._download(out, nets[lo : lo + n])
        shape = (faces, config.layout.count)
        cond = np.broadcast_to(cond, shape).copy()
        return nets.astype(np.float64), np.broadcast_to(counts, shape).copy(), cond

    def _fit_faces(self, uv, points, config, weights):
        """Normal equations and Cholesky solves of every (face, patch) on the device."""
        faces, landmarks = points.shape[:2]
        k, c = config.layout.count, config.coefficients
        p, q = config.degree
        windows = config.layout.windows()
        area = (windows[:, 1] - windows[:, 0]) * (windows[:, 3] - windows[:, 2])
        penalty = config.ridge * np.eye(c) + config.smoothness * reference.smoothness_matrix(p, q)
        prog = self._program("fit.cl", config.degree)
        win = self._upload("windows", windows, self.real)
        pen = self._upload("penalty", penalty[np.tril_indices(c)], self.real)
        size = np.dtype(self.real).itemsize
        chunk = self._chunk(landmarks * 6 * size + k * (c * 3 + 2) * size)
        nets = np.empty((faces, k, c, 3), self.real)
        cond = np.empty((faces, k), self.real)
        counts = np.empty((faces, k), np.int32)
        for lo in range(0, faces, chunk):
            sl = slice(lo, lo + chunk)
            n = points[sl].shape[0]
            args = [
                self._upload("uv", uv[sl], self.real),
                self._upload("points", points[sl], self.real),
                self._upload("weights", weights[sl], self.real),
                win,
                pen,
                self._upload("scale", weights[sl].sum(-1)[:, None] * area, self.real),
                self._buffer("nets", nets[sl].nbytes),
                self._buffer("cond", cond[sl].nbytes),
                self._buffer("counts", counts[sl].nbytes),
            ]
            self._launch(prog, "fit_patches", (n * k,), n, landmarks, k, *args)
            for buffer, out in zip(args[-3:], (nets, cond, counts), strict=True):
                self._download(buffer, out[sl])
        return nets.astype(np.float64), counts.astype(np.int64), cond.astype(np.float64)

    # -- evaluation --------------------------------------------------------------------------

    def evaluate(self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...]) -> np.ndarray:
        """Blended maps (F, H, W, C) float32, channels stacked in the order given."""
        out = np.empty((nets.faces, *grid.shape, reference.channel_width(channels)), np.float32)
        self._evaluate(nets, grid, channels, out)
        return out

    def host_array(self, shape: tuple[int, ...], memory=None) -> np.ndarray:
        """An empty float32 host array for ``evaluate_async``, on ``memory`` (a writable
        buffer, e.g. shared memory) when given."""
        if memory is None:
            return np.empty(shape, np.float32)
        return np.ndarray(shape, np.float32, buffer=memory)

    def evaluate_async(
        self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...], out: np.ndarray
    ):
        """``evaluate`` into host ``out`` (F, H, W, C) float32 (the dispatcher recycles such
        buffers); synchronous, so the returned wait has nothing to wait for."""
        check_maps_buffer(out, nets, grid, channels)
        self._evaluate(nets, grid, channels, out)
        return no_wait

    def evaluate_device(self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...]):
        """The maps of ``evaluate`` left on the device: a buffer of (F, H, W, C) float32, all
        faces in one chunk (for chaining on the device and device-side timing)."""
        buffer = self._evaluate(nets, grid, channels, None)
        self.queue.finish()
        return buffer

    def _evaluate(self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...], out):
        """Run the grid kernels chunk by chunk, downloading each into ``out`` (F, H, W, C), or
        with ``out`` None in one chunk; returns the maps' device buffer."""
        config = nets.config
        faces, (height, width) = nets.faces, grid.shape
        rows, cols = config.layout.rows, config.layout.cols
        offsets, stacked = {}, 0
        for name in channels:
            offsets[name], stacked = stacked, stacked + CHANNELS[name]
        defines = [f"-DNCH={stacked}"] + [f"-DOFF_{n.upper()}={o}" for n, o in offsets.items()]
        stride = -(-width // LOCAL_SIZE) * LOCAL_SIZE  # tables padded to whole work-groups
        u, v = grid.axes()
        ucol, utab = _axis_table(config, "u", np.pad(u, (0, stride - width), mode="edge"))
        utab[..., width:] = 0.0
        vrow, vtab = _axis_table(config, "v", v)
        defines.append(f"-DNSU={ucol.shape[0]}")
        surface = any(n in offsets for n in ("depth", "position", "normal"))
        dense = self.evaluation != "grid" and width % 4 == 0
        dense = dense and tuple(channels) in (("depth",), ("depth", "mask"))
        if dense:  # the column tables by patch column, 4 columns a float4 (see evaluate_dense)
            kc = cols * (config.degree[0] + 1)
            defines.append(f"-DKC={kc}")
            table = np.zeros((cols, config.degree[0] + 1, width), np.float32)
            column = np.arange(width)
            for slot in range(ucol.shape[0]):  # unused slots add zeros
                weights = utab[slot, 0, :, :width].T
                np.add.at(table, (ucol[slot, :width], slice(None), column), weights)
            dense_table = self._upload("col4", table.reshape(kc, width), np.float32)
        tables = [
            self._upload("ucol", ucol, np.int32),
            self._upload("utab", utab, np.float32),
            self._upload("vrow", vrow, np.int32),
            self._upload("vtab", vtab, np.float32),
        ]
        mask = "mask" in offsets
        if mask and nets.outline is None:
            raise ValueError(
                "the mask channel needs the face outline: fit through bezier_batch.fit"
            )
        shared_outline = mask and nets.outline.shape[0] == 1
        vertices = nets.outline.shape[1] if mask else 0
        rows_floats = height * cols * config.coefficients * 3  # at most, per face
        net_floats = config.layout.count * config.coefficients * 3
        per_face = 4 * (height * width * stacked + rows_floats + net_floats)
        per_face += height * vertices * np.dtype(self.real).itemsize
        crossings, most = None, 0
        if shared_outline:
            crossings, most = self._crossings(nets.outline, height)
        chunk = self._chunk(per_face) if out is not None else max(faces, 1)
        for lo in range(0, faces, chunk):
            n = min(chunk, faces - lo)
            if mask and not shared_outline:
                crossings, most = self._crossings(nets.outline[lo : lo + n], height)
            prog = self._program("evaluate_grid.cl", config.degree, *defines, f"-DNCROSS={most}")
            row = None
            if surface:
                net = self._upload("nets32", nets.nets[lo : lo + n], np.float32)
                row = self._buffer("rows", n * rows_floats * 4)
                self._launch(
                    prog,
                    "blend_rows",
                    (n * height * cols,),
                    n,
                    height,
                    rows,
                    cols,
                    vrow.shape[0],
                    tables[2],
                    tables[3],
                    net,
                    row,
                )
            result = self._buffer("maps", n * height * width * stacked * 4)
            if dense:
                groups = width // 4
                shape = (groups, -(-height // DENSE_ROWS), n)
                args = (height, groups, dense_table, row, crossings, vertices)
                self._launch(prog, "evaluate_dense", shape, *args, int(not shared_outline), result)
                if out is not None:
                    self._download(result, out[lo : lo + n])
                continue
            self._launch(
                prog,
                "evaluate_grid",
                (stride, height, n),
                height,
                width,
                stride,
                cols,
                tables[0],
                tables[1],
                row,
                crossings,
                vertices,
                0 if shared_outline else 1,
                result,
            )
            if out is not None:
                self._download(result, out[lo : lo + n])
        return self._buffer("maps", 0)

    def _crossings(self, outline: np.ndarray, height: int):
        """Device buffer of the outlines' edge crossings (O, H, B) and the most in any row."""
        count, vertices = outline.shape[:2]
        prog = self._program("outline.cl", None)
        poly = self._upload("outline", outline, self.real)
        size = np.dtype(self.real).itemsize
        crossings = self._buffer("crossings", count * height * vertices * size)
        counts = self._buffer("crossing_counts", count * height * 4)
        self._launch(
            prog,
            "cross_outline",
            (count * height,),
            count,
            height,
            vertices,
            poly,
            crossings,
            counts,
        )
        most = np.empty(count * height, np.int32)
        self._download(counts, most)
        return crossings, int(most.max())

    def rasterise(self, vertices: np.ndarray, valid: np.ndarray, box: np.ndarray, grid: GridSpec):
        """``render.rasterise`` by ``kernels/opencl/render.cl`` (float32): the same (covered
        (F, H, W), index (F, H, W, 3), weight (F, H, W, 3)) on the host, faces in chunks."""
        cl, prog = self._cl, self._program("render.cl", None)
        tris = render.triangles(valid)
        faces, flat = vertices.shape[0], vertices.reshape(vertices.shape[0], -1, 3)
        pixels = grid.height * grid.width
        won = np.empty((faces, *grid.shape), np.int32)
        weight = np.empty((faces, *grid.shape, 3), np.float32)
        if len(tris) == 0:
            won.fill(-1)
            weight.fill(0.0)
        triangles = self._upload("render_tris", tris, np.int32)
        chunk = self._chunk(flat.shape[1] * 12 + pixels * 20)
        for lo in range(0, faces if len(tris) else 0, chunk):
            n = min(chunk, faces - lo)
            points = np.empty((n, flat.shape[1], 3), np.float32)
            for f in range(n):  # column, row (pixel units) and z of each vertex
                points[f, :, :2] = render.pixel_coordinates(flat[lo + f], box[lo + f], grid)
            points[..., 2] = flat[lo : lo + n, :, 2]
            buffers = [
                self._upload("render_points", points, np.float32),
                self._buffer("render_depth", n * pixels * 4),
                self._buffer("render_winner", n * pixels * 4),
                self._buffer("render_weight", n * pixels * 12),
            ]
            cl.enqueue_fill_buffer(self.queue, buffers[1], np.int32(-(2**31)), 0, n * pixels * 4)
            cl.enqueue_fill_buffer(self.queue, buffers[2], np.int32(-1), 0, n * pixels * 4)
            for stage in range(3):  # NEAREST, CLAIM, WEIGH
                self._launch(
                    prog,
                    "rasterise_pass",
                    (len(tris), n),
                    len(tris),
                    flat.shape[1],
                    grid.height,
                    grid.width,
                    stage,
                    buffers[0],
                    triangles,
                    *buffers[1:],
                )
            self._download(buffers[2], won[lo : lo + n])
            self._download(buffers[3], weight[lo : lo + n])
        covered = won >= 0
        index = np.where(covered[..., None], tris[np.maximum(won, 0)], 0)
        return covered, index, np.where(covered[..., None], weight, 0.0)

    def evaluate_points(self, nets: ControlNets, uv: np.ndarray) -> np.ndarray:
        """Blended surface (F, N, 3) float32 at (N, 2) or (F, N, 2) points in [0, 1]^2."""
        config = nets.config
        uv = np.asarray(uv, np.float64)
        faces, count = nets.faces, uv.shape[-2]
        blend = ("-DBLEND_GAUSSIAN",) if config.blend == "gaussian" else ()
        prog = self._program("evaluate_points.cl", config.degree, *blend)
        windows = self._upload("windows", config.layout.windows(), self.real)
        out = np.empty((faces, count, 3), np.float32)
        size = np.dtype(self.real).itemsize
        chunk = self._chunk(count * (2 * size + 12) + nets.nets[0].size * 4)
        shared = uv.ndim == 2
        points = self._upload("uv", uv, self.real) if shared else None
        for lo in range(0, faces, chunk):
            n = min(chunk, faces - lo)
            if not shared:
                points = self._upload("uv", uv[lo : lo + n], self.real)
            net = self._upload("nets32", nets.nets[lo : lo + n], np.float32)
            result = self._buffer("points_out", n * count * 12)
            self._launch(
                prog,
                "evaluate_points",
                (count, n),
                n,
                count,
                0 if shared else 1,
                config.layout.rows,
                config.layout.cols,
                self.real(config.sigma),
                points,
                windows,
                net,
                result,
            )
            self._download(result, out[lo : lo + n])
        return out

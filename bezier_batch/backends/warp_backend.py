"""Warp backends: ``warp-cpu`` (Warp's CPU device) and ``warp-cuda[:N]`` (a CUDA GPU).

Host arrays cross the Protocol (float64 in, float32 out); on the device the data are float32
and the fit's normal equations are assembled and solved in float64. Fitted nets stay on the
device: ``fit`` remembers the device array of each ControlNets it returns (keyed by its nets
array, which is made read-only), so ``evaluate`` of those nets uploads nothing. The ``*_arrays``
methods take and return device arrays, for callers that chain work on the device (the
dispatcher, the benchmark).

Device layouts: uv (F, L) vec2, points (F, L) vec3, weights (F, L) float32; nets (F, K, C)
vec3 with C = (p + 1) (q + 1), c = i (q + 1) + j; maps (F, H, W, channels) float32.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import hashlib
import math
import os
import threading
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cache

import numpy as np

from .. import reference, render, surface, systems
from ..config import CHANNELS, FitConfig, GridSpec
from ..kernel_sources import load_module
from ..native import dropping_native_stderr
from ..reference import ControlNets
from . import BackendUnavailable, check_maps_buffer, no_wait, verbose

CU_MEMHOSTREGISTER_PORTABLE = 1
COND_ITERATIONS = 10  # inverse iterations of the condition-number estimate (and 6 power)
ROWS_BUDGET = 1 << 28  # bytes of per-row coefficients in flight during one evaluate launch
MAX_LAUNCH_ELEMENTS = (1 << 31) - 1  # kernels index flat outputs with 32-bit integers
FIT_SCRATCH_BYTES = 1 << 30  # scratch of the staged fit's chunk (moments, lists, factors)
FIT_MAX_LANDMARKS = 2048  # per-face fits of more landmarks a face take fit_patches (v3)
#: a shared operator is applied in float32 (``fit_shared32``) when every row's sum of |entries|
#: is at most this; measured against float64 on synthetic faces, largest error / largest net
#: (``bench/shared_float32_probe.py``): row sums 17-34 (the canonical 4 x 4 patch and 4 x 4,
#: 10 x 10 coupled operators) 5.1e-7 to 1.0e-6, 262 (no smoothness) 1.0e-6; the paper's
#: operators (ridge 1e-9: 2,886 at 4 x 4, 5,122 at 8 x 8) 8.6e-6 and 1.3e-5, so they keep
#: float64 (``fit_shared``)
SHARED_FLOAT32_ROWSUM = 1e3
# Warp's CPU tiles keep their "shared memory" behind one static pointer (tile.h: not
# thread_local on x86), so CPU launches of tile kernels from two threads at once corrupt each
# other (seen: segfaults with the face split); they take turns under this lock
_CPU_TILES = threading.Lock()
CPU_FIT_CHUNK = 128  # faces per assemble_patches launch on the CPU
GPU_ROWS = 4  # rows per GPU evaluate thread (one column each: a warp's stores stay coalesced)
# multiply-adds of one CPU depth matmul: OpenBLAS runs calls this small on the calling thread;
# larger ones went multi-threaded and, called from two threads at once, 2-4x slower
BLAS_BLOCK = 1 << 19


def _warp():
    """Warp, initialised (once: see ``_start``)."""
    collecting = gc.isenabled()
    gc.disable()  # its import makes ~85 k objects, all long-lived: collections there are waste
    try:
        import warp as wp
    except ImportError as exc:
        raise BackendUnavailable(
            f"the warp backends need NVIDIA Warp, which does not import here ({exc}): "
            "pip install warp-lang, or use backend 'numpy'"
        ) from None
    finally:
        if collecting:
            gc.enable()
    return _start(wp)


@cache
def _start(wp):
    """Initialise Warp, silent unless ``backends.set_verbose(True)``; returns it."""
    loud = verbose()
    if hasattr(wp, "LOG_INFO"):  # Warp >= 1.20: a log level instead of config.quiet
        wp.config.log_level = wp.LOG_INFO if loud else wp.LOG_WARNING
    else:
        wp.config.quiet = not loud
    if loud:
        wp.init()
    else:  # its native library prints this warning on every machine without a GPU
        with dropping_native_stderr("Could not find or load the NVIDIA CUDA driver"):
            wp.init()
    # Warp's import leaves ~85 k long-lived objects (its table of builtins): in the permanent
    # generation, no later collection walks them, nor the one at the interpreter's exit
    # (0.2 s of a process's life on the 2-core machine; the import without collections: 0.06 s)
    gc.freeze()
    return wp


def cuda_backend(device: str | None = None) -> WarpBackend:
    """``warp-cuda`` on GPU ``device`` (an ordinal such as "1", or "cuda:1"; default 0)."""
    wp = _warp()
    if not wp.is_cuda_available():
        raise BackendUnavailable(
            "warp-cuda needs a CUDA GPU and NVIDIA driver visible to Warp, and none is here "
            "(check nvidia-smi and CUDA_VISIBLE_DEVICES); use warp-cpu or numpy instead"
        )
    text = (device or "0").removeprefix("cuda:")
    count = wp.get_cuda_device_count()
    if not text.isdigit() or int(text) >= count:
        raise BackendUnavailable(
            f"warp-cuda:{device}: no such GPU; choose an ordinal 0..{count - 1} (warp-cuda:N)"
        )
    return _backend(f"warp-cuda:{int(text)}", f"cuda:{int(text)}")


def cpu_backend(device: str | None = None) -> WarpBackend:
    """``warp-cpu``: Warp's CPU device."""
    _warp()
    if device not in (None, "cpu"):
        raise BackendUnavailable(f"warp-cpu runs on Warp's CPU device only, not {device!r}")
    return _backend("warp-cpu", "cpu")


@cache
def _backend(name: str, device: str) -> WarpBackend:
    return WarpBackend(name, device)


@dataclass(frozen=True)
class DeviceNets:
    """Fitted nets on the device: nets (F, K, C) vec3, counts (F, K) int32, cond (F, K)."""

    nets: object
    counts: object
    cond: object


@dataclass(frozen=True)
class GridTables:
    """Separable column and row tables of one (config, grid) on the device (see warp_eval)."""

    col_patch: object  # (E, W) int32, flat
    col_u: object  # (E, W) of Coeffs (P floats), flat
    col_du: object
    col_alpha: object  # (W,)
    row_patch: object  # (E, H) int32
    row_v: object  # (E, Q, H)
    row_dv: object
    row_beta: object  # (H,)
    u_axis: object  # (W,)
    v_axis: object  # (H,)
    col_dense: np.ndarray | None  # CPU: (cols (p + 1), W) float32 host, col_u by patch column
    row_dense: np.ndarray | None  # CPU: (H, rows (q + 1)) float32 host, row_v by patch row
    col4: object  # (cols (p + 1), G) vec4: col_u by patch column, 4 columns each, G = ceil(W / 4)
    dcol4: object  # the same of col_du
    alpha4: object  # (G,) vec4 of col_alpha
    u4: object  # (G,) vec4 of u_axis (2 past W: never inside an outline)
    k_span: object  # (G,) vec2i: the k range of the patch columns covering each 4 columns
    u_dense: object  # (cols (p + 1), W) 2-D: col_u by patch column (evaluate_product's U)
    v_dense: object  # (H, rows (q + 1)) 2-D: row_v by patch row (evaluate_product's V)


@dataclass(frozen=True)
class SharedOperator:
    """Regularised pseudo-inverse of a shared parameterisation, per patch: operator (K, M) of
    C float64 on the landmarks ``members`` (K, M) inside each window; ``operator32`` the same
    in float32, or None where its rounding would show (``SHARED_FLOAT32_ROWSUM``); counts and
    cond (K,); ``dense`` (K C, L) float64, the same map on the host (the CPU's fit by BLAS)."""

    operator: object
    operator32: object
    members: object
    member_count: object
    counts: np.ndarray
    cond: np.ndarray
    dense: np.ndarray


def _page_lock(wp, device, array: np.ndarray) -> None:
    """Register ``array``'s memory with the CUDA driver (page-locked, usable by every context)
    until the array is freed."""
    cuda = _libcuda()
    pointer, size = ctypes.c_void_p(array.ctypes.data), ctypes.c_size_t(array.nbytes)
    with wp.ScopedDevice(device):
        code = cuda.cuMemHostRegister_v2(pointer, size, ctypes.c_uint(CU_MEMHOSTREGISTER_PORTABLE))
    if code != 0:
        raise RuntimeError(f"cuMemHostRegister failed with CUDA error {code}")

    def unlock() -> None:
        with wp.ScopedDevice(device):
            cuda.cuMemHostUnregister(pointer)

    weakref.finalize(array, unlock).atexit = False  # the process's end unlocks it anyway


@cache
def _libcuda() -> ctypes.CDLL:
    return ctypes.CDLL("libcuda.so.1" if os.name != "nt" else "nvcuda.dll")


class _Copy:
    """``evaluate_async``'s (and ``start_device_maps``') wait on a GPU: blocks until the event
    (the copy's, the evaluation's) has passed, and keeps ``source`` alive until then."""

    def __init__(self, wp, event, source):
        self.wp, self.event, self.source = wp, event, source

    def __call__(self) -> None:
        self.wp.synchronize_event(self.event)
        self.source = None


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha1()
    for a in arrays:
        h.update(repr((a.shape, a.dtype.str)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def axis_table(x: np.ndarray, windows: np.ndarray, degree: int, config: FitConfig):
    """Separable factors along one axis at samples x (X,) for patch windows (n, 2).

    Returns (patch (E, X) index of the e-th covering patch or -1, table (E, d+1, X) =
    a(s) b_i(s) / sum a, dtable = d/dx (a(s) b_i(s)) / sum a, slope (X,) = (sum a)' / sum a),
    float64; a patch covers x where its blend factor a > 0.
    """
    scale = 1.0 / (windows[:, 1] - windows[:, 0])
    s = (x[None, :] - windows[:, :1]) * scale[:, None]  # (n, X)
    a, da = reference.blend_factor(s, config)
    da = da * scale[:, None]
    basis = reference.bernstein(degree, s)  # (n, X, d+1)
    dbasis = reference.bernstein_derivative(degree, s) * scale[:, None, None]
    covered = a > 0
    total = a.sum(axis=0)
    slots = np.cumsum(covered, axis=0) - 1
    size = int(covered.sum(axis=0).max())
    patch = np.full((size, x.size), -1, np.int32)
    table = np.zeros((size, degree + 1, x.size))
    dtable = np.zeros((size, degree + 1, x.size))
    for c in range(len(windows)):
        xs = np.flatnonzero(covered[c])
        es = slots[c, xs]
        patch[es, xs] = c
        table[es, :, xs] = a[c, xs, None] * basis[c, xs] / total[xs, None]
        dtable[es, :, xs] = (
            da[c, xs, None] * basis[c, xs] + a[c, xs, None] * dbasis[c, xs]
        ) / total[xs, None]
    return patch, table, dtable, da.sum(axis=0) / total


def by_patch_column(patch: np.ndarray, table: np.ndarray, cols: int) -> np.ndarray:
    """``axis_table``'s patch (E, X) and table (E, d+1, X) regrouped by patch column (or row)
    c of ``cols``: (cols (d+1), X), row c (d+1) + i the factor i of c, zero where c does not
    cover x."""
    dense = np.zeros((cols, table.shape[1], patch.shape[1]))
    for c in range(cols):
        slot, column = np.nonzero(patch == c)
        dense[c][:, column] = table[slot, :, column].T
    return dense.reshape(cols * table.shape[1], patch.shape[1])


def column_spans(patch: np.ndarray, groups: int, degree_count: int) -> np.ndarray:
    """(groups, 2) int32: for each 4 grid columns, the range [lo, hi) of dense column-table
    rows (patch column c: rows c (p + 1) .. c (p + 1) + p) of the patch columns that cover any
    of them (``axis_table``'s patch (E, W)); empty past W."""
    spans = np.zeros((groups, 2), np.int32)
    for g in range(groups):
        covering = patch[:, 4 * g : 4 * g + 4]
        covering = covering[covering >= 0]
        if covering.size:
            spans[g] = covering.min() * degree_count, (covering.max() + 1) * degree_count
    return spans


class WarpBackend:
    """Fit and evaluate with Warp kernels (kernels/warp_fit.py, kernels/warp_eval.py).

    ``evaluation`` picks the dense-grid kernels: "auto" (on the CPU depth and mask by BLAS and
    runs, else "tiles"; on GPUs channel sets with normals by "grid"), "product" (v9:
    ``evaluate_product``, depth alone as (V Z_f) U, two tiled FP32 products a block, other
    channels by "tiles"), "split" (v10: depth alone as the rows pass R, then R U as one tiled
    FP32 product, ``multiply_rows``), "tiles" (v4: ``evaluate_tiles_*``, dense products in
    registers, 16-byte stores) or "grid" (v3: ``evaluate_grid_*``, one pixel column a thread).
    ``fitting`` picks the per-face fit the same way.
    """

    evaluation = "auto"
    #: the per-face fit: "auto" ("thread", the kernel measured on GPUs and, on this CPU, 1.5x
    #: the staged one), "staged" (v9: candidates, assemble_patches in shared-memory tiles,
    #: solve_patches in float32 with a float64 fallback; 0.93x v3 on an H200), "thread" (v3:
    #: fit_patches, one thread per (patch, face)) or "transposed" (v12: v3 on (L, F) inputs,
    #: a warp's faces' patches together)
    fitting = "auto"
    #: the shared-parameterisation fit: "auto" (on the CPU one BLAS GEMM of the float64
    #: operator for all faces: the 10 x 10 coupled operator is dense, 2.2 M multiply-adds a face,
    #: which Warp's scalar CPU code runs ~10x slower; on GPUs "float32" where the operator
    #: allows it, else "float64"), "float32" (v11: ``fit_shared32`` on transposed points, float32
    #: operator and sums, where the operator allows it; else "float64") or "float64" (v3:
    #: ``fit_shared``, float64 sums, gathers from the points as stored)
    shared_fit = "auto"
    #: faces each ``fit_shared32`` thread fits (1, or 2: v11x2)
    shared_per_thread = 1

    def __init__(self, name: str, device: str):
        self.wp = _warp()
        self.name = name
        self.device = self.wp.get_device(device)
        self.kernels_fit = load_module("warp_fit")
        self.kernels_eval = load_module("warp_eval")
        # evaluate threads: whole rows on the CPU; one column of GPU_ROWS rows on GPUs
        self.span = None
        self.rows_per_thread = None
        self.threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        self._pool = ThreadPoolExecutor(self.threads) if self.device.is_cpu else None
        self._nets: dict[int, tuple[weakref.ref, DeviceNets]] = {}
        self._tables: dict[tuple, GridTables] = {}
        self._operators: dict[tuple, SharedOperator] = {}
        self._constants: dict[tuple, tuple] = {}
        self._copies = None  # the copy stream of evaluate_async, on GPUs
        self._uploads = None  # the stream of _upload, on GPUs

    # -- host interface (the Protocol) ------------------------------------------------------

    def fit(
        self,
        uv: np.ndarray,
        points: np.ndarray,
        config: FitConfig,
        weights: np.ndarray | None = None,
    ) -> ControlNets:
        systems.require_fixed(config)
        faces, count = points.shape[:2]
        if weights is None:
            weights = np.ones(uv.shape[:-1])
        if config.fit == "coupled" and not (uv.ndim == 2 and weights.ndim == 1):
            return systems.fit(uv, points, config, weights)  # per face: float64 on the host
        p, q = config.degree
        k = config.layout.count
        points_dev = self.to_device(points, self.wp.vec3)
        if uv.ndim == 2 and weights.ndim == 1:
            shared = self.shared_operator(uv, weights, config)
            fitted = self.fit_shared_arrays(shared, points_dev, config)
            counts = np.broadcast_to(shared.counts, (faces, k))
            cond = np.broadcast_to(shared.cond, (faces, k))
        else:
            uv_dev = self.to_device(np.broadcast_to(uv, (faces, count, 2)), self.wp.vec2)
            weights_dev = self.to_device(np.broadcast_to(weights, (faces, count)), float)
            fitted = self.fit_arrays(uv_dev, points_dev, config, weights_dev)
            counts = self.to_host(fitted.counts).astype(np.int64)
            cond = self.to_host(fitted.cond).astype(np.float64)
        nets = self.to_host(fitted.nets).reshape(faces, k, p + 1, q + 1, 3)
        for array in (nets, counts, cond):
            array.flags.writeable = False
        self._remember(nets, fitted)
        return ControlNets(config, nets, np.ascontiguousarray(counts), np.ascontiguousarray(cond))

    def evaluate(self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...]) -> np.ndarray:
        return self.to_host(self._evaluate_nets(nets, grid, channels))

    def host_array(self, shape: tuple[int, ...], memory=None) -> np.ndarray:
        """An empty float32 host array for ``evaluate_async``, on ``memory`` (a writable buffer
        of at least its size, e.g. shared memory) when given. Page-locked when the device is a
        GPU (``memory`` is registered with the driver while the array lives), so that copies
        into it run at the link's full speed and asynchronously."""
        if memory is None:
            pinned = self.device.is_cuda
            return self.wp.empty(shape, dtype=float, device="cpu", pinned=pinned).numpy()
        array = np.ndarray(shape, np.float32, buffer=memory)
        if self.device.is_cuda and array.nbytes:
            _page_lock(self.wp, self.device, array)
        return array

    def evaluate_async(
        self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...], out: np.ndarray
    ) -> Callable[[], None]:
        """Start evaluating maps into host ``out`` (F, H, W, C) float32, C-contiguous (best
        from ``host_array``); returns ``wait()``, which blocks until ``out`` holds them.

        On a GPU the device-to-host copy runs on a stream of its own, after the evaluation:
        whatever is launched next (the next chunk's fit and evaluation) computes while it
        copies. On the CPU the kernels write into ``out`` directly and ``wait`` has nothing to
        wait for.
        """
        check_maps_buffer(out, nets, grid, channels)
        host = self.wp.array(out, dtype=float, device="cpu", copy=False)
        if self.device.is_cpu:
            self._evaluate_nets(nets, grid, channels, host)
            return no_wait
        maps = self._evaluate_nets(nets, grid, channels)
        stream = self._copy_stream()
        stream.wait_stream(self.device.stream)
        self.wp.copy(host, maps, stream=stream)
        return _Copy(self.wp, stream.record_event(), maps)

    def device_maps(self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...]) -> dict:
        """Maps left on the device: channel -> float32 ``wp.array`` (F, H, W) for depth and mask,
        (F, H, W, 3) for the others, each C-contiguous (compact DLPack strides, which JAX's
        import needs), so one evaluation per channel; complete when returned (the CUDA array
        interface carries no stream)."""
        maps, wait = self.start_device_maps(nets, grid, channels)
        if wait is not None:
            wait()
        return maps

    def start_device_maps(self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...]):
        """``device_maps`` begun: (maps, wait), where ``wait()`` blocks until the maps are
        complete (None on the CPU, where they are when returned). On a GPU the nets (and the
        mask's outline) are uploaded on a stream of their own, so this returns without waiting
        for the device's earlier work: the next batch is prepared while this one computes."""
        device_nets = self.device_nets(nets, upload=True)
        outline = None
        if "mask" in channels and nets.outline is not None:
            outline = self._upload(nets.outline, self.wp.vec2)
        maps = {}
        for name in channels:
            out = self.evaluate_arrays(device_nets, nets.config, grid, (name,), outline)
            maps[name] = out.reshape(out.shape[:3]) if CHANNELS[name] == 1 else out
        if not self.device.is_cuda:
            return maps, None
        return maps, _Copy(self.wp, self.device.stream.record_event(), None)

    def evaluate_points(self, nets: ControlNets, uv: np.ndarray) -> np.ndarray:
        """Surface points (F, N, 3) float32 at uv (N, 2) or (F, N, 2)."""
        wp = self.wp
        nets_dev = self.device_nets(nets).nets
        uv_dev = self.to_device(uv.reshape((-1,) + uv.shape[-2:]), wp.vec2)
        out = wp.empty((nets.faces, uv.shape[-2]), dtype=wp.vec3, device=self.device)
        kernel = self.kernels_eval.point_kernels(*nets.config.degree).evaluate_points
        blend = self._blend_inputs(nets.config)

        def run(lo: int, hi: int) -> None:
            rows = uv_dev[lo:hi] if uv_dev.shape[0] > 1 else uv_dev
            wp.launch(
                kernel,
                dim=(hi - lo, uv.shape[-2]),
                inputs=[nets_dev[lo:hi], rows, *blend],
                outputs=[out[lo:hi]],
                device=self.device,
            )

        self._split(kernel, nets.faces, run)
        return self.to_host(out)

    def measure(self, nets: ControlNets, uv: np.ndarray, points: np.ndarray):
        """Errors |S(uv) - X| (F, L), RMSE (F,) and maximum error (F,), float32, in one kernel."""
        wp = self.wp
        uv_dev = self.to_device(uv.reshape((-1,) + uv.shape[-2:]), wp.vec2)
        out = self.measure_arrays(
            self.device_nets(nets).nets, nets.config, uv_dev, self.to_device(points, wp.vec3)
        )
        return tuple(self.to_host(a) for a in out)

    def rasterise(self, vertices: np.ndarray, valid: np.ndarray, box: np.ndarray, grid: GridSpec):
        """``render.rasterise`` by Warp kernels (``kernels/warp_render.py``, float32): the same
        (covered (F, H, W), index (F, H, W, 3), weight (F, H, W, 3)) on the host."""
        tris = render.triangles(valid)
        flat = vertices.reshape(vertices.shape[0], -1, 3)
        points = np.empty(flat.shape)
        for f in range(len(flat)):  # column, row (pixel units) and z of each vertex
            points[f, :, :2] = render.pixel_coordinates(flat[f], box[f], grid)
        points[..., 2] = flat[..., 2]
        tris_dev = self.wp.array(tris.astype(np.int32), dtype=self.wp.vec3i, device=self.device)
        winner, weight = self._zbuffer(self.to_device(points, self.wp.vec3), tris_dev, grid)
        won, weight = self.to_host(winner), self.to_host(weight)
        covered = won >= 0
        index = np.where(covered[..., None], tris[np.maximum(won, 0)], 0)
        return covered, index, weight.astype(np.float64)

    def _zbuffer(self, points, tris, grid: GridSpec):
        """(winner (F, H, W) int32, weight (F, H, W) vec3) on the device: the three passes of
        ``rasterise_pass`` over device points (F, V) vec3 (column, row, z) and tris (N,)."""
        wp = self.wp
        kernels = load_module("warp_render")
        shape = (points.shape[0], *grid.shape)
        depth = wp.full(shape, -np.inf, dtype=float, device=self.device)
        winner = wp.full(shape, -1, dtype=wp.int32, device=self.device)
        weight = wp.zeros(shape, dtype=wp.vec3, device=self.device)
        for stage in (kernels.NEAREST, kernels.CLAIM, kernels.WEIGH) if tris.shape[0] else ():
            wp.launch(
                kernels.rasterise_pass,
                dim=(shape[0], tris.shape[0]),
                inputs=[points, tris, stage, depth, winner, weight],
                device=self.device,
            )
        return winner, weight

    def render_maps(self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...]) -> dict:
        """Rendered maps (``nets.box``) of ``surface.DEVICE_RENDERED`` channels left on the
        device, as ``device_maps``: the displacement evaluated on the tessellation, composed
        with the base and projected onto the box (``project``), rasterised and shaded by
        ``kernels/warp_render.py``, with the mask's outline test by the evaluation kernels."""
        wp = self.wp
        kernels = load_module("warp_render")
        tess = render.tessellation(grid)
        tris, base = self._render_constants(tess)
        faces, shape = nets.faces, (nets.faces, *grid.shape)
        device_nets = self.device_nets(nets)
        displacement = self.evaluate_arrays(device_nets, nets.config, tess, ("position",))
        scale, rotation, shift = surface.decompose(nets.alignment)
        points = wp.empty((faces, tess.height * tess.width), dtype=wp.vec3, device=self.device)
        composed = wp.empty_like(points)
        box = self.to_device(nets.box, wp.vec4)
        wp.launch(
            kernels.project,
            dim=points.shape,
            inputs=[
                displacement,
                base,
                self.to_device(rotation, wp.mat33),
                self.to_device(scale, float),
                self.to_device(shift, wp.vec3),
                box,
                grid.width,
                grid.height,
            ],
            outputs=[composed, points],
            device=self.device,
        )
        normals = wp.empty((0, 0), dtype=wp.vec3, device=self.device)
        if "normal" in channels:
            normals = wp.empty_like(points)
            wp.launch(
                kernels.vertex_normals,
                dim=points.shape,
                inputs=[composed, tess.width],
                outputs=[normals],
                device=self.device,
            )
        winner, weight = self._zbuffer(points, tris, grid)
        outline = self.to_device(nets.outline, wp.vec2)
        inside = self.evaluate_arrays(device_nets, nets.config, grid, ("mask",), outline)

        def output(name: str):  # size 0 where not asked for: ``shade`` skips it
            extra = (3,) if CHANNELS[name] > 1 else ()
            size = shape + extra if name in channels else (0,) * (3 + len(extra))
            return wp.empty(size, dtype=float, device=self.device)

        maps = {name: output(name) for name in surface.DEVICE_RENDERED}
        wp.launch(
            kernels.shade,
            dim=shape,
            inputs=[points, tris, winner, weight, inside, box, normals],
            outputs=[maps[name] for name in ("depth", "mask", "position", "normal")],
            device=self.device,
        )
        if self.device.is_cuda:
            self.wp.synchronize_stream(self.device.stream)
        return {name: maps[name] for name in channels}

    def _render_constants(self, tess: GridSpec):
        """(triangles (N,) vec3i, base B (T * T,) vec3) of a tessellation on the device."""
        key = ("render", tess)
        if key not in self._constants:
            tris = render.triangles(surface.tessellation_vertices(tess)).astype(np.int32)
            self._constants[key] = (
                self.wp.array(tris, dtype=self.wp.vec3i, device=self.device),
                self.to_device(surface.base_grid(tess)[0].reshape(-1, 3), self.wp.vec3),
            )
        return self._constants[key]

    # -- device interface ------------------------------------------------------------------

    def to_host(self, array) -> np.ndarray:
        """A host NumPy copy of a device array (a view on the CPU device).

        Copies on the device's stream and waits for that stream only: Warp's ``array.numpy()``
        copies on the CUDA null stream, which would also wait for ``evaluate_async``'s copies.
        """
        if self.device.is_cpu:
            return array.numpy()
        host = self.wp.empty(array.shape, dtype=array.dtype, device="cpu")
        self.wp.copy(host, array, stream=self.device.stream)
        self.wp.synchronize_stream(self.device.stream)
        return host.numpy()

    def device_array(self, array: np.ndarray):
        """A host array (F, H, W) or (F, H, W, 3) as a float32 ``wp.array`` on the device,
        complete when returned (as ``device_maps``' arrays)."""
        out = self.wp.array(np.ascontiguousarray(array, np.float32), device=self.device)
        if self.device.is_cuda:
            self.wp.synchronize_stream(self.device.stream)
        return out

    def to_device(self, array: np.ndarray, dtype):
        """A float32 device copy of a host array; vector dtypes take the last axis."""
        return self.wp.array(
            np.ascontiguousarray(array, np.float32), dtype=dtype, device=self.device
        )

    def _upload(self, array: np.ndarray, dtype):
        """``to_device`` that on a GPU copies on the upload stream, which the device's stream
        then waits for: a copy on the device's own stream would first wait for all the work
        queued there. ``array`` is pageable host memory (the copy has read it on return)."""
        if not self.device.is_cuda:
            return self.to_device(array, dtype)
        wp = self.wp
        source = np.ascontiguousarray(array, np.float32)
        host = wp.array(source, dtype=dtype, device="cpu", copy=False)
        out = wp.empty(host.shape, dtype=dtype, device=self.device)
        if self._uploads is None:
            self._uploads = wp.Stream(self.device)
        wp.copy(out, host, stream=self._uploads)
        self.device.stream.wait_stream(self._uploads)
        return out

    def fit_arrays(self, uv, points, config: FitConfig, weights) -> DeviceNets:
        """Per-face fit of device uv (F, L) vec2, points (F, L) vec3, weights (F, L):
        ``fit_patches`` (v3), or the staged kernels (v9) where ``fitting == "staged"`` and L
        fits a block's shared memory."""
        if self.fitting != "staged" or uv.shape[1] > FIT_MAX_LANDMARKS:
            return self._fit_thread(uv, points, config, weights)
        return self._fit_staged(uv, points, config, weights)

    def _fit_thread(self, uv, points, config: FitConfig, weights) -> DeviceNets:
        """v3: ``fit_patches``, one thread per (patch, face) over all landmarks; v12
        (``fitting == "transposed"``): the same on inputs transposed on the device to (L, F)."""
        wp = self.wp
        faces = points.shape[0]
        k, c = config.layout.count, config.coefficients
        windows, gram = self._fit_constants(config)
        nets = wp.empty((faces, k, c), dtype=wp.vec3, device=self.device)
        counts = wp.empty((faces, k), dtype=wp.int32, device=self.device)
        cond = wp.empty((faces, k), dtype=float, device=self.device)
        transposed = self.fitting == "transposed"
        kernel = self.kernels_fit.fit_kernels(*config.degree, transposed).fit_patches
        if transposed:
            uv, points, weights = (self._transposed(a) for a in (uv, points, weights))

        def run(lo: int, hi: int) -> None:
            face_range = (slice(None), slice(lo, hi)) if transposed else slice(lo, hi)
            wp.launch(
                kernel,
                dim=self._threads(hi - lo, k, grouped=transposed),
                inputs=[
                    uv[face_range],
                    points[face_range],
                    weights[face_range],
                    windows,
                    gram,
                    COND_ITERATIONS,
                ],
                outputs=[nets[lo:hi], counts[lo:hi], cond[lo:hi]],
                device=self.device,
            )

        self._split(kernel, faces, run)
        return DeviceNets(nets, counts, cond)

    def _fit_staged(self, uv, points, config: FitConfig, weights) -> DeviceNets:
        """v9: candidates per patch for the batch (``mark_candidates``, ``list_candidates``),
        then per chunk of faces ``assemble_patches`` (float64 moments and right-hand sides,
        each block's faces staged in shared memory), ``solve_patches`` (float32 Cholesky and
        condition estimate), ``refine_patches`` (a thread per coordinate: the solve plus one
        float64-residual refinement) and ``solve_fallback`` (float64, the patches whose
        condition estimate is >= 1e4)."""
        wp = self.wp
        fit = self.kernels_fit
        faces, count = uv.shape
        k, c = config.layout.count, config.coefficients
        p, q = config.degree
        moments_count = (2 * p + 1) * (2 * q + 1)
        windows, gram = self._fit_constants(config)
        nets = wp.empty((faces, k, c), dtype=wp.vec3, device=self.device)
        counts = wp.empty((faces, k), dtype=wp.int32, device=self.device)
        cond = wp.empty((faces, k), dtype=float, device=self.device)
        if faces == 0:
            return DeviceNets(nets, counts, cond)
        flat = wp.array(ptr=nets.ptr, dtype=float, shape=(faces, k, 3 * c), device=self.device)
        flags = wp.zeros((k, count), dtype=wp.int32, device=self.device)
        members = wp.empty((k, count), dtype=wp.int32, device=self.device)
        member_count = wp.empty(k, dtype=wp.int32, device=self.device)
        run = fit.CANDIDATE_RUN
        wp.launch(
            fit.mark_candidates,
            dim=(-(-faces // run), count),
            inputs=[uv, weights, windows, run],
            outputs=[flags],
            device=self.device,
        )
        wp.launch(
            fit.list_candidates,
            dim=k,
            inputs=[flags],
            outputs=[members, member_count],
            device=self.device,
        )
        order = wp.empty(k, dtype=wp.int32, device=self.device)
        wp.launch(
            fit.order_patches,
            dim=1,
            inputs=[member_count],
            outputs=[order],
            device=self.device,
        )
        tile = -(-count // 32) * 32
        per_block = max(
            1, min(fit.ASSEMBLE_THREADS // k, fit.ASSEMBLE_SHARED // (tile * fit.LANDMARK_BYTES))
        )
        assemble = fit.assemble_kernel(p, q, per_block, tile)
        solve = fit.solve_kernels(p, q)
        item_bytes = 8 * (moments_count + 3 * c) + 4 * (c * (c + 3) // 2 + 1 + count)
        chunk = max(per_block, FIT_SCRATCH_BYTES // (k * item_bytes) // per_block * per_block)
        if self.device.is_cpu:  # short turns under _CPU_TILES: one core solves, one assembles
            chunk = min(chunk, CPU_FIT_CHUNK // per_block * per_block)

        def run_range(lo: int, hi: int) -> None:
            size = min(chunk, hi - lo)
            moments = wp.empty((moments_count, size * k), dtype=wp.float64, device=self.device)
            rhs = wp.empty((3 * c, size * k), dtype=wp.float64, device=self.device)
            totals = wp.empty(size, dtype=wp.float64, device=self.device)
            fallback = wp.empty((size, k), dtype=wp.int32, device=self.device)
            factor = wp.empty((solve.factor_size, size * k), dtype=float, device=self.device)
            inside = wp.empty((size * k, count), dtype=wp.int32, device=self.device)
            for a in range(lo, hi, size):
                b = min(hi, a + size)
                with _CPU_TILES if self.device.is_cpu else contextlib.nullcontext():
                    wp.launch_tiled(
                        assemble,
                        dim=[-(-(b - a) // per_block)],
                        inputs=[
                            uv[a:b],
                            points[a:b],
                            weights[a:b],
                            windows,
                            members,
                            member_count,
                            order,
                        ],
                        outputs=[inside, moments, rhs, totals, counts[a:b]],
                        block_dim=per_block * k,
                        device=self.device,
                    )
                common = [moments, rhs, totals, windows, gram]
                wp.launch(
                    solve.solve_patches,
                    dim=(b - a) * k,
                    inputs=[*common, COND_ITERATIONS],
                    outputs=[factor, cond[a:b], fallback],
                    device=self.device,
                )
                wp.launch(
                    solve.refine_patches,
                    dim=3 * (b - a) * k,
                    inputs=[*common, factor[:, : (b - a) * k], fallback],
                    outputs=[flat[a:b]],
                    device=self.device,
                )
                wp.launch(
                    solve.solve_fallback,
                    dim=(b - a) * k,
                    inputs=[*common, COND_ITERATIONS, fallback],
                    outputs=[flat[a:b], cond[a:b]],
                    device=self.device,
                )

        if self.device.is_cpu:  # compile before the threads
            for kernel in (assemble, solve.solve_patches):
                wp.load_module(kernel.module, device=self.device)
        self._split(solve.solve_patches, faces, run_range)
        return DeviceNets(nets, counts, cond)

    def _threads(self, faces: int, patches: int, grouped: bool, per_thread: int = 1) -> int:
        """Threads of a (patch, face) launch: one each, or with ``grouped`` (the kernels on
        transposed inputs) SHARED_GROUP x ``per_thread`` faces a group, whole groups."""
        if not grouped:
            return faces * patches
        group = self.kernels_fit.SHARED_GROUP
        return -(-faces // (group * per_thread)) * group * patches

    def _transposed(self, array):
        """A device (F, L) array as (L, F), by ``transpose_points``."""
        out = self.wp.empty(array.shape[::-1], dtype=array.dtype, device=self.device)
        self.wp.launch(
            self.kernels_fit.transpose_points,
            dim=out.shape,
            inputs=[array],
            outputs=[out],
            device=self.device,
        )
        return out

    def shared_operator(
        self, uv: np.ndarray, weights: np.ndarray, config: FitConfig
    ) -> SharedOperator:
        """The float64 regularised pseudo-inverse of a shared (L, 2) parameterisation, cached."""
        key = (config.layout, config.degree, config.ridge, config.smoothness, config.fit)
        key += (config.blend, config.sigma, _digest(uv, weights))
        if key not in self._operators:
            wp = self.wp
            operator, counts, cond = systems.shared_operator(uv, weights, config)  # (K, C, L)
            inside = np.abs(operator).sum(axis=1) > 0  # (K, L)
            size = max(1, int(inside.sum(axis=1).max()))
            members = np.zeros((len(inside), size), np.int32)
            table = np.zeros((len(inside), size, config.coefficients))
            for k, row in enumerate(inside):
                m = np.flatnonzero(row)
                members[k, : m.size] = m
                table[k, : m.size] = operator[k][:, m].T
            column = self.kernels_fit.fit_kernels(*config.degree).Column
            flat = table.reshape(-1, config.coefficients)
            benign = np.abs(operator).sum(axis=-1).max() <= SHARED_FLOAT32_ROWSUM
            column32 = self.kernels_fit.shared32_kernels(*config.degree).Column32
            self._operators[key] = SharedOperator(
                wp.array(flat, dtype=column, device=self.device),
                wp.array(flat.astype(np.float32), dtype=column32, device=self.device)
                if benign
                else None,
                wp.array(members.ravel(), dtype=wp.int32, device=self.device),
                wp.array(inside.sum(axis=1).astype(np.int32), dtype=wp.int32, device=self.device),
                counts,
                cond,
                operator.reshape(-1, operator.shape[-1]),
            )
        return self._operators[key]

    def fit_shared_arrays(self, shared: SharedOperator, points, config: FitConfig):
        """Shared-parameterisation fit of device points (F, L) vec3: nets (F, K, C)."""
        wp = self.wp
        faces = points.shape[0]
        k, c = config.layout.count, config.coefficients
        if self.device.is_cpu and self.shared_fit == "auto":  # one BLAS GEMM for all faces
            host = systems.apply(shared.dense, points.numpy()).astype(np.float32)
            nets = wp.array(host.reshape(faces, k, c, 3), dtype=wp.vec3, device=self.device)
            return DeviceNets(nets, None, None)
        nets = wp.empty((faces, k, c), dtype=wp.vec3, device=self.device)
        single = shared.operator32 is not None and self.shared_fit != "float64"
        if single:  # v11
            per_thread = self.shared_per_thread
            kernel = self.kernels_fit.shared32_kernels(*config.degree, per_thread).fit_shared32
            operator, points = shared.operator32, self._transposed(points)
        else:  # v3
            kernel = self.kernels_fit.fit_kernels(*config.degree).fit_shared
            operator, per_thread = shared.operator, 1

        def run(lo: int, hi: int) -> None:
            faces_of = (slice(None), slice(lo, hi)) if single else slice(lo, hi)
            wp.launch(
                kernel,
                dim=self._threads(hi - lo, k, grouped=single, per_thread=per_thread),
                inputs=[operator, shared.members, shared.member_count, points[faces_of]],
                outputs=[nets[lo:hi]],
                device=self.device,
            )

        self._split(kernel, faces, run)
        return DeviceNets(nets, None, None)

    def evaluate_arrays(
        self, nets: DeviceNets, config: FitConfig, grid: GridSpec, channels, outline=None, out=None
    ):
        """Maps (F, H, W, channels) float32 on the device from device nets; ``outline`` (F or
        1, B) vec2 on the device is needed for the mask; ``out`` may be given to reuse."""
        wp = self.wp
        kernels = self.kernels_eval.eval_kernels(*config.degree)
        tables = self.grid_tables(config, grid)
        faces, height, width = nets.nets.shape[0], grid.height, grid.width
        cols, pp = config.layout.cols, config.degree[0] + 1
        at = self._channel_slots(channels)
        depth = reference.channel_width(channels)
        mode = max(self.kernels_eval.MODES[name] for name in channels)
        if "mask" in channels and outline is None:
            raise ValueError(
                "the mask channel needs the face outline: fit through bezier_batch.fit"
            )
        if out is None:
            out = wp.empty((faces, height, width, depth), dtype=float, device=self.device)
        masked = outline if "mask" in channels else None
        crossings, crossing_count = self._crossings(masked, tables, height)
        outlines = [crossings.flatten(), crossing_count.flatten(), crossings.shape[0]]
        stride = crossings.shape[2]
        # rows: value (and v-derivative) coefficients per (face, row, patch column, i)
        row_bytes = height * cols * pp * (4 if mode == 1 else 24 if mode == 3 else 12)
        chunk = min(
            faces, MAX_LAUNCH_ELEMENTS // (height * width * depth), ROWS_BUDGET // row_bytes
        )
        chunk = max(1, chunk)
        span = self.span or (width if self.device.is_cpu else 1)
        rows_per_thread = self.rows_per_thread or (1 if self.device.is_cpu else GPU_ROWS)
        threads = ((height + rows_per_thread - 1) // rows_per_thread) * ((width + span - 1) // span)
        if tables.col_patch.shape[0] > self.kernels_eval.MAX_SLOTS * width:
            raise ValueError(f"more than {self.kernels_eval.MAX_SLOTS} patches cover a column")
        path = self.evaluation
        if path == "auto":
            path = "blas" if self.device.is_cpu and mode <= 1 else "tiles"
            if not self.device.is_cpu and mode == 3:
                path = "grid"  # normals: v3 measured 2.7x v4 on the H100 (bench/NOTES-warp.md)
        if path in ("product", "split") and tuple(channels) != ("depth",):
            path = "tiles"  # the product kernels form depth alone
        grid_kernel = getattr(kernels, f"evaluate_grid_{mode}")
        if path == "product":
            kv, ku = config.layout.rows * (config.degree[1] + 1), cols * pp
            grid_kernel = self.kernels_eval.product_kernel(kv, ku)
            tm, tn = self.kernels_eval.PRODUCT_TILE
            tiles = (-(-height // tm), -(-width // tn))
        if path == "split":
            grid_kernel = self.kernels_eval.rows_product_kernel(cols * pp)
            tm, tn = self.kernels_eval.SPLIT_TILE
        if path in ("product", "split"):
            self.wp.load_module(kernels.dense_z.module, device=self.device)  # before threads
        if path == "tiles":
            wide = self.kernels_eval.WIDE["scalar"]
            if width % 4 == 0:
                if depth == 1:
                    wide = self.kernels_eval.WIDE["one"]
                elif tuple(channels) == ("depth", "mask"):
                    wide = self.kernels_eval.WIDE["depth_mask"]
                elif tuple(channels) == tuple(CHANNELS):
                    wide = self.kernels_eval.WIDE["all"]
            grid_kernel = self.kernels_eval.tiles_kernels()[mode, wide]
            tile_rows = self.kernels_eval.TILE_ROWS[mode]
        shared_inputs = [
            tables.col_patch,
            tables.col_u,
            tables.col_du,
            tables.col_alpha,
            tables.row_beta,
            tables.u_axis,
            *outlines,
        ]
        maps = out.numpy().reshape(faces * height, width, depth) if self.device.is_cpu else None

        def run(lo: int, hi: int) -> None:
            scratch = {"size": 0}  # (n, H, cols) row coefficients, reused by later chunks
            for f0 in range(lo, hi, chunk):
                n = min(chunk, hi - f0)
                if path == "blas":  # the CPU's depth by BLAS, mask by runs
                    if at["mask"] >= 0:  # first: it also stores 0 in the depth channel
                        flat = out[f0 : f0 + n].flatten()
                        lanes = wp.array(
                            ptr=flat.ptr,
                            dtype=kernels.Lanes,
                            shape=flat.shape[0] // 8,
                            device=self.device,
                        )
                        wp.launch(
                            kernels.mask_rows_cpu,
                            dim=n * height,
                            inputs=[tables.u_axis, *outlines, f0, height, depth, at["mask"]],
                            outputs=[flat, lanes],
                            device=self.device,
                        )
                    if mode == 1:
                        self._depth_cpu(
                            nets.nets[f0 : f0 + n].numpy(),
                            config,
                            tables,
                            maps[f0 * height : (f0 + n) * height, :, at["depth"]],
                        )
                    continue
                if path == "product":
                    if scratch["size"] < n:
                        scratch.update(size=n, z=wp.empty((n, kv, ku), float, self.device))
                    z = scratch["z"][:n]
                    part = nets.nets[f0 : f0 + n]
                    wp.launch(
                        kernels.dense_z,
                        dim=part.shape,
                        inputs=[part, cols],
                        outputs=[z],
                        device=self.device,
                    )
                    inputs = [tables.v_dense, z, tables.u_dense]
                    self._launch_product(
                        grid_kernel, (n, *tiles), inputs, out[f0], (n, height, width)
                    )
                    continue
                size = n * height * cols
                if scratch["size"] < size:
                    scratch.update(size=size, rows_depth=None, rows=None, drows=None)
                    if mode == 1:
                        scratch["rows_depth"] = wp.empty(
                            size, dtype=kernels.Coeffs, device=self.device
                        )
                    elif mode >= 2:
                        scratch["rows"] = wp.empty(
                            size, dtype=kernels.CoeffsXYZ, device=self.device
                        )
                    if mode == 3:
                        scratch["drows"] = wp.empty(
                            size, dtype=kernels.CoeffsXYZ, device=self.device
                        )
                rows_depth, rows, drows = scratch["rows_depth"], scratch["rows"], scratch["drows"]
                part = nets.nets[f0 : f0 + n]
                if mode == 1:
                    wp.launch(
                        kernels.blend_rows_depth,
                        dim=size,
                        inputs=[part, tables.row_patch, tables.row_v, cols],
                        outputs=[rows_depth],
                        device=self.device,
                    )
                elif mode >= 2:
                    wp.launch(
                        kernels.blend_rows_derivative if mode == 3 else kernels.blend_rows,
                        dim=size,
                        inputs=[part, tables.row_patch, tables.row_v, tables.row_dv, cols],
                        outputs=[rows, drows],
                        device=self.device,
                    )
                if path == "split":  # S (n H, W) = R (n H, kc) U (kc, W), tiled
                    r = wp.array(
                        ptr=rows_depth.ptr,
                        dtype=float,
                        shape=(n * height, cols * pp),
                        device=self.device,
                    )
                    dim = (-(-(n * height) // tm), -(-width // tn))
                    self._launch_product(
                        grid_kernel, dim, [r, tables.u_dense], out[f0], (n * height, width)
                    )
                    continue
                if path == "tiles":
                    self._launch_tiles(
                        grid_kernel,
                        (n, -(-height // tile_rows), tables.u4.shape[0]),
                        scratch,
                        size * pp,
                        tables,
                        outlines,
                        [f0, height, width, cols * pp, stride, depth],
                        [at["depth"], at["position"], at["normal"], at["mask"]],
                        out[f0 : f0 + n].flatten(),
                    )
                    continue
                wp.launch(
                    grid_kernel,
                    dim=n * threads,
                    inputs=[
                        rows_depth,
                        rows,
                        drows,
                        *shared_inputs,
                        f0,
                        height,
                        cols,
                        span,
                        rows_per_thread,
                        depth,
                        at["depth"],
                        at["position"],
                        at["normal"],
                        at["mask"],
                    ],
                    outputs=[out[f0 : f0 + n].flatten()],
                    device=self.device,
                )

        self._split(grid_kernel, faces, run)
        return out

    def _launch_product(self, kernel, dim, inputs, start, shape) -> None:
        """Launch a tiled depth product (``evaluate_product``, ``multiply_rows``) over dim into
        the float32 maps of ``shape`` that begin at ``start`` (the chunk's first face)."""
        maps = self.wp.array(ptr=start.ptr, dtype=float, shape=shape, device=self.device)
        with _CPU_TILES if self.device.is_cpu else contextlib.nullcontext():
            self.wp.launch_tiled(
                kernel,
                dim=dim,
                inputs=inputs,
                outputs=[maps],
                block_dim=self.kernels_eval.PRODUCT_BLOCK,
                device=self.device,
            )

    def _launch_tiles(self, kernel, dim, scratch, count, tables, outlines, sizes, slots, flat):
        """Launch ``evaluate_tiles_*`` over dim (faces, row tiles, column groups) on the row
        coefficients in ``scratch`` (``count`` = faces x H x kc of them), as dense views."""
        wp = self.wp

        def view(array, dtype, length):
            if array is None:
                return None
            return wp.array(ptr=array.ptr, dtype=dtype, shape=length, device=self.device)

        wp.launch(
            kernel,
            dim=dim,
            inputs=[
                view(scratch["rows_depth"], float, count),
                view(scratch["rows"], wp.vec3, count),
                view(scratch["drows"], wp.vec3, count),
                tables.col4,
                tables.dcol4,
                tables.alpha4,
                tables.u4,
                tables.k_span,
                tables.row_beta,
                *outlines,
                *sizes,
                *slots,
            ],
            outputs=[flat, view(flat, wp.vec4, flat.shape[0] // 4)],
            device=self.device,
        )

    def measure_arrays(self, nets, config: FitConfig, uv, points):
        """Device errors (F, L), RMSE (F,), maximum (F,) of device nets at uv (F or 1, L)."""
        wp = self.wp
        faces, count = points.shape
        errors = wp.empty((faces, count), dtype=float, device=self.device)
        rmse = wp.empty(faces, dtype=float, device=self.device)
        largest = wp.empty(faces, dtype=float, device=self.device)
        wp.launch(
            self.kernels_eval.point_kernels(*config.degree).measure_landmarks,
            dim=faces,
            inputs=[nets, uv, points, *self._blend_inputs(config)],
            outputs=[errors, rmse, largest],
            device=self.device,
        )
        return errors, rmse, largest

    def device_nets(self, nets: ControlNets, upload: bool = False) -> DeviceNets:
        """The device copy of ``nets``: the one fit left there, else an upload (remembered);
        ``upload``: by ``_upload`` (on GPUs its own stream) instead of ``to_device``."""
        found = self._nets.get(id(nets.nets))
        if found is not None and found[0]() is nets.nets:
            return found[1]
        flat = np.asarray(nets.nets).reshape(nets.faces, nets.config.layout.count, -1, 3)
        send = self._upload if upload else self.to_device
        device = DeviceNets(send(flat, self.wp.vec3), None, None)
        if isinstance(nets.nets, np.ndarray) and not nets.nets.flags.writeable:
            self._remember(nets.nets, device)
        return device

    def grid_tables(self, config: FitConfig, grid: GridSpec) -> GridTables:
        """Column and row tables of ``grid`` for ``config``'s layout, degree and blend (cached)."""
        key = (config.layout, config.degree, config.blend, config.sigma, grid)
        if key not in self._tables:
            wp = self.wp
            u, v = grid.axes()
            windows = config.layout.windows()
            cols = config.layout.cols
            p, q = config.degree
            col_patch, col_u, col_du, alpha = axis_table(u, windows[:cols, :2], p, config)
            row_patch, row_v, row_dv, beta = axis_table(v, windows[::cols, 2:], q, config)

            def put(a, dtype=float):
                return wp.array(np.ascontiguousarray(a), dtype=dtype, device=self.device)

            def coeffs(table):  # (E, P, W) -> (E * W) of Coeffs
                return put(np.swapaxes(table, 1, 2).astype(np.float32), kernels.Coeffs).flatten()

            kernels = self.kernels_eval.eval_kernels(p, q)
            col_dense = by_patch_column(col_patch, col_u, cols).astype(np.float32)
            rows = config.layout.rows
            row_dense = np.ascontiguousarray(by_patch_column(row_patch, row_v, rows).T, "f4")
            groups = -(-grid.width // 4)

            def fours(a, fill=0.0):  # (..., W) -> (... G) of vec4, padded with fill
                padded = np.full(a.shape[:-1] + (4 * groups,), fill, np.float32)
                padded[..., : grid.width] = a
                return put(padded.reshape(-1, 4), wp.vec4)

            self._tables[key] = GridTables(
                put(col_patch.ravel(), wp.int32),
                coeffs(col_u),
                coeffs(col_du),
                put(alpha.astype(np.float32)),
                put(row_patch, wp.int32),
                put(row_v.astype(np.float32)),
                put(row_dv.astype(np.float32)),
                put(beta.astype(np.float32)),
                put(u.astype(np.float32)),
                put(v.astype(np.float32)),
                col_dense if self.device.is_cpu else None,
                row_dense if self.device.is_cpu else None,
                fours(col_dense),
                fours(by_patch_column(col_patch, col_du, cols)),
                fours(alpha),
                fours(u, 2.0),
                put(column_spans(col_patch, groups, p + 1), wp.vec2i),
                put(col_dense),
                put(row_dense),
            )
        return self._tables[key]

    # -- helpers ---------------------------------------------------------------------------

    def _evaluate_nets(self, nets: ControlNets, grid: GridSpec, channels, out=None):
        outline = None if nets.outline is None else self.to_device(nets.outline, self.wp.vec2)
        return self.evaluate_arrays(
            self.device_nets(nets), nets.config, grid, channels, outline, out
        )

    def _copy_stream(self):
        """The GPU stream that copies maps to the host (one per backend, made on first use)."""
        if self._copies is None:
            self._copies = self.wp.Stream(self.device)
        return self._copies

    def _split(self, kernel, faces: int, run) -> None:
        """run(lo, hi) over faces [0, faces): at once on a GPU; on the CPU, whose Warp launches
        run on one thread each, in one contiguous range per core, concurrently (a launch
        releases the GIL)."""
        parts = min(self.threads, faces) if self.device.is_cpu else 1
        if faces == 0:
            return
        if parts <= 1:
            run(0, faces)
            return
        self.wp.load_module(kernel.module, device=self.device)  # compile before the threads
        edges = [faces * i // parts for i in range(parts + 1)]
        list(self._pool.map(run, edges[:-1], edges[1:]))

    @staticmethod
    def _depth_cpu(nets: np.ndarray, config: FitConfig, tables: GridTables, out: np.ndarray):
        """CPU depth maps out (n H, W) of nets (n, K, C, 3), float32, by BLAS: row coefficients
        (n, H, cols (p + 1)) = row_dense @ the nets' z as (n, rows (q + 1), cols (p + 1)), then
        out = coefficients @ col_dense, in blocks of rows small enough that BLAS runs each on
        the calling thread (``_split`` already gives each core its own faces)."""
        p, q = config.degree
        rows, cols = config.layout.rows, config.layout.cols
        z = nets[..., 2].reshape(-1, rows, cols, p + 1, q + 1).transpose(0, 1, 4, 2, 3)
        z = z.reshape(-1, rows * (q + 1), cols * (p + 1))
        coefficients = np.matmul(tables.row_dense, z).reshape(-1, cols * (p + 1))
        step = max(1, BLAS_BLOCK // tables.col_dense.size)
        for r in range(0, len(coefficients), step):
            np.matmul(coefficients[r : r + step], tables.col_dense, out=out[r : r + step])

    def _remember(self, host: np.ndarray, device: DeviceNets) -> None:
        key = id(host)
        self._nets[key] = (weakref.ref(host), device)
        weakref.finalize(host, self._nets.pop, key, None)

    def _fit_constants(self, config: FitConfig):
        """(windows (K,) vec4d, gram (C * C,) vec3d) on the device, cached per config: for each
        entry of A, the factor c_ik c_jl of its moment, the moment's index (see warp_fit) and
        the penalty ridge I + smoothness D2^T D2."""
        key = (config.layout, config.degree, config.ridge, config.smoothness)
        if key not in self._constants:
            wp = self.wp
            p, q = config.degree
            i, j = np.divmod(np.arange(config.coefficients), q + 1)
            ik, jl = i[:, None] + i[None, :], j[:, None] + j[None, :]
            comb = np.vectorize(math.comb)
            factor = comb(p, i)[:, None] * comb(p, i)[None, :] * comb(q, j)[:, None]
            factor = factor * comb(q, j)[None, :] / (comb(2 * p, ik) * comb(2 * q, jl))
            penalty = config.ridge * np.eye(config.coefficients)
            penalty = penalty + config.smoothness * reference.smoothness_matrix(p, q)
            gram = np.stack([factor, ik * (2 * q + 1) + jl, penalty], axis=-1).reshape(-1, 3)
            self._constants[key] = (
                wp.array(config.layout.windows(), dtype=wp.vec4d, device=self.device),
                wp.array(gram, dtype=wp.vec3d, device=self.device),
            )
        return self._constants[key]

    def _blend_inputs(self, config: FitConfig) -> list:
        windows = self.to_device(config.layout.windows(), self.wp.vec4)
        blend = 0 if config.blend == "smooth" else 1
        return [windows, config.layout.cols, blend, float(config.sigma)]

    @staticmethod
    def _channel_slots(channels) -> dict[str, int]:
        at, slots = 0, dict.fromkeys(CHANNELS, -1)
        for name in channels:
            slots[name] = at
            at += CHANNELS[name]
        return slots

    def _crossings(self, outline, tables: GridTables, height: int):
        """Outline crossings (O, H, B) and counts (O, H) per grid row; a stub without mask."""
        wp = self.wp
        if outline is None:
            return (
                wp.zeros((1, 1, 1), dtype=float, device=self.device),
                wp.zeros((1, 1), dtype=wp.int32, device=self.device),
            )
        count, size = outline.shape
        crossings = wp.empty((count, height, size), dtype=float, device=self.device)
        crossing_count = wp.empty((count, height), dtype=wp.int32, device=self.device)
        kernel = self.kernels_eval.cross_outline

        def run(lo: int, hi: int) -> None:
            wp.launch(
                kernel,
                dim=(hi - lo, height),
                inputs=[outline[lo:hi], tables.v_axis],
                outputs=[crossings[lo:hi], crossing_count[lo:hi]],
                device=self.device,
            )

        self._split(kernel, count, run)
        return crossings, crossing_count

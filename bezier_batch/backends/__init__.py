"""Backends: one small interface, one file per implementation, imported lazily.

Arrays cross the interface as host NumPy arrays so that every backend is tested the same way
against the reference (``bezier_batch.reference``)::

    class Backend(Protocol):
        name: str
        def fit(self, uv, points, config, weights=None) -> ControlNets: ...
        def evaluate(self, nets, grid, channels) -> np.ndarray: ...        # (F, H, W, C)
        def evaluate_points(self, nets, uv) -> np.ndarray: ...             # (F, N, 3)

Shapes: uv (F, L, 2) per face or (L, 2) shared; points (F, L, 3) prepared landmarks; weights
(F, L) or (L,). ``nets.outline`` is attached by the caller before ``evaluate`` needs a mask.

A backend that can overlap its device-to-host copies with further work (Warp) also has::

        def host_array(self, shape, memory=None) -> np.ndarray: ...  # float32, page-locked on GPUs
        def evaluate_async(self, nets, grid, channels, out) -> Callable[[], None]: ...

``evaluate_async`` starts filling ``out`` (F, H, W, C) and returns ``wait()``, which blocks until
``out`` holds the maps; the dispatcher uses the pair when a backend has it, and recycles the
buffers. ``memory`` (a writable buffer: the shared memory of the writer processes) is where
``host_array`` builds the array, when given. (OpenCL has the pair too, synchronous: its maps
land in recycled buffers.)

A backend whose arrays export DLPack (Warp, NumPy) can leave maps on its device::

        def device_maps(self, nets, grid, channels) -> dict: ...  # channel -> (F, H, W[, 3])

        def device_array(self, array) -> array: ...  # a host map copied to the device

one C-contiguous array per channel, complete when returned (``FitResult.evaluate(device=True)``
and ``bb.stream`` use them; channels composed on the host go through ``device_array``). OpenCL
has none: pyopencl arrays export no DLPack. Warp also has ``start_device_maps(nets, grid,
channels) -> (maps, wait)``, the same begun and not awaited (``wait`` None where complete), by
which ``bb.stream`` begins a batch before handing on the one before.
"""

from __future__ import annotations

import sys
from importlib import import_module
from typing import Protocol, runtime_checkable

import numpy as np

from ..config import FitConfig, GridSpec
from ..reference import ControlNets, channel_width


def no_wait() -> None:
    """The wait that a synchronous ``evaluate_async`` returns: its maps are in place."""


def check_maps_buffer(out: np.ndarray, nets: ControlNets, grid: GridSpec, channels) -> None:
    """Raise ValueError unless ``out`` can take ``evaluate_async``'s maps: C-contiguous
    float32 of shape (F, H, W, C)."""
    shape = (nets.faces, grid.height, grid.width, channel_width(channels))
    if out.shape != shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(
            f"out must be a C-contiguous float32 array of shape {shape}, got {out.dtype} "
            f"{out.shape}"
        )


class BackendUnavailable(RuntimeError):
    """The backend cannot run here; the message says how to make it available."""


@runtime_checkable
class Backend(Protocol):
    name: str

    def fit(
        self,
        uv: np.ndarray,
        points: np.ndarray,
        config: FitConfig,
        weights: np.ndarray | None = None,
    ) -> ControlNets: ...

    def evaluate(
        self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...]
    ) -> np.ndarray: ...

    def evaluate_points(self, nets: ControlNets, uv: np.ndarray) -> np.ndarray: ...


# backend family -> (module, factory); the factory takes the text after "family:" (or None).
# Order matters: `auto` takes the first that runs here.
_REGISTRY: dict[str, tuple[str, str]] = {
    "warp-cuda": (".warp_backend", "cuda_backend"),
    "warp-cpu": (".warp_backend", "cpu_backend"),
    "opencl": (".opencl_backend", "OpenCLBackend"),
    "numpy": (".numpy_backend", "NumpyBackend"),
}


_verbose = False


def set_verbose(verbose: bool) -> None:
    """Show (True) or silence (False, the default) the device libraries' own messages: Warp's
    banner, its module loads and its warning that no CUDA driver is here (the CLI's
    ``--verbose``)."""
    global _verbose
    _verbose = verbose
    warp = sys.modules.get("warp")
    if warp is not None and hasattr(warp, "LOG_INFO"):
        warp.config.log_level = warp.LOG_INFO if verbose else warp.LOG_WARNING


def verbose() -> bool:
    """Whether ``set_verbose`` asked for the device libraries' messages."""
    return _verbose


def families() -> list[str]:
    return list(_REGISTRY)


def get_backend(name: str | Backend = "numpy") -> Backend:
    """A backend by name: ``numpy``, ``auto`` (the fastest available), or ``family[:device]``."""
    if not isinstance(name, str):
        return name
    if name == "auto":
        return _auto()
    family, _, device = name.partition(":")
    if family not in _REGISTRY:
        raise BackendUnavailable(
            f"unknown backend {name!r}: choose from auto, {', '.join(_REGISTRY)} "
            "(`bezier-batch info` lists what runs here)"
        )
    module, factory = _REGISTRY[family]
    try:
        loaded = import_module(module, __name__)
    except ModuleNotFoundError as exc:
        raise BackendUnavailable(
            f"backend {name!r} needs the Python package {exc.name!r}: pip install bezier-batch "
            "reinstalls every dependency"
        ) from exc
    return getattr(loaded, factory)(device or None)


def available() -> dict[str, str]:
    """Backend family -> 'ok' or the reason it cannot run here."""
    status = {}
    for family in _REGISTRY:
        try:
            get_backend(family)
            status[family] = "ok"
        except BackendUnavailable as exc:
            status[family] = str(exc)
    return status


def _auto() -> Backend:
    """The first registered accelerated backend that runs here, else numpy."""
    for family in _REGISTRY:
        if family == "numpy":
            continue
        try:
            return get_backend(family)
        except BackendUnavailable:
            continue
    return get_backend("numpy")


def devices() -> dict[str, list[str]]:
    """Backend module -> the backend names of its devices, for modules that can list them
    (a module's ``device_names()``); modules that fail to import are left out."""
    found = {}
    for module in dict.fromkeys(module for module, _ in _REGISTRY.values()):
        try:
            lister = getattr(import_module(module, __name__), "device_names", None)
        except ImportError:
            continue
        if lister is not None:
            found[module.lstrip(".").removesuffix("_backend")] = lister()
    return found

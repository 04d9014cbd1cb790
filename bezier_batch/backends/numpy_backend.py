"""The NumPy float64 reference as a backend."""

from __future__ import annotations

import numpy as np

from .. import reference, systems
from ..config import CHANNELS, FitConfig, GridSpec
from ..reference import ControlNets
from . import BackendUnavailable


class NumpyBackend:
    """Runs ``bezier_batch.reference`` (float64, vectorised NumPy) on the host."""

    name = "numpy"

    def __init__(self, device: str | None = None):
        if device not in (None, "cpu"):
            raise BackendUnavailable(f"the numpy backend runs on the host only, not {device!r}")

    def fit(
        self,
        uv: np.ndarray,
        points: np.ndarray,
        config: FitConfig,
        weights: np.ndarray | None = None,
    ) -> ControlNets:
        systems.require_fixed(config)
        if config.fit == "coupled":
            return systems.fit(uv, points, config, weights)
        return reference.fit(uv, points, config, weights)

    def evaluate(self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...]) -> np.ndarray:
        return reference.evaluate(nets, grid, channels)

    def device_maps(
        self, nets: ControlNets, grid: GridSpec, channels: tuple[str, ...]
    ) -> dict[str, np.ndarray]:
        """``evaluate``'s maps as channel -> C-contiguous (F, H, W) or (F, H, W, 3) float64: the
        host is this backend's device, and NumPy arrays export DLPack."""
        stacked, maps, at = reference.evaluate(nets, grid, channels), {}, 0
        for name in channels:
            width = CHANNELS[name]
            part = stacked[..., at] if width == 1 else stacked[..., at : at + width]
            maps[name], at = np.ascontiguousarray(part), at + width
        return maps

    def device_array(self, array: np.ndarray) -> np.ndarray:
        """A host array as this backend's device array: C-contiguous float64."""
        return np.ascontiguousarray(array, np.float64)

    def evaluate_points(self, nets: ControlNets, uv: np.ndarray) -> np.ndarray:
        return reference.evaluate_points(nets, uv)

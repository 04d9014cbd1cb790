"""The NumPy float64 reference as a backend."""

from __future__ import annotations

import numpy as np

from .. import reference, systems
from ..config import FitConfig, GridSpec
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

    def evaluate_points(self, nets: ControlNets, uv: np.ndarray) -> np.ndarray:
        return reference.evaluate_points(nets, uv)

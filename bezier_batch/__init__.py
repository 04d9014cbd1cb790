"""bezier-batch: piecewise Bezier surfaces fitted to facial landmarks, in batches.

import bezier_batch as bb
result = bb.fit(landmarks, bb.FitConfig())          # landmarks (F, 468, 3)
maps = result.evaluate(bb.GridSpec(512), "depth,normal,mask")
print(result.rmse)
"""

from ._version import __version__
from .api import FitResult, fit, holdout_rmse, split_channels
from .backends import Backend, BackendUnavailable, available, get_backend
from .config import CHANNELS, ConfigError, FitConfig, GridSpec, PatchLayout, parse_channels
from .io.store import FaceStore, open_store
from .params import FaceError, sample_faces
from .reference import ControlNets
from .synth import synthetic_faces

__all__ = [
    "__version__",
    "CHANNELS",
    "Backend",
    "BackendUnavailable",
    "ConfigError",
    "ControlNets",
    "FaceError",
    "FaceStore",
    "FitConfig",
    "FitResult",
    "GridSpec",
    "PatchLayout",
    "available",
    "fit",
    "get_backend",
    "holdout_rmse",
    "open_store",
    "parse_channels",
    "sample_faces",
    "split_channels",
    "synthetic_faces",
]

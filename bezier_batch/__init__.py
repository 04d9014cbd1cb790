"""bezier-batch: piecewise Bezier surfaces fitted to facial landmarks, in batches.

import bezier_batch as bb
result = bb.fit(landmarks, bb.FitConfig())          # landmarks (F, 468, 3)
maps = result.evaluate(bb.GridSpec(512), "depth,normal,mask")
print(result.rmse)
for batch in bb.stream(landmarks, 256, 512, "depth", "warp-cuda"):  # maps stay on the GPU
    depth = torch.from_dlpack(batch.maps["depth"])  # (B, 512, 512), no copy
"""

from ._version import __version__
from .api import FitResult, fit, holdout_rmse, split_channels
from .backends import Backend, BackendUnavailable, available, get_backend
from .config import CHANNELS, ConfigError, FitConfig, GridSpec, PatchLayout, parse_channels
from .io.store import FaceStore, open_store
from .params import FaceError, sample_faces
from .reference import ControlNets
from .streaming import Batch, Stream, stream
from .synth import synthetic_faces

__all__ = [
    "__version__",
    "CHANNELS",
    "Batch",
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
    "Stream",
    "available",
    "fit",
    "get_backend",
    "holdout_rmse",
    "open_store",
    "parse_channels",
    "sample_faces",
    "split_channels",
    "stream",
    "synthetic_faces",
]

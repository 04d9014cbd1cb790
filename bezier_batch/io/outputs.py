"""What a run writes for each face, and how: the output options and ``write_face``.

The dispatcher asks ``OutputOptions.requests()`` which maps to evaluate (a name, a grid and its
channels), evaluates them with the backend, and hands each face's maps to ``write_face``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..config import ConfigError, GridSpec, parse_channels
from . import exr, mesh, preview

OUTPUTS = ("exr", "mesh", "preview")
PREVIEW_GRID = GridSpec(160)


@dataclass(frozen=True)
class OutputOptions:
    """What to write for each face: ``outputs`` among exr, mesh, preview (empty: metrics only)."""

    outputs: tuple[str, ...] = OUTPUTS
    grid: GridSpec = field(default_factory=lambda: GridSpec(256))
    channels: tuple[str, ...] = ("depth", "mask")
    dtype: str = "half"
    layout: str = "texture"
    compression: str = "zip"
    mesh_format: str = "glb"
    mesh_grid: GridSpec = field(default_factory=lambda: GridSpec(128))

    def __post_init__(self) -> None:
        bad = set(self.outputs) - set(OUTPUTS)
        if bad:
            raise ConfigError(
                f"unknown outputs {sorted(bad)}: choose from {', '.join(OUTPUTS)} or none"
            )
        object.__setattr__(self, "channels", parse_channels(self.channels))
        for name, value, allowed in (
            ("dtype", self.dtype, exr.DTYPES),
            ("layout", self.layout, exr.LAYOUTS),
            ("compression", self.compression, exr.COMPRESSIONS),
            ("mesh format", self.mesh_format, mesh.FORMATS),
        ):
            if value not in allowed:
                raise ConfigError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")

    def requests(self) -> dict[str, tuple[GridSpec, tuple[str, ...]]]:
        """Output kind -> (grid, channels) that it needs evaluated."""
        wanted = {
            "exr": (self.grid, self.channels),
            "mesh": (self.mesh_grid, ("position", "normal", "mask")),
            "preview": (PREVIEW_GRID, ("position", "depth", "mask")),
        }
        return {kind: wanted[kind] for kind in self.outputs}

    def to_dict(self) -> dict:
        values = asdict(self)
        values["grid"] = list(self.grid.shape)
        values["mesh_grid"] = list(self.mesh_grid.shape)
        return values


@dataclass(frozen=True)
class FaceOutput:
    """One face's evaluated data. ``maps``: output kind -> channel -> (H, W) or (H, W, 3);
    ``nets`` (K, p+1, q+1, 3); ``landmarks`` (L, 3) prepared; ``attributes`` JSON-able metadata
    (face id, configuration, metrics) stored in the files that can hold it."""

    id: str
    stem: str
    maps: dict[str, dict[str, np.ndarray]]
    nets: np.ndarray
    landmarks: np.ndarray
    attributes: dict


def write_face(directory: Path, face: FaceOutput, options: OutputOptions) -> list[str]:
    """Write every selected output of one face atomically; returns the file names written."""
    files: list[str] = []
    if "exr" in face.maps:
        for name, channels in exr.layout_files(face.stem, options.channels, options.layout).items():
            exr.write(
                directory / name,
                {c: face.maps["exr"][c] for c in channels},
                layout=options.layout,
                dtype=options.dtype,
                compression=options.compression,
                attributes=face.attributes,
            )
            files.append(name)
    if "mesh" in face.maps:
        name = f"{face.stem}.{options.mesh_format}"
        mesh.write(
            directory / name, face.maps["mesh"], face.nets, face.landmarks, options.mesh_format
        )
        files.append(name)
    if "preview" in face.maps:
        name = f"{face.stem}.png"
        metrics = face.attributes["metrics"]
        share = 100 * metrics["rmse_rel"]
        title = f"{face.id}: RMSE {metrics['rmse']:.4g} ({share:.2f}% of the face)"
        preview.write(directory / name, face.maps["preview"], face.landmarks, title)
        files.append(name)
    return files

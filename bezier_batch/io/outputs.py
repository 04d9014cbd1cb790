"""What a run writes for each face, and how: the output options, ``write_face`` and the batch's
contact sheet.

The dispatcher asks ``OutputOptions.requests()`` which maps to evaluate (a name, a grid and its
channels), evaluates them with the backend, hands each face's maps to ``write_face`` and, when
the batch is done, calls ``write_contact_sheet`` with the manifest's rows.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..config import ConfigError, GridSpec, parse_channels
from . import exr, mesh, preview

OUTPUTS = ("exr", "mesh", "preview")
PREVIEW_GRID = GridSpec(160)
CONTACT_SHEET = "contact_sheet.png"
CONTACT_SHEET_LIMIT = 100


@dataclass(frozen=True)
class OutputOptions:
    """What to write for each face: ``outputs`` among exr, mesh, preview (empty: metrics only).

    ``channels``: EXR maps (depth, mask, normal, position, uncertainty); ``layout``, ``dtype``,
    ``compression``: see ``io.exr``; ``data_window``: ``full`` or ``mask`` (store only the
    mask's bounding box); ``mesh_format``: one or more of glb, ply, obj (a tuple or a comma
    list).
    """

    outputs: tuple[str, ...] = OUTPUTS
    grid: GridSpec = field(default_factory=lambda: GridSpec(256))
    channels: tuple[str, ...] = ("depth", "mask")
    dtype: str = "half"
    layout: str = "texture"
    compression: str = exr.DEFAULT_COMPRESSION
    data_window: str = "full"
    mesh_format: tuple[str, ...] = ("glb",)
    mesh_grid: GridSpec = field(default_factory=lambda: GridSpec(128))

    def __post_init__(self) -> None:
        bad = set(self.outputs) - set(OUTPUTS)
        if bad:
            raise ConfigError(
                f"unknown outputs {sorted(bad)}: choose from {', '.join(OUTPUTS)} or none"
            )
        object.__setattr__(self, "channels", parse_channels(self.channels))
        formats = self.mesh_format
        if isinstance(formats, str):
            formats = tuple(f.strip() for f in formats.split(",") if f.strip())
        object.__setattr__(self, "mesh_format", tuple(dict.fromkeys(formats)))
        if not self.mesh_format or set(self.mesh_format) - set(mesh.FORMATS):
            raise ConfigError(
                f"mesh format must be a comma list of {', '.join(mesh.FORMATS)}, got {formats!r}"
            )
        for name, value, allowed in (
            ("dtype", self.dtype, exr.DTYPES),
            ("layout", self.layout, exr.LAYOUTS),
            ("compression", self.compression, exr.COMPRESSIONS),
            ("data window", self.data_window, exr.DATA_WINDOWS),
        ):
            if value not in allowed:
                raise ConfigError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")

    def requests(self) -> dict[str, tuple[GridSpec, tuple[str, ...]]]:
        """Output kind -> (grid, channels) that it needs evaluated."""
        needs_mask = self.data_window == "mask" and "mask" not in self.channels
        wanted = {
            "exr": (self.grid, self.channels + (("mask",) if needs_mask else ())),
            "mesh": (self.mesh_grid, ("position", "normal", "mask")),
            "preview": (PREVIEW_GRID, ("position", "normal", "depth", "mask")),
        }
        return {kind: wanted[kind] for kind in self.outputs}

    @property
    def needs_nets(self) -> bool:
        """Whether the outputs need each face's nets and landmarks (the mesh, the preview)."""
        return "mesh" in self.outputs or "preview" in self.outputs

    def to_dict(self) -> dict:
        values = asdict(self)
        values["grid"] = list(self.grid.shape)
        values["mesh_grid"] = list(self.mesh_grid.shape)
        return values


@dataclass(frozen=True)
class FaceOutput:
    """One face's evaluated data. ``maps``: output kind -> channel -> (H, W) or (H, W, 3);
    ``nets`` (K, p+1, q+1, 3) and ``landmarks`` (L, 3) prepared, for the mesh and the preview
    (None when neither is written: ``OutputOptions.needs_nets``); ``attributes`` JSON-able metadata
    (face id, configuration, metrics, ``map``: "depth" or "uv displacement") stored in the files
    that can hold it; ``photo``: the photograph, when known, for the preview's Fig. 1."""

    id: str
    stem: str
    maps: dict[str, dict[str, np.ndarray]]
    nets: np.ndarray | None
    landmarks: np.ndarray | None
    attributes: dict
    photo: preview.Photo | None = None


def write_face(directory: Path, face: FaceOutput, options: OutputOptions) -> list[str]:
    """Write every selected output of one face atomically; returns the file names written."""
    files: list[str] = []
    if "exr" in face.maps:
        maps = face.maps["exr"]
        window = exr.mask_window(maps["mask"]) if options.data_window == "mask" else None
        for name, channels in exr.layout_files(face.stem, options.channels, options.layout).items():
            exr.write(
                directory / name,
                {c: maps[c] for c in channels},
                layout=options.layout,
                dtype=options.dtype,
                compression=options.compression,
                attributes=face.attributes,
                data_window=window,
            )
            files.append(name)
    if "mesh" in face.maps:
        for fmt in options.mesh_format:
            name = f"{face.stem}.{fmt}"
            mesh.write(directory / name, face.maps["mesh"], face.nets, face.landmarks, fmt)
            files.append(name)
    if "preview" in face.maps:
        name = f"{face.stem}.png"
        metrics = face.attributes["metrics"]
        share = 100 * metrics["rmse_rel"]
        title = f"{face.id}: RMSE {metrics['rmse']:.4g} ({share:.2f}% of the face)"
        preview.write(
            directory / name,
            face.maps["preview"],
            face.landmarks,
            title,
            photo=face.photo,
            depth_label=face.attributes.get("map", "depth"),
        )
        files.append(name)
    return files


def write_contact_sheet(
    directory: Path, rows: Iterable[dict], limit: int = CONTACT_SHEET_LIMIT
) -> str | None:
    """Tile the previews of the ``ok`` rows (manifest rows, in order) into ``contact_sheet.png``
    in ``directory``, the first ``limit`` that exist; returns its name, or None when there is
    no preview (an old sheet, if any, is left alone)."""
    names = [
        name
        for row in rows
        if row.get("status") == "ok"
        for name in row.get("files", [])
        if name.endswith(".png")
    ]
    existing = (directory / name for name in names if (directory / name).exists())
    shown = list(itertools.islice(existing, limit))
    if not shown:
        return None
    title = f"{len(shown)} of {len(names)} faces" if len(shown) < len(names) else None
    preview.contact_sheet(shown, directory / CONTACT_SHEET, title=title)
    return CONTACT_SHEET

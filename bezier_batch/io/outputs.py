"""What a run writes for each face, and how: the output options, ``write_face`` and the batch's
contact sheet.

The dispatcher asks ``OutputOptions.requests()`` which maps to evaluate (a name, a grid and its
channels), evaluates them with the backend, hands each face's maps to ``write_face`` and, when
the batch is done, calls ``write_contact_sheet`` with the manifest's rows.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..config import ConfigError, GridSpec, parse_channels
from . import exr, mesh, preview
from .store import DEFAULT_STORE_CODEC, STORE_CODECS, StoreOptions

OUTPUTS = ("exr", "mesh", "preview")
STORE = "zarr"  # the dataset store OUT/faces.zarr (io.store), combinable with the others
DEFAULT_OUTPUTS = ("exr",)  # a dataset's maps; meshes and previews when asked
PREVIEW_GRID = GridSpec(160)
CONTACT_SHEET = "contact_sheet.png"
CONTACT_SHEET_LIMIT = 64


@dataclass(frozen=True)
class OutputOptions:
    """What to write for each face: ``outputs`` among exr, mesh, preview (default exr; empty:
    metrics only).

    ``channels``: EXR maps (depth, mask, normal, position, uncertainty); ``layout``, ``dtype``,
    ``compression``: see ``io.exr``; ``data_window``: ``full`` or ``mask`` (store only the
    mask's bounding box); ``mesh_format``: one or more of glb, ply, obj (a tuple or a comma
    list).
    """

    outputs: tuple[str, ...] = DEFAULT_OUTPUTS
    grid: GridSpec = field(default_factory=lambda: GridSpec(256))
    channels: tuple[str, ...] = ("depth", "mask")
    dtype: str = "half"
    layout: str = "texture"
    compression: str = exr.DEFAULT_COMPRESSION
    data_window: str = "full"
    mesh_format: tuple[str, ...] = ("glb",)
    mesh_grid: GridSpec = field(default_factory=lambda: GridSpec(128))
    store_codec: str = DEFAULT_STORE_CODEC
    shard_faces: int | None = None

    def __post_init__(self) -> None:
        bad = set(self.outputs) - {*OUTPUTS, STORE}
        if bad:
            raise ConfigError(
                f"unknown outputs {sorted(bad)}: choose from {', '.join(OUTPUTS)}, {STORE} or none"
            )
        none = self.channels in ("none", (), [])
        object.__setattr__(self, "channels", () if none else parse_channels(self.channels))
        if none and (STORE not in self.outputs or "exr" in self.outputs):
            raise ConfigError(
                "--channels none writes no maps: it goes with --outputs zarr alone (nets and "
                "metrics); choose channels for exr"
            )
        if self.store_codec not in STORE_CODECS:
            raise ConfigError(
                f"store codec must be one of {', '.join(STORE_CODECS)}, got {self.store_codec!r}"
            )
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
            "preview": (PREVIEW_GRID, ("position", "depth", "mask")),  # normals from positions
        }
        if STORE in self.outputs and self.channels and "exr" not in self.outputs:
            wanted[STORE] = (self.grid, self.channels)  # with exr, the store takes exr's maps
        return {kind: wanted[kind] for kind in self.outputs if kind in wanted}

    @property
    def files(self) -> tuple[str, ...]:
        """The outputs written per face (all but the store)."""
        return tuple(kind for kind in self.outputs if kind != STORE)

    def store_options(self, outline_points: int) -> StoreOptions:
        """The store's options (``outline_points``: vertices of the face outline polygon)."""
        return StoreOptions(
            self.grid, self.channels, self.dtype, self.store_codec, self.shard_faces, outline_points
        )

    @property
    def needs_nets(self) -> bool:
        """Whether the outputs need each face's nets and landmarks (the mesh, the preview)."""
        return "mesh" in self.outputs or "preview" in self.outputs

    def to_dict(self) -> dict:
        values = asdict(self)
        values["grid"] = list(self.grid.shape)
        values["mesh_grid"] = list(self.mesh_grid.shape)
        if STORE not in self.outputs:  # config.json of file runs stays as it was
            del values["store_codec"], values["shard_faces"]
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


HALF_MAX = float(np.finfo(np.float16).max)  # 65504


def face_problem(face: FaceOutput, options: OutputOptions) -> str | None:
    """Why a face must be failed rather than written, or None: its RMSE is not finite, or a map
    is not finite where it is written (an EXR's stored pixels, in half precision up to
    HALF_MAX; a mesh's or preview's pixels inside the mask)."""
    rmse = face.attributes["metrics"].get("rmse")
    if rmse is None or not math.isfinite(rmse):
        return (
            "its RMSE is not finite: the landmarks are too large to fit (give them in "
            "MediaPipe's normalised image coordinates, about 0..1)"
        )
    for kind, maps in face.maps.items():
        if kind == "exr":
            window = exr.mask_window(maps["mask"]) if options.data_window == "mask" else None
            x0, y0, x1, y1 = window or (0, 0, options.grid.width - 1, options.grid.height - 1)
            stored = {c: maps[c][y0 : y1 + 1, x0 : x1 + 1] for c in options.channels}
        else:
            inside = maps["mask"] > 0.5
            stored = {c: values[inside] for c, values in maps.items()}
        for channel, values in stored.items():
            bad = np.count_nonzero(~np.isfinite(values))
            if bad:
                where = "in its EXR" if kind == "exr" else f"inside the mask of its {kind}"
                return f"{channel} is not finite at {bad} pixel(s) {where} (the fit diverged)"
            if kind == "exr" and options.dtype == "half" and values.size:
                peak = float(np.abs(values).max())
                if peak > HALF_MAX:
                    return (
                        f"{channel} reaches {peak:.3g}, beyond half precision's {HALF_MAX:g}: "
                        "write it with --dtype float, or give the landmarks in MediaPipe's "
                        "normalised image coordinates"
                    )
    return None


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
    """Tile the previews of the ``ok`` rows (manifest rows, in order, streamed) into
    ``contact_sheet.png`` in ``directory``, the first ``limit`` that exist; returns its name, or
    None when there is no preview (an old sheet, if any, is left alone)."""
    shown, previews = [], 0
    for row in rows:
        if row.get("status") != "ok":
            continue
        for name in row.get("files", []):
            if name.endswith(".png"):
                previews += 1
                if len(shown) < limit and (directory / name).exists():
                    shown.append(directory / name)
    if not shown:
        return None
    title = f"{len(shown)} of {previews} faces" if len(shown) < previews else None
    preview.contact_sheet(shown, directory / CONTACT_SHEET, title=title)
    return CONTACT_SHEET

"""OpenEXR depth / displacement maps through the OpenEXR library.

Layouts (docs/outputs.md says which tool reads which):

- ``texture`` (default): the map in ``Y`` and the mask in ``A``; Blender loads it as a greyscale
  float texture (a displacement map); position and normal maps go to separate RGB(A) files
  ``<stem>_position.exr`` and ``<stem>_normal.exr``, the uncertainty (the depth's standard
  deviation) to ``<stem>_uncertainty.exr`` (``Y``, ``A``).
- ``compositing``: one single-part file with depth in ``Z`` (what Nuke and OpenImageIO's
  conventions look for), the mask in ``A`` and layered ``P.X P.Y P.Z``, ``N.X N.Y N.Z``,
  ``uncertainty.Y``.
- ``multilayer``: one multi-part file, one part per map named after it (``depth``, ``mask``,
  ``normal``, ``position``) with channels ``depth.Z``, ``mask.A``, ``normal.X`` ...; Blender
  loads it as a multilayer image with one pass per map, OpenImageIO as one subimage per map.

Pixel (row i, column j) holds the surface at u = (j + 0.5) / W, v = 1 - (i + 0.5) / H (row 0
is the top of the face). The display window is the whole H x W grid; the data window is the
whole grid or the mask's bounding box (``mask_window``), outside which readers see zeros. Every
file (every part) carries the face id, the fit configuration and its metrics as string
attributes named ``bezierbatch:*`` (strings as they are, other values as JSON, listed in
``bezierbatch:json``), plus ``bezierbatch:layout``, ``bezierbatch:channels``
(EXR channel -> map) and ``bezierbatch:pixel`` (the grid convention above).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import OpenEXR

from .atomic import atomic_path

LAYOUTS = ("texture", "compositing", "multilayer")
DTYPES = {"half": np.float16, "float": np.float32}
COMPRESSIONS = {
    "none": OpenEXR.NO_COMPRESSION,
    "zip": OpenEXR.ZIP_COMPRESSION,
    "zips": OpenEXR.ZIPS_COMPRESSION,
    "piz": OpenEXR.PIZ_COMPRESSION,
    "pxr24": OpenEXR.PXR24_COMPRESSION,
    "zstd": OpenEXR.ZSTD_COMPRESSION,
    "htj2k": OpenEXR.HTJ2K32_COMPRESSION,
}
#: Chosen from the measured table in docs/exr-codecs.md (smallest lossless file that every
#: reader opens, Blender's OpenEXR 3.3 included).
DEFAULT_COMPRESSION = "zip"
DATA_WINDOWS = ("full", "mask")
ATTRIBUTE_PREFIX = "bezierbatch:"
PIXEL_CONVENTION = "row i, column j: u = (j + 0.5) / W, v = 1 - (i + 0.5) / H; row 0 is the top"
VECTORS = ("position", "normal")
#: layout -> map -> its EXR channel names (one per component).
CHANNEL_NAMES = {
    "texture": {
        "depth": ("Y",),
        "mask": ("A",),
        "position": ("R", "G", "B"),
        "normal": ("R", "G", "B"),
        "uncertainty": ("Y",),
    },
    "compositing": {
        "depth": ("Z",),
        "mask": ("A",),
        "position": ("P.X", "P.Y", "P.Z"),
        "normal": ("N.X", "N.Y", "N.Z"),
        "uncertainty": ("uncertainty.Y",),
    },
    "multilayer": {
        "depth": ("depth.Z",),
        "mask": ("mask.A",),
        "position": ("position.X", "position.Y", "position.Z"),
        "normal": ("normal.X", "normal.Y", "normal.Z"),
        "uncertainty": ("uncertainty.Y",),
    },
}

#: (x_min, y_min, x_max, y_max), inclusive pixel bounds as EXR stores windows.
Window = tuple[int, int, int, int]


def layout_files(stem: str, channels: tuple[str, ...], layout: str) -> dict[str, tuple[str, ...]]:
    """File name -> the maps it holds, for ``layout``."""
    if layout != "texture":
        return {f"{stem}.exr": channels}
    files: dict[str, tuple[str, ...]] = {}
    scalars = tuple(c for c in channels if c in ("depth", "mask"))
    if "depth" in scalars or not any(c in channels for c in VECTORS):
        files[f"{stem}.exr"] = scalars
    for name in (*VECTORS, "uncertainty"):
        if name in channels:
            files[f"{stem}_{name}.exr"] = (name,) + (("mask",) if "mask" in channels else ())
    return files


def mask_window(mask: np.ndarray) -> Window | None:
    """Bounding box of an (H, W) mask's pixels > 0.5, or None when the mask is empty."""
    rows = np.flatnonzero((mask > 0.5).any(axis=1))
    cols = np.flatnonzero((mask > 0.5).any(axis=0))
    if not rows.size:
        return None
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def exr_channels(maps: dict[str, np.ndarray], layout: str, dtype: str) -> dict[str, np.ndarray]:
    """EXR channel name -> (H, W) array of ``dtype`` for one file's (or part's) maps."""
    vectors = [name for name in maps if name in VECTORS]
    if layout == "texture" and len(vectors) > 1:
        raise ValueError(
            f"the texture layout holds one vector map per file, got {vectors}: split them with "
            "layout_files() or use the compositing or multilayer layout"
        )
    kind = DTYPES[dtype]
    out: dict[str, np.ndarray] = {}
    for name, values in maps.items():
        names = CHANNEL_NAMES[layout][name]
        planes = [values] if len(names) == 1 else [values[..., i] for i in range(len(names))]
        for channel, plane in zip(names, planes, strict=True):
            out[channel] = np.ascontiguousarray(plane, dtype=kind)
    return out


def write(
    path: str | Path,
    maps: dict[str, np.ndarray],
    *,
    layout: str = "texture",
    dtype: str = "half",
    compression: str = DEFAULT_COMPRESSION,
    attributes: dict | None = None,
    data_window: Window | None = None,
) -> None:
    """Write one EXR atomically.

    maps: map name -> (H, W) or (H, W, 3) over the whole grid (the display window);
    attributes: JSON-able values stored as ``bezierbatch:<key>``; data_window: the pixels to
    store (``mask_window``), None for all of them.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    height, width = next(iter(maps.values())).shape[:2]
    x0, y0, x1, y1 = data_window or (0, 0, width - 1, height - 1)
    if not (0 <= x0 <= x1 < width and 0 <= y0 <= y1 < height):
        raise ValueError(f"data window {data_window} is not inside the {height}x{width} grid")
    cropped = {name: values[y0 : y1 + 1, x0 : x1 + 1] for name, values in maps.items()}
    names = CHANNEL_NAMES[layout]
    header = {
        "compression": COMPRESSIONS[compression],
        "type": OpenEXR.scanlineimage,
        "displayWindow": ((0, 0), (width - 1, height - 1)),
        "dataWindow": ((x0, y0), (x1, y1)),
    }
    described = {
        "layout": layout,
        "pixel": PIXEL_CONVENTION,
        **(attributes or {}),
    }
    encoded = sorted(key for key, value in described.items() if not isinstance(value, str))
    for key, value in described.items():
        header[ATTRIBUTE_PREFIX + key] = value if isinstance(value, str) else json.dumps(value)
    header[ATTRIBUTE_PREFIX + "json"] = json.dumps(encoded + ["channels"])

    def part_header(part_maps: dict[str, np.ndarray]) -> dict:
        channels = {
            channel: name if len(names[name]) == 1 else f"{name}.{'xyz'[i]}"
            for name in part_maps
            for i, channel in enumerate(names[name])
        }
        return {**header, ATTRIBUTE_PREFIX + "channels": json.dumps(channels)}

    with atomic_path(path) as temp:
        if layout == "multilayer":
            parts = [
                OpenEXR.Part(
                    part_header({name: values}),
                    exr_channels({name: values}, layout, dtype),
                    name,
                )
                for name, values in cropped.items()
            ]
            exr = OpenEXR.File(parts)
        else:
            exr = OpenEXR.File(part_header(cropped), exr_channels(cropped, layout, dtype))
        with exr:
            exr.write(str(temp))


def read(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Channels and metadata of an EXR file (any number of parts).

    Channels: EXR channel name -> (H, W) array over the display window in the stored pixel
    type (float16 or float32), zeros outside the data window. Metadata: the ``bezierbatch:*``
    attributes of the first part, decoded back to what ``write`` was given (``channels``, EXR
    channel -> map, joined over every part), and under ``"exr"`` the ``compression``,
    ``display_window`` and ``data_window`` (x_min, y_min, x_max, y_max) of the first part and
    ``parts`` (part name -> its channel names).
    """
    channels: dict[str, np.ndarray] = {}
    parts: dict[str, list[str]] = {}
    headers = []
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        for part in exr.parts:
            header = dict(part.header)
            headers.append(header)
            parts[part.name()] = list(part.channels)
            for name, channel in part.channels.items():
                channels[name] = _on_display(
                    channel.pixels, _window(header["dataWindow"]), _window(header["displayWindow"])
                )
    described = [_attributes(header) for header in headers]
    metadata = described[0]
    if "channels" in metadata:
        metadata["channels"] = {k: v for d in described for k, v in d.get("channels", {}).items()}
    first = headers[0]
    codec = first["compression"]
    by_enum = {v: k for k, v in COMPRESSIONS.items()}
    metadata["exr"] = {
        "compression": by_enum.get(codec, codec.name.removesuffix("_COMPRESSION").lower()),
        "display_window": _window(first["displayWindow"]),
        "data_window": _window(first["dataWindow"]),
        "parts": parts,
    }
    return channels, metadata


def _attributes(header: dict) -> dict:
    """The ``bezierbatch:*`` attributes of one header, those written as JSON decoded."""
    ours = {
        k[len(ATTRIBUTE_PREFIX) :]: v for k, v in header.items() if k.startswith(ATTRIBUTE_PREFIX)
    }
    encoded = set(json.loads(ours.pop("json", "[]")))
    return {k: json.loads(v) if k in encoded else v for k, v in ours.items()}


def _on_display(pixels: np.ndarray, data: Window, display: Window) -> np.ndarray:
    """(h, w) pixels of the data window placed on the display window, zeros elsewhere."""
    x0, y0, x1, y1 = data
    dx0, dy0, dx1, dy1 = display
    full = np.zeros((dy1 - dy0 + 1, dx1 - dx0 + 1), pixels.dtype)
    ix0, iy0, ix1, iy1 = max(x0, dx0), max(y0, dy0), min(x1, dx1), min(y1, dy1)
    if ix0 <= ix1 and iy0 <= iy1:
        full[iy0 - dy0 : iy1 - dy0 + 1, ix0 - dx0 : ix1 - dx0 + 1] = pixels[
            iy0 - y0 : iy1 - y0 + 1, ix0 - x0 : ix1 - x0 + 1
        ]
    return full


def _window(pair) -> Window:
    (x0, y0), (x1, y1) = pair
    return int(x0), int(y0), int(x1), int(y1)

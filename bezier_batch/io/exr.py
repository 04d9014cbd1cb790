"""OpenEXR depth / displacement maps through the OpenEXR library.

Layouts (what each tool reads):

- ``texture`` (default): the map in ``Y`` and the mask in ``A``; Blender loads it as a greyscale
  float texture (a displacement map); position and normal maps go to separate RGB(A) files
  ``<stem>_position.exr`` and ``<stem>_normal.exr``.
- ``compositing``: one file with depth in ``Z`` (what Nuke and OpenImageIO's conventions look
  for), the mask in ``A`` and layered ``P.X P.Y P.Z``, ``N.X N.Y N.Z``.

Pixel (row i, column j) holds the surface at u = (j + 0.5) / W, v = 1 - (i + 0.5) / H (row 0
is the top of the face). Every file carries the face id, the fit configuration and its metrics
as string attributes named ``bezierbatch:*``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import OpenEXR

from .atomic import atomic_path

LAYOUTS = ("texture", "compositing")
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
ATTRIBUTE_PREFIX = "bezierbatch:"
_COMPONENTS = {"position": ("X", "Y", "Z"), "normal": ("X", "Y", "Z")}
_LAYER = {"position": "P", "normal": "N"}


def layout_files(stem: str, channels: tuple[str, ...], layout: str) -> dict[str, tuple[str, ...]]:
    """File name -> the channels it holds, for ``layout``."""
    if layout == "compositing":
        return {f"{stem}.exr": channels}
    files: dict[str, tuple[str, ...]] = {}
    scalars = tuple(c for c in channels if c in ("depth", "mask"))
    if "depth" in scalars or not any(c in channels for c in _COMPONENTS):
        files[f"{stem}.exr"] = scalars
    for name in _COMPONENTS:
        if name in channels:
            files[f"{stem}_{name}.exr"] = (name,) + (("mask",) if "mask" in channels else ())
    return files


def exr_channels(maps: dict[str, np.ndarray], layout: str, dtype: str) -> dict[str, np.ndarray]:
    """EXR channel name -> (H, W) array for one file's maps (channel -> (H, W) or (H, W, 3))."""
    kind = DTYPES[dtype]
    out: dict[str, np.ndarray] = {}
    vectors = [name for name in maps if name in _COMPONENTS]
    for name, values in maps.items():
        if name == "mask":
            out["A"] = values.astype(kind)
        elif name == "depth":
            out["Z" if layout == "compositing" else "Y"] = values.astype(kind)
        elif layout == "compositing":
            for i, axis in enumerate(_COMPONENTS[name]):
                out[f"{_LAYER[name]}.{axis}"] = values[..., i].astype(kind)
        else:
            assert len(vectors) == 1, "texture layout writes one vector map per file"
            for i, axis in enumerate("RGB"):
                out[axis] = values[..., i].astype(kind)
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


def write(
    path: str | Path,
    maps: dict[str, np.ndarray],
    *,
    layout: str = "texture",
    dtype: str = "half",
    compression: str = "zip",
    attributes: dict | None = None,
) -> None:
    """Write one EXR atomically. maps: channel -> (H, W) or (H, W, 3); attributes: JSON-able."""
    header = {
        "compression": COMPRESSIONS[compression],
        "type": OpenEXR.scanlineimage,
    }
    for key, value in (attributes or {}).items():
        header[ATTRIBUTE_PREFIX + key] = value if isinstance(value, str) else json.dumps(value)
    with atomic_path(path) as temp:
        with OpenEXR.File(header, exr_channels(maps, layout, dtype)) as exr:
            exr.write(str(temp))


def read(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Channels (name -> (H, W) array) and attributes (``bezierbatch:*`` decoded from JSON)."""
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        channels = {name: ch.pixels.copy() for name, ch in exr.channels().items()}
        header = dict(exr.header())
    attributes = {}
    for key, value in header.items():
        if key.startswith(ATTRIBUTE_PREFIX):
            name = key[len(ATTRIBUTE_PREFIX) :]
            try:
                attributes[name] = json.loads(value)
            except (TypeError, json.JSONDecodeError):
                attributes[name] = value
    return channels, attributes

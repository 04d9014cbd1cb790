"""Meshes through trimesh: the evaluated surface, its control nets and its net lines.

``glb`` writes one scene per face: ``surface`` (triangles inside the mask, with normals and
UVs), ``control_net`` (each patch's control polygon as line segments, orange), ``net_lines``
(the isoparametric lines of the blended surface: the paper's "structured net lines", blue) and
``landmarks`` (a point cloud, red). ``ply`` (binary, normals as nx ny nz, UVs as s t) and
``obj`` (v, vt, vn; no material) hold the surface alone. Coordinates are the prepared frame:
x right, y up, z toward the camera, centred on the landmarks' centroid.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .atomic import write_bytes

if TYPE_CHECKING:
    import trimesh

FORMATS = ("glb", "ply", "obj")
#: RGBA colours of the scene's line and point geometry.
COLOURS = {
    "control_net": (255, 127, 14, 255),
    "net_lines": (31, 119, 180, 255),
    "landmarks": (214, 39, 40, 255),
}


@cache
def _trimesh():
    """trimesh, imported on first use: it takes most of a second (scipy), which a run that
    writes no mesh should not wait for."""
    import trimesh

    return trimesh


def surface_mesh(position: np.ndarray, normal: np.ndarray, mask: np.ndarray) -> trimesh.Trimesh:
    """Triangle mesh of an (H, W, 3) position map: two triangles per grid cell whose four
    corners are inside the (H, W) mask; vertices carry normals and (u, v)."""
    height, width = mask.shape
    inside = mask > 0.5
    index = np.arange(height * width).reshape(height, width)
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, d = index[1:, :-1], index[1:, 1:]
    keep = inside[:-1, :-1] & inside[:-1, 1:] & inside[1:, :-1] & inside[1:, 1:]
    # rows run downward (v decreasing), so (a, c, b) is counter-clockwise seen from +z.
    faces = np.concatenate([np.stack([a, c, b], -1)[keep], np.stack([b, c, d], -1)[keep]]).reshape(
        -1, 3
    )
    used = np.unique(faces)
    remap = np.full(height * width, -1)
    remap[used] = np.arange(used.size)
    u = (np.arange(width) + 0.5) / width
    v = 1.0 - (np.arange(height) + 0.5) / height
    uv = np.stack(np.meshgrid(u, v), -1).reshape(-1, 2)[used]
    mesh = _trimesh().Trimesh(
        vertices=position.reshape(-1, 3)[used],
        faces=remap[faces],
        vertex_normals=normal.reshape(-1, 3)[used],
        process=False,
    )
    mesh.visual = _trimesh().visual.TextureVisuals(uv=uv)
    return mesh


def control_net_lines(nets: np.ndarray) -> trimesh.path.Path3D:
    """Line segments of (K, p+1, q+1, 3) control nets along both index directions."""
    along_u = np.stack([nets[:, :-1, :, :], nets[:, 1:, :, :]], axis=-2).reshape(-1, 2, 3)
    along_v = np.stack([nets[:, :, :-1, :], nets[:, :, 1:, :]], axis=-2).reshape(-1, 2, 3)
    return _coloured(_trimesh().load_path(np.concatenate([along_u, along_v])), "control_net")


def net_lines(position: np.ndarray, mask: np.ndarray, every: int) -> trimesh.path.Path3D | None:
    """Isoparametric lines: every ``every``-th row and column of the position map, in the mask."""
    inside = mask > 0.5
    segments = []
    for grid, keep in ((position, inside), (position.swapaxes(0, 1), inside.T)):
        lines, valid = grid[::every], keep[::every]
        both = valid[:, :-1] & valid[:, 1:]
        segments.append(np.stack([lines[:, :-1], lines[:, 1:]], axis=-2)[both])
    segments = np.concatenate(segments)
    return _coloured(_trimesh().load_path(segments), "net_lines") if len(segments) else None


def _coloured(path: trimesh.path.Path3D, name: str) -> trimesh.path.Path3D:
    path.colors = np.tile(COLOURS[name], (len(path.entities), 1))
    return path


def scene(
    maps: dict[str, np.ndarray], nets: np.ndarray, landmarks: np.ndarray, net_every: int = 8
) -> trimesh.Scene:
    """One face's scene: surface, control_net, net_lines (when any) and landmarks (L, 3)."""
    out = _trimesh().Scene()
    out.add_geometry(
        surface_mesh(maps["position"], maps["normal"], maps["mask"]), geom_name="surface"
    )
    out.add_geometry(control_net_lines(nets), geom_name="control_net")
    lines = net_lines(maps["position"], maps["mask"], net_every)
    if lines is not None:
        out.add_geometry(lines, geom_name="net_lines")
    points = _trimesh().PointCloud(
        landmarks, colors=np.tile(COLOURS["landmarks"], (len(landmarks), 1))
    )
    out.add_geometry(points, geom_name="landmarks")
    return out


def write(
    path: str | Path,
    maps: dict[str, np.ndarray],
    nets: np.ndarray,
    landmarks: np.ndarray,
    fmt: str = "glb",
    net_every: int = 8,
) -> None:
    """Write one face atomically in ``fmt``. maps: position (H, W, 3), normal (H, W, 3), mask
    (H, W); nets (K, p+1, q+1, 3); landmarks (L, 3)."""
    if fmt not in FORMATS:
        raise ValueError(f"mesh format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "glb":
        data = scene(maps, nets, landmarks, net_every).export(file_type="glb")
    else:
        data = surface_mesh(maps["position"], maps["normal"], maps["mask"]).export(file_type=fmt)
    if fmt == "obj":
        # trimesh names a material file for UV'd meshes; there is no texture, so no material.
        data = "".join(
            line
            for line in data.splitlines(keepends=True)
            if not line.startswith(("mtllib", "usemtl"))
        )
    write_bytes(path, data if isinstance(data, bytes) else data.encode())

"""Meshes through trimesh: the evaluated surface, its control nets and its net lines.

``glb`` writes one scene per face: ``surface`` (triangles inside the mask, with normals and
UVs), ``control_net`` (each patch's control polygon as line segments), ``net_lines`` (the
isoparametric lines of the blended surface: the paper's "structured net lines") and
``landmarks`` (a point cloud). ``ply`` and ``obj`` hold the surface alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from .atomic import write_bytes

FORMATS = ("glb", "ply", "obj")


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
    mesh = trimesh.Trimesh(
        vertices=position.reshape(-1, 3)[used],
        faces=remap[faces],
        vertex_normals=normal.reshape(-1, 3)[used],
        process=False,
    )
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
    return mesh


def control_net_lines(nets: np.ndarray) -> trimesh.path.Path3D:
    """Line segments of (K, p+1, q+1, 3) control nets along both index directions."""
    along_u = np.stack([nets[:, :-1, :, :], nets[:, 1:, :, :]], axis=-2).reshape(-1, 2, 3)
    along_v = np.stack([nets[:, :, :-1, :], nets[:, :, 1:, :]], axis=-2).reshape(-1, 2, 3)
    return trimesh.load_path(np.concatenate([along_u, along_v]))


def net_lines(position: np.ndarray, mask: np.ndarray, every: int) -> trimesh.path.Path3D | None:
    """Isoparametric lines: every ``every``-th row and column of the position map, in the mask."""
    inside = mask > 0.5
    segments = []
    for grid, keep in ((position, inside), (position.swapaxes(0, 1), inside.T)):
        lines, valid = grid[::every], keep[::every]
        both = valid[:, :-1] & valid[:, 1:]
        segments.append(np.stack([lines[:, :-1], lines[:, 1:]], axis=-2)[both])
    segments = np.concatenate(segments)
    return trimesh.load_path(segments) if len(segments) else None


def write(
    path: str | Path,
    maps: dict[str, np.ndarray],
    nets: np.ndarray,
    landmarks: np.ndarray,
    fmt: str = "glb",
    net_every: int = 8,
) -> None:
    """Write one face atomically. maps: position (H, W, 3), normal (H, W, 3), mask (H, W)."""
    surface = surface_mesh(maps["position"], maps["normal"], maps["mask"])
    if fmt == "glb":
        scene = trimesh.Scene()
        scene.add_geometry(surface, geom_name="surface")
        scene.add_geometry(control_net_lines(nets), geom_name="control_net")
        lines = net_lines(maps["position"], maps["mask"], net_every)
        if lines is not None:
            scene.add_geometry(lines, geom_name="net_lines")
        scene.add_geometry(trimesh.PointCloud(landmarks), geom_name="landmarks")
        data = scene.export(file_type="glb")
    else:
        data = surface.export(file_type=fmt)
    write_bytes(path, data if isinstance(data, bytes) else data.encode())

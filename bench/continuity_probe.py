"""Issue 17 item 2: where the continuity metric's largest neighbour jump comes from.

    python bench/continuity_probe.py

For the default canonical fit of the astronaut: the largest position jump at 256^2 and 1024^2
(where, and its nearest landmarks), the same ratio for the canonical base alone, the jump
around the largest one on ever finer local grids (a continuous surface's local ratio tends to
0.25), and the normal map's ratio with the base's folds (pixels whose interpolated normal faces
away from its mesh triangle's).
"""

from __future__ import annotations

import numpy as np

import bezier_batch as bb
from bezier_batch import params, surface


def largest(position, mask, uv):
    """(largest neighbour jump inside the mask, uv there)."""
    across = np.linalg.norm(np.diff(position, axis=1), axis=-1)
    across[~(mask[:, 1:] & mask[:, :-1])] = 0
    down = np.linalg.norm(np.diff(position, axis=0), axis=-1)
    down[~(mask[1:] & mask[:-1])] = 0
    jumps = across if across.max() > down.max() else down
    i, k = np.unravel_index(np.argmax(jumps), jumps.shape)
    return jumps[i, k], uv[i, k]


def main() -> None:
    face = params.canonical_face()
    result = bb.fit(bb.sample_faces()["astronaut"][None], bb.FitConfig(param="canonical"))
    found = {}
    for size in (256, 1024):
        grid = bb.GridSpec(size)
        uv = surface.grid_points(grid)
        maps = result.evaluate(grid, "position,normal,mask")
        mask = maps["mask"][0] > 0
        for name, values in (
            ("surface", maps["position"][0]),
            ("base alone", surface.base_grid(grid)[0]),
            ("normal map", maps["normal"][0]),
        ):
            jump, where = largest(values, mask, uv)
            found.setdefault(name, []).append(jump)
            near = np.argsort(np.linalg.norm(face.uv - where, axis=1))[:3]
            print(f"{size}: {name} largest jump x size {jump * size:.3f} at uv {where.round(4)}")
            print(f"    nearest landmarks {near.tolist()}")
            if name == "surface" and size == 1024:
                centre = where
    for name, (low, high) in found.items():
        print(f"{name}: ratio 1024/256 {high / low:.4f}")
    previous = None
    for size in (256, 1024, 4096, 16384):  # a 0.02-wide window (at most 400 steps) about it
        count = min(400, round(0.02 * size))
        axis = (np.arange(count) - count // 2) / size
        local = np.stack(np.meshgrid(centre[0] + axis, centre[1] + axis), -1)
        values = result.evaluate_points(local.reshape(-1, 2))[0].reshape(count, count, 3)
        jump = max(np.linalg.norm(np.diff(values, axis=a), axis=-1).max() for a in (0, 1))
        ratio = "" if previous is None else f", ratio {jump / previous:.4f}"
        print(f"local grid 1/{size}: largest jump x size {jump * size:.3f}{ratio}")
        previous = jump
    finder = surface._mesh()[0]
    corners = [face.xyz[face.triangles[:, i]] for i in range(3)]
    flat = [face.uv[face.triangles[:, i]] for i in range(3)]
    e1, e2 = flat[1] - flat[0], flat[2] - flat[0]
    orientation = np.sign(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    normals = np.cross(corners[1] - corners[0], corners[2] - corners[0]) * orientation[:, None]
    for size in (256, 1024):
        uv = surface.grid_points(bb.GridSpec(size)).reshape(-1, 2)
        triangle = finder(uv[:, 0], uv[:, 1])
        inside = triangle >= 0
        _, b_u, b_v = (a.reshape(-1, 3) for a in surface.base_grid(bb.GridSpec(size)))
        facing = np.einsum("ij,ij->i", np.cross(b_u, b_v)[inside], normals[triangle[inside]])
        folded = np.unique(triangle[inside][facing < 0])
        print(
            f"{size}: base normal facing away from its triangle's at {(facing < 0).sum()} of "
            f"{inside.sum()} pixels, in {len(folded)} triangles"
        )


if __name__ == "__main__":
    main()

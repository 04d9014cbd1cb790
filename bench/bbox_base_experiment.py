"""Issue 17 item 2, measured before building it: does a bbox base help bbox held-out z error?

    python bench/bbox_base_experiment.py

Same protocol as ``bench/accuracy.py`` (5 folds, coupled 6x6 GCV fit of bbox uv, medians over
landmarks divided by the face's extent). Two bases, each subtracted from the landmarks before
the fit and added back at the held-out landmarks (canonical face aligned by Umeyama on the
training landmarks only):

- ``xy``: what a bbox base can be, the aligned canonical mesh's frontmost depth at each
  landmark's own (x, y) (the mesh projected to the image plane; a landmark outside the
  projection keeps its aligned vertex's depth);
- ``vertex``: the aligned canonical vertex's own depth (uses the landmark's index, so it is the
  canonical correspondence in disguise: no map over (x, y) can reproduce it; an upper bound).
"""

from __future__ import annotations

import numpy as np
from accuracy import folds_of, prepared, summary  # bench/ on sys.path

import bezier_batch as bb
from bezier_batch import params, reference, surface, systems


def front_depth(mesh: np.ndarray, triangles: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N,) largest z of the (V, 3) mesh's triangles over (N, 2) xy; NaN outside them all."""
    a, b, c = (mesh[triangles[:, i]] for i in range(3))
    e0, e1 = (b - a)[None, :, :2], (c - a)[None, :, :2]
    d = xy[:, None, :] - a[None, :, :2]
    det = e0[..., 0] * e1[..., 1] - e0[..., 1] * e1[..., 0]
    det = np.where(np.abs(det) < 1e-300, np.nan, det)
    lb = (d[..., 0] * e1[..., 1] - d[..., 1] * e1[..., 0]) / det
    lc = (e0[..., 0] * d[..., 1] - e0[..., 1] * d[..., 0]) / det
    inside = (lb >= -1e-9) & (lc >= -1e-9) & (1 - lb - lc >= -1e-9)
    z = (1 - lb - lc) * a[None, :, 2] + lb * b[None, :, 2] + lc * c[None, :, 2]
    best = np.where(inside, z, -np.inf).max(axis=1)
    return np.where(np.isfinite(best), best, np.nan)


def held_out(faces: np.ndarray, base: str) -> dict:
    face = params.canonical_face()
    fold = folds_of(faces.shape[1], 5)
    points, uv, extent = prepared(faces, "bbox")
    config = bb.FitConfig(fit="coupled", smoothness="auto", patches=6)
    prediction = np.empty(points.shape)
    for k in range(5):
        held = fold == k
        weights = np.broadcast_to((~held).astype(float), uv.shape[:2])
        alignment = surface.umeyama(face.xyz, points, weights[0])
        offset = np.zeros(points.shape)
        for f in range(len(points)):
            if base == "none":
                continue
            mesh = face.xyz @ alignment[f, :3, :3].T + alignment[f, :3, 3]
            depth = mesh[:, 2].copy()
            if base == "xy":
                found = front_depth(mesh, face.triangles, points[f, :, :2])
                depth = np.where(np.isnan(found), depth, found)
            offset[f, :, 2] = depth
        target = points - offset
        smoothness = systems.choose_smoothness(uv, target, config, weights)
        nets = systems.fit(uv, target, config, weights, smoothness=smoothness)
        guess = reference.evaluate_points(nets, uv) + offset
        prediction[:, held] = guess[:, held]
    return summary(prediction, points, extent)


def main() -> None:
    sets = {
        "astronaut (real)": bb.sample_faces()["astronaut"][None],
        "synthetic (4)": bb.synthetic_faces(4, seed=17),
    }
    for name, faces in sets.items():
        for base in ("none", "xy", "vertex"):
            row = held_out(faces, base)
            print(f"{name:18s} base {base:6s} 3-D {row['error_3d']:.4f} z {row['error_z']:.4f}")


if __name__ == "__main__":
    main()

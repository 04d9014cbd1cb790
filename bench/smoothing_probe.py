"""Issue 17: how well ``smoothness="auto"`` (GCV) chooses on real faces, beside k-fold
cross-validation over the landmarks and fixed smoothnesses, on the held-out protocol of
``accuracy.py`` (six real faces, same folds, pooled median 3-D error over the x-y extent).

    python bench/smoothing_probe.py [--patches 8,10] [--fixed 1e-8,3e-8,1e-7] [--json OUT]

"k-fold CV" replaces GCV's score in the shared-uv path (``systems._choose_shared``, patched
here, not in the package): for each smoothness one (L, L) map whose row m predicts landmark m
from a fit without its inner fold (5 folds of a seeded permutation, the fit's own weights), so
a face's CV score is |W^1/2 C y|^2, one L^2 GEMM per value as GCV's residuals cost. Fixed
smoothnesses chosen on the same faces are an optimistic bound, not a protocol result.
"""

from __future__ import annotations

import argparse
import json
import time

import accuracy  # bench/ on sys.path
import numpy as np

import bezier_batch as bb
from bezier_batch import systems

INNER_FOLDS, INNER_SEED = 5, 1


def cv_map(uv: np.ndarray, weights: np.ndarray, config: bb.FitConfig, value: float) -> np.ndarray:
    """(L, L): row m maps a face's (L, 3) targets to landmark m's prediction by the fit that
    left out m's inner fold, minus y_m (zero rows where the weight is 0)."""
    phi, psi, _ = systems.designs(uv, config)
    inner = np.random.default_rng(INNER_SEED).permutation(len(uv)) % INNER_FOLDS
    penalty = systems.penalty(config, value)
    out = np.zeros((len(uv), len(uv)))
    for f in range(INNER_FOLDS):
        held = (inner == f) & (weights > 0)
        kept = weights * (inner != f)
        system = systems.normal(uv, np.zeros((1, len(uv), 3)), config, kept)
        operator = np.linalg.solve(system.gram[0] + system.n[0] * penalty, (psi * kept[:, None]).T)
        out[held] = phi[held] @ operator
        out[held, np.flatnonzero(held)] -= 1.0
    return out


_MAPS: dict = {}


def choose_by_cv(uv, points, config, weights) -> np.ndarray:
    """(F,) smoothness minimising each face's k-fold CV error (``cv_map``)."""
    key = (config, weights.tobytes())
    if key not in _MAPS:
        _MAPS[key] = [cv_map(uv, weights, config, v) for v in systems.lambdas(config)]
    count = points.shape[1]
    stacked = np.moveaxis(points, 0, 1).reshape(count, -1)
    scores = [weights @ ((m @ stacked) ** 2).reshape(count, -1, 3).sum(axis=-1) for m in _MAPS[key]]
    return np.asarray(systems.lambdas(config))[np.argmin(scores, axis=0)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patches", default="8,10")
    parser.add_argument("--fixed", default="1e-8,3e-8,1e-7")
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    faces = accuracy.REAL.frame()
    fold = accuracy.folds_of(faces.shape[1], 5)
    points, _, extent = accuracy.prepared(faces, "canonical")
    gcv = systems._choose_shared
    rows = []
    for patches in map(int, args.patches.split(",")):
        modes = [("GCV (auto, the default)", "auto", gcv), ("k-fold CV", "auto", choose_by_cv)]
        modes += [(f"fixed {v}", float(v), gcv) for v in args.fixed.split(",")]
        for name, smoothness, chooser in modes:
            systems._choose_shared = chooser
            config = bb.FitConfig(param="canonical", patches=patches, smoothness=smoothness)
            started = time.perf_counter()
            prediction = accuracy.ours(faces, config, fold)[0]
            error = np.linalg.norm(prediction - points, axis=-1) / extent[:, None]
            row = {
                "patches": patches,
                "mode": name,
                "error_3d": float(np.median(error)),
                "per_face": dict(
                    zip(accuracy.REAL.ids, np.median(error, axis=1).tolist(), strict=True)
                ),
                "seconds": time.perf_counter() - started,
            }
            rows.append(row)
            faces_text = " ".join(f"{v:.4f}" for v in row["per_face"].values())
            line = f"{patches}x{patches} {name:24s} {row['error_3d']:.5f}  [{faces_text}]"
            print(line, flush=True)
    systems._choose_shared = gcv
    if args.json:
        with open(args.json, "w") as out:
            json.dump({"faces": accuracy.REAL.ids, "rows": rows}, out, indent=1)


if __name__ == "__main__":
    main()

"""Issue 17: how well ``smoothness="auto"`` (GCV) chooses on real faces, beside
``smoothness="cv"`` (5-fold cross-validation over the landmarks) and fixed smoothnesses, on the
held-out protocol of ``accuracy.py`` (six real faces, same folds, pooled median 3-D error over
the x-y extent).

    python bench/smoothing_probe.py [--patches 8,10] [--fixed 1e-8,3e-8,1e-7] [--json OUT]

Fixed smoothnesses chosen on these same faces are an optimistic bound, not a protocol result.
"""

from __future__ import annotations

import argparse
import json
import time

import accuracy  # bench/ on sys.path
import numpy as np

import bezier_batch as bb


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patches", default="8,10")
    parser.add_argument("--fixed", default="1e-8,3e-8,1e-7")
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    faces = accuracy.REAL.frame()
    fold = accuracy.folds_of(faces.shape[1], 5)
    points, _, extent = accuracy.prepared(faces, "canonical")
    rows = []
    for patches in map(int, args.patches.split(",")):
        modes = [("GCV (auto)", "auto"), ("k-fold CV (cv, the default)", "cv")]
        modes += [(f"fixed {v}", float(v)) for v in args.fixed.split(",")]
        for name, smoothness in modes:
            config = bb.FitConfig(param="canonical", patches=patches, smoothness=smoothness)
            started = time.perf_counter()
            prediction = accuracy.ours(faces, config, fold)[0]
            error = np.linalg.norm(prediction - points, axis=-1) / extent[:, None]
            per_face = np.median(error, axis=1).tolist()
            row = {
                "patches": patches,
                "mode": name,
                "error_3d": float(np.median(error)),
                "per_face": dict(zip(accuracy.REAL.ids, per_face, strict=True)),
                "seconds": time.perf_counter() - started,
            }
            rows.append(row)
            faces_text = " ".join(f"{v:.4f}" for v in per_face)
            line = f"{patches}x{patches} {name:24s} {row['error_3d']:.5f}  [{faces_text}]"
            print(line, flush=True)
    if args.json:
        with open(args.json, "w") as out:
            json.dump({"faces": accuracy.REAL.ids, "rows": rows}, out, indent=1)


if __name__ == "__main__":
    main()

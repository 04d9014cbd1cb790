"""Issue 17 item 1: bbox uv, coupled fits with the bending penalty at finer layouts, on the
held-out protocol of ``accuracy.py`` (same folds, same medians), beside the differences penalty.

    python bench/bbox_bending_sweep.py [--sets real,synthetic] [--synthetic 4] [--patches 6,8,10,12]
    python bench/bbox_bending_sweep.py --patches 10 --penalties bending --lambdas 1e-9,1e-8,1e-7
    python bench/bbox_bending_sweep.py --patches 10 --penalties bending --lambdas 1e-8 \
        --coupling 0.03,0.1,0.3,1

``--lambdas`` fixes the smoothness instead of GCV's choice, ``--coupling`` overrides
``systems.BENDING_COUPLING`` / ``systems.COUPLING``: both show what the layout could reach with
its constants chosen on the held-out error itself (an optimistic bound, not a protocol result).
"""

from __future__ import annotations

import argparse
import json
import time

import accuracy  # bench/ on sys.path

import bezier_batch as bb
from bezier_batch import systems


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", default="real")
    parser.add_argument("--synthetic", type=int, default=4)
    parser.add_argument("--patches", default="6,8,10,12")
    parser.add_argument("--penalties", default="differences,bending")
    parser.add_argument("--lambdas", default="auto")
    parser.add_argument("--coupling", default="")
    args = parser.parse_args()
    sets = {}
    if "real" in args.sets:
        sets["astronaut (real)"] = bb.sample_faces()["astronaut"][None]
    if "synthetic" in args.sets:
        sets["synthetic"] = bb.synthetic_faces(args.synthetic, seed=17)
    lambdas = ["auto"] if args.lambdas == "auto" else [float(x) for x in args.lambdas.split(",")]
    couplings = [float(x) for x in args.coupling.split(",")] if args.coupling else [None]
    for name, faces in sets.items():
        fold = accuracy.folds_of(faces.shape[1], 5)
        points, _, extent = accuracy.prepared(faces, "bbox")
        for penalty in args.penalties.split(","):
            for patches in (int(p) for p in args.patches.split(",")):
                for coupling in couplings:
                    if coupling is not None:
                        attr = "BENDING_COUPLING" if penalty == "bending" else "COUPLING"
                        setattr(systems, attr, coupling)
                    for lam in lambdas:
                        config = bb.FitConfig(
                            fit="coupled", smoothness=lam, patches=patches, penalty=penalty
                        )
                        started = time.perf_counter()
                        prediction, calibration = accuracy.ours(faces, config, fold)
                        row = accuracy.summary(prediction, points, extent, calibration)
                        row = {k: round(v, 5) for k, v in row.items()}
                        row.update(
                            faces=name,
                            penalty=penalty,
                            patches=patches,
                            smoothness=lam,
                            coupling=coupling,
                            unknowns=config.layout.count * config.coefficients,
                            seconds=round(time.perf_counter() - started, 1),
                        )
                        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()

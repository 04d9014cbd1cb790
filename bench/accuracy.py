"""Accuracy on the bundled faces: RMSE and k-fold held-out RMSE, normalised by the face's extent.

    python bench/accuracy.py [--folds 5]

Prints a table for the default configuration (smooth blend) and for paper mode (gaussian blend,
no smoothness, ridge 1e-9), with both parameterisations.
"""

from __future__ import annotations

import argparse

import bezier_batch as bb


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folds", type=int, default=5)
    args = parser.parse_args()
    configs = {
        "default (smooth)": bb.FitConfig(),
        "paper mode": bb.FitConfig.paper(),
    }
    print(
        f"{'face':10s} {'configuration':18s} {'param':9s} {'RMSE/extent':>12s} "
        f"{'max/extent':>11s} {f'{args.folds}-fold held-out/extent':>26s}"
    )
    for face_id, face in bb.sample_faces().items():
        for label, base in configs.items():
            for param in ("bbox", "canonical"):
                config = bb.FitConfig.from_dict({**base.to_dict(), "param": param})
                result = bb.fit(face, config)
                held = bb.holdout_rmse(face, config, folds=args.folds)
                extent = result.extent[0]
                print(
                    f"{face_id:10s} {label:18s} {param:9s} {result.rmse[0] / extent:12.4%} "
                    f"{result.max_error[0] / extent:11.4%} {held[0] / extent:26.4%}"
                )


if __name__ == "__main__":
    main()

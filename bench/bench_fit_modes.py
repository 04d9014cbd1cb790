"""Faces per second of ``bb.fit`` in its modes, per backend (one process, warm caches).

    python bench/bench_fit_modes.py [--faces 2000] [--repeats 3] [--backends numpy,warp-cpu]
        [--json OUT.json]

Modes: the old default (canonical uv, no base, patch fit, smoothness 1e-4), the canonical
coupled fit at a fixed smoothness 1e-4, with GCV, with cv at 8 x 8, and the canonical default
(``FitConfig(param="canonical")``: 10 x 10, cv). Each mode is fitted once to warm its caches
(kernels, shared operators), then timed in ``--repeats`` interleaved rounds on the same
synthetic faces; the table gives medians of wall time (faces/s) and of process CPU time, and
each mode's time over that of the fixed-smoothness coupled fit (issue 17: the automatic
smoothing adds at most 2x).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

import bezier_batch as bb

FIXED = "canonical coupled, fixed 1e-4"
MODES = {
    "old default (patch, no base, 1e-4)": dict(
        param="canonical", base="none", fit="patch", smoothness=1e-4
    ),
    FIXED: dict(param="canonical", smoothness=1e-4),
    "canonical coupled, auto (GCV)": dict(param="canonical", smoothness="auto"),
    "canonical coupled, cv, 8x8 (the previous layout)": dict(param="canonical", patches=8),
    "canonical default": dict(param="canonical"),
}


def measure(faces: np.ndarray, configs: dict, backend: str, repeats: int) -> dict:
    """mode -> (median wall s, median process CPU s) of ``bb.fit`` over ``repeats`` rounds
    after one warm-up; each round fits every mode once (interleaved, so that load from other
    processes falls on all modes alike)."""
    for config in configs.values():
        bb.fit(faces, config, backend=backend)
    times = {mode: [] for mode in configs}
    for _ in range(repeats):
        for mode, config in configs.items():
            wall, cpu = time.perf_counter(), time.process_time()
            bb.fit(faces, config, backend=backend)
            times[mode].append((time.perf_counter() - wall, time.process_time() - cpu))
    return {mode: tuple(np.median(np.array(t), axis=0)) for mode, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--backends", default="numpy,warp-cpu")
    parser.add_argument("--json", help="write the rows and the machine to this file")
    args = parser.parse_args()
    faces = bb.synthetic_faces(args.faces, seed=3)
    configs = {mode: bb.FitConfig(**values) for mode, values in MODES.items()}
    rows = []
    print("| backend | mode | faces/s | faces per CPU s | time / fixed-smoothness coupled |")
    print("| --- | --- | --- | --- | --- |")
    for backend in args.backends.split(","):
        measured = measure(faces, configs, backend, args.repeats)
        for mode, (wall, cpu) in measured.items():
            row = {"backend": backend, "mode": mode, "faces_per_s": len(faces) / wall}
            row.update(faces_per_cpu_s=len(faces) / cpu, ratio_to_fixed=wall / measured[FIXED][0])
            rows.append(row)
            print(
                f"| {backend} | {mode} | {row['faces_per_s']:.0f} | {row['faces_per_cpu_s']:.0f} "
                f"| {row['ratio_to_fixed']:.2f} |",
                flush=True,
            )
    if args.json:
        meta = {
            "machine": platform.processor() or platform.machine(),
            "faces": args.faces,
            "repeats": args.repeats,
            "smoothness_default": bb.FitConfig(param="canonical").smoothness,
            "load_average": os.getloadavg(),
        }
        with open(args.json, "w") as out:
            json.dump({"meta": meta, "rows": rows}, out, indent=1)


if __name__ == "__main__":
    main()

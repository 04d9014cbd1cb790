"""Faces per second of ``bb.fit`` in its modes, per backend (one process, warm caches).

    python bench/bench_fit_modes.py [--faces 2000] [--repeats 3] [--backends numpy,warp-cpu]
        [--json OUT.json]

Modes: the old default (canonical uv, no base, patch fit, smoothness 1e-4), the canonical
coupled fit at a fixed smoothness 1e-4, and the canonical default (``FitConfig(param=
"canonical")``). Each mode is fitted once to warm its caches (kernels, shared operators), then
timed ``--repeats`` times on the same synthetic faces; the table gives the median.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

import bezier_batch as bb

MODES = {
    "old default (patch, no base, 1e-4)": dict(
        param="canonical", base="none", fit="patch", smoothness=1e-4
    ),
    "canonical coupled, fixed 1e-4": dict(param="canonical", smoothness=1e-4),
    "canonical coupled, auto (GCV)": dict(param="canonical", smoothness="auto"),
    "canonical default": dict(param="canonical"),
}


def measure(faces: np.ndarray, config: bb.FitConfig, backend: str, repeats: int) -> float:
    """Median faces/s of ``bb.fit`` over ``repeats`` timed runs after one warm-up."""
    bb.fit(faces, config, backend=backend)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        bb.fit(faces, config, backend=backend)
        times.append(time.perf_counter() - start)
    return len(faces) / float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--backends", default="numpy,warp-cpu")
    parser.add_argument("--json", help="write the rows and the machine to this file")
    args = parser.parse_args()
    faces = bb.synthetic_faces(args.faces, seed=3)
    rows = []
    for backend in args.backends.split(","):
        for mode, values in MODES.items():
            config = bb.FitConfig(**values)
            rate = measure(faces, config, backend, args.repeats)
            rows.append({"backend": backend, "mode": mode, "faces_per_s": rate})
            print(f"{backend:10s} {mode:40s} {rate:10.0f} faces/s", flush=True)
    if args.json:
        meta = {
            "machine": platform.processor() or platform.machine(),
            "faces": args.faces,
            "repeats": args.repeats,
            "smoothness_default": bb.FitConfig(param="canonical").smoothness,
        }
        with open(args.json, "w") as out:
            json.dump({"meta": meta, "rows": rows}, out, indent=1)


if __name__ == "__main__":
    main()

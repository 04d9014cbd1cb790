"""Fit + evaluate throughput of OpenCL devices against the NumPy reference, in one run.

    python3 bench/bench_opencl.py --faces 100 --grid 256 --json bench/results/cpu-pocl.json

Each case times ``bb.fit(landmarks, config, backend=...)`` followed by ``result.evaluate(grid,
channels)``: the NumPy reference once, each OpenCL device (``--backends``, default every device
that ``device_names()`` lists) after a warm-up run that builds its programs, best of
``--repeat``. It also times evaluation alone, through the host (``evaluate``) and with the maps
left on the device (``evaluate_device``, comparable with Warp's device-resident timings).
Prints one line per case and optionally writes the results as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import bezier_batch as bb
from bezier_batch.backends.opencl_backend import device_names
from bezier_batch.synth import synthetic_faces


def run(landmarks, config, backend, grid, channels) -> float:
    """Seconds for one fit + evaluate."""
    start = time.perf_counter()
    bb.fit(landmarks, config, backend=backend).evaluate(grid, channels)
    return time.perf_counter() - start


def commit() -> str:
    """The checkout's commit (the reference's speed changes with it), or 'unknown'."""
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def best_of(repeat: int, fn, *args) -> float:
    """Shortest of ``repeat`` timed calls after one warm-up call."""
    fn(*args)
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=100)
    parser.add_argument("--grid", type=int, default=256)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--backends", default="", help="comma-separated opencl:... names")
    parser.add_argument("--params", default="bbox,canonical")
    parser.add_argument("--channels", nargs="+", default=["depth,mask", "all"])
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()

    load = [round(x, 2) for x in os.getloadavg()]  # other work on the machine skews timings
    names = [n for n in args.backends.split(",") if n] or device_names()
    backends = [bb.get_backend(name) for name in names]
    landmarks = synthetic_faces(args.faces, seed=0)
    grid = bb.GridSpec(args.grid)
    cases = []
    for param in args.params.split(","):
        config = bb.FitConfig(param=param)
        for text in args.channels:
            channels = bb.parse_channels(text)
            numpy_s = run(landmarks, config, "numpy", grid, channels)
            for backend in backends:
                run(landmarks, config, backend, grid, channels)  # builds the programs
                best = min(
                    run(landmarks, config, backend, grid, channels) for _ in range(args.repeat)
                )
                fitted = bb.fit(landmarks, config, backend=backend)
                host = best_of(args.repeat, backend.evaluate, fitted.nets, grid, channels)
                device = best_of(args.repeat, backend.evaluate_device, fitted.nets, grid, channels)
                case = {
                    "param": param,
                    "channels": list(channels),
                    "backend": backend.name,
                    "device": backend.device.name.strip(),
                    "fp64": backend.fp64,
                    "numpy_s": round(numpy_s, 4),
                    "opencl_s": round(best, 4),
                    "speedup": round(numpy_s / best, 1),
                    "evaluate_host_s": round(host, 4),
                    "evaluate_device_s": round(device, 4),
                }
                cases.append(case)
                print(
                    f"{param:9s} {','.join(channels):27s} {backend.name:22s} numpy {numpy_s:7.3f}s"
                    f"  opencl {best:6.3f}s  x{case['speedup']}  (evaluate: host {host:.3f}s,"
                    f" device {device:.3f}s)"
                )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        result = {
            "what": f"bb.fit + FitResult.evaluate of {args.faces} synthetic faces at "
            f"{args.grid}^2, default FitConfig per param; OpenCL best of {args.repeat} after a "
            "warm-up, NumPy reference once, same process",
            "commit": commit(),
            "host": {
                "machine": platform.machine(),
                "cpus": os.cpu_count(),
                "python": platform.python_version(),
                "load_average_at_start": load,
            },
            "cases": cases,
        }
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()

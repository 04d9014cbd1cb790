"""How soon the Ray engine's first rows come on a large input: the run is stopped at its first
ok face (the naming of a large input, serial before issue 16's changes, shows here).

    python bench/bench_ray_first.py [--faces 300000] [--grid 128] [--outputs exr]
        [--shard-faces N] [--actors 2] [--repeats 2] [--input PATH] [--json FILE]

One ``.npy`` of ``--faces`` synthetic faces as ``ray_engine.FileInputs``, numpy backend, into a
fresh folder each time; a local Ray instance started first (``ray.init`` not counted). Reports,
from the call: ``first_rows_s`` (the driver has the first ok face's row) and
``first_block_s`` (the first block an actor finished, its own clock); medians of
``--repeats``. Uses only ``ray_engine.run``'s arguments, so it measures the engine before and
after alike.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import ray
from bench_ray import output_options

from bezier_batch.dispatch import RunInterrupted
from bezier_batch.engines import ray_engine
from bezier_batch.synth import write_synthetic


def first_rows(path: Path, options, args, out: Path) -> dict:
    started, first = time.perf_counter(), []

    def progress(summary) -> None:
        if summary.ok and not first:
            first.append(time.perf_counter() - started)
            raise KeyboardInterrupt  # the engine stops the run cleanly

    try:
        ray_engine.run(
            ray_engine.FileInputs([path]),
            out,
            options=options,
            chunk=args.chunk,
            actors=args.actors,
            progress=progress,
        )
    except RunInterrupted as stopped:
        summary = stopped.summary
    else:
        raise AssertionError("the run was not stopped at its first rows")
    return {"first_rows_s": first[0], "first_block_s": summary.startup["first_block_s"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=300_000)
    parser.add_argument("--grid", type=int, default=128)
    parser.add_argument("--outputs", default="exr")
    parser.add_argument("--shard-faces", type=int)
    parser.add_argument("--chunk", type=int, default=256)
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--input", type=Path, help="an .npy of --faces faces (made if absent)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    options = output_options(args)
    with tempfile.TemporaryDirectory(prefix="bench-ray-first-") as root:
        path = args.input or Path(root) / "faces.npy"
        if not path.exists():
            write_synthetic(path, args.faces, seed=0)
        ray.init(include_dashboard=False, log_to_driver=False, logging_level="ERROR")
        runs = [
            first_rows(path, options, args, Path(root) / f"out{k}") for k in range(args.repeats)
        ]
        ray.shutdown()
    median = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
    namer = "streamed (_Namer)" if hasattr(ray_engine, "_Namer") else "before the Dataset"
    print(
        f"{args.faces} faces, outputs {args.outputs}, naming {namer}: first rows after "
        f"{median['first_rows_s']:.2f} s, first block finished {median['first_block_s']:.2f} s "
        f"after the call (median of {args.repeats})"
    )
    if args.json:
        document = {
            "machine": f"{os.cpu_count()} cores, {platform.machine()}",
            "naming": namer,
            "faces": args.faces,
            "grid": args.grid,
            "outputs": args.outputs,
            "shard_faces": args.shard_faces,
            "chunk": args.chunk,
            "actors": args.actors,
            "ray_version": ray.__version__,
            "median": median,
            "runs": runs,
        }
        args.json.write_text(json.dumps(document, indent=1) + "\n")


if __name__ == "__main__":
    main()

"""The Ray engine beside the local engine: the same faces, outputs and machine, in one run.

    python bench/bench_ray.py [--faces 3000] [--grid 128] [--backend numpy] [--outputs exr]
        [--shard-faces N] [--actors N] [--writers N] [--local-writers N] [--pool auto]
        [--address ADDR] [--repeats 1] [--json bench/results/NAME.json]

Both engines read the same .npy of synthetic faces and write the same files (depth + mask EXR,
texture layout, half, zip, by default; ``--outputs zarr`` the store, ``--shard-faces`` a shard,
one Ray block each) into fresh folders: ``dispatch.run`` (one worker,
``--local-writers`` writers, default the CPU count) and ``engines.ray_engine.run`` (``--actors``
actors, default one per GPU for warp-cuda, else one per CPU, ``--writers`` each). Rates as in
``bench_dispatch``: **steady** (faces finished per second between 10% and 90% done) and
**total** (the whole call: for Ray, its actors' start-up and the Dataset's planning included,
``ray.init`` not: a cluster is up before a run). Also reported: ``ray.init`` (a local instance
started by the benchmark, or joining ``--address``), and the **actor start-up**: the time from
the call to the first block's rows, less one block at the steady rate. ``--repeats R`` runs
both R times in alternating order and keeps medians. Prints a table; writes JSON with
``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import ray

from bezier_batch import dispatch
from bezier_batch.config import GridSpec
from bezier_batch.engines import ray_engine
from bezier_batch.io.outputs import OutputOptions
from bezier_batch.synth import write_synthetic

sys.path.insert(0, str(Path(__file__).parent))
from bench_dispatch import Marks, settle  # noqa: E402


def measure(engine: str, path: Path, options, args, directory: Path) -> dict:
    """Rates of one engine on the faces of ``path``, and for Ray its first block's latency."""
    marks = Marks(args.faces)
    started = time.perf_counter()
    first = []

    def progress(summary) -> None:
        if summary.ok and not first:
            first.append(time.perf_counter() - started)
        marks.add(summary.ok)

    common = dict(
        options=options, backend=args.backend, chunk=args.chunk, pool=args.pool, progress=progress
    )
    faces = dispatch.faces_from_files([path])
    if engine == "local":
        summary = dispatch.run(faces, directory, writers=args.local_writers, **common)
    else:
        summary = ray_engine.run(
            faces, directory, writers=args.writers, actors=args.actors, **common
        )
    assert summary.ok == args.faces, (summary.ok, summary.failed)
    rates = marks.rates()
    per_block = dispatch.faces_per_chunk(options, args.chunk, dispatch.DEFAULT_MEMORY_BUDGET, 1)
    rates["first_rows_s"] = first[0]
    rates["startup_s"] = max(0.0, first[0] - per_block / rates["steady"])
    rates["backends"], rates["writers"] = summary.backends, summary.writers
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=3000)
    parser.add_argument("--grid", type=int, default=128)
    parser.add_argument("--backend", default="numpy")
    parser.add_argument("--outputs", default="exr")
    parser.add_argument("--shard-faces", type=int)
    parser.add_argument("--chunk", type=int, default=256)
    parser.add_argument("--actors", type=int)
    parser.add_argument("--writers", type=int)
    parser.add_argument("--local-writers", type=int, default=os.cpu_count())
    parser.add_argument("--pool", default="auto")
    parser.add_argument("--address")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    options = OutputOptions(
        outputs=tuple(args.outputs.split(",")),
        grid=GridSpec(args.grid),
        shard_faces=args.shard_faces,
    )
    root = Path(tempfile.mkdtemp(prefix="bench-ray-"))
    path = root / "faces.npy"
    write_synthetic(path, args.faces, seed=0)
    started = time.perf_counter()
    ray.init(
        address=args.address or "local",
        include_dashboard=False,
        log_to_driver=False,
        logging_level="ERROR",
    )
    ray_init = time.perf_counter() - started
    runs: dict[str, list[dict]] = {"local": [], "ray": []}
    for repeat in range(args.repeats):
        for engine in ("local", "ray") if repeat % 2 == 0 else ("ray", "local"):
            runs[engine].append(measure(engine, path, options, args, root / engine))
            settle(root / engine)
    ray.shutdown()
    settle(root)
    keys = ("steady", "total", "first_rows_s", "startup_s")
    med = {e: {k: statistics.median(r[k] for r in rs) for k in keys} for e, rs in runs.items()}
    ratio = {k: med["ray"][k] / med["local"][k] for k in ("steady", "total")}
    print(
        f"{args.faces} faces at {args.grid}^2, outputs {args.outputs}, backend {args.backend}, "
        f"{os.cpu_count()} cores, median of {args.repeats}; ray.init {ray_init:.1f} s"
    )
    print(f"{'engine':6s} | {'steady':>8s} {'total':>8s} faces/s | first rows | start-up | run on")
    for engine, rates in med.items():
        last = runs[engine][-1]
        print(
            f"{engine:6s} | {rates['steady']:8.1f} {rates['total']:8.1f}         | "
            f"{rates['first_rows_s']:8.2f} s | {rates['startup_s']:6.2f} s | "
            f"{', '.join(last['backends'])}, {last['writers']} writers"
        )
    print(f"ray / local: steady {ratio['steady']:.2f}, total {ratio['total']:.2f}")
    if args.json:
        document = {
            "machine": f"{os.cpu_count()} cores, {platform.machine()}",
            "faces": args.faces,
            "grid": args.grid,
            "outputs": args.outputs,
            "backend": args.backend,
            "repeats": args.repeats,
            "ray_version": ray.__version__,
            "ray_init_s": ray_init,
            "rates": "faces_per_s: steady (10% to 90% of the faces finished); total: whole call",
            "median": med,
            "ray_over_local": ratio,
            "runs": runs,
        }
        args.json.write_text(json.dumps(document, indent=1) + "\n")


if __name__ == "__main__":
    main()

"""The Ray engine beside the local engine: the same faces, outputs and machine, in one run.

    python bench/bench_ray.py [--faces 3000] [--grid 128] [--backend numpy] [--outputs exr]
        [--shard-faces N] [--actors N] [--writers N] [--local-writers N] [--pool auto]
        [--address ADDR] [--inline] [--repeats 1] [--json bench/results/NAME.json]

Both engines read the same .npy of synthetic faces and write the same files (depth + mask EXR,
texture layout, half, zip, by default; ``--outputs zarr`` the store, ``--shard-faces`` a shard,
one Ray block each) into fresh folders: ``dispatch.run`` (one worker,
``--local-writers`` writers, default the CPU count) and ``engines.ray_engine.run`` (``--actors``
actors, default one per GPU for warp-cuda, else one per CPU, ``--writers`` each). Rates as in
``bench_dispatch``: **steady** (faces finished per second between 10% and 90% done) and
**total** (the whole call: for Ray, its actors' start-up and the Dataset's planning included,
``ray.init`` not: a cluster is up before a run). The Ray engine reads the file in its actors
(``ray_engine.FileInputs``: the driver reads the ids only); ``--inline`` gives it the local
engine's Faces instead (the landmarks read by the driver and sent to the actors, as before
the streamed inputs). Also reported: ``ray.init`` (a local instance started by the benchmark,
or joining ``--address``); the **actor start-up**: ``first_block_s``, from the call to the
first block an actor finished (its own clock), ``actor_born_s``, from the call to each
actor's ``__init__`` (Ray starting its worker process), ``actor_init_s``, how long each
``__init__`` took (its backend and writers), and ``startup_s``, the first rows less one
block at the steady rate; and the **namer** alone: how fast it names the faces and makes the
blocks (no Ray; in a run a Ray Data read task, overlapped with the fitting),
``driver_faces_per_s``; ``bench_ray_driver.py`` measures it, and the store's commit, at
scale. ``--repeats R`` runs both R times in alternating order and keeps medians. Prints a
table; writes JSON with ``--json``.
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


def output_options(args) -> OutputOptions:
    """The OutputOptions of the Ray benchmarks' --outputs, --grid and --shard-faces."""
    return OutputOptions(
        outputs=tuple(args.outputs.split(",")),
        grid=GridSpec(args.grid),
        shard_faces=args.shard_faces,
    )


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
    if engine == "local":
        faces = dispatch.faces_from_files([path])
        summary = dispatch.run(faces, directory, writers=args.local_writers, **common)
    else:
        faces = dispatch.faces_from_files([path]) if args.inline else ray_engine.FileInputs([path])
        summary = ray_engine.run(
            faces, directory, writers=args.writers, actors=args.actors, **common
        )
    assert summary.ok == args.faces, (summary.ok, summary.failed)
    rates = marks.rates()
    per_block = dispatch.faces_per_chunk(options, args.chunk, dispatch.DEFAULT_MEMORY_BUDGET, 1)
    rates["first_rows_s"] = first[0]
    rates["startup_s"] = max(0.0, first[0] - per_block / rates["steady"])
    rates["backends"], rates["writers"] = summary.backends, summary.writers
    if engine == "ray":
        rates["first_block_s"] = summary.startup["first_block_s"]
        rates["actor_init_s"] = summary.startup["actor_init_s"]
        rates["actor_born_s"] = summary.startup["actor_born_s"]
    return rates


def driver_rate(path: Path, options, args) -> float:
    """Faces a second that the Ray engine's namer names and packs into blocks (no Ray; in a
    run it is a Ray Data read task, its blocks fitted as they come)."""
    faces = dispatch.faces_from_files([path]) if args.inline else ray_engine.FileInputs([path])
    per_block = dispatch.faces_per_chunk(options, args.chunk, dispatch.DEFAULT_MEMORY_BUDGET, 1)
    store = None
    if "zarr" in options.outputs:
        from bezier_batch.config import FitConfig
        from bezier_batch.io.store import StoreWriter
        from bezier_batch.params import outline_indices

        store_options = options.store_options(len(outline_indices()))
        folder = Path(tempfile.mkdtemp(prefix="driver-", dir=path.parent))
        store = StoreWriter(folder / "faces.zarr", FitConfig(), store_options, True)
    started = time.perf_counter()
    blocks = list(ray_engine._Namer(options, {}, per_block, store).blocks(faces))
    seconds = time.perf_counter() - started
    named = sum(len(t) for b in blocks for t in ray_engine._unpacked(b)) - 1  # the marker
    assert named == args.faces, named
    return args.faces / seconds


def store_commit_rate(path: Path, options, args) -> float:
    """Faces a second that the driver can take into the store: per shard, the arrays grown
    (their metadata rewritten when they need room: in steps, see ``StoreWriter.grow``) and the
    shard's record appended (the actors write the shard's files, in parallel), for 200 shards
    of ``--shard-faces``."""
    from bezier_batch.config import FitConfig
    from bezier_batch.io.store import StoreWriter
    from bezier_batch.params import outline_indices

    store_options = options.store_options(len(outline_indices()))
    folder = Path(tempfile.mkdtemp(prefix="commit-", dir=path.parent))
    store = StoreWriter(folder / "faces.zarr", FitConfig(), store_options, True)
    shards, faces = 200, store.faces
    ids = [str(k) for k in range(faces)]
    started = time.perf_counter()
    for shard in range(shards):
        store.grow(shard, faces)
        store.commit({"shard": shard, "first": shard * faces, "count": faces, "ids": ids})
    return shards * faces / (time.perf_counter() - started)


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
    parser.add_argument("--inline", action="store_true", help="Faces from the driver")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    options = output_options(args)
    if "zarr" in options.outputs and args.shard_faces is None:
        parser.error("--outputs zarr: give --shard-faces (a Ray block is a shard)")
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
    driver = statistics.median(driver_rate(path, options, args) for _ in range(3))
    commit = store_commit_rate(path, options, args) if "zarr" in options.outputs else None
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
    first = statistics.median(r["first_block_s"] for r in runs["ray"])
    inits = [s for r in runs["ray"] for s in r["actor_init_s"]]
    born = statistics.median(min(r["actor_born_s"]) for r in runs["ray"])
    print(
        f"ray actors: the first began __init__ {born:.2f} s after the call; __init__ took "
        f"{min(inits):.2f} to {max(inits):.2f} s ({len(inits)} actors over {args.repeats} runs); "
        f"the first block finished {first:.2f} s after the call"
    )
    inputs = "Faces from the driver (--inline)" if args.inline else "FileInputs"
    print(f"namer alone ({inputs}): {driver:.0f} faces/s named and packed into blocks")
    if commit is not None:
        print(
            f"store at the driver (grow + record, a shard of {args.shard_faces}): "
            f"{commit:.0f} faces/s"
        )
    if args.json:
        document = {
            "machine": f"{os.cpu_count()} cores, {platform.machine()}",
            "faces": args.faces,
            "chunk": args.chunk,
            "shard_faces": args.shard_faces,
            "grid": args.grid,
            "outputs": args.outputs,
            "backend": args.backend,
            "repeats": args.repeats,
            "ray_version": ray.__version__,
            "ray_init_s": ray_init,
            "ray_inputs": "inline" if args.inline else "FileInputs",
            "driver_faces_per_s": driver,
            "store_commit_faces_per_s": commit,
            "ray_first_block_s": first,
            "ray_actor_init_s": inits,
            "ray_first_actor_born_s": born,
            "rates": "faces_per_s: steady (10% to 90% of the faces finished); total: whole call",
            "median": med,
            "ray_over_local": ratio,
            "runs": runs,
        }
        args.json.write_text(json.dumps(document, indent=1) + "\n")


if __name__ == "__main__":
    main()

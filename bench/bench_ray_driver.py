"""The Ray engine's serial parts at its driver, alone (no Ray): naming the faces, and the store's
commit of each shard, for the code at hand (it measures the engine before and after issue 16's
driver changes alike).

    python bench/bench_ray_driver.py [--faces 200000] [--chunk 256] [--shard-faces 256]
        [--shards 1000] [--repeats 3] [--json bench/results/NAME.json]

**naming**: one ``.npy`` of ``--faces`` synthetic faces as ``ray_engine.FileInputs`` (the
driver reads its ids only), named and packed into blocks (Arrow tables) as the engine does it:
``_Driver.read`` then ``_table`` (before: every block built before the first is fitted), or
``_Namer.blocks`` (after: each block yielded as it is named, in a Ray Data read task). Reports
faces a second over the whole input, ``naming_faces_per_s``, and the seconds until the first
block is ready to fit, ``first_block_s`` (before: the whole pass). With ``--outputs zarr`` the
blocks are shards (``--shard-faces``), otherwise of ``--chunk`` faces.

**commit**: ``--shards`` shards of ``--shard-faces`` faces taken into a fresh store as the
driver does (``StoreWriter.grow`` then ``commit``, the shard's record with its ids and
fingerprints), ``commit_faces_per_s``; also the two apart: ``grow_faces_per_s`` (the arrays'
metadata rewritten) and ``record_faces_per_s`` (``shards.jsonl`` appended). Medians of
``--repeats``.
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
from types import SimpleNamespace

from bench_ray import output_options

from bezier_batch import dispatch
from bezier_batch.config import FitConfig
from bezier_batch.engines import ray_engine
from bezier_batch.io.store import StoreWriter
from bezier_batch.params import outline_indices
from bezier_batch.synth import write_synthetic


def store_of(folder: Path, options) -> StoreWriter:
    store_options = options.store_options(len(outline_indices()))
    path = Path(tempfile.mkdtemp(prefix="store-", dir=folder)) / "faces.zarr"
    return StoreWriter(path, FitConfig(), store_options, True)


def naming(path: Path, options, args, folder: Path) -> tuple[float, float]:
    """(faces a second over the whole input, seconds until the first block is ready)."""
    faces = ray_engine.FileInputs([path])
    per_block = dispatch.faces_per_chunk(options, args.chunk, dispatch.DEFAULT_MEMORY_BUDGET, 1)
    store = store_of(folder, options) if "zarr" in options.outputs else None
    summary = dispatch.Summary(folder)
    started = time.perf_counter()
    first, named = None, 0
    if hasattr(ray_engine, "_Namer"):  # after: blocks as they are named
        for packed in ray_engine._Namer(options, {}, per_block, store).blocks(faces):
            first = first or time.perf_counter() - started
            for table in ray_engine._unpacked(packed):  # the marker row has no id
                named += len(table) - table.column("id").null_count
    else:  # before: every block named, then the tables made
        driver = ray_engine._Driver(options, summary, store, time.time())
        blocks = driver.read(faces, SimpleNamespace(add=lambda row: None), {}, per_block)
        tables = [ray_engine._table(block) for block in blocks]
        first = time.perf_counter() - started
        named = sum(len(t) for t in tables)
    seconds = time.perf_counter() - started
    assert named == args.faces, (named, args.faces)
    return args.faces / seconds, first


def commit(options, args, folder: Path) -> dict[str, float]:
    """The driver's store commit: grow + record, each shard; and each part alone."""
    faces = args.shard_faces
    ids = [f"faces#{k}" for k in range(faces)]
    prints = ["0123456789abcdef" * 2] * faces  # a fingerprint's length (32 hex digits)
    total = args.shards * faces
    out = {}
    for name, grow, record in (("commit", True, True), ("grow", True, False), ("record", 0, 1)):
        store = store_of(folder, options)
        started = time.perf_counter()
        for shard in range(args.shards):
            if grow:
                store.grow(shard, faces)
            if record:
                store.commit(
                    {"shard": shard, "first": shard * faces, "count": faces, "ids": ids}
                    | {"fingerprints": prints, "bytes": 1, "failed": {}}
                )
        out[f"{name}_faces_per_s"] = total / (time.perf_counter() - started)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=200_000)
    parser.add_argument("--chunk", type=int, default=256)
    parser.add_argument("--outputs", default="zarr")
    parser.add_argument("--grid", type=int, default=128)
    parser.add_argument("--shard-faces", type=int, default=256)
    parser.add_argument("--shards", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    options = output_options(args)
    with tempfile.TemporaryDirectory(prefix="bench-ray-driver-") as root:
        folder = Path(root)
        path = folder / "faces.npy"
        write_synthetic(path, args.faces, seed=0)
        names = [naming(path, options, args, folder) for _ in range(args.repeats)]
        commits = [commit(options, args, folder) for _ in range(args.repeats)]
    result = {
        "naming_faces_per_s": statistics.median(rate for rate, _ in names),
        "first_block_s": statistics.median(first for _, first in names),
        **{k: statistics.median(c[k] for c in commits) for k in commits[0]},
    }
    code = "after (_Namer.blocks)" if hasattr(ray_engine, "_Namer") else "before (_Driver.read)"
    print(f"{args.faces} faces, outputs {args.outputs}, blocks of {args.shard_faces}; {code}")
    print(
        f"naming {result['naming_faces_per_s']:.0f} faces/s, the first block ready after "
        f"{result['first_block_s']:.3f} s"
    )
    print(
        f"store commit {result['commit_faces_per_s']:.0f} faces/s ({args.shards} shards of "
        f"{args.shard_faces}): grow alone {result['grow_faces_per_s']:.0f}, record alone "
        f"{result['record_faces_per_s']:.0f}"
    )
    if args.json:
        document = {
            "machine": f"{os.cpu_count()} cores, {platform.machine()}",
            "code": code,
            "faces": args.faces,
            "outputs": args.outputs,
            "chunk": args.chunk,
            "shard_faces": args.shard_faces,
            "shards": args.shards,
            "repeats": args.repeats,
            "median": result,
            "naming": names,
            "commits": commits,
        }
        args.json.write_text(json.dumps(document, indent=1) + "\n")


if __name__ == "__main__":
    main()

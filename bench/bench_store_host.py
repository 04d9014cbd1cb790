"""The host's work a face on the nets-only store path, stage by stage, on one thread.

    python bench/bench_store_host.py [--faces 20000] [--chunk 256] [--repeats 3] [--json PATH]

The stages of ``bezier-batch fit faces.npy --outputs zarr --channels none`` run one after the
other on one thread (the pipeline runs them on its reader, worker, encode and writer threads),
on a backend that computes nothing (``bench_store.HostOnly``: what a GPU leaves to the host),
each timed in CPU seconds of the process (``time.process_time``: the fingerprint pool's threads
count too) and given in microseconds a face; the least of ``--repeats`` runs. Runs the
package found first on PYTHONPATH (an earlier checkout too: before/after on one machine).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_store import HostOnly

from bezier_batch import FitConfig, dispatch
from bezier_batch.api import fit_checked
from bezier_batch.io import manifest
from bezier_batch.io import store as store_io
from bezier_batch.io.outputs import OutputOptions
from bezier_batch.io.report import write_report
from bezier_batch.params import outline_indices
from bezier_batch.synth import write_synthetic


def stages(source: Path, out: Path, faces: int, chunk: int) -> dict[str, float]:
    """CPU microseconds a face of each stage, for the faces of the .npy ``source``."""
    options = OutputOptions(outputs=("zarr",), channels="none")
    config, engine = FitConfig(), HostOnly()
    writer = store_io.StoreWriter(
        out / store_io.STORE_NAME,
        config,
        options.store_options(len(outline_indices())),
        overwrite=True,
    )
    shard = writer.shard()
    evolve = getattr(dispatch, "evolve", dataclasses.replace)  # (before it: the earlier code)
    stems = None if hasattr(dispatch, "evolve") else dispatch.FileStems(options, {})
    seconds: dict[str, float] = {}
    clock = time.process_time()

    def tick(name: str) -> None:
        nonlocal clock
        now = time.process_time()
        seconds[name] = seconds.get(name, 0.0) + now - clock
        clock = now

    read = list(dispatch.faces_from_files([source]))
    tick("read the .npy, fingerprints")
    seen: dict[str, str] = {}
    named = [dispatch.name_face(face, seen, stems) for face in read]
    tick("name faces")
    lines: list[str] = []
    for start in range(0, len(named), chunk):
        part = [evolve(f, index=start + k) for k, f in enumerate(named[start : start + chunk])]
        tick("admit (store index)")
        batch, _ = dispatch.check_chunk(part, config.param)
        tick("check faces")
        result = fit_checked(
            np.array([f.landmarks for f in batch]), [f.id for f in batch], config, engine
        )
        tick("fit_checked (host work)")
        values, metrics = dispatch.store_values(result, batch, {}, options)
        tick("store values, metrics")
        at = np.arange(len(batch))
        shard.fill(writer, at, np.array([f.index for f in batch]) % writer.faces, values)
        tick("shard buffers")
        lines += store_io.ok_lines([f.id for f in batch], at, metrics)
        tick("manifest rows")
    with manifest.Manifest(out) as rows:
        for start in range(0, len(lines), chunk):
            rows.add_lines(lines[start : start + chunk])
    tick("manifest write")
    writer.write_files(0, len(lines), shard.buffers, shard.chunks)
    tick("shard encode, write")
    (out / "config.json").write_text("{}")
    write_report(out)
    tick("report.html")
    return {name: value / faces * 1e6 for name, value in seconds.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=20000)
    parser.add_argument("--chunk", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench_store_host_"))
    try:
        source = root / "faces.npy"
        write_synthetic(source, args.faces, seed=2)
        runs = []
        for _ in range(args.repeats):
            shutil.rmtree(root / "out", ignore_errors=True)
            (root / "out").mkdir()
            runs.append(stages(source, root / "out", args.faces, args.chunk))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    best = {name: min(run[name] for run in runs) for name in runs[0]}
    print(f"{args.faces} faces, chunks of {args.chunk}, least of {args.repeats}: CPU us a face")
    for name, value in best.items():
        print(f"  {name:30s} {value:7.1f}")
    print(f"  {'total':30s} {sum(best.values()):7.1f}")
    if args.json:
        machine = f"{platform.node()} ({os.cpu_count()} cores, {platform.machine()})"
        args.json.write_text(
            json.dumps(
                {
                    "machine": machine,
                    "args": vars(args) | {"json": str(args.json)},
                    "us_per_face": best,
                    "total": sum(best.values()),
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()

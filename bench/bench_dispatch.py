"""End-to-end dispatcher throughput to EXR on disk, beside the encode-only ceiling.

    python bench/bench_dispatch.py [--faces 2000] [--backend auto] [--devices LIST]
        [--codecs zip,none,htj2k] [--dtypes half,float] [--grids 256,512] [--writers N]
        [--kernel-only] [--json bench/results/NAME.json]

For each codec x dtype x grid it measures, in the same run and with the same thread count,
files and channels (depth + mask, texture layout):

- ceiling: the writer threads encoding N EXR files of maps already in memory (no fitting);
- end to end: ``bezier_batch.dispatch.run`` on N synthetic faces: read, fit, evaluate, encode,
  manifest.

``--kernel-only`` adds the pipeline without files (fit + evaluate + queues; the writer drops the
maps), the figure to compare across device counts, twice when the backend has
``evaluate_async``: as the dispatcher runs it (chunk i's copy to the host overlaps chunk i + 1's
compute) and with synchronous copies (``SyncCopies``, the path of backends without it). Prints
a table; writes JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import bezier_batch as bb
from bezier_batch import dispatch
from bezier_batch.io import exr
from bezier_batch.io.outputs import OutputOptions
from bezier_batch.synth import synthetic_faces


class SyncCopies:
    """A backend with the Protocol's methods only: the dispatcher then evaluates each chunk
    synchronously into a fresh host array, without overlap."""

    def __init__(self, engine):
        self.engine, self.name = engine, engine.name

    def fit(self, *args):
        return self.engine.fit(*args)

    def evaluate(self, *args):
        return self.engine.evaluate(*args)

    def evaluate_points(self, *args):
        return self.engine.evaluate_points(*args)


def encode_ceiling(maps: dict, count: int, options: OutputOptions, writers: int, directory: Path):
    """Faces/s of writing ``count`` EXR files of the given (H, W) maps with ``writers`` threads."""
    attributes = {"face_id": "x", "config": bb.FitConfig().to_dict(), "metrics": {"rmse": 0.0}}

    def one(index: int) -> None:
        exr.write(
            directory / f"face_{index}.exr",
            maps,
            layout=options.layout,
            dtype=options.dtype,
            compression=options.compression,
            attributes=attributes,
        )

    directory.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    with ThreadPoolExecutor(writers) as pool:
        list(pool.map(one, range(count)))
    return count / (time.perf_counter() - started)


def end_to_end(faces, options, args, directory: Path, writer=None, backend=None) -> float:
    kwargs = {"writer": writer} if writer is not None else {}
    summary = dispatch.run(
        dispatch.faces_from_array(faces),
        directory,
        options=options,
        backend=backend or args.backend,
        devices=None if backend else args.devices,
        writers=args.writers,
        progress=False,
        overwrite=True,
        **kwargs,
    )
    assert summary.ok == len(faces), (summary.ok, summary.failed)
    return len(faces) / summary.seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=2000)
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--devices")
    parser.add_argument("--codecs", default="zip,none,htj2k")
    parser.add_argument("--dtypes", default="half,float")
    parser.add_argument("--grids", default="256,512")
    parser.add_argument("--writers", type=int, default=os.cpu_count())
    parser.add_argument("--kernel-only", action="store_true")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    faces = synthetic_faces(args.faces, seed=11)
    engine = bb.get_backend(args.backend)
    workers = dispatch.worker_backends(engine.name, args.devices)
    # Warm-up: compile kernels and fill caches outside the timed runs.
    bb.fit(faces[:4], backend=engine).evaluate(64, "depth,mask")
    root = Path(tempfile.mkdtemp(prefix="bench-dispatch-"))
    results = []
    try:
        for size in (int(g) for g in args.grids.split(",")):
            grid = bb.GridSpec(size)
            sample = bb.fit(faces[:1], backend=engine).evaluate(grid, "depth,mask")
            maps = {name: values[0] for name, values in sample.items()}
            if args.kernel_only:
                options = OutputOptions(outputs=("exr",), grid=grid)
                drop = lambda *a: []  # noqa: E731
                rate = end_to_end(faces, options, args, root / "k", writer=drop)
                results.append({"grid": size, "mode": "kernel-only", "faces_per_s": rate})
                print(f"{size:5d}² kernel-only {rate:9.1f} faces/s", flush=True)
                if hasattr(engine, "evaluate_async") and not args.devices:
                    sync = SyncCopies(engine)
                    rate = end_to_end(faces, options, args, root / "s", writer=drop, backend=sync)
                    results.append({"grid": size, "mode": "kernel-sync", "faces_per_s": rate})
                    print(f"{size:5d}² kernel-sync {rate:9.1f} faces/s", flush=True)
            for codec in args.codecs.split(","):
                for dtype in args.dtypes.split(","):
                    options = OutputOptions(
                        outputs=("exr",), grid=grid, dtype=dtype, compression=codec
                    )
                    ceiling = encode_ceiling(maps, args.faces, options, args.writers, root / "c")
                    shutil.rmtree(root / "c", ignore_errors=True)
                    rate = end_to_end(faces, options, args, root / "e")
                    shutil.rmtree(root / "e", ignore_errors=True)
                    results.append(
                        {
                            "grid": size,
                            "mode": "end-to-end",
                            "codec": codec,
                            "dtype": dtype,
                            "faces_per_s": rate,
                            "encode_ceiling_faces_per_s": ceiling,
                            "fraction_of_ceiling": rate / ceiling,
                        }
                    )
                    print(
                        f"{size:5d}² {codec:6s} {dtype:5s}  end to end {rate:9.1f} faces/s  "
                        f"ceiling {ceiling:9.1f}  ratio {rate / ceiling:6.1%}",
                        flush=True,
                    )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    report = {
        "machine": f"{platform.node()} ({os.cpu_count()} cores, {platform.machine()})",
        "backend": engine.name,
        "workers": workers,
        "writers": args.writers,
        "faces": args.faces,
        "results": results,
    }
    print(
        f"\nbackend {engine.name}, workers {workers}, {args.writers} writer threads, "
        f"{args.faces} faces"
    )
    print(
        f"{'grid':>6s} {'mode':12s} {'codec':6s} {'dtype':5s} {'faces/s':>10s} "
        f"{'ceiling':>10s} {'ratio':>7s}"
    )
    for row in results:
        ceiling = row.get("encode_ceiling_faces_per_s")
        ceiling_text = f"{ceiling:10.1f}" if ceiling else f"{'-':>10s}"
        ratio_text = f"{row['fraction_of_ceiling']:7.1%}" if ceiling else f"{'-':>7s}"
        print(
            f"{row['grid']:6d} {row['mode']:12s} {row.get('codec', '-'):6s} "
            f"{row.get('dtype', '-'):5s} {row['faces_per_s']:10.1f} {ceiling_text} {ratio_text}"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

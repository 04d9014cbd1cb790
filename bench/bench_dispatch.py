"""End-to-end dispatcher throughput to EXR on disk, beside the encode-only ceiling.

    python bench/bench_dispatch.py [--faces 4000] [--backend auto] [--devices LIST]
        [--codecs zip,none,htj2k] [--dtypes half,float] [--grids 256,512] [--writers N]
        [--pools process,thread] [--repeats 1] [--kernel-only] [--json bench/results/NAME.json]

For each pool x codec x dtype x grid it measures, in the same run and with the same writer
pool (processes or threads, as many), files and channels (depth + mask, texture layout):

- ceiling: the writer pool encoding N EXR files of maps already in memory (no fitting): the
  dispatcher's write jobs of one sample map;
- end to end: ``bezier_batch.dispatch.run`` on N synthetic faces: read, fit, evaluate, encode,
  manifest.

Each is timed two ways. **steady**: faces finished per second between the moments 10% and 90%
of the N faces were finished (what a dataset of millions of faces sees: no start-up, no
draining); **total**: N over the whole call, the pool's start (and for end to end the
backend's, the buffers' and the first chunk's latency) included, which a short run inflates.
The ratio (the target: end to end >= 80% of the ceiling) compares the steady rates; the total
rates are printed beside them. Each measurement starts on a settled disk (the previous one's
files deleted, ``os.sync``). ``--repeats R`` runs ceiling and end to end R times, in alternating
order, and keeps the median of each (machines are shared and noisy).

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
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

import bezier_batch as bb
from bezier_batch import dispatch, writers
from bezier_batch.io.outputs import OutputOptions, write_face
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


def drop(directory, face, options) -> list[str]:
    """The writer of the pipeline without files: drops the maps."""
    return []


class Marks:
    """When faces finished: ``add(done)`` records the count of faces finished so far."""

    def __init__(self, faces: int):
        self.faces, self.started = faces, time.perf_counter()
        self.times: list[float] = []
        self.done: list[int] = []

    def add(self, done: int) -> None:
        self.times.append(time.perf_counter())
        self.done.append(done)

    def rates(self) -> dict:
        """{"total": faces/s over the whole run, "steady": faces/s between 10% and 90% done}."""
        assert self.done and self.done[-1] == self.faces, (self.done[-1:], self.faces)
        times, done = np.array(self.times), np.array(self.done)
        a = int(np.searchsorted(done, 0.1 * self.faces))
        b = int(np.searchsorted(done, 0.9 * self.faces))
        steady = (done[b] - done[a]) / (times[b] - times[a]) if times[b] > times[a] else np.nan
        return {"total": self.faces / (times[-1] - self.started), "steady": float(steady)}


def encode_ceiling(result, stacked, count: int, options, args, pool: str, directory: Path):
    """Rates (``Marks.rates``) of the writer pool writing ``count`` EXR files of one face's maps
    (1, H, W, C) ``stacked`` in jobs like the dispatcher's (same size, nets, landmarks and
    attributes)."""
    channels = options.requests()["exr"][1]
    per_chunk = dispatch.faces_per_chunk(options, 256, dispatch.DEFAULT_MEMORY_BUDGET, 1)
    per_job = dispatch.faces_per_job(per_chunk, args.writers)
    buffer = writers.HostBuffer((per_job, *stacked.shape[1:]), shared=pool == "process")
    buffer.array[...] = stacked
    metrics, attributes = result.metrics(0), dispatch.exr_attributes(result)
    nets = np.repeat(result.nets.nets[:1], per_job, axis=0) if options.needs_nets else None
    points = np.repeat(result.points[:1], per_job, axis=0) if options.needs_nets else None
    left, done, lock, finished = [0], [0], threading.Lock(), threading.Event()
    directory.mkdir(parents=True, exist_ok=True)
    marks = Marks(count)

    def on_done(written) -> None:
        with lock:
            done[0] += len(written.lines)
            marks.add(done[0])
            left[0] -= 1
            if left[0] == 0:
                finished.set()

    pool_ = writers.make_writers(pool, args.writers, directory, options, write_face)
    starts = range(0, count, per_job)
    left[0] = len(starts)
    for start in starts:
        n = min(per_job, count - start)
        ids = [f"c{i}" for i in range(start, start + n)]
        job = writers.WriteJob(
            first=0,
            ids=ids,
            stems=ids,
            metrics={name: [value] * n for name, value in metrics.items()},
            maps={"exr": (buffer, channels)},
            nets=nets[:n] if nets is not None else None,
            points=points[:n] if points is not None else None,
            attributes=attributes,
        )
        pool_.submit(job, on_done)
    finished.wait()
    pool_.close()
    buffer.close()
    return marks.rates()


def end_to_end(faces, options, args, pool, directory: Path, writer=None, backend=None) -> dict:
    """Rates (``Marks.rates``) of ``dispatch.run`` on ``faces``."""
    kwargs = {"writer": writer} if writer is not None else {}
    marks = Marks(len(faces))
    summary = dispatch.run(
        dispatch.faces_from_array(faces),
        directory,
        options=options,
        backend=backend or args.backend,
        devices=None if backend else args.devices,
        writers=args.writers,
        pool=pool,
        progress=lambda summary: marks.add(summary.ok),
        overwrite=True,
        **kwargs,
    )
    assert summary.ok == len(faces), (summary.ok, summary.failed)
    return marks.rates()


def end_to_end_beside_ceiling(sample, stacked, faces, options, args, pool, root: Path):
    """(ceiling, end to end) median rates of ``args.repeats`` runs of each, in alternating
    order (odd repeats run end to end first)."""
    ceilings, rates = [], []
    for repeat in range(args.repeats):
        order = ("ceiling", "end to end") if repeat % 2 == 0 else ("end to end", "ceiling")
        for measure in order:
            if measure == "ceiling":
                ceilings.append(
                    encode_ceiling(sample, stacked, len(faces), options, args, pool, root / "c")
                )
                settle(root / "c")
            else:
                rates.append(end_to_end(faces, options, args, pool, root / "e"))
                settle(root / "e")
    return median_rates(ceilings), median_rates(rates)


def settle(directory: Path) -> None:
    """Delete a measurement's files and wait until the disk has written back what is left, so
    that the next measurement does not pay for this one's dirty pages."""
    shutil.rmtree(directory, ignore_errors=True)
    os.sync()


def median_rates(runs: list[dict]) -> dict:
    return {key: statistics.median(run[key] for run in runs) for key in runs[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=4000)
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--devices")
    parser.add_argument("--codecs", default="zip,none,htj2k")
    parser.add_argument("--dtypes", default="half,float")
    parser.add_argument("--grids", default="256,512")
    parser.add_argument("--writers", type=int, default=os.cpu_count())
    parser.add_argument("--pools", default="process")
    parser.add_argument("--repeats", type=int, default=1)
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
            sample = bb.fit(faces[:1], backend=engine)
            stacked = engine.evaluate(sample.nets, grid, ("depth", "mask"))
            for pool in args.pools.split(","):
                common = {"grid": size, "pool": pool}
                if args.kernel_only:
                    options = OutputOptions(outputs=("exr",), grid=grid)
                    modes = [("kernel-only", None)]
                    if hasattr(engine, "evaluate_async") and not args.devices:
                        modes.append(("kernel-sync", SyncCopies(engine)))
                    for mode, backend in modes:
                        rates = median_rates(
                            [
                                end_to_end(faces, options, args, pool, root / "k", drop, backend)
                                for _ in range(args.repeats)
                            ]
                        )
                        results.append({**common, "mode": mode, **row_rates(rates)})
                        print(format_row(results[-1]), flush=True)
                for codec in args.codecs.split(","):
                    for dtype in args.dtypes.split(","):
                        options = OutputOptions(
                            outputs=("exr",), grid=grid, dtype=dtype, compression=codec
                        )
                        ceiling, rates = end_to_end_beside_ceiling(
                            sample, stacked, faces, options, args, pool, root
                        )
                        row = {**common, "mode": "end-to-end", "codec": codec, "dtype": dtype}
                        row.update(row_rates(rates, ceiling))
                        results.append(row)
                        print(format_row(row), flush=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    report = {
        "machine": f"{platform.node()} ({os.cpu_count()} cores, {platform.machine()})",
        "backend": engine.name,
        "workers": workers,
        "writers": args.writers,
        "faces": args.faces,
        "repeats": args.repeats,
        "rates": "faces_per_s: steady (10% to 90% of the faces finished); *_total: whole call",
        "results": results,
    }
    print(
        f"\nbackend {engine.name}, workers {workers}, {args.writers} writers, {args.faces} faces, "
        f"median of {args.repeats}; steady = faces/s from 10% to 90% done, total = whole call"
    )
    print(HEADER)
    for row in results:
        print(format_row(row))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))


HEADER = (
    f"{'grid':>5s} {'pool':7s} {'mode':11s} {'codec':5s} {'dtype':5s} | {'steady':>8s} "
    f"{'ceiling':>8s} {'ratio':>6s} | {'total':>8s} {'ceiling':>8s} {'ratio':>6s}"
)


def row_rates(rates: dict, ceiling: dict | None = None) -> dict:
    """A result row's rates: steady and total, with the ceiling's and the ratios when given."""
    row = {"faces_per_s": rates["steady"], "faces_per_s_total": rates["total"]}
    if ceiling is not None:
        row.update(
            encode_ceiling_faces_per_s=ceiling["steady"],
            encode_ceiling_faces_per_s_total=ceiling["total"],
            fraction_of_ceiling=rates["steady"] / ceiling["steady"],
            fraction_of_ceiling_total=rates["total"] / ceiling["total"],
        )
    return row


def format_row(row: dict) -> str:
    def cells(rate: float, ceiling: float | None, ratio: float | None) -> str:
        if ceiling is None:
            return f"{rate:8.1f} {'-':>8s} {'-':>6s}"
        return f"{rate:8.1f} {ceiling:8.1f} {ratio:6.1%}"

    steady = cells(
        row["faces_per_s"], row.get("encode_ceiling_faces_per_s"), row.get("fraction_of_ceiling")
    )
    total = cells(
        row["faces_per_s_total"],
        row.get("encode_ceiling_faces_per_s_total"),
        row.get("fraction_of_ceiling_total"),
    )
    return (
        f"{row['grid']:5d} {row['pool']:7s} {row['mode']:11s} {row.get('codec', '-'):5s} "
        f"{row.get('dtype', '-'):5s} | {steady} | {total}"
    )


if __name__ == "__main__":
    main()

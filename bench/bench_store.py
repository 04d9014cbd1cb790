"""The dataset store against per-face EXR files, end to end from a .npy of faces, on one disk.

    python bench/bench_store.py [--faces 2000] [--nets-faces 20000] [--backend auto]
        [--grid 256] [--dtype half] [--channels depth,mask] [--codecs lz4,zstd,none]
        [--writers N] [--pool auto] [--dir DIR] [--dd-mib 1024] [--repeats 1] [--table]
        [--nets-only] [--host] [--json bench/results/NAME.json]

In one run, in one folder (``--dir``, default a temporary folder: give one on the disk you mean
to measure), each measurement starting on a settled disk (the previous outputs deleted,
``os.sync``):

- **exr**: ``bezier-batch fit faces.npy --outputs exr`` (zip, the default codec): a file a face;
- **store**: the same faces into ``OUT/faces.zarr`` (``--outputs zarr``), for each ``--codecs``;
- **nets only**: ``--outputs zarr --channels none`` on ``--nets-faces`` faces: faces/s and the
  bytes/s written, beside **dd**: the disk's own sequential write rate (``dd conv=fdatasync``);
- **nets only, host** (``--host``): the same run on a backend that computes nothing (zero nets,
  zero residuals), so the rate and the CPU seconds a face are the host's work alone: what a GPU
  leaves to the host; with maps also **exr zip, host** and **store CODEC, host** (the maps are
  what the host buffers hold: a GPU's copies fill them without the host's CPU).
  ``--nets-only`` runs the nets-only cases alone (no maps, no dd);
  ``--nets-only --backend host-only`` the host's work alone.

After a warm-up run of each case (backend start, kernel loads), rates are faces over the whole
``dispatch.run`` call (reading the .npy, fitting, evaluating,
encoding, writing, the manifest), and over the call plus the ``os.sync`` that puts its bytes on
the disk. ``--repeats`` keeps the medians. ``--table`` adds bytes a face and single-core encode
rates for codec x dtype x grid x channels (maps of real fits, no disk), docs/stores.md's table.
Prints a table; writes JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

import bezier_batch as bb
from bezier_batch import dispatch
from bezier_batch.backends import no_wait
from bezier_batch.io import store as store_io
from bezier_batch.io.outputs import OutputOptions
from bezier_batch.synth import write_synthetic

TABLE_GRIDS = (64, 256, 512)
TABLE_CHANNELS = ("depth,mask", "all")
TABLE_FACES = 16
TABLE_REPEATS = 3  # the fastest of three encodes: the machine may be shared


def folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def settle(directory: Path) -> None:
    """Delete a measurement's files and let the disk write back what is left."""
    shutil.rmtree(directory, ignore_errors=True)
    os.sync()


class HostOnly:
    """A backend that computes nothing (zero nets, zero surface): a run on it measures the
    host's work alone. Its map buffers hold ``sample`` (H, W, C: one real face's stacked maps,
    so that codecs see real data) in every row from the start, and evaluating leaves them as
    they are, as a GPU's copy fills them without the host's CPU."""

    name = "host-only"

    def __init__(self, sample: np.ndarray | None = None):
        self.sample = sample

    def fit(self, uv, points, config, weights=None):
        from bezier_batch.reference import ControlNets

        faces, patches = points.shape[0], config.layout.count
        p, q = config.degree
        nets = np.zeros((faces, patches, p + 1, q + 1, 3), np.float32)
        return ControlNets(config, nets, np.full((faces, patches), 16), np.ones((faces, patches)))

    def evaluate(self, nets, grid, channels):
        raise ValueError("the host-only backend fills host buffers only (evaluate_async)")

    def host_array(self, shape, memory=None):
        array = (
            np.zeros(shape, np.float32)
            if memory is None
            else np.ndarray(shape, np.float32, buffer=memory)
        )
        if self.sample is not None:
            array[...] = self.sample
        return array

    def evaluate_async(self, nets, grid, channels, out):
        return no_wait

    def evaluate_points(self, nets, uv):
        return np.zeros((nets.faces, uv.shape[-2], 3))


def sample_maps(source: Path, grid, channels) -> np.ndarray:
    """(H, W, C) stacked maps of the first face of the .npy ``source`` (numpy backend)."""
    result = bb.fit(np.load(source)[:1], bb.FitConfig(), backend="numpy")
    maps = result.evaluate(grid, channels)
    return np.concatenate([np.atleast_3d(maps[c][0]) for c in channels], axis=-1)


def machine_cpu_seconds() -> float:
    """Busy CPU seconds of the whole machine since boot (every process: /proc/stat), or NaN
    where there is no /proc. Writer processes are children of a fork server, not of this
    process, so neither ``time.process_time`` nor RUSAGE_CHILDREN sees their CPU."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    except OSError:
        return float("nan")
    user, nice, system, idle, iowait, irq, softirq, steal = (int(f) for f in fields[:8])
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def timed_run(source: Path, out: Path, options: OutputOptions, args, backend=None) -> dict:
    """One ``dispatch.run`` of the .npy ``source`` into ``out``: faces/s, bytes, seconds, the
    process's CPU seconds a face (every thread) and the machine's (writer processes too, and
    whatever else runs: exact on an otherwise idle machine)."""
    faces = dispatch.count_faces([source])
    started, cpu, machine = time.perf_counter(), time.process_time(), machine_cpu_seconds()
    summary = dispatch.run(
        dispatch.faces_from_files([source]),
        out,
        options=options,
        backend=backend or args.backend,
        writers=args.writers,
        pool=args.pool,
        progress=False,
        overwrite=True,
    )
    call = time.perf_counter() - started
    cpu, machine = time.process_time() - cpu, machine_cpu_seconds() - machine
    os.sync()
    synced = time.perf_counter() - started
    assert summary.ok == faces, (summary.ok, summary.failed)
    size = folder_bytes(out)
    return {
        "faces": faces,
        "seconds": call,
        "faces_per_s": faces / call,
        "faces_per_s_synced": faces / synced,
        "bytes": size,
        "bytes_per_face": size / faces,
        "bytes_per_s": size / call,
        "cpu_us_per_face": cpu / faces * 1e6,
        "machine_cpu_us_per_face": machine / faces * 1e6,
    }


def median(runs: list[dict]) -> dict:
    return {key: statistics.median(run[key] for run in runs) for key in runs[0]}


def dd_rate(directory: Path, mib: int) -> float:
    """The disk's sequential write rate, bytes/s: dd of ``mib`` MiB with conv=fdatasync."""
    target = directory / "dd.bin"
    done = subprocess.run(
        ["dd", "if=/dev/zero", f"of={target}", "bs=1M", f"count={mib}", "conv=fdatasync"],
        capture_output=True,
        text=True,
        check=True,
    )
    target.unlink()
    found = re.search(r"(\d+) bytes .* copied, ([\d.]+) s", done.stderr)
    return int(found.group(1)) / float(found.group(2))


def codec_table(backend: str) -> list[dict]:
    """Bytes a face and single-core encode rate of the store's map arrays, per codec x dtype
    x grid x channels, on the maps of TABLE_FACES fitted synthetic faces."""
    result = bb.fit(bb.synthetic_faces(TABLE_FACES, seed=7), backend=backend)
    rows = []
    for grid in TABLE_GRIDS:
        maps = result.evaluate(grid, "all")
        for channels in TABLE_CHANNELS:
            for dtype in store_io.STORE_DTYPES:
                options = store_io.StoreOptions(
                    bb.GridSpec(grid), bb.parse_channels(channels), dtype
                )
                for codec in store_io.STORE_CODECS:
                    specs = store_io.store_arrays(bb.FitConfig(), options, TABLE_FACES)
                    maps_specs = [s for s in specs if s.name in bb.CHANNELS]
                    values = [maps[spec.name].astype(spec.dtype) for spec in maps_specs]
                    encoders = [store_io._Encoder(spec, codec) for spec in maps_specs]
                    seconds = []
                    for _ in range(TABLE_REPEATS):
                        started = time.perf_counter()
                        size = sum(
                            len(e.shard(v, TABLE_FACES))
                            for e, v in zip(encoders, values, strict=True)
                        )
                        seconds.append(time.perf_counter() - started)
                    raw = sum(s.face_bytes for s in maps_specs)
                    rows.append(
                        {
                            "grid": grid,
                            "channels": channels,
                            "dtype": dtype,
                            "codec": codec,
                            "bytes_per_face": size / TABLE_FACES,
                            "raw_bytes_per_face": raw,
                            "encode_faces_per_s_per_core": TABLE_FACES / min(seconds),
                        }
                    )
    return rows


#: Blosc configurations of the maps' inner chunks measured by ``--sweep``: (label, compressor,
#: level, shuffle of the float maps, shuffle of the uint8 mask); typesize is the dtype's.
SWEEP = (
    ("lz4-5 shuffle (lz4 before)", "lz4", 5, "shuffle", "bitshuffle"),
    ("lz4-5 bitshuffle", "lz4", 5, "bitshuffle", "bitshuffle"),
    ("lz4-1 shuffle", "lz4", 1, "shuffle", "bitshuffle"),
    ("lz4-9 shuffle", "lz4", 9, "shuffle", "bitshuffle"),
    ("lz4-5 shuffle, mask noshuffle", "lz4", 5, "shuffle", "noshuffle"),
    ("lz4-5 shuffle, mask shuffle", "lz4", 5, "shuffle", "shuffle"),
    ("blosclz-5 shuffle", "blosclz", 5, "shuffle", "bitshuffle"),
    ("zstd-1 shuffle (zstd before)", "zstd", 1, "shuffle", "bitshuffle"),
    ("zstd-1 bitshuffle", "zstd", 1, "bitshuffle", "bitshuffle"),
    ("zstd-3 shuffle", "zstd", 3, "shuffle", "bitshuffle"),
    ("zstd-1 shuffle, mask noshuffle", "zstd", 1, "shuffle", "noshuffle"),
)


def codec_sweep(backend: str, grids=TABLE_GRIDS) -> list[dict]:
    """Bytes a face and single-core encode faces/s of the maps' inner chunks (one a face, as
    the store writes them) for each SWEEP configuration, per dtype x grid x channels, on the
    maps of TABLE_FACES fitted synthetic faces (the fastest of TABLE_REPEATS encodes)."""
    import numcodecs

    numcodecs.blosc.use_threads = False  # one core, as on the store's encode threads
    shuffles = {
        "noshuffle": numcodecs.Blosc.NOSHUFFLE,
        "shuffle": numcodecs.Blosc.SHUFFLE,
        "bitshuffle": numcodecs.Blosc.BITSHUFFLE,
    }
    result = bb.fit(bb.synthetic_faces(TABLE_FACES, seed=7), backend=backend)
    rows = []
    for grid in grids:
        maps = result.evaluate(grid, "all")
        for channels in TABLE_CHANNELS:
            for dtype, name in store_io.STORE_DTYPES.items():
                arrays = [
                    np.ascontiguousarray(maps[c].astype("uint8" if c == "mask" else name))
                    for c in bb.parse_channels(channels)
                ]
                for label, cname, level, floats, mask in SWEEP:
                    coders = [
                        numcodecs.Blosc(
                            cname, level, shuffles[mask if a.dtype == np.uint8 else floats]
                        )
                        for a in arrays
                    ]
                    seconds = []
                    for _ in range(TABLE_REPEATS):
                        started = time.perf_counter()
                        size = sum(
                            len(coder.encode(array[face]))
                            for coder, array in zip(coders, arrays, strict=True)
                            for face in range(TABLE_FACES)
                        )
                        seconds.append(time.perf_counter() - started)
                    rows.append(
                        {
                            "grid": grid,
                            "channels": channels,
                            "dtype": dtype,
                            "codec": label,
                            "bytes_per_face": size / TABLE_FACES,
                            "raw_bytes_per_face": sum(a[0].nbytes for a in arrays),
                            "encode_faces_per_s_per_core": TABLE_FACES / min(seconds),
                        }
                    )
    return rows


def print_table(table: list[dict]) -> None:
    if table:
        print("\ncodec table: bytes a face of the map arrays, single-core encode faces/s")
    for row in table:
        print(
            f"  {row['grid']:4d} {row['channels']:10s} {row['dtype']:5s} {row['codec']:30s} "
            f"{row['bytes_per_face'] / 1024:9.1f} KiB "
            f"(raw {row['raw_bytes_per_face'] / 1024:.0f}) "
            f"{row['encode_faces_per_s_per_core']:9.0f} faces/s"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=2000)
    parser.add_argument("--nets-faces", type=int, default=20000)
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--grid", type=int, default=256)
    parser.add_argument("--dtype", default="half")
    parser.add_argument("--channels", default="depth,mask")
    parser.add_argument("--codecs", default=",".join(store_io.STORE_CODECS))
    parser.add_argument("--writers", type=int, default=os.cpu_count())
    parser.add_argument("--pool", default="auto")
    parser.add_argument("--dir", type=Path)
    parser.add_argument("--dd-mib", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--table", action="store_true")
    parser.add_argument("--table-only", action="store_true", help="the codec table alone")
    parser.add_argument("--sweep", action="store_true", help="Blosc configurations alone")
    parser.add_argument("--sweep-grids", default=",".join(map(str, TABLE_GRIDS)))
    parser.add_argument("--nets-only", action="store_true", help="the nets-only cases alone")
    parser.add_argument("--host", action="store_true", help="add nets only on a host-only backend")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if args.table_only or args.sweep:
        grids = [int(g) for g in args.sweep_grids.split(",")]
        table = codec_sweep(args.backend, grids) if args.sweep else codec_table(args.backend)
        print_table(table)
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({"codec_table": table}, indent=2))
        return

    if args.dir:
        args.dir.mkdir(parents=True, exist_ok=True)
    root = Path(tempfile.mkdtemp(prefix="bench_store_", dir=args.dir))
    try:
        faces, nets_faces = root / "faces.npy", root / "nets.npy"
        write_synthetic(faces, args.faces, seed=1)
        write_synthetic(nets_faces, args.nets_faces, seed=2)
        grid = bb.GridSpec(args.grid)
        maps = {"grid": grid, "dtype": args.dtype, "channels": args.channels}
        cases = {}
        if not args.nets_only:
            exr = OutputOptions(outputs=("exr",), compression="zip", **maps)
            cases["exr zip"] = (faces, exr, None)
            for codec in args.codecs.split(","):
                options = OutputOptions(outputs=("zarr",), store_codec=codec, **maps)
                cases[f"store {codec}"] = (faces, options, None)
        nets = OutputOptions(outputs=("zarr",), channels="none")
        alone = HostOnly() if args.backend == "host-only" else None  # --nets-only alone
        cases[f"nets only (store {nets.store_codec})"] = (nets_faces, nets, alone)
        if args.host:
            cases["nets only, host"] = (nets_faces, nets, HostOnly())
            if not args.nets_only:
                sample = sample_maps(faces, grid, exr.channels)
                cases["exr zip, host"] = (faces, exr, HostOnly(sample))
                for codec in args.codecs.split(","):
                    options = OutputOptions(outputs=("zarr",), store_codec=codec, **maps)
                    cases[f"store {codec}, host"] = (faces, options, HostOnly(sample))
        warm = root / "warm.npy"
        write_synthetic(warm, 32, seed=3)
        for _, options, backend in cases.values():  # backend start, kernel loads: not measured
            timed_run(warm, root / "out", options, args, backend)
        runs: dict[str, list[dict]] = {name: [] for name in cases}
        for repeat in range(args.repeats):
            order = list(cases) if repeat % 2 == 0 else list(reversed(cases))
            for name in order:
                source, options, backend = cases[name]
                settle(root / "out")
                runs[name].append(timed_run(source, root / "out", options, args, backend))
        settle(root / "out")
        disk = dd_rate(root, args.dd_mib) if not args.nets_only else float("nan")
        results = {name: median(r) for name, r in runs.items()}
        table = codec_table(args.backend) if args.table else []
    finally:
        shutil.rmtree(root, ignore_errors=True)

    engine = "host-only" if args.backend == "host-only" else bb.get_backend(args.backend).name
    print(
        f"backend {engine}, {args.writers} writers ({args.pool}), {args.faces} faces at "
        f"{args.grid}^2 {args.dtype} {args.channels}; nets only: {args.nets_faces} faces; "
        f"median of {args.repeats}"
    )
    print(
        f"{'':24s} {'faces/s':>10s} {'+sync':>10s} {'x exr':>6s} {'KiB/face':>9s} {'MB/s':>8s} "
        f"{'CPU us/face':>11s} {'machine us':>10s}"
    )
    for name, r in results.items():
        base = results.get("exr zip, host" if name.endswith(", host") else "exr zip")
        ratio = r["faces_per_s"] / base["faces_per_s"] if base and "nets" not in name else math.nan
        print(
            f"{name:24s} {r['faces_per_s']:10.1f} {r['faces_per_s_synced']:10.1f} "
            f"{ratio:6.2f} {r['bytes_per_face'] / 1024:9.1f} {r['bytes_per_s'] / 1e6:8.1f} "
            f"{r['cpu_us_per_face']:11.1f} {r['machine_cpu_us_per_face']:10.1f}"
        )
    print(f"{'disk (dd conv=fdatasync)':24s} {'':10s} {'':10s} {'':6s} {'':9s} {disk / 1e6:8.1f}")
    print_table(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {
                    "machine": f"{platform.node()} ({os.cpu_count()} cores, {platform.machine()})",
                    "backend": engine,
                    "args": {k: str(v) for k, v in vars(args).items()},
                    "results": results,
                    "disk_bytes_per_s": disk,
                    "codec_table": table,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()

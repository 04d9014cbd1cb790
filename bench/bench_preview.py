"""Previews per second: the renderer alone, beside the renderer of an earlier revision, and the
pipeline writing previews end to end.

    python bench/bench_preview.py [--faces 100] [--writers 2] [--chunk 16] [--baseline de7d76c]

- ``render``: ``io.preview.write`` of each face in one thread (maps evaluated beforehand);
- ``baseline``: the same loop with ``bezier_batch/io/preview.py`` as it was at git revision
  ``--baseline`` (default de7d76c: matplotlib's 3-D axes), loaded from git when git and that
  revision are there; ``--baseline none`` skips it;
- ``pipeline``: ``dispatch.run`` with outputs exr and preview, writer threads
  (``--writers``), chunks of ``--chunk`` faces, numpy backend: faces/s in steady state
  (between 10% and 90% of the faces finished, what a dataset sees) and over the whole call
  (start-up, contact sheet and report included).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import bezier_batch as bb
from bezier_batch import dispatch
from bezier_batch.io import preview
from bezier_batch.io.outputs import OutputOptions

ROOT = Path(__file__).resolve().parents[1]


def baseline_module(revision: str):
    """io/preview.py at ``revision`` as a module of the package, or None (no git, no such
    revision)."""
    try:
        source = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{revision}:bezier_batch/io/preview.py"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    name = "bezier_batch.io._preview_baseline"
    module = types.ModuleType(name)
    module.__package__ = "bezier_batch.io"
    sys.modules[name] = module  # dataclasses look their module up
    exec(compile(source, f"{revision}:bezier_batch/io/preview.py", "exec"), module.__dict__)
    return module


def render_rate(module, faces, result, maps, folder: Path) -> tuple[float, float]:
    """Previews/s of ``module.write`` over the faces in this thread, and CPU ms a preview (what
    a busy shared machine leaves the wall-clock rate)."""
    module.write(folder / "warm.png", {k: v[0] for k, v in maps.items()}, result.points[0], "w")
    started, cpu = time.perf_counter(), time.process_time()
    for n in range(len(faces)):
        face = {k: v[n] for k, v in maps.items()}
        module.write(folder / f"{n}.png", face, result.points[n], f"face {n}: RMSE 0.01")
    seconds, cpu = time.perf_counter() - started, time.process_time() - cpu
    return len(faces) / seconds, 1000 * cpu / len(faces)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=100)
    parser.add_argument("--writers", type=int, default=2)
    parser.add_argument("--chunk", type=int, default=16, help="faces a chunk: rows flow steadily")
    parser.add_argument("--baseline", default="de7d76c", help="git revision, or none")
    args = parser.parse_args()
    faces = bb.synthetic_faces(args.faces, seed=0)
    result = bb.fit(faces)
    grid, channels = OutputOptions(outputs=("preview",)).requests()["preview"]
    maps = result.evaluate(grid, channels + ("normal",))  # the baseline shades by normals
    print(f"{args.faces} faces, {os.cpu_count()} cores, preview grid {grid.shape}")
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        ours = {k: v for k, v in maps.items() if k in channels}  # what the pipeline hands it
        new, cpu = render_rate(preview, faces, result, ours, folder)
        print(
            f"render    (this tree, NumPy + Pillow): {new:7.2f} previews/s, {cpu:5.0f} CPU ms each"
        )
        old = baseline_module(args.baseline) if args.baseline != "none" else None
        if old is not None:
            few = faces[: max(2, args.faces // 10)]  # ~0.5 s a face: a tenth of them
            rate, cpu = render_rate(old, few, result, maps, folder)
            print(
                f"baseline  ({args.baseline}, matplotlib 3-D):  {rate:7.2f} previews/s, "
                f"{cpu:5.0f} CPU ms each ({len(few)} faces; {new / rate:.0f}x slower)"
            )
        elif args.baseline != "none":
            print(f"baseline  {args.baseline}: not found in git here; skipped")
        marks: list[tuple[float, int]] = []
        started = time.perf_counter()
        summary = dispatch.run(
            dispatch.faces_from_array(faces),
            folder / "out",
            options=OutputOptions(outputs=("exr", "preview")),
            backend="numpy",
            chunk=args.chunk,
            writers=args.writers,
            pool="thread",
            progress=lambda s: marks.append((time.perf_counter(), s.total)),
        )
        seconds = time.perf_counter() - started
        print(
            f"pipeline  (exr + preview, {args.writers} writer threads): "
            f"{steady(marks, summary.total):7.2f} faces/s steady, {summary.ok / seconds:.2f} "
            f"whole call ({summary.ok} faces in {seconds:.1f} s, contact sheet and report included)"
        )


def steady(marks: list[tuple[float, int]], total: int) -> float:
    """Faces/s between the moments 10% and 90% of ``total`` faces had finished."""
    low = next(m for m in marks if m[1] >= 0.1 * total)
    high = next(m for m in marks if m[1] >= 0.9 * total)
    return (high[1] - low[1]) / max(high[0] - low[0], 1e-9)


if __name__ == "__main__":
    main()

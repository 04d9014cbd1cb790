"""Whole-process start: ``bezier-batch fit`` of a few faces with ``--outputs none``, per backend.

Each backend runs once untimed (kernel caches warm), then ``--repeats`` times in alternating
order; the medians are reported beside the NumPy backend's:

- ``total``: wall time of ``python -m bezier_batch.cli fit FACES -o DIR --outputs none -q``,
  from before the process is spawned to its exit;
- ``first_face``: from before the spawn to the first manifest row (the first face fitted and
  recorded), in a run of the same command through this script's ``--child`` wrapper, which
  notes the time of that row.

    python bench/bench_start.py --faces 10 --repeats 7 --json bench/results/cpu-2core-start.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIRST = "bench_start first face at "


def child(argv: list[str]) -> int:
    """Run the CLI with ``argv``, printing the wall-clock time of the first manifest row."""
    sys.path.insert(0, str(ROOT))
    from bezier_batch import cli
    from bezier_batch.io import manifest

    noted = []

    def note(original):
        def wrapper(self, *args, **kwargs):
            if not noted:
                noted.append(time.time())
                print(f"{FIRST}{noted[0]:.6f}", file=sys.stderr, flush=True)
            return original(self, *args, **kwargs)

        return wrapper

    manifest.Manifest.add = note(manifest.Manifest.add)
    manifest.Manifest.add_lines = note(manifest.Manifest.add_lines)
    return cli.main(argv)


def one_run(backend: str, faces: Path, out: Path, wrapped: bool) -> dict:
    """Wall time of one process, and the first face's time when ``wrapped``."""
    command = [sys.executable]
    command += [__file__, "--child"] if wrapped else ["-m", "bezier_batch.cli"]
    command += ["fit", str(faces), "-o", str(out), "--outputs", "none", "-q", "--overwrite"]
    command += ["--backend", backend]
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, PYTHONPATH=path)
    start = time.time()
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    total = time.time() - start
    if done.returncode != 0:
        raise RuntimeError(f"{backend}: exit {done.returncode}\n{done.stderr[-2000:]}")
    row = {"total": total}
    if wrapped:
        line = next(x for x in done.stderr.splitlines() if x.startswith(FIRST))
        row["first_face"] = float(line.removeprefix(FIRST)) - start
    else:
        row["stderr"] = done.stderr  # what a default run prints there (should be nothing)
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--backends", default="numpy,warp-cpu,opencl")
    parser.add_argument("--faces", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from bezier_batch.synth import synthetic_faces

    names = args.backends.split(",")
    report = {
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "python": sys.executable,
        "faces": args.faces,
        "repeats": args.repeats,
        "command": "python -m bezier_batch.cli fit FACES.npy -o DIR --outputs none -q "
        "--overwrite --backend B",
        "backends": {},
    }
    with tempfile.TemporaryDirectory() as scratch:
        faces = Path(scratch) / f"{args.faces}faces.npy"
        np.save(faces, synthetic_faces(args.faces, seed=0))
        out = Path(scratch) / "out"
        runs = {name: {"total": [], "first_face": []} for name in names}
        for name in names:  # warm the kernel caches
            one_run(name, faces, out, wrapped=False)
        for repeat in range(args.repeats):
            order = names if repeat % 2 == 0 else names[::-1]
            for name in order:
                plain = one_run(name, faces, out, wrapped=False)
                runs[name]["total"].append(plain["total"])
                runs[name]["stderr"] = plain["stderr"]
                runs[name]["first_face"].append(one_run(name, faces, out, True)["first_face"])
    base = statistics.median(runs["numpy"]["total"]) if "numpy" in runs else None
    for name, row in runs.items():
        entry = {
            "total_s": statistics.median(row["total"]),
            "first_face_s": statistics.median(row["first_face"]),
            "totals": row["total"],
            "first_faces": row["first_face"],
            "stderr_of_a_default_run": row["stderr"],
        }
        if base:
            entry["total_vs_numpy"] = entry["total_s"] / base
        report["backends"][name] = entry
        ratio = f"{entry['total_vs_numpy']:6.2f}x numpy" if base else ""
        print(
            f"{name:<10} total {entry['total_s']:6.3f} s  first face {entry['first_face_s']:6.3f} s"
            f"  {ratio}  (stderr: {len(row['stderr'])} chars)"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        sys.exit(child(sys.argv[2:]))
    sys.exit(main())

"""How long ``report.html`` takes for a long manifest, how large it gets and how much memory
making it needs.

    python bench/bench_report.py [--rows 1000000]

Writes a manifest of ``--rows`` rows like a run's (one in a thousand failed, errors
log-normal, finish times 2,000 faces/s apart) into a temporary folder, then times
``io.report.write_report`` on it and prints rows/s, the page's size and the peak resident memory
before and after (the report streams the manifest, so the peak should not grow with the rows).
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from bezier_batch.io import manifest
from bezier_batch.io.report import write_report


def write_manifest(folder: Path, rows: int) -> None:
    started = time.time()
    (folder / "config.json").write_text(json.dumps({"started": started, "fit": {}}))
    rng = np.random.default_rng(0)
    with manifest.Manifest(folder) as out:
        for first in range(0, rows, 10_000):
            shares = rng.lognormal(np.log(0.017), 0.2, 10_000)
            lines = []
            for k, share in enumerate(shares[: rows - first], start=first):
                row = {"id": f"faces#{k}", "t": started + k / 2000}
                if k % 1000 == 7:
                    row |= {"status": "failed", "reason": f"{k} landmark(s) are NaN or inf"}
                else:
                    row |= {"status": "ok", "rmse": 0.004 * share / 0.017, "rmse_rel": share}
                    row |= {"max_error": 0.05, "extent": 0.2, "files": [f"faces_{k}.exr"]}
                lines.append(manifest.line(row))
            out.add_lines(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        write_manifest(folder, args.rows)
        size = (folder / manifest.NAME).stat().st_size
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        started = time.perf_counter()
        page = write_report(folder)
        seconds = time.perf_counter() - started
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print(
            f"{args.rows:,} rows ({size / 2**20:.0f} MiB of manifest): report in {seconds:.1f} s "
            f"({args.rows / seconds:,.0f} rows/s), {page.stat().st_size / 1024:.0f} KiB; peak "
            f"memory {before / 1024:.0f} MiB before, {after / 1024:.0f} MiB after"
        )


if __name__ == "__main__":
    main()

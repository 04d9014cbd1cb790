"""EXR codecs x pixel types: file size, write and read time, exactness, on a real 512^2 map.

    python bench/bench_exr.py [--grid 512] [--repeats 7] [--json bench/results/cpu-exr-codecs.json]

The astronaut's landmarks are fitted with the default configuration and evaluated once; then
each codec writes (1) the default texture file, depth in Y and the mask in A, and (2) every
channel in the compositing layout (Z, A, P.*, N.*: 8 channels). Times are the fastest of the
repeats through ``bezier_batch.io.exr`` (atomic write included, OpenEXR's default threading);
``max error`` is the largest difference from the map converted to the pixel type, so it shows
the codec's own loss (0 means lossless). Prints a Markdown table for docs/exr-codecs.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np

import bezier_batch as bb
from bezier_batch.io import exr

FILES = {
    "depth": ("texture", ("depth", "mask")),
    "all": ("compositing", ("depth", "position", "normal", "mask")),
}


def measure(maps: dict, layout: str, dtype: str, codec: str, repeats: int, folder: Path) -> dict:
    """Size, fastest write and read seconds and max error of one file written ``repeats`` times
    (the fastest run is the least disturbed by other work on the machine)."""
    path = folder / f"{layout}-{dtype}-{codec}.exr"
    writes, reads = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        exr.write(path, maps, layout=layout, dtype=dtype, compression=codec)
        writes.append(time.perf_counter() - start)
        start = time.perf_counter()
        channels, _ = exr.read(path)
        reads.append(time.perf_counter() - start)
    expected = exr.exr_channels(maps, layout, dtype)
    error = max(
        float(np.abs(channels[k].astype(np.float64) - v.astype(np.float64)).max())
        for k, v in expected.items()
    )
    return {
        "bytes": path.stat().st_size,
        "write_s": min(writes),
        "read_s": min(reads),
        "max_error": error,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    result = bb.fit(bb.sample_faces()["astronaut"])
    evaluated = result.evaluate(args.grid, "all")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for dtype in exr.DTYPES:
            for codec in exr.COMPRESSIONS:
                row = {"codec": codec, "dtype": dtype}
                for label, (layout, names) in FILES.items():
                    maps = {name: evaluated[name][0] for name in names}
                    row[label] = measure(maps, layout, dtype, codec, args.repeats, Path(folder))
                rows.append(row)
    print(f"| codec | dtype | {' | '.join(_header(label) for label in FILES)} |")
    print("| --- | --- |" + " ---: | ---: | ---: | ---: |" * len(FILES))
    for row in rows:
        cells = []
        for label in FILES:
            m = row[label]
            cells += [
                f"{m['bytes'] / 1024:.0f}",
                f"{1000 * m['write_s']:.1f}",
                f"{1000 * m['read_s']:.1f}",
                "0" if m["max_error"] == 0 else f"{m['max_error']:.1e}",
            ]
        print(f"| {row['codec']} | {row['dtype']} | {' | '.join(cells)} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        machine = {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "OpenEXR": version("OpenEXR"),
            "numpy": np.__version__,
        }
        files = {
            label: {"layout": layout, "maps": names} for label, (layout, names) in FILES.items()
        }
        document = {
            "benchmark": "bench/bench_exr.py",
            "grid": [args.grid, args.grid],
            "repeats": args.repeats,
            "machine": machine,
            "files": files,
            "rows": rows,
        }
        args.json.write_text(json.dumps(document, indent=2) + "\n")


def _header(label: str) -> str:
    what = "depth + mask (texture)" if label == "depth" else "all 8 channels (compositing)"
    return f"{what} KiB | write ms | read ms | max error"


if __name__ == "__main__":
    main()

"""Microseconds a face with the GIL held, from ``py-spy record --gil`` samples of a run.

    py-spy record --gil -r 250 -f raw -o gil.txt -- python bench/bench_store.py \
        --backend host-only --nets-only --nets-faces 20000 --writers 2 --repeats 3
    python bench/gil_samples.py gil.txt --faces 60000 [--rate 250] [--top 25]

With ``--gil`` py-spy samples only the thread that holds the GIL, so samples / rate is the
time the process's Python ran, on whichever thread: the time that more cores do not spread
(one process). Samples in making the synthetic input and in imports are left out; ``--faces``
is the faces of the timed runs (``--repeats`` x ``--nets-faces``; the 32-face warm-up is left
in). Prints the total and the functions (of this package, else the innermost) that held it
longest, inclusive.
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

SKIPPED = ("synth.py", "importlib", "write_synthetic")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("samples", type=Path, help="py-spy's raw (folded) output")
    parser.add_argument("--faces", type=int, required=True)
    parser.add_argument("--rate", type=float, default=250.0, help="py-spy's -r")
    parser.add_argument("--top", type=int, default=25)
    args = parser.parse_args()
    total, inclusive = 0, collections.Counter()
    for line in args.samples.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        frames = stack.split(";")
        if any(skip in frame for frame in frames for skip in SKIPPED):
            continue
        total += int(count)
        for name in {frame.split(" (")[0] for frame in frames[1:]}:
            inclusive[name] += int(count)
    us = 1e6 / args.rate / args.faces
    print(f"{total} samples: {total * us:.1f} us a face with the GIL held")
    for name, count in inclusive.most_common(args.top):
        print(f"  {count * us:6.2f}  {name}")


if __name__ == "__main__":
    main()

"""Rendered bbox maps (``--param bbox --base canonical``) beside the canonical map, per backend.

    python bench/bench_render.py [--backends numpy,warp-cpu] [--faces 16] [--sizes 256,512]

For each backend and grid: faces/s of the fit, of the canonical-base UV map (depth, mask) and
of the rendered image-aligned map (depth, mask: on Warp all on the device, ``render_maps``;
with normals: composed on the host and rasterised by the backend or the NumPy reference),
medians of ``--repeats`` after a warm-up, all in one process so the ratios compare.
"""

from __future__ import annotations

import argparse
import json
import platform

from bench_stream import median_seconds

import bezier_batch as bb

RENDERED = bb.FitConfig(param="bbox", base="canonical")
CANONICAL = bb.FitConfig(param="canonical")


def rate(call, faces: int, repeats: int) -> float:
    """Median faces/s of ``call()`` over ``repeats`` runs after one warm-up."""
    return faces / median_seconds(call, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", default="numpy,warp-cpu")
    parser.add_argument("--faces", type=int, default=16)
    parser.add_argument("--sizes", default="256,512")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    faces = bb.synthetic_faces(args.faces, seed=3)
    rows = []
    for name in args.backends.split(","):
        engine = bb.get_backend(name)
        fitted = {
            label: bb.fit(faces, config, backend=engine)
            for label, config in (("canonical", CANONICAL), ("rendered", RENDERED))
        }

        def fit(engine=engine) -> None:
            bb.fit(faces, RENDERED, backend=engine)

        fit_rate = rate(fit, args.faces, args.repeats)
        for size in (int(s) for s in args.sizes.split(",") if s):
            row = {"backend": name, "grid": size, "faces": args.faces, "fit": fit_rate}
            for label, channels in (
                ("canonical", "depth,mask"),
                ("rendered", "depth,mask"),
                ("rendered", "depth,mask,normal"),
            ):

                def evaluate(result=fitted[label], size=size, channels=channels) -> None:
                    result.evaluate(size, channels)

                row[f"{label} {channels}"] = rate(evaluate, args.faces, args.repeats)
            rows.append(row)
            shown = {k: round(v, 2) if isinstance(v, float) else v for k, v in row.items()}
            print(json.dumps(shown), flush=True)
    if args.json:
        meta = {"machine": platform.processor() or platform.machine(), "unit": "faces/s"}
        with open(args.json, "w") as file:
            json.dump({"meta": meta, "rows": rows}, file, indent=1)


if __name__ == "__main__":
    main()

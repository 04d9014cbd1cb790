"""The README's pictures, made from what `bezier-batch demo` writes.

    python scripts/make_docs_images.py [--docs docs]

Runs the demo into a temporary directory, reads the astronaut's files back (the EXR maps through
``bezier_batch.io.exr.read``, the landmarks from the GLB scene) and writes:

- ``depth-astronaut.png``: the depth map (``astronaut.exr``'s Y, masked by its A), colour-mapped;
- ``mesh-astronaut.png``: ``astronaut.glb``'s surface, shaded, with its net lines;
- ``fig3-astronaut.png``: the paper's Fig. 3, the surface with its structured net lines.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from bezier_batch.cli import main as cli
from bezier_batch.io import exr, preview


def maps_from_exr(directory: Path, stem: str) -> tuple[dict, dict]:
    """depth, mask (H, W) and position, normal (H, W, 3) from the texture layout's three files;
    and the depth file's metadata."""
    scalars, metadata = exr.read(directory / f"{stem}.exr")
    maps = {"depth": scalars["Y"], "mask": scalars["A"]}
    for name in ("position", "normal"):
        rgb, _ = exr.read(directory / f"{stem}_{name}.exr")
        maps[name] = np.stack([rgb["R"], rgb["G"], rgb["B"]], axis=-1)
    return {k: v.astype(np.float64) for k, v in maps.items()}, metadata


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=Path(__file__).parents[1] / "docs")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        demo = Path(folder) / "demo"
        if cli(["demo", "-o", str(demo)]) != 0:
            raise SystemExit("the demo failed; see its messages above")
        maps, metadata = maps_from_exr(demo, "astronaut")
        scene = trimesh.load(demo / "astronaut.glb")
        landmarks = scene.geometry["landmarks"].vertices
        outputs = {
            "depth-astronaut.png": preview.render(
                ["depth"], maps, landmarks, depth_label=metadata["map"]
            ),
            "fig3-astronaut.png": preview.render(
                ["surface"],
                maps,
                landmarks,
                net_every=16,
            ),
            "mesh-astronaut.png": preview.render_mesh(
                demo / "astronaut.glb", title="astronaut.glb"
            ),
        }
    for name, data in outputs.items():
        (args.docs / name).write_bytes(data)
        print(f"wrote {args.docs / name}")


if __name__ == "__main__":
    main()

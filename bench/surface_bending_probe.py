"""Probe: the canonical default's penalty replaced by the bending energy of the blended surface.

    python bench/surface_bending_probe.py [--grid 97] [--knobs] [--json bench/results/NAME.json]

The coupled fit's ``penalty="bending"`` sums each patch's own thin-plate energy over its window
plus an overlap-agreement term (``BENDING_COUPLING``). Here the smoothness part is instead the
energy of the blended surface S = phi^T P itself, integral over [0, 1]^2 of S_uu^2 + 2 S_uv^2 +
S_vv^2, from second differences of the blended basis on a ``--grid`` x ``--grid`` lattice (an
approximation: the blend weights' second derivatives are not in closed form here), with the
overlap term kept or dropped. Held-out error by ``accuracy.py``'s protocol (5 folds, medians
of 3-D and z error over the extent) on its real and synthetic faces, canonical uv, beside the
default. ``--knobs`` adds the default's own neighbours on the real faces (overlap coupling,
ridge, overlap, layouts, half-decade smoothness steps). A probe, not a mode: it patches
``systems`` for its own runs.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import accuracy
import numpy as np

import bezier_batch as bb
from bezier_batch import systems

FINER = (1e-9, 3e-9, 1e-8, 3e-8, 1e-7, 3e-7, 1e-6)  # half-decade steps over the chosen range


def surface_bending(config: bb.FitConfig, grid: int) -> np.ndarray:
    """(K C, K C) R with P^T R P = the bending energy of the blended surface over [0, 1]^2 (one
    coordinate), from second differences of the basis on a grid x grid lattice."""
    x = np.linspace(0.0, 1.0, grid)
    h = x[1] - x[0]
    u, v = np.meshgrid(x, x, indexing="ij")
    phi = systems.designs(np.stack([u.ravel(), v.ravel()], -1), config)[0]
    phi = phi.reshape(grid, grid, -1)
    uu = (phi[2:, 1:-1] - 2 * phi[1:-1, 1:-1] + phi[:-2, 1:-1]) / h**2
    vv = (phi[1:-1, 2:] - 2 * phi[1:-1, 1:-1] + phi[1:-1, :-2]) / h**2
    uv = (phi[2:, 2:] - phi[2:, :-2] - phi[:-2, 2:] + phi[:-2, :-2]) / (4 * h**2)
    count = phi.shape[-1]
    energy = np.zeros((count, count))
    for second, weight in ((uu, 1.0), (vv, 1.0), (uv, 2.0)):
        flat = second.reshape(-1, count)
        energy += weight * (flat.T @ flat)
    return energy * h * h


def held_out(faces: np.ndarray, config: bb.FitConfig) -> dict:
    """accuracy.py's held-out medians of ``faces`` for ``config`` (fresh system caches)."""
    for cache in (systems._SHARED, systems._CV, systems._COND, systems._NORMAL):
        cache.clear()
    points, _, extent = accuracy.prepared(faces, "canonical")
    started = time.perf_counter()
    prediction, calibration = accuracy.ours(faces, config, accuracy.folds_of(faces.shape[1], 5))
    row = accuracy.summary(prediction, points, extent, calibration)
    return {**row, "seconds": time.perf_counter() - started}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=97)
    parser.add_argument("--knobs", action="store_true", help="the default's neighbours too")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    config = bb.FitConfig(param="canonical")
    sets = {"real": accuracy.REAL.frame(), "synthetic": bb.synthetic_faces(32, seed=17)}
    started = time.perf_counter()
    energy = surface_bending(config, args.grid)
    made = time.perf_counter() - started
    original, grid_values = systems._penalties, systems.BENDING_LAMBDAS
    variants = {
        "default (patch bending + overlap term)": (None, 1.0, grid_values),
        "surface bending + overlap term": (energy, 1.0, grid_values),
        "surface bending alone": (energy, 0.0, grid_values),
        "surface bending alone, half-decade lambdas": (energy, 0.0, FINER),
    }
    rows = []
    for name, (smooth, coupling, values) in variants.items():

        def penalties(layout, degree, kind="differences", smooth=smooth, coupling=coupling):
            ridge, own, overlap = original(layout, degree, kind)
            return ridge, own if smooth is None else smooth, coupling * overlap

        systems._penalties, systems.BENDING_LAMBDAS = penalties, values
        try:
            for set_name, faces in sets.items():
                row = {"variant": name, "faces": set_name, **held_out(faces, config)}
                rows.append(row)
                print(
                    f"{name:44s} {set_name:9s} 3-D {row['error_3d']:.5f} z {row['error_z']:.5f}",
                    flush=True,
                )
        finally:
            systems._penalties, systems.BENDING_LAMBDAS = original, grid_values
    if args.knobs:
        canonical = {"param": "canonical"}
        knobs = {
            **{f"overlap coupling {c:g}": ({"BENDING_COUPLING": c}, {}) for c in (0.1, 1.0, 3.0)},
            **{f"ridge {r:g}": ({}, {"ridge": r}) for r in (1e-8, 1e-7, 1e-5)},
            **{f"overlap {o:g}": ({}, {"overlap": o}) for o in (0.15, 0.35, 0.5)},
            **{f"{n} x {n}": ({}, {"patches": n}) for n in (12, 14)},
            "half-decade lambdas": ({"BENDING_LAMBDAS": FINER}, {}),
        }
        for name, (constants, fields) in knobs.items():
            saved = {key: getattr(systems, key) for key in constants}
            for key, value in constants.items():
                setattr(systems, key, value)
            try:
                row = held_out(sets["real"], bb.FitConfig(**canonical, **fields))
            finally:
                for key, value in saved.items():
                    setattr(systems, key, value)
            rows.append({"variant": f"default, {name}", "faces": "real", **row})
            print(f"default, {name:35s} real      3-D {row['error_3d']:.5f} z {row['error_z']:.5f}")
    if args.json:
        meta = {"grid": args.grid, "energy_seconds": made, "config": config.to_dict()}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

"""Held-out accuracy of every fitting mode beside scipy's RBF interpolators, on one protocol.

    python bench/accuracy.py [--synthetic 32] [--folds 5] [--out bench/results/cpu-accuracy-v3]

Protocol (issue 17): k folds of landmarks (one seeded permutation shared by all faces); each
landmark is predicted by a fit that did not see it (its weight 0, as ``holdout_rmse``); its
3-D error and z error are divided by the face's x-y extent (the largest side of the prepared
landmarks' bounding box); the table gives medians over all (face, landmark) pairs. Peers
(``scipy.interpolate.RBFInterpolator``, thin-plate and cubic at a few smoothings) fit the same
uv -> xyz on the same folds; "RBF on displacement" fits the displacement from the aligned
canonical face (alignment from the training landmarks, as ours). Face sets: six real faces
(``bench/data/real_faces.npz``: public-domain photographs, the bundled astronaut first; made by
``scripts/extract_real_faces.py``, read isotropic as every landmark file with image sizes) and
synthetic faces (``bb.synthetic_faces``: the canonical face deformed by smooth random fields,
posed and noised, so they flatter the base).

Also: continuity (the largest neighbour-to-neighbour jump of the position map inside the mask
at 1024^2 divided by that at 256^2, of the first real face: about 0.25 for a continuous
surface, about 1 for a seam)
and, for modes with uncertainty, its calibration on the held-out landmarks (share of z errors
within 2 sigma; Spearman correlation of sigma with |z error|).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
from scipy.interpolate import RBFInterpolator
from scipy.ndimage import distance_transform_edt
from scipy.stats import spearmanr

import bezier_batch as bb
from bezier_batch import params, render, surface
from bezier_batch.io import landmarks as landmark_io

MODES = {  # every smoothness explicit, so a name stays true when a default changes
    "canonical": {
        "paper mode": bb.FitConfig.paper(param="canonical"),
        "patch, no base (old default)": bb.FitConfig(
            param="canonical", base="none", fit="patch", smoothness=1e-4, patches=4
        ),
        "patch, canonical base": bb.FitConfig(
            param="canonical", fit="patch", smoothness=1e-4, patches=4
        ),
        "patch, canonical base, auto": bb.FitConfig(
            param="canonical", fit="patch", smoothness="auto", patches=4
        ),
        "coupled, canonical base": bb.FitConfig(
            param="canonical", smoothness=1e-4, patches=4, penalty="differences"
        ),
        "coupled, canonical base, auto, 4x4": bb.FitConfig(
            param="canonical", smoothness="auto", patches=4, penalty="differences"
        ),
        "coupled, canonical base, auto, 6x6": bb.FitConfig(
            param="canonical", smoothness="auto", patches=6, penalty="differences"
        ),
        "coupled, canonical base, auto, 8x8": bb.FitConfig(
            param="canonical", smoothness="auto", patches=8, penalty="differences"
        ),
        "coupled, canonical base, auto, bending, 8x8 (previous default)": bb.FitConfig(
            param="canonical", smoothness="auto", patches=8
        ),
        "coupled, canonical base, auto, bending, 10x10": bb.FitConfig(
            param="canonical", smoothness="auto", patches=10
        ),
        "coupled, canonical base, cv, bending, 8x8": bb.FitConfig(
            param="canonical", smoothness="cv", patches=8
        ),
        "coupled, canonical base, cv, bending, 10x10 (default)": bb.FitConfig(param="canonical"),
    },
    "bbox": {
        "paper mode": bb.FitConfig.paper(),
        "patch (default)": bb.FitConfig(),
        "patch, auto": bb.FitConfig(smoothness="auto"),
        "coupled": bb.FitConfig(fit="coupled"),
        "coupled, auto": bb.FitConfig(fit="coupled", smoothness="auto"),
        "coupled, auto, 6x6": bb.FitConfig(fit="coupled", smoothness="auto", patches=6),
        "canonical base, rendered, auto, 4x4": bb.FitConfig(
            base="canonical", smoothness="auto", patches=4, penalty="differences"
        ),
        "canonical base, rendered, auto, 6x6": bb.FitConfig(
            base="canonical", smoothness="auto", patches=6, penalty="differences"
        ),
        "canonical base, rendered, auto, bending, 8x8 (its previous default)": bb.FitConfig(
            base="canonical", smoothness="auto", patches=8
        ),
        "canonical base, rendered, cv, bending, 10x10 (its default)": bb.FitConfig(
            base="canonical"
        ),
    },
}
REAL = landmark_io.read(Path(__file__).parent / "data" / "real_faces.npz")
RENDER_GRID = 512  # the map that rendered modes' held-out depth is read from
PEERS = [("thin_plate_spline", s) for s in (0.0, 1e-5, 1e-4, 1e-3)] + [
    ("cubic", s) for s in (1e-5, 1e-4, 1e-3, 1e-2)
]


def folds_of(count: int, folds: int, seed: int = 0) -> np.ndarray:
    """(count,) fold of each landmark: the permutation ``holdout_rmse`` uses."""
    return np.random.default_rng(seed).permutation(count) % folds


def prepared(faces: np.ndarray, param: str):
    """(points (F, L, 3), uv (F, L, 2), extent (F,)) of (F, L, 3) image landmarks."""
    points, _, _ = params.prepare(faces, "none")
    uv = params.parameterise(points, bb.FitConfig(param=param))
    uv = np.broadcast_to(uv, points.shape[:2] + (2,))
    lo, hi = params.bounds(points)
    return points, uv, (hi - lo).max(axis=1)


def ours(faces: np.ndarray, config: bb.FitConfig, fold: np.ndarray):
    """Held-out predictions (F, L, 3) (prepared frame) and, each (F, L): the depth channel's
    held-out error (signed; the aligned frame's z with a base), its uncertainty sigma and its
    predictive sigma (a new landmark's spread)."""
    prediction = np.empty(faces.shape)
    depth_error, sigma, predictive = (np.empty(faces.shape[:2]) for _ in range(3))
    for k in np.unique(fold):
        held = fold == k
        result = bb.fit(faces, config, weights=(~held).astype(np.float64))
        if config.rendered:  # the image-aligned map at each landmark's x, y: its depth there
            surface_points = result.points.copy()
            surface_points[..., 2] = rendered_depth(result, result.points)
        else:
            surface_points = result.evaluate_points(result.uv)
        prediction[:, held] = surface_points[:, held]
        error = surface_points - result.points
        if result.nets.alignment is not None and not config.rendered:  # the aligned frame's z
            error = np.einsum("fld,fdi->fli", error, surface.decompose(result.nets.alignment)[1])
        depth_error[:, held] = error[:, held, 2]
        sigma[:, held] = result.uncertainty_points(result.uv)[:, held]
        predictive[:, held] = result.uncertainty_points(result.uv, predictive=True)[:, held]
    return prediction, (depth_error, sigma, predictive)


def rendered_depth(result, points: np.ndarray, size: int = RENDER_GRID) -> np.ndarray:
    """(F, L) depth of a rendered fit's map (``render``) at (F, L, 3) prepared points' x, y:
    bilinear over the four nearest pixel centres inside the mask, weights renormalised (the
    nearest pixel inside the mask where none of the four is)."""
    grid = bb.GridSpec(size)
    maps = result.evaluate(grid, "depth,mask")
    out = np.empty(points.shape[:2])
    for f in range(points.shape[0]):
        outside = maps["mask"][f] == 0
        nearest = distance_transform_edt(outside, return_distances=False, return_indices=True)
        col, row = render.pixel_coordinates(points[f], result.nets.box[f], grid).T
        c0, r0 = np.floor(col).astype(int), np.floor(row).astype(int)
        total, weight = np.zeros(len(col)), np.zeros(len(col))
        for dc, dr in ((0, 0), (1, 0), (0, 1), (1, 1)):
            c, r = np.clip(c0 + dc, 0, size - 1), np.clip(r0 + dr, 0, size - 1)
            w = (1 - np.abs(col - (c0 + dc))) * (1 - np.abs(row - (r0 + dr)))
            w = w * ~outside[r, c]
            total += w * maps["depth"][f, r, c]
            weight += w
        rounded = np.clip(np.rint([row, col]).astype(int), 0, size - 1)
        fallback = maps["depth"][f, *nearest[:, rounded[0], rounded[1]]]
        out[f] = np.where(weight > 0, total / np.maximum(weight, 1e-300), fallback)
    return out


def rbf(points, uv, fold, kernel: str, smoothing: float, displacement: bool):
    """Held-out predictions (F, L, 3) of an RBF fitted to uv -> xyz (or to the displacement
    from the canonical face aligned on the training landmarks)."""
    prediction = np.empty(points.shape)
    base = surface.canonical_points(points.shape[1])
    for k in np.unique(fold):
        held = fold == k
        for f in range(points.shape[0]):
            target, alignment = points[f : f + 1], None
            if displacement:
                alignment = surface.umeyama(base, target, (~held).astype(float))
                target = surface.displacement_targets(target, alignment)
            model = RBFInterpolator(
                uv[f, ~held], target[0, ~held], kernel=kernel, smoothing=smoothing
            )
            guess = model(uv[f, held])[None]
            if displacement:
                guess = surface.compose(alignment, base[held], guess)
            prediction[f, held] = guess[0]
    return prediction


def canonical_alone(points, fold):
    """Held-out predictions of the aligned canonical face, not fitted at all."""
    prediction = np.empty(points.shape)
    base = surface.canonical_points(points.shape[1])
    for k in np.unique(fold):
        held = fold == k
        alignment = surface.umeyama(base, points, (~held).astype(float))
        zero = np.zeros((points.shape[0], int(held.sum()), 3))
        prediction[:, held] = surface.compose(alignment, base[held], zero)
    return prediction


def summary(prediction, points, extent, calibration=None) -> dict:
    """Median relative 3-D and z errors over all (face, landmark) pairs, and the uncertainty's
    calibration: the share of depth errors within 2 sigma (the surface's sigma, and the
    predictive one that adds the landmark noise) and Spearman's rho of each sigma with |error|
    (a held-out landmark's error is a new landmark's: the predictive sigma is its forecast)."""
    error = prediction - points
    row = {
        "error_3d": float(np.median(np.linalg.norm(error, axis=-1) / extent[:, None])),
        "error_z": float(np.median(np.abs(error[..., 2]) / extent[:, None])),
    }
    if calibration is not None:
        depth_error, sigma, predictive = (np.abs(a) for a in calibration)
        row["within_2_sigma"] = float(np.mean(depth_error <= 2 * sigma))
        row["within_2_sigma_predictive"] = float(np.mean(depth_error <= 2 * predictive))
        rho = spearmanr(sigma.ravel(), depth_error.ravel()).statistic
        row["spearman_sigma_error"] = float(rho)
        rho = spearmanr(predictive.ravel(), depth_error.ravel()).statistic
        row["spearman_predictive_error"] = float(rho)
    return row


#: Face Mesh's inner-lip loop: its upper and lower halves are 0.003 apart in the canonical UV
#: but up to 0.6 cm apart in 3-D, so any surface over UV is steep there (the mouth's crease).
INNER_LIPS = (78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308, 415, 310, 311, 312, 13, 82)


def jump_ratio(face: np.ndarray, config: bb.FitConfig, skip_lips: bool = False) -> float:
    """Largest neighbour jump of the position map inside the mask, 1024^2 over 256^2;
    ``skip_lips`` leaves out pixels within 0.01 (uv) of the inner lips' landmarks."""
    result = bb.fit(face, config)
    jumps = []
    for size in (256, 1024):
        maps = result.evaluate(size, "position,mask")
        position, mask = maps["position"][0], maps["mask"][0] > 0
        if skip_lips:
            lips = params.canonical_face().uv[list(INNER_LIPS)]
            uv = surface.grid_points(bb.GridSpec(size))
            near = np.linalg.norm(uv[:, :, None] - lips, axis=-1).min(axis=-1) < 0.01
            mask &= ~near
        across = np.linalg.norm(np.diff(position, axis=1), axis=-1)[mask[:, 1:] & mask[:, :-1]]
        down = np.linalg.norm(np.diff(position, axis=0), axis=-1)[mask[1:] & mask[:-1]]
        jumps.append(max(across.max(), down.max()))
    return float(jumps[1] / jumps[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--synthetic", type=int, default=32, help="synthetic faces (default 32)")
    parser.add_argument("--params", default="canonical,bbox")
    parser.add_argument("--sets", default="real,synthetic", help="face sets (default both)")
    parser.add_argument("--out", type=Path, help="write OUT.json and OUT.md")
    parser.add_argument(
        "--modes", help="only our modes whose name contains this text, and no peers (a quick look)"
    )
    args = parser.parse_args()
    sets = {}
    if "real" in args.sets.split(","):
        sets[f"{len(REAL.ids)} real"] = REAL.frame()
    if "synthetic" in args.sets.split(",") and args.synthetic > 0:
        sets["synthetic"] = bb.synthetic_faces(args.synthetic, seed=17)
    rows = []
    started = time.perf_counter()
    for set_name, faces in sets.items():
        fold = folds_of(faces.shape[1], args.folds)
        for param in args.params.split(","):
            points, uv, extent = prepared(faces, param)

            def add(
                mode, prediction, calibration=None, extra=None, at=(set_name, param, points, extent)
            ):
                row = {"faces": at[0], "param": at[1], "mode": mode}
                row.update(summary(prediction, at[2], at[3], calibration))
                row.update(extra or {})
                rows.append(row)
                print(json.dumps(row), flush=True)

            for mode, config in MODES[param].items():
                if args.modes and args.modes not in mode:
                    continue
                prediction, calibration = ours(faces, config, fold)
                extra = {"config": config.to_dict()}
                if set_name.endswith("real"):
                    extra["jump_ratio"] = jump_ratio(faces[0], config)
                    if param == "canonical":
                        extra["jump_ratio_off_lips"] = jump_ratio(faces[0], config, True)
                add(mode, prediction, calibration, extra)
            if args.modes:
                continue
            if param == "canonical":
                add("canonical face alone (aligned, not fitted)", canonical_alone(points, fold))
            for kernel, smoothing in PEERS:
                for displacement in (False, True) if param == "canonical" else (False,):
                    name = f"RBF {kernel} s={smoothing:g}" + (" on displacement" * displacement)
                    add(name, rbf(points, uv, fold, kernel, smoothing, displacement))
    if args.out:
        meta = {
            "sets": args.sets,
            "machine": platform.processor() or platform.machine(),
            "folds": args.folds,
            "synthetic_faces": args.synthetic,
            "seconds": time.perf_counter() - started,
        }
        args.out.with_suffix(".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
        args.out.with_suffix(".md").write_text(markdown(rows))


def markdown(rows: list[dict]) -> str:
    """One table per (faces, param): mode, 3-D error, z error, continuity, calibration."""
    out = []
    for key in dict.fromkeys((r["faces"], r["param"]) for r in rows):
        out += [
            f"\n### {key[0]} faces, `{key[1]}` uv\n",
            "| mode | 3-D error | z error | jump ratio | off the lips | within 2σ (surface / "
            "predictive) | Spearman σ, err (surface / predictive) |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for r in rows:
            if (r["faces"], r["param"]) != key:
                continue
            cells = [
                r["mode"],
                f"{r['error_3d']:.4f}",
                f"{r['error_z']:.4f}",
                f"{r['jump_ratio']:.2f}" if "jump_ratio" in r else "",
                f"{r['jump_ratio_off_lips']:.2f}" if "jump_ratio_off_lips" in r else "",
                f"{r['within_2_sigma']:.1%} / {r['within_2_sigma_predictive']:.1%}"
                if "within_2_sigma" in r
                else "",
                " / ".join(
                    f"{r[k]:.2f}"
                    for k in ("spearman_sigma_error", "spearman_predictive_error")
                    if k in r
                ),
            ]
            out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    main()

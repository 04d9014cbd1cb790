"""Synthetic faces: the canonical face with random smooth deformations, poses and noise."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io.atomic import atomic_path
from .params import canonical_landmarks


def synthetic_faces(count: int, seed: int = 0, noise: float = 1e-3) -> np.ndarray:
    """(count, 468, 3) float64 landmarks in MediaPipe's normalised image coordinates.

    Each face is the canonical face, deformed by a random low-order polynomial field (smooth,
    a few percent of the face's size), rotated by up to 10 degrees about each axis, scaled by
    0.8..1.2, shifted inside the image, with Gaussian noise of ``noise`` (image units) added.
    """
    rng = np.random.default_rng(seed)
    base = canonical_landmarks()
    centre = base.mean(axis=0)
    local = (base - centre) / np.ptp(base[:, 0])  # about [-0.5, 0.5] across the face
    x, y = local[:, 0], local[:, 1]
    monomials = np.stack([x, y, x * y, x**2, y**2, x**2 * y, x * y**2])  # (7, 468)
    field = np.einsum("fdm,ml->fld", rng.normal(0.0, 0.04, (count, 3, 7)), monomials)
    shape = local + field
    angles = np.deg2rad(rng.uniform(-10.0, 10.0, (count, 3)))
    rotated = np.einsum("fij,flj->fli", _rotations(angles), shape)
    size = np.ptp(base[:, 0]) * rng.uniform(0.8, 1.2, (count, 1, 1))
    shift = rng.uniform(-0.1, 0.1, (count, 1, 3)) * np.array([1.0, 1.0, 0.0])
    faces = centre + shift + rotated * size
    return faces + rng.normal(0.0, noise, faces.shape)


def _rotations(angles: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotation matrices Rz @ Ry @ Rx from (F, 3) angles in radians."""
    cx, cy, cz = np.cos(angles).T
    sx, sy, sz = np.sin(angles).T
    one, zero = np.ones_like(cx), np.zeros_like(cx)
    rx = np.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).reshape(-1, 3, 3)
    ry = np.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).reshape(-1, 3, 3)
    rz = np.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).reshape(-1, 3, 3)
    return rz @ ry @ rx


def write_synthetic(
    path: str | Path, count: int, seed: int = 0, noise: float = 1e-3, slice_faces: int = 4096
) -> None:
    """Write ``count`` synthetic faces to an (count, 468, 3) float64 .npy, atomically, one
    slice of ``slice_faces`` at a time (a run of any size stays within memory)."""
    path = Path(path)
    with atomic_path(path) as temp:
        out = np.lib.format.open_memmap(temp, mode="w+", dtype=np.float64, shape=(count, 468, 3))
        for index, lo in enumerate(range(0, count, slice_faces)):
            hi = min(lo + slice_faces, count)
            out[lo:hi] = synthetic_faces(hi - lo, seed=seed * 1_000_003 + index, noise=noise)
        out.flush()
        del out

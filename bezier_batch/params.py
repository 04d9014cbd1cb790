"""Prepare landmarks and parameterise them into [0, 1]^2 (DESIGN steps 1-2).

Input landmarks are MediaPipe's normalised image coordinates: x right and y down in [0, 1] of
the image, z a relative depth (smaller is nearer the camera). ``prepare`` negates y and z, which
gives a right-handed frame with x right, y up and z toward the camera (the nose tip has the
largest z), then centres each face on its centroid and optionally normalises its scale.
MediaPipe normalises x by the image's width and y by its height, so a face found in a non-square
photograph is stretched in those coordinates; ``isotropic`` undoes that where the image size is
known (landmark files with ``image_sizes``, as ``bezier-batch landmarks`` writes them).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from .config import FitConfig

MESH_LANDMARKS = 468  # MediaPipe Face Mesh; 478 with iris refinement (468..477 are ignored)
IRIS_LANDMARKS = 478
EYE_CORNERS = (33, 263)  # outer eye corners, for interocular normalisation


class FaceError(ValueError):
    """A face's landmarks cannot be fitted; the message names the face and the problem."""

    def __init__(self, face: str, problem: str):
        super().__init__(f"face {face!r}: {problem}")
        self.face = face
        self.problem = problem


@dataclass(frozen=True)
class CanonicalFace:
    """MediaPipe's canonical face model (Apache-2.0), in landmark order.

    ``xyz`` (468, 3) cm, y up, z toward the viewer; ``uv`` (468, 2) texture coordinates with v up
    (the file's v points down; it is flipped here so u, v match x, y); ``triangles`` (898, 3).
    """

    xyz: np.ndarray
    uv: np.ndarray
    triangles: np.ndarray


@lru_cache(maxsize=1)
def canonical_face() -> CanonicalFace:
    text = (
        resources.files("bezier_batch.data")
        .joinpath("geometry_pipeline_metadata_landmarks.pbtxt")
        .read_text()
    )
    vertices = np.array(re.findall(r"vertex_buffer:\s*([-+\d.eE]+)", text), float).reshape(-1, 5)
    triangles = np.array(re.findall(r"index_buffer:\s*(\d+)", text), np.int64).reshape(-1, 3)
    uv = np.column_stack([vertices[:, 3], 1.0 - vertices[:, 4]])
    for array in (vertices, uv, triangles):
        array.setflags(write=False)
    return CanonicalFace(vertices[:, :3], uv, triangles)


@lru_cache(maxsize=1)
def outline_indices() -> np.ndarray:
    """Landmark indices of the face mesh's outer boundary loop (the face oval), in order."""
    tri = canonical_face().triangles
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = unique[counts == 1]
    # Chain boundary edges into loops; keep the longest (the outer oval, not the eyes or lips).
    neighbours: dict[int, list[int]] = {}
    for a, b in boundary:
        neighbours.setdefault(int(a), []).append(int(b))
        neighbours.setdefault(int(b), []).append(int(a))
    loops, seen = [], set()
    for start in neighbours:
        if start in seen:
            continue
        loop, prev, node = [start], None, start
        seen.add(start)
        while True:
            nxt = next((n for n in neighbours[node] if n != prev and n not in seen), None)
            if nxt is None:
                break
            loop.append(nxt)
            seen.add(nxt)
            prev, node = node, nxt
        loops.append(loop)
    out = np.array(max(loops, key=len), np.int64)
    out.setflags(write=False)
    return out


def canonical_landmarks() -> np.ndarray:
    """The canonical face as a (468, 3) landmark array in MediaPipe's normalised coordinates."""
    xyz = canonical_face().xyz
    scale = 2.0 * np.ptp(xyz[:, 0])  # face spans half the image width
    return np.column_stack([0.5 + xyz[:, 0] / scale, 0.5 - xyz[:, 1] / scale, -xyz[:, 2] / scale])


def sample_faces() -> dict[str, np.ndarray]:
    """Bundled faces: id -> (468, 3) landmarks (the canonical face, the astronaut photograph)."""
    with resources.files("bezier_batch.data").joinpath("astronaut_landmarks.npy").open("rb") as f:
        astronaut = np.load(f)
    return {"canonical": canonical_landmarks(), "astronaut": astronaut}


def check_face(landmarks: np.ndarray, face: str, param: str) -> None:
    """Raise FaceError unless ``landmarks`` (L, 3) is a fittable face for ``param``."""
    if landmarks.ndim != 2 or landmarks.shape[-1] != 3:
        raise FaceError(face, f"landmarks must have shape (L, 3), got {landmarks.shape}")
    count = landmarks.shape[0]
    if count == 0:
        raise FaceError(face, "no landmarks (empty array)")
    if param != "given" and count not in (MESH_LANDMARKS, IRIS_LANDMARKS):
        raise FaceError(
            face,
            f"expected {MESH_LANDMARKS} (or {IRIS_LANDMARKS}) MediaPipe Face Mesh landmarks, got "
            f"{count}; pass your own (u, v) with param='given' for other landmark sets",
        )
    if not np.isfinite(landmarks).all():
        rows = np.flatnonzero(~np.isfinite(landmarks).all(axis=1))
        raise FaceError(
            face,
            f"{rows.size} landmark(s) are NaN or inf (first: index {rows[0]}, "
            f"value {landmarks[rows[0]].tolist()})",
        )
    scale = max(float(np.abs(landmarks).max()), 1e-12)
    for axis, name in enumerate("xy"):
        column = landmarks[:, axis]  # one column at a time: axis-0 reductions are slow here
        extent = float(column.max() - column.min())
        if extent <= 1e-9 * scale:
            raise FaceError(face, f"degenerate face: all {name} are equal (extent {extent:g})")


def face_problems(faces: list[np.ndarray], ids: list[str], param: str) -> list[str | None]:
    """``check_face``'s problem with each (L, 3) face, None for the fittable ones; faces of one
    shape are checked together (finite, not degenerate), only the failing ones one by one."""
    problems: list[str | None] = [None] * len(faces)
    shapes: dict[tuple, list[int]] = {}
    for index, face in enumerate(faces):
        shapes.setdefault(face.shape, []).append(index)
    for shape, members in shapes.items():
        counted = param == "given" or shape[:1] in ((MESH_LANDMARKS,), (IRIS_LANDMARKS,))
        suspect = members  # shapes that check_face refuses: each face gets its message
        if counted and len(shape) == 2 and shape[-1] == 3 and shape[0] > 0:
            # np.array of same-shape arrays: 15x faster than np.stack; NaN and inf carry
            lo, hi = bounds(np.array([faces[i] for i in members]), axes=3)
            finite = np.isfinite(lo).all(axis=1) & np.isfinite(hi).all(axis=1)
            scale = np.maximum(np.maximum(np.abs(lo), np.abs(hi)).max(axis=1), 1e-12)
            flat = ((hi - lo)[:, :2] <= 1e-9 * scale[:, None]).any(axis=1)
            suspect = [i for i, bad in zip(members, ~finite | flat, strict=True) if bad]
        for index in suspect:
            try:
                check_face(faces[index], ids[index], param)
            except FaceError as exc:
                problems[index] = exc.problem
    return problems


def isotropic_factors(image_sizes: np.ndarray) -> np.ndarray:
    """(..., 3) factors x W / M, y H / M, z W / M (M = max(W, H)) of (..., 2) image widths and
    heights: ``landmarks * factors[..., None, :]`` puts MediaPipe's per-axis normalised image
    coordinates (z on x's scale) in one isotropic frame, every axis in units of the image's
    larger side; a square image's factors are 1."""
    size = np.asarray(image_sizes, np.float64)
    width, height = size[..., 0], size[..., 1]
    return np.stack([width, height, width], axis=-1) / np.maximum(width, height)[..., None]


def isotropic(landmarks: np.ndarray, image_sizes: np.ndarray) -> np.ndarray:
    """(..., L, 3) landmarks of images of (..., 2) width and height in pixels, each axis in units
    of its image's larger side (``isotropic_factors``): a face of a 2:3 portrait keeps its
    shape instead of being 1.5 times too wide. ``bb.fit`` takes landmarks in any isotropic frame
    (pixels too); the files that carry image sizes are converted on reading."""
    return np.asarray(landmarks, np.float64) * isotropic_factors(image_sizes)[..., None, :]


def bounds(points: np.ndarray, axes: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Per face, the least and the greatest of the first ``axes`` coordinates of (F, L, D)
    points: (lo, hi), each (F, axes). (Reduces a transposed copy: NumPy reduces a short last
    axis of (F, L, D) along L about ten times slower.)"""
    columns = np.ascontiguousarray(np.moveaxis(points[..., :axes], -1, 1))  # (F, axes, L)
    return columns.min(axis=2), columns.max(axis=2)


FLIP = np.array([1.0, -1.0, -1.0])  # image x right, y down, z away -> x right, y up, z toward


def prepare(landmarks: np.ndarray, normalise: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flip, centre and normalise (F, L, 3) landmarks (L <= 468 kept from iris input).

    Returns (points (F, L, 3) float64, centroid (F, 3) in the flipped frame, scale (F,)) with
    points = (flip(landmarks) - centroid) / scale.
    """
    return prepare_bounded(landmarks, normalise)[:3]


def prepare_bounded(landmarks: np.ndarray, normalise: str):
    """``prepare``, the prepared points' x and y as rows and their bounds: (points, centroid,
    scale, rows (F, 2, L), lo (F, 2), hi (F, 2)), lo and hi equal to ``bounds(points)`` (found
    from the landmarks' bounds: each step of the preparation is monotone, so the extreme
    landmarks stay the extreme points).

    Works on the transposed (F, 3, L) copy that the reductions need, each step in place over
    whole rows of a face (NumPy's loops are several times slower along a last axis of 3), and
    gives the same values as the column-wise steps, operation for operation."""
    points = np.asarray(landmarks, np.float64)
    if points.shape[1] == IRIS_LANDMARKS:
        points = points[:, :MESH_LANDMARKS]
    faces = points.shape[0]
    # (F, 3, L), always a copy (the steps below work in place): fast reductions
    columns = np.array(np.moveaxis(points, -1, 1), order="C")
    mean = columns.mean(axis=2)
    centroid = mean * FLIP  # the mean of the flipped: negation is exact
    low, high = columns[:, :2].min(axis=2), columns[:, :2].max(axis=2)
    lo = np.stack([low[:, 0], -high[:, 1]], axis=1) - centroid[:, :2]  # y flips: max -> min
    hi = np.stack([high[:, 0], -low[:, 1]], axis=1) - centroid[:, :2]
    if normalise == "bbox":
        scale = (hi - lo).max(axis=1)
    elif normalise == "interocular":
        a, b = EYE_CORNERS
        corners = points[:, [a, b]] * FLIP - centroid[:, None]
        scale = np.linalg.norm(corners[:, 0] - corners[:, 1], axis=-1)
    else:
        scale = np.ones(faces)
    # flipped and centred in one step, in place: x - c_x, and -y - c_y (c_y = -mean y) as
    # mean y - y, the same sum
    np.subtract(columns[:, :1], mean[:, :1, None], out=columns[:, :1])
    np.subtract(mean[:, 1:, None], columns[:, 1:], out=columns[:, 1:])
    if normalise != "none":  # x / 1 is x
        columns /= scale[:, None, None]
    prepared = np.ascontiguousarray(np.moveaxis(columns, 1, -1))  # (F, L, 3)
    rows = columns[:, :2]
    if normalise != "none":
        if np.isfinite(scale).all() and (scale > 0).all():
            lo, hi = lo / scale[:, None], hi / scale[:, None]
        else:  # a degenerate scale: no longer monotone
            lo, hi = rows.min(axis=2), rows.max(axis=2)
    return prepared, centroid, scale, rows, lo, hi


def parameterise(
    points: np.ndarray,
    config: FitConfig,
    uv: np.ndarray | None = None,
    box: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """(u, v) of each landmark: (F, L, 2) per face (``bbox``, ``given``) or (L, 2) shared.

    ``bbox``: x, y normalised by each face's bounding box (``box``: (rows (F, 2, L), lo (F, 2),
    hi (F, 2)) when known: the points' x and y as rows and ``bounds(points)``). ``canonical``,
    and ``bbox`` with a canonical base (``config.rendered``: the surface lives over the canonical
    UV, its maps over the box): MediaPipe's canonical UV of each landmark index, the same for
    every face. ``given``: ``uv``
    as passed, (L, 2) or (F, L, 2) in [0, 1].
    """
    if config.param == "bbox" and not config.rendered:
        if box is None:
            columns = np.ascontiguousarray(np.moveaxis(points[..., :2], -1, 1))  # (F, 2, L)
            lo, hi = columns.min(axis=2, keepdims=True), columns.max(axis=2, keepdims=True)
        else:
            columns, lo, hi = box[0], box[1][:, :, None], box[2][:, :, None]
        uv = np.empty((columns.shape[0], columns.shape[2], 2))
        np.divide(columns - lo, hi - lo, out=np.moveaxis(uv, -1, 1))  # straight into (F, L, 2)
        return uv
    if config.param == "canonical" or config.rendered:
        return canonical_face().uv[: points.shape[1]].copy()
    if uv is None:
        raise ValueError("param='given' needs uv: an (L, 2) or (F, L, 2) array in [0, 1]")
    uv = np.asarray(uv, np.float64)
    if uv.shape[-2:] != points.shape[-2:-1] + (2,) or uv.ndim not in (2, 3):
        raise ValueError(
            f"uv must have shape (L, 2) or (F, L, 2) with L={points.shape[1]}, got {uv.shape}"
        )
    if uv.ndim == 3 and uv.shape[0] != points.shape[0]:
        raise ValueError(f"uv has {uv.shape[0]} faces, landmarks have {points.shape[0]}")
    if not (np.isfinite(uv).all() and uv.min() >= 0.0 and uv.max() <= 1.0):
        raise ValueError("uv must be finite and inside [0, 1]")
    return uv


def outline(uv: np.ndarray) -> np.ndarray:
    """The face region's boundary polygon in (u, v): (F, B, 2) or (1, B, 2) for shared uv.

    Face Mesh landmarks use the mesh's outer boundary loop; other landmark sets use their convex
    hull (padded by repeating its last vertex so every face has B vertices).
    """
    faces = uv[None] if uv.ndim == 2 else uv
    if faces.shape[1] == MESH_LANDMARKS:
        return faces[:, outline_indices()]
    hulls = [_convex_hull(face) for face in faces]
    size = max(len(h) for h in hulls)
    return np.stack([np.concatenate([h, np.repeat(h[-1:], size - len(h), axis=0)]) for h in hulls])


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (Andrew's monotone chain) of (N, 2) points."""
    pts = np.unique(points, axis=0)
    if len(pts) < 3:
        return pts

    def half(seq: np.ndarray) -> list:
        chain: list = []
        for p in seq:
            while len(chain) >= 2 and _turn(chain[-2], chain[-1], p) <= 0:
                chain.pop()
            chain.append(p)
        return chain[:-1]

    return np.array(half(pts) + half(pts[::-1]))


def _turn(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """z of (b - a) x (c - a): > 0 for a left turn."""
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def inside_polygon(u: np.ndarray, v: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd test on a grid: (H, W) bool, True where (u[j], v[i]) is inside the (B, 2) polygon.

    u (W,) must be increasing. Each polygon edge that straddles row i's v crosses it at one x;
    a pixel is inside when an odd number of crossings lie left of it. Counting crossings by a
    histogram of their column positions and a cumulative sum costs O(H B + H W), not O(H W B).
    """
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    rows = v[:, None]
    straddles = (y0 > rows) != (y1 > rows)  # (H, B)
    with np.errstate(divide="ignore", invalid="ignore"):
        cross_x = x0 + (rows - y0) * (x1 - x0) / (y1 - y0)
    first_right = np.searchsorted(u, np.where(straddles, cross_x, np.inf), side="right")
    counts = np.zeros((v.size, u.size + 1), np.int64)
    row_index = np.broadcast_to(np.arange(v.size)[:, None], first_right.shape)
    np.add.at(counts, (row_index[straddles], first_right[straddles]), 1)
    return np.cumsum(counts, axis=1)[:, :-1] % 2 == 1

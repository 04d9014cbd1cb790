"""Face Mesh landmarks from photographs, through MediaPipe (the optional ``mediapipe`` extra).

``pip install "bezier-batch[mediapipe]"`` brings mediapipe 0.10.21, the newest release that
bundles the Face Mesh model and so runs offline. It pins numpy<2: where your main environment
needs numpy 2, install the extra in a virtual environment of its own, extract there, and fit
the landmark file anywhere. Only this module imports mediapipe, and only when it is used.

Landmarks stay as MediaPipe gives them (what the fit's prepare step expects): x by the image
width, y by its height (down), z a relative depth on the scale of x; (F, 468, 3) per image, or
(F, 478, 3) with ``refine`` (the iris landmarks).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io.landmarks import IMAGE_SUFFIXES

INSTALL = 'pip install "bezier-batch[mediapipe]"'
WHY_SEPARATE = (
    "in a virtual environment of its own when this one needs numpy 2 (mediapipe 0.10.21, the "
    "newest release that bundles the Face Mesh model and so runs offline, pins numpy<2)"
)


class ExtractionUnavailable(RuntimeError):
    """mediapipe or Pillow cannot be imported here; the message says how to install them."""


@dataclass(frozen=True)
class Extraction:
    """Faces found in images: ``ids`` (F) ``stem#k`` with k counting faces left to right,
    ``landmarks`` (F, L, 3) normalised, ``image_sizes`` (F, 2) width and height in pixels,
    ``sources`` (F) image paths, and ``skipped``: image path -> why no face came from it."""

    ids: list[str]
    landmarks: np.ndarray
    image_sizes: np.ndarray
    sources: list[str]
    skipped: dict[str, str]


class FaceMesh:
    """MediaPipe Face Mesh on still images: ``landmarks(image)`` gives (F, L, 3), faces left to
    right, L = 468 or 478 with ``refine``. A context manager (or call ``close``)."""

    def __init__(self, *, refine: bool = False, max_faces: int = 4, min_confidence: float = 0.5):
        if not isinstance(max_faces, int) or max_faces < 1:
            raise ValueError(f"max_faces must be a whole number >= 1, got {max_faces!r}")
        if not 0 < min_confidence <= 1:
            raise ValueError(f"min_confidence must be in (0, 1], got {min_confidence!r}")
        try:
            from mediapipe.python.solutions import face_mesh
        except ImportError as exc:
            raise ExtractionUnavailable(
                f"extracting landmarks needs mediapipe 0.10.21 ({exc}): {INSTALL}, {WHY_SEPARATE}"
            ) from None
        self.count = (
            face_mesh.FACEMESH_NUM_LANDMARKS_WITH_IRISES
            if refine
            else face_mesh.FACEMESH_NUM_LANDMARKS
        )
        self.min_confidence = min_confidence
        self._mesh = face_mesh.FaceMesh(
            static_image_mode=True,
            max_num_faces=max_faces,
            refine_landmarks=refine,
            min_detection_confidence=min_confidence,
        )

    def landmarks(self, image: np.ndarray) -> np.ndarray:
        """(F, L, 3) float64 landmarks of an (H, W, 3) uint8 RGB image; F = 0 without a face."""
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(
                f"an image must be an (H, W, 3) uint8 RGB array, got {image.dtype} {image.shape}: "
                "read files with bezier_batch.extract.read_image"
            )
        found = self._mesh.process(np.ascontiguousarray(image)).multi_face_landmarks or []
        faces = [np.array([(p.x, p.y, p.z) for p in face.landmark]) for face in found]
        faces.sort(key=lambda face: (face[:, 0].mean(), face[:, 1].mean()))
        return np.stack(faces) if faces else np.empty((0, self.count, 3))

    def close(self) -> None:
        self._mesh.close()

    def __enter__(self) -> FaceMesh:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_image(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of an image file, turned upright by its EXIF orientation."""
    try:
        from PIL import Image, ImageOps
    except ImportError as exc:
        raise ExtractionUnavailable(f"reading images needs Pillow ({exc}): {INSTALL}") from None
    try:
        with Image.open(path) as image:
            return np.asarray(ImageOps.exif_transpose(image).convert("RGB"))
    except Image.DecompressionBombError as exc:
        raise ValueError(str(exc)) from None


def expand_images(inputs: Sequence[str | Path]) -> list[Path]:
    """Input paths with folders replaced by their image files (sorted, by IMAGE_SUFFIXES),
    each path once; other paths are kept, so extract() records what is wrong with them."""
    paths: list[Path] = []
    for item in map(Path, inputs):
        if item.is_dir():
            paths.extend(
                sorted(
                    p for p in item.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
                )
            )
        else:
            paths.append(item)
    unique = {p.resolve(): p for p in reversed(paths)}  # the first mention of a file wins
    return [p for p in paths if unique[p.resolve()] is p]


def _id_bases(paths: list[Path]) -> list[str]:
    """Each image's id base: its stem, or where stems collide its path from the inputs'
    common folder (``a/photo.jpg``)."""
    stems = [p.stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    resolved = [p.resolve() for p in paths]
    common = Path(os.path.commonpath([p.parent for p in resolved]))
    return [p.relative_to(common).as_posix() for p in resolved]


def _recorded(path: Path, relative_to: str | Path | None) -> str:
    if relative_to is None:
        return str(path)
    try:
        return os.path.relpath(path.resolve(), Path(relative_to).resolve())
    except ValueError:  # another drive (Windows): no relative path
        return str(path.resolve())


def extract(
    images: Sequence[str | Path], mesh: FaceMesh, *, relative_to: str | Path | None = None
) -> Extraction:
    """The faces in image files, in input order; unreadable images and images without a face
    go to ``skipped`` with the reason. ``relative_to``: record sources relative to this folder
    (the landmark file's, so that the file and the photographs can move together)."""
    paths = list(map(Path, images))
    ids, faces, sizes, sources, skipped = [], [], [], [], {}
    for path, base in zip(paths, _id_bases(paths), strict=True):
        source = _recorded(path, relative_to)
        try:
            pixels = read_image(path)
        except FileNotFoundError:
            skipped[source] = "no such file"
            continue
        except (OSError, ValueError) as exc:
            skipped[source] = f"not a readable image ({exc})"
            continue
        found = mesh.landmarks(pixels)
        if not len(found):
            skipped[source] = (
                f"no face found (MediaPipe Face Mesh, detection confidence {mesh.min_confidence})"
            )
            continue
        ids += [f"{base}#{k}" for k in range(len(found))]
        faces.append(found)
        sizes += [(pixels.shape[1], pixels.shape[0])] * len(found)
        sources += [source] * len(found)
    landmarks = np.concatenate(faces) if faces else np.empty((0, mesh.count, 3))
    return Extraction(ids, landmarks, np.array(sizes, np.int64).reshape(-1, 2), sources, skipped)

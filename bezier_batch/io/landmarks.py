"""Landmark files in: ``.npy`` and ``.npz`` arrays of shape (L, 3) or (F, L, 3).

Face ids: the file's stem for one face, ``stem#k`` for face k of a batch, or the strings of an
``ids`` array stored beside ``landmarks`` in an ``.npz``.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SUFFIXES = (".npy", ".npz")


class LandmarkFileError(ValueError):
    """A landmark file cannot be read; the message names the file and the problem."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


@dataclass(frozen=True)
class LandmarkFile:
    """The faces of one file: ``landmarks`` (F, L, 3) float64 and their ``ids``."""

    path: Path
    ids: list[str]
    landmarks: np.ndarray


def read(path: str | Path) -> LandmarkFile:
    """Read one landmark file; raises LandmarkFileError naming the file and the problem."""
    path = Path(path)
    if not path.exists():
        raise LandmarkFileError(path, "no such file")
    if path.suffix not in SUFFIXES:
        raise LandmarkFileError(path, f"unsupported format {path.suffix!r}: use .npy or .npz")
    if path.stat().st_size == 0:
        raise LandmarkFileError(path, "the file is empty")
    ids = None
    try:
        if path.suffix == ".npy":
            array = np.load(path, allow_pickle=False)
        else:
            with np.load(path, allow_pickle=False) as archive:
                keys = [k for k in archive.files if k != "ids"]
                if "landmarks" in archive.files:
                    keys = ["landmarks"]
                if len(keys) != 1:
                    raise LandmarkFileError(
                        path,
                        "expected one array named 'landmarks' (and optional 'ids'), "
                        f"got {archive.files}",
                    )
                array = archive[keys[0]]
                ids = archive["ids"] if "ids" in archive.files else None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        if isinstance(exc, LandmarkFileError):
            raise
        raise LandmarkFileError(path, f"not a readable {path.suffix} array ({exc})") from None
    if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
        raise LandmarkFileError(path, f"landmarks must be real numbers, got dtype {array.dtype}")
    if array.size == 0:
        raise LandmarkFileError(path, f"no landmarks (empty array of shape {array.shape})")
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or array.shape[-1] != 3:
        raise LandmarkFileError(
            path, f"landmarks must have shape (L, 3) or (F, L, 3), got {array.shape[-array.ndim :]}"
        )
    if ids is None:
        ids = (
            [path.stem] if array.shape[0] == 1 else [f"{path.stem}#{k}" for k in range(len(array))]
        )
    else:
        ids = [str(i) for i in np.asarray(ids).ravel()]
        if len(ids) != len(array) or len(set(ids)) != len(ids):
            raise LandmarkFileError(
                path, f"'ids' must hold {len(array)} distinct ids, got {len(ids)}"
            )
    return LandmarkFile(path, ids, array.astype(np.float64))


def expand(inputs: list[str | Path]) -> list[Path]:
    """Input paths with directories replaced by their .npy/.npz files (sorted)."""
    paths: list[Path] = []
    for item in map(Path, inputs):
        if item.is_dir():
            paths.extend(sorted(p for p in item.iterdir() if p.suffix in SUFFIXES))
        else:
            paths.append(item)
    return paths

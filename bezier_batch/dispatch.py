"""The batch pipeline: faces in chunks through fit, evaluate and the writers, with a manifest.

Data flows one way: sources -> validation -> backend.fit -> backend.evaluate -> io writers ->
manifest. Failures are isolated per face (a ``failed`` row with the reason); every file is
written atomically; a re-run skips faces whose manifest row is ``ok`` and whose files exist.
"""

from __future__ import annotations

import errno
import json
import re
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._version import __version__
from .api import FitResult, fit
from .backends import Backend, get_backend
from .config import FitConfig
from .io import atomic, manifest
from .io.landmarks import LandmarkFileError, expand, read
from .io.outputs import FaceOutput, OutputOptions, write_face
from .params import FaceError, check_face


class DiskFullError(OSError):
    """The output disk is full: the run stops; the manifest stays consistent."""


@dataclass(frozen=True)
class Face:
    """One face to process: ``landmarks`` (L, 3), or ``problem`` when it could not be read."""

    id: str
    landmarks: np.ndarray | None = None
    problem: str | None = None


@dataclass
class Summary:
    """What a run did: counts and the manifest's path."""

    directory: Path
    ok: int = 0
    failed: int = 0
    skipped: int = 0
    rows: list[dict] = field(default_factory=list)

    @property
    def total(self) -> int:
        return self.ok + self.failed + self.skipped


def faces_from_files(inputs: Iterable[str | Path]) -> Iterator[Face]:
    """Faces of landmark files and directories; an unreadable file yields one failed Face."""
    for path in expand(list(inputs)):
        try:
            batch = read(path)
        except LandmarkFileError as exc:
            yield Face(Path(path).stem, problem=str(exc))
            continue
        for face_id, landmarks in zip(batch.ids, batch.landmarks, strict=True):
            yield Face(face_id, landmarks)


def faces_from_array(landmarks: np.ndarray, ids: list[str] | None = None) -> Iterator[Face]:
    """Faces of an (F, L, 3) array (ids default to the index)."""
    ids = ids or [str(i) for i in range(len(landmarks))]
    for face_id, face in zip(ids, landmarks, strict=True):
        yield Face(face_id, np.asarray(face, np.float64))


def safe_name(face_id: str) -> str:
    """A file-name stem for a face id: characters other than letters, digits, . _ - become _."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", face_id) or "_"


def run(
    faces: Iterable[Face],
    directory: str | Path,
    config: FitConfig | None = None,
    options: OutputOptions | None = None,
    *,
    backend: str | Backend = "numpy",
    chunk: int = 64,
    overwrite: bool = False,
    progress: bool | None = None,
) -> Summary:
    """Fit, evaluate and write every face into ``directory``; returns the run's Summary.

    Writes ``config.json`` (the effective configuration) and appends ``manifest.jsonl``. Faces
    already ``ok`` in the manifest with their files present are skipped unless ``overwrite``.
    Raises DiskFullError when the disk fills (rows written so far stay valid).
    """
    config = config or FitConfig()
    options = options or OutputOptions()
    engine = get_backend(backend)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    atomic.remove_partials(directory)
    _write_config(directory, config, options, engine)
    done = {} if overwrite else _completed(directory)
    summary = Summary(directory)
    bar = _progress_bar(progress)
    with manifest.Manifest(directory) as rows:
        for batch in _chunks(faces, chunk):
            pending = []
            for face in batch:
                if face.id in done:
                    summary.skipped += 1
                    bar.update(1)
                    continue
                problem = face.problem or _problem(face, config)
                if problem:
                    _record(rows, summary, {"id": face.id, "status": "failed", "reason": problem})
                    bar.update(1)
                else:
                    pending.append(face)
            if pending:
                result = fit(
                    np.stack([f.landmarks for f in pending]),
                    config,
                    backend=engine,
                    ids=[f.id for f in pending],
                )
                for row in _write_outputs(result, directory, options):
                    _record(rows, summary, row)
                    bar.update(1)
    bar.close()
    return summary


def _problem(face: Face, config: FitConfig) -> str | None:
    try:
        check_face(face.landmarks, face.id, config.param)
    except FaceError as exc:
        return exc.problem
    return None


def _record(rows: manifest.Manifest, summary: Summary, row: dict) -> None:
    rows.add(row)
    summary.rows.append(row)
    if row["status"] == "ok":
        summary.ok += 1
    else:
        summary.failed += 1


def _chunks(faces: Iterable[Face], size: int) -> Iterator[list[Face]]:
    batch: list[Face] = []
    for face in faces:
        batch.append(face)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _completed(directory: Path) -> set[str]:
    """Ids whose last manifest row is ok and whose files all exist."""
    return {
        face_id
        for face_id, row in manifest.latest(directory).items()
        if row.get("status") == "ok" and all((directory / f).exists() for f in row.get("files", []))
    }


def _write_config(
    directory: Path, config: FitConfig, options: OutputOptions, engine: Backend
) -> None:
    effective = {
        "software": f"bezier-batch {__version__}",
        "backend": engine.name,
        "fit": config.to_dict(),
        "outputs": options.to_dict(),
        "grid_convention": "row i, column j: u = (j + 0.5) / W, v = 1 - (i + 0.5) / H",
        "frame": "x right, y up, z toward the camera; centred on the landmarks' centroid",
    }
    atomic.write_bytes(directory / "config.json", json.dumps(effective, indent=2).encode())


def _write_outputs(result: FitResult, directory: Path, options: OutputOptions) -> Iterator[dict]:
    """Write each face's files; yields its manifest row (``failed`` on a write error)."""
    evaluated = {
        kind: result.evaluate(grid, channels)
        for kind, (grid, channels) in options.requests().items()
    }
    for index, face_id in enumerate(result.ids):
        metrics = result.metrics(index)
        face = FaceOutput(
            id=face_id,
            stem=safe_name(face_id),
            maps={kind: {c: m[index] for c, m in maps.items()} for kind, maps in evaluated.items()},
            nets=result.nets.nets[index],
            landmarks=result.points[index],
            attributes={
                "face_id": face_id,
                "config": result.config.to_dict(),
                "metrics": metrics,
                "software": f"bezier-batch {__version__}",
                "map": "depth" if result.config.param == "bbox" else "uv displacement",
                "units": "prepared landmark units (normalised image units / scale)",
            },
        )
        try:
            files = write_face(directory, face, options)
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                raise DiskFullError(
                    errno.ENOSPC, f"disk full while writing {face_id!r} into {directory}"
                ) from exc
            yield {"id": face_id, "status": "failed", "reason": f"write error: {exc}", **metrics}
            continue
        yield {"id": face_id, "status": "ok", "reason": None, **metrics, "files": files}


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(progress: bool | None):
    """A tqdm bar (faces, faces/s, ETA unknown for streams) on a terminal, else nothing."""
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(unit="face", desc="fitting", dynamic_ncols=True)

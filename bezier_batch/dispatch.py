"""The batch pipeline: stream faces through fit, evaluate and the writers, with a manifest.

Data flows one way, through bounded queues so memory stays flat however many faces come::

    reader thread          faces -> skip done -> validate -> chunks   (failed rows go straight on)
    one worker per device  chunk -> backend.fit -> evaluate into a host buffer -> per-face jobs
    writer threads         job -> io.outputs.write_face (atomic files, retried) -> row
    calling thread         row -> manifest.jsonl (appended, flushed) -> progress

Each worker keeps one chunk in flight: it launches chunk i + 1 before it hands chunk i to the
writers, so on a GPU (``evaluate_async``) chunk i's maps copy to the host while chunk i + 1
computes. Maps arrive in a few host buffers per worker, page-locked on GPUs and recycled when
the writers are done with a chunk.

Failures are isolated per face (a ``failed`` row with the reason). A re-run of the same command
resumes: faces whose row is ``ok`` and whose files exist are skipped, and the manifest is
compacted so that every face ends with exactly one row.
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import hashlib
import json
import os
import queue
import re
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._version import __version__
from .api import FitResult, fit_checked, split_channels
from .backends import Backend, get_backend
from .config import CHANNELS, ConfigError, FitConfig, GridSpec
from .io import atomic, manifest
from .io.exr import VECTORS
from .io.landmarks import LandmarkFileError, expand, image_paths, read
from .io.outputs import FaceOutput, OutputOptions, write_contact_sheet, write_face
from .io.preview import Photo
from .params import FaceError, check_face
from .reference import channel_width

WRITE_ATTEMPTS = 3
DEFAULT_MEMORY_BUDGET = 1 << 30  # bytes of evaluated maps in flight
BUFFERS_PER_WORKER = 3  # chunks of maps per worker: arriving, being written, spare


class DiskFullError(OSError):
    """The output disk is full: the run stops; the manifest stays consistent."""


@dataclass(frozen=True)
class Face:
    """One face to process: ``landmarks`` (L, 3) as given (MediaPipe's normalised image
    coordinates), or ``problem`` when it could not be read; ``photo`` its photograph, if known."""

    id: str
    landmarks: np.ndarray | None = None
    problem: str | None = None
    photo: Path | None = None
    stem: str = ""  # its outputs' file-name stem, given by the pipeline's reader


@dataclass
class Summary:
    """What a run did: counts, the rows it wrote, the backends that ran."""

    directory: Path
    backends: list[str] = field(default_factory=list)
    ok: int = 0
    failed: int = 0
    skipped: int = 0
    rows: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def total(self) -> int:
        return self.ok + self.failed + self.skipped


def faces_from_files(
    inputs: Iterable[str | Path], images: str | Path | None = None
) -> Iterator[Face]:
    """Faces of landmark files and directories, one file at a time (``.npy`` memory-mapped).
    An unreadable file yields one failed Face named after it; so does each image in which the
    landmark extraction found no face. Photographs (for the preview's Fig. 1) come from the
    ``images`` folder, else from the paths kept in the landmark files."""
    for path in expand(list(inputs)):
        try:
            batch = read(path)
        except LandmarkFileError as exc:
            yield Face(Path(path).stem, problem=str(exc))
            continue
        for face_id, reason in batch.skipped.items():
            yield Face(face_id, problem=reason)
        photos = image_paths(batch, images)
        for face_id, landmarks, photo in zip(batch.ids, batch.landmarks, photos, strict=True):
            yield Face(face_id, np.asarray(landmarks, np.float64), photo=photo)


def faces_from_array(
    landmarks: Sequence[np.ndarray], ids: Sequence[str] | None = None
) -> Iterator[Face]:
    """Faces of an (F, L, 3) array, a memory-mapped one included (ids default to the index)."""
    ids = ids if ids is not None else [str(i) for i in range(len(landmarks))]
    for face_id, face in zip(ids, landmarks, strict=True):
        yield Face(str(face_id), np.asarray(face, np.float64))


def count_faces(inputs: Iterable[str | Path]) -> int | None:
    """Faces in the inputs when cheap to know (every file an .npy: its header), else None."""
    total = 0
    for path in expand(list(inputs)):
        if path.suffix != ".npy":
            return None
        try:
            shape = np.load(path, mmap_mode="r").shape
        except (OSError, ValueError, EOFError):
            total += 1  # an unreadable file becomes one failed row
            continue
        total += shape[0] if len(shape) == 3 else 1
    return total


def safe_name(face_id: str) -> str:
    """A file-name stem for a face id: characters other than letters, digits, . _ - become _."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", face_id) or "_"


class FileStems:
    """Gives each face a file-name stem that no other face of the directory uses.

    The stem is ``safe_name(id)``, unless that, or one of the texture layout's extra names
    (``<stem>_normal``, ``<stem>_position``: face "a" writes a_normal.exr), is taken by another
    face: then 8 hex digits of the id's SHA-1 are appended (so "a b" and "a_b" do not share
    files). Faces are named in input order, after the finished faces' files.
    """

    def __init__(self, options: OutputOptions, finished: dict[str, dict]):
        vectors = (
            [c for c in options.channels if c in VECTORS] if options.layout == "texture" else []
        )
        self.suffixes = ["", *(f"_{name}" for name in vectors)]
        self.owner: dict[str, str] = {}
        for face_id, row in finished.items():
            for name in row.get("files", []):
                self.owner[name.rsplit(".", 1)[0]] = face_id

    def __call__(self, face_id: str) -> str:
        stem = safe_name(face_id)
        if any(self.owner.get(stem + s, face_id) != face_id for s in self.suffixes):
            stem = f"{stem}-{hashlib.sha1(face_id.encode()).hexdigest()[:8]}"
        for suffix in self.suffixes:
            self.owner[stem + suffix] = face_id
        return stem


def worker_backends(backend: str, devices: str | Sequence[str] | None) -> list[str]:
    """Backend names, one per worker.

    ``devices``: None (one worker on ``backend``), ``all`` (every CUDA device through Warp, else
    one worker on ``backend``), or a comma list whose items are backend names (``warp-cuda:1``,
    ``opencl:NVIDIA:0``) or Warp aliases ``cuda:N`` (= ``warp-cuda:N``) and ``cpu`` (=
    ``backend`` when it runs on the host, else ``warp-cpu``). Repeat an item for several workers.
    """
    if devices is None:
        return [backend]
    if devices == "all":
        from .backends import devices as listed

        cuda = [n for n in listed().get("warp", []) if n.startswith("warp-cuda")]
        return cuda or [backend]
    items = devices.split(",") if isinstance(devices, str) else list(devices)
    names = []
    for item in (i.strip() for i in items if i.strip()):
        if item.startswith("cuda"):
            names.append(f"warp-{item}")
        elif item == "cpu":
            names.append(backend if backend in ("numpy", "warp-cpu", "opencl") else "warp-cpu")
        else:
            names.append(item)
    if not names:
        raise ConfigError(f"--devices names no device: {devices!r}")
    return names


def faces_per_chunk(options: OutputOptions, chunk: int, memory_budget: int, workers: int) -> int:
    """Faces per chunk so that the maps in flight (``BUFFERS_PER_WORKER`` chunks a worker)
    stay within ``memory_budget`` bytes, at most ``chunk``."""
    per_face = sum(
        grid.height * grid.width * sum(CHANNELS[c] for c in channels) * 8
        for grid, channels in options.requests().values()
    )
    if per_face == 0:
        return chunk
    in_flight = per_face * BUFFERS_PER_WORKER * workers
    return int(max(1, min(chunk, memory_budget // in_flight)))


def run(
    faces: Iterable[Face],
    directory: str | Path,
    config: FitConfig | None = None,
    options: OutputOptions | None = None,
    *,
    backend: str | Backend = "numpy",
    devices: str | Sequence[str] | None = None,
    chunk: int = 256,
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
    writers: int | None = None,
    overwrite: bool = False,
    progress: bool | None = None,
    total: int | None = None,
    writer: Callable[[Path, FaceOutput, OutputOptions], list[str]] = write_face,
) -> Summary:
    """Fit, evaluate and write every face into ``directory``; returns the run's Summary.

    Writes ``config.json`` (the effective configuration) and ``manifest.jsonl``. ``writers``
    threads encode files (default: the CPU count). ``writer`` is the per-face output function
    (benchmarks swap it). Raises ConfigError when ``directory`` holds finished faces of another
    configuration (use ``overwrite``), DiskFullError when the disk fills (rows written so far
    stay valid and a re-run resumes).
    """
    started = time.perf_counter()
    config = config or FitConfig()
    options = options or OutputOptions()
    engines = (
        [backend]
        if not isinstance(backend, str)
        else [get_backend(name) for name in worker_backends(backend, devices)]
    )
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    atomic.remove_partials(directory)
    finished = _prepare_directory(directory, config, options, engines, overwrite)
    per_chunk = faces_per_chunk(options, chunk, memory_budget, len(engines))
    pipeline = _Pipeline(directory, config, options, engines, per_chunk, writer, finished)
    summary = Summary(directory, backends=[e.name for e in engines])
    bar = Progress(progress, total)
    with manifest.Manifest(directory) as rows:
        for row in pipeline.rows(faces, writers or os.cpu_count() or 1):
            if row["status"] == "skipped":
                summary.skipped += 1
            else:
                rows.add(row)
                summary.rows.append(row)
                if row["status"] == "ok":
                    summary.ok += 1
                else:
                    summary.failed += 1
            bar.update(summary)
    bar.close(summary)
    if "preview" in options.outputs:
        write_contact_sheet(directory, manifest.latest(directory).values())
    summary.seconds = time.perf_counter() - started
    if pipeline.disk_full is not None:
        raise pipeline.disk_full
    return summary


class _Pipeline:
    """The threads of one run and the bounded queues between them."""

    def __init__(self, directory, config, options, engines, per_chunk, writer, finished):
        self.directory, self.config, self.options = directory, config, options
        self.engines, self.per_chunk, self.writer = engines, per_chunk, writer
        self.done = set(finished)
        self.stems = FileStems(options, finished)
        self.stop = threading.Event()
        self.disk_full: DiskFullError | None = None
        self.failure: BaseException | None = None
        self.chunks: queue.Queue = queue.Queue(maxsize=len(engines) + 1)
        self.jobs: queue.Queue = queue.Queue(maxsize=per_chunk)
        self.out: queue.Queue = queue.Queue()

    def rows(self, faces: Iterable[Face], writers: int) -> Iterator[dict]:
        """Run the pipeline; yields each face's row (status ok, failed or skipped) as it ends."""
        stages = [threading.Thread(target=self._guard, args=(self._read, None, faces))]
        stages += [
            threading.Thread(target=self._guard, args=(self._compute, self.chunks, engine))
            for engine in self.engines
        ]
        pool = [
            threading.Thread(target=self._guard, args=(self._write, self.jobs))
            for _ in range(writers)
        ]

        def close() -> None:
            for thread in stages:
                thread.join()
            for _ in pool:
                self.jobs.put(None)
            for thread in pool:
                thread.join()
            self.out.put(None)

        for thread in [*stages, *pool, threading.Thread(target=close)]:
            thread.daemon = True
            thread.start()
        while (row := self.out.get()) is not None:
            yield row
        if self.failure is not None:
            raise self.failure

    def _guard(self, stage, inbox: queue.Queue | None, *args) -> None:
        """Run a stage. An unexpected error stops the run (``rows`` re-raises it); the stage then
        keeps emptying its inbox up to its end marker, so that no other stage blocks."""
        try:
            stage(*args)
        except BaseException as exc:  # noqa: BLE001 (re-raised in the calling thread)
            self.failure = self.failure or exc
            self.stop.set()
            while inbox is not None and inbox.get() is not None:
                pass

    def _read(self, faces: Iterable[Face]) -> None:
        batch: list[Face] = []
        seen: set[str] = set()
        try:
            for face in faces:
                if self.stop.is_set():
                    break
                if face.id in seen:
                    reason = (
                        f"duplicate face id {face.id!r}: an earlier input has it too; rename "
                        "one file or give distinct ids"
                    )
                    self.out.put(
                        {"id": f"{face.id} (duplicate)", "status": "failed", "reason": reason}
                    )
                    continue
                seen.add(face.id)
                face = dataclasses.replace(face, stem=self.stems(face.id))
                if face.id in self.done:
                    self.out.put({"id": face.id, "status": "skipped"})
                    continue
                problem = face.problem or _problem(face, self.config)
                if problem:
                    self.out.put({"id": face.id, "status": "failed", "reason": problem})
                    continue
                batch.append(face)
                if len(batch) == self.per_chunk:
                    self.chunks.put(batch)
                    batch = []
            if batch and not self.stop.is_set():
                self.chunks.put(batch)
        finally:
            for _ in self.engines:
                self.chunks.put(None)

    def _compute(self, engine: Backend) -> None:
        """Fit and evaluate chunks; chunk i goes to the writers once chunk i + 1 is launched."""
        staging = _Staging(engine, self.per_chunk, self.stop)
        arriving = None
        try:
            while (batch := self.chunks.get()) is not None:
                if self.stop.is_set():
                    continue
                launched = self._launch(engine, staging, batch)
                if arriving is not None:
                    self._hand_off(engine, staging, arriving)
                arriving = launched
            if arriving is not None and not self.stop.is_set():
                self._hand_off(engine, staging, arriving)
        except _Stopped:
            while self.chunks.get() is not None:
                pass

    def _launch(self, engine: Backend, staging: _Staging, batch: list[Face]) -> _Chunk | None:
        """Fit a chunk and start evaluating its maps; None when it failed (then each face has
        been redone alone, so only the faces that fail alone get a ``failed`` row)."""
        chunk = _Chunk(batch)
        try:
            chunk.result = fit_checked(
                np.stack([f.landmarks for f in batch]),
                [f.id for f in batch],
                self.config,
                engine,
            )
            for kind, (grid, channels) in self.options.requests().items():
                chunk.maps[kind] = staging.evaluate(chunk, grid, channels)
        except BACKEND_ERRORS as exc:
            chunk.release()
            self._redo_alone(engine, staging, batch, exc)
            return None
        return chunk

    def _hand_off(self, engine: Backend, staging: _Staging, chunk: _Chunk) -> None:
        """Wait for a chunk's maps and queue one write job per face."""
        try:
            maps = {kind: arrived() for kind, arrived in chunk.maps.items()}
        except BACKEND_ERRORS as exc:
            chunk.release()
            self._redo_alone(engine, staging, chunk.faces, exc)
            return
        result = chunk.result
        attributes = _attributes(result)
        lease = _Lease(len(chunk.faces), chunk.release)
        for index, face in enumerate(chunk.faces):
            metrics = result.metrics(index)
            face_maps = {k: {c: m[index] for c, m in ms.items()} for k, ms in maps.items()}
            output = _face_output(result, index, face, metrics, face_maps, attributes)
            self.jobs.put((output, metrics, lease))

    def _redo_alone(self, engine, staging, batch: list[Face], exc: Exception) -> None:
        if len(batch) == 1:
            reason = f"backend {engine.name} failed: {exc}"
            self.out.put({"id": batch[0].id, "status": "failed", "reason": reason})
            return
        for face in batch:
            if (chunk := self._launch(engine, staging, [face])) is not None:
                self._hand_off(engine, staging, chunk)

    def _write(self) -> None:
        while (job := self.jobs.get()) is not None:
            face, metrics, lease = job
            try:
                if not self.stop.is_set() and (row := self._write_with_retries(face, metrics)):
                    self.out.put(row)
            finally:
                lease.done()

    def _write_with_retries(self, face: FaceOutput, metrics: dict) -> dict | None:
        """Write one face; its row, or None when the disk is full (the run stops; the face has
        no row, so a re-run redoes it)."""
        for attempt in range(1, WRITE_ATTEMPTS + 1):
            try:
                files = self.writer(self.directory, face, self.options)
                return {"id": face.id, "status": "ok", "reason": None, **metrics, "files": files}
            except OSError as exc:
                if exc.errno == errno.ENOSPC:
                    self.disk_full = DiskFullError(
                        errno.ENOSPC, f"disk full while writing {face.id!r} into {self.directory}"
                    )
                    self.stop.set()
                    return None
                if attempt == WRITE_ATTEMPTS:
                    reason = f"write error after {WRITE_ATTEMPTS} attempts: {exc}"
                    return {"id": face.id, "status": "failed", "reason": reason, **metrics}
                time.sleep(0.05 * 4**attempt)
            except Exception as exc:  # noqa: BLE001 (any other error fails this face only)
                reason = f"could not write its outputs: {type(exc).__name__}: {exc}"
                return {"id": face.id, "status": "failed", "reason": reason, **metrics}
        return None


BACKEND_ERRORS = (ValueError, ArithmeticError, RuntimeError)  # a chunk that raises is redone


class _Stopped(Exception):
    """The run is stopping while a worker waits for a host buffer."""


@dataclass
class _Chunk:
    """A chunk on its way: its faces, their fit, and per output kind a callable that waits
    for its maps and returns them (channel -> (F, H, W[, 3]))."""

    faces: list[Face]
    result: FitResult | None = None
    maps: dict[str, Callable[[], dict]] = field(default_factory=dict)
    releases: list[Callable[[], None]] = field(default_factory=list)

    def release(self) -> None:
        """Give the chunk's host buffers back (its faces are written, or it failed)."""
        for give_back in self.releases:
            give_back()
        self.releases.clear()


class _Lease:
    """Calls ``release`` once ``count`` write jobs are done."""

    def __init__(self, count: int, release: Callable[[], None]):
        self.count, self.release, self.lock = count, release, threading.Lock()

    def done(self) -> None:
        with self.lock:
            self.count -= 1
            last = self.count == 0
        if last:
            self.release()


class _Staging:
    """One worker's host buffers for evaluated maps.

    With a backend that has ``evaluate_async`` the maps of a chunk arrive in one of
    ``BUFFERS_PER_WORKER`` buffers per (grid, channel count), each for a whole chunk and
    allocated once by ``backend.host_array`` (page-locked on GPUs); a buffer is reused once the
    writers are done with its chunk, and a worker waits while all are in use. Other backends
    evaluate synchronously into fresh arrays.
    """

    def __init__(self, engine: Backend, per_chunk: int, stop: threading.Event):
        self.engine, self.per_chunk, self.stop = engine, per_chunk, stop
        self.asynchronous = hasattr(engine, "evaluate_async") and hasattr(engine, "host_array")
        self.free: dict[tuple[int, int, int], queue.Queue] = {}

    def evaluate(self, chunk: _Chunk, grid: GridSpec, channels: tuple[str, ...]):
        """Start evaluating ``chunk``'s maps; returns the callable that waits for them."""
        result = chunk.result
        if not self.asynchronous:
            maps = result.evaluate(grid, channels)
            return lambda: maps
        buffer, give_back = self._take((grid.height, grid.width, channel_width(channels)))
        chunk.releases.append(give_back)
        out = buffer[: len(result)]
        wait = self.engine.evaluate_async(result.nets, grid, channels, out)

        def arrived() -> dict:
            wait()
            return split_channels(out, channels)

        return arrived

    def _take(self, shape: tuple[int, int, int]):
        if shape not in self.free:
            self.free[shape] = queue.Queue()
            for _ in range(BUFFERS_PER_WORKER):
                self.free[shape].put(self.engine.host_array((self.per_chunk, *shape)))
        free = self.free[shape]
        while True:
            try:
                buffer = free.get(timeout=0.1)
            except queue.Empty:
                if self.stop.is_set():
                    raise _Stopped from None
                continue
            return buffer, functools.partial(free.put, buffer)


def _attributes(result: FitResult) -> dict:
    """The EXR header attributes that every face of a chunk shares."""
    return {
        "config": result.config.to_dict(),
        "software": f"bezier-batch {__version__}",
        "map": "depth" if result.config.param == "bbox" else "uv displacement",
        "units": "prepared landmark units (normalised image units / scale)",
    }


def _face_output(
    result: FitResult, index: int, face: Face, metrics: dict, maps: dict, attributes: dict
) -> FaceOutput:
    return FaceOutput(
        id=face.id,
        stem=face.stem,
        maps=maps,
        nets=result.nets.nets[index],
        landmarks=result.points[index],
        photo=Photo(face.photo, face.landmarks) if face.photo is not None else None,
        attributes={"face_id": face.id, "metrics": metrics, **attributes},
    )


def _problem(face: Face, config: FitConfig) -> str | None:
    try:
        check_face(face.landmarks, face.id, config.param)
    except FaceError as exc:
        return exc.problem
    return None


def _prepare_directory(
    directory: Path, config: FitConfig, options: OutputOptions, engines: list, overwrite: bool
) -> set[str]:
    """Write config.json and compact the manifest; returns the finished rows (id -> row).

    Keeps one row per finished face (``ok`` with its files present) and drops every other row:
    those faces are redone. With ``overwrite`` the manifest starts empty.
    """
    effective = {
        "software": f"bezier-batch {__version__}",
        "backends": [e.name for e in engines],
        "fit": config.to_dict(),
        "outputs": options.to_dict(),
        "grid_convention": "row i, column j: u = (j + 0.5) / W, v = 1 - (i + 0.5) / H",
        "frame": "x right, y up, z toward the camera; centred on the landmarks' centroid",
    }
    finished = {} if overwrite else _finished_rows(directory)
    previous = directory / "config.json"
    if finished and previous.exists():
        old = json.loads(previous.read_text())
        new = json.loads(json.dumps(effective))
        if (old.get("fit"), old.get("outputs")) != (new["fit"], new["outputs"]):
            raise ConfigError(
                f"{directory} holds {len(finished)} faces made with another configuration "
                "(see its config.json): pass --overwrite to redo them, or choose another -o"
            )
    atomic.write_bytes(previous, json.dumps(effective, indent=2).encode())
    lines = "".join(json.dumps(row) + "\n" for row in finished.values())
    atomic.write_bytes(directory / manifest.NAME, lines.encode())
    return finished


def _finished_rows(directory: Path) -> dict[str, dict]:
    """id -> last row, for faces whose last row is ok and whose files all exist."""
    return {
        face_id: row
        for face_id, row in manifest.latest(directory).items()
        if row.get("status") == "ok" and all((directory / f).exists() for f in row.get("files", []))
    }


class Progress:
    """A tqdm bar (faces, faces/s, ETA) on a terminal; plain log lines every few seconds
    otherwise; nothing when ``enabled`` is False."""

    LOG_EVERY = 5.0

    def __init__(self, enabled: bool | None, total: int | None):
        self.enabled = True if enabled is None else enabled
        self.total = total
        self.started = self.last_log = time.perf_counter()
        self.bar = None
        if self.enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="face", desc="fitting", dynamic_ncols=True)

    def update(self, summary: Summary) -> None:
        if self.bar is not None:
            self.bar.update(1)
        elif self.enabled and time.perf_counter() - self.last_log >= self.LOG_EVERY:
            self.last_log = time.perf_counter()
            print(self._line(summary), file=sys.stderr, flush=True)

    def close(self, summary: Summary) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.enabled and time.perf_counter() - self.started >= self.LOG_EVERY:
            print(self._line(summary), file=sys.stderr, flush=True)

    def _line(self, summary: Summary) -> str:
        elapsed = max(time.perf_counter() - self.started, 1e-9)
        rate = summary.total / elapsed
        line = f"fitting: {summary.total}"
        if self.total:
            left = max(self.total - summary.total, 0)
            eta = left / rate if rate > 0 else float("inf")
            line += f"/{self.total} faces ({100 * summary.total / self.total:.1f}%)"
            line += f", {rate:.1f} faces/s, ETA {eta:.0f}s"
        else:
            line += f" faces, {rate:.1f} faces/s"
        return line + f", {summary.failed} failed"

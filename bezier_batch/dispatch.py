"""The batch pipeline: stream faces through fit, evaluate and the writers, with a manifest.

Data flows one way, through bounded queues so memory stays flat however many faces come::

    reader thread          faces -> skip done -> validate -> chunks   (failed rows go straight on)
    one worker per device  chunk -> backend.fit -> evaluate into a host buffer -> write jobs
    writers                job (a few faces) -> io.outputs.write_face (atomic files) -> rows
    calling thread         row -> manifest.jsonl (appended, flushed per face) -> progress

Each worker keeps one chunk in flight: it launches chunk i + 1 before it hands chunk i to the
writers, so on a GPU (``evaluate_async``) chunk i's maps copy to the host while chunk i + 1
computes. Maps arrive in a few host buffers per worker, page-locked on GPUs and recycled when
the writers are done with a chunk. The writers (``bezier_batch.writers``) are processes by
default, the buffers then in shared memory: the Python around each file runs beside this
process's, not under its GIL; or threads of this process (``pool="thread"``).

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

from . import surface
from ._version import __version__
from .api import FitResult, fit_checked
from .backends import Backend, get_backend, no_wait
from .config import CHANNELS, ConfigError, FitConfig, GridSpec
from .io import atomic, manifest
from .io.exr import VECTORS
from .io.landmarks import LandmarkFileError, expand, image_paths, read
from .io.outputs import OutputOptions, write_contact_sheet, write_face
from .io.preview import Photo
from .params import face_problems
from .reference import channel_width
from .writers import HostBuffer, WriteJob, Writer, Written, make_writers, pool_kind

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
    """What a run did: counts, the backends that ran, the first ``ROWS_KEPT`` rows it wrote
    and failed rows (every row is in the manifest), and the RMSE share (``rmse_rel``) of its
    ok faces: mean and worst."""

    ROWS_KEPT = 1000

    directory: Path
    backends: list[str] = field(default_factory=list)
    writers: str = ""  # "<count> process" or "<count> thread"
    ok: int = 0
    failed: int = 0
    skipped: int = 0
    rows: list[dict] = field(default_factory=list)
    failures: list[dict] = field(default_factory=list)
    share_total: float = 0.0
    share_worst: float = 0.0
    seconds: float = 0.0

    @property
    def total(self) -> int:
        return self.ok + self.failed + self.skipped

    @property
    def share_mean(self) -> float:
        return self.share_total / self.ok if self.ok else float("nan")

    def add_row(self, row: dict) -> None:
        """Count a failed row that no writer made (a bad face, a backend failure)."""
        self.failed += 1
        self._keep([row], [row])

    def add_written(self, written: Written) -> None:
        """Count a writer job's rows."""
        self.ok += len(written.shares)
        self.failed += len(written.failed)
        self.share_total += float(sum(written.shares))
        self.share_worst = max([self.share_worst, *written.shares])
        room = self.ROWS_KEPT - len(self.rows)
        self._keep([json.loads(line) for line in written.lines[:room]], written.failed)

    def _keep(self, rows: list[dict], failed: list[dict]) -> None:
        self.rows.extend(rows[: self.ROWS_KEPT - len(self.rows)])
        self.failures.extend(failed[: self.ROWS_KEPT - len(self.failures)])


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


def faces_per_job(per_chunk: int, writers: int) -> int:
    """Faces per write job: a chunk goes out in two jobs per writer, so that all writers work."""
    return max(1, -(-per_chunk // (2 * writers)))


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
    pool: str = "auto",
    overwrite: bool = False,
    progress: bool | Callable[[Summary], None] | None = None,
    total: int | None = None,
    writer: Writer = write_face,
) -> Summary:
    """Fit, evaluate and write every face into ``directory``; returns the run's Summary.

    Writes ``config.json`` (the effective configuration) and ``manifest.jsonl``. ``writers``
    processes (``pool="process"``) or threads (``"thread"``) encode files (default: the CPU
    count; ``"auto"``: processes above ``writers.THREADS_UP_TO_CORES`` cores, else threads).
    ``writer`` is the per-face output function (benchmarks and tests swap it; with processes
    it must be a module-level function). ``progress``: None (a bar on a terminal, log lines
    otherwise), False (silent), or a callable given the Summary so far whenever rows arrive, in
    the calling thread (instead of the bar). Raises ConfigError when ``directory`` holds finished
    faces of another configuration (use ``overwrite``), DiskFullError when the disk fills (rows
    written so far stay valid and a re-run resumes).
    """
    pool = pool_kind(pool)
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
    count = writers or os.cpu_count() or 1
    summary = Summary(directory, backends=[e.name for e in engines], writers=f"{count} {pool}")
    bar = Progress(progress, total)
    with manifest.Manifest(directory) as rows:
        for item in pipeline.rows(faces, pool, count):
            if isinstance(item, Written):
                rows.add_lines(item.lines)
                summary.add_written(item)
            elif item["status"] == "skipped":
                summary.skipped += 1
            else:
                rows.add(item)
                summary.add_row(item)
            bar.update(summary)
    bar.close(summary)
    if "preview" in options.outputs:
        write_contact_sheet(directory, manifest.latest(directory).values())
    summary.seconds = time.perf_counter() - started
    if pipeline.disk_full is not None:
        raise pipeline.disk_full
    return summary


class _Pipeline:
    """The threads of one run, its writer pool and the bounded queues between them."""

    def __init__(self, directory, config, options, engines, per_chunk, writer, finished):
        self.directory, self.config, self.options = directory, config, options
        self.engines, self.per_chunk, self.writer = engines, per_chunk, writer
        self.done = set(finished)
        self.stems = FileStems(options, finished)
        self.stop = threading.Event()
        self.disk_full: DiskFullError | None = None
        self.failure: BaseException | None = None
        self.writers = None
        self.stagings: list[_Staging] = []
        self.faces_per_job = per_chunk
        self.chunks: queue.Queue = queue.Queue(maxsize=len(engines) + 1)
        self.out: queue.Queue = queue.Queue()

    def rows(self, faces: Iterable[Face], pool: str, writers: int) -> Iterator[dict | Written]:
        """Run the pipeline with ``writers`` writers of ``pool``; yields the rows of faces that
        no writer gets (failed or skipped) and each writer job's ``Written`` as it ends."""
        self.writers = make_writers(pool, writers, self.directory, self.options, self.writer)
        self.faces_per_job = faces_per_job(self.per_chunk, writers)
        stages = [threading.Thread(target=self._guard, args=(self._read, None, faces))]
        stages += [
            threading.Thread(target=self._guard, args=(self._compute, self.chunks, engine))
            for engine in self.engines
        ]

        def close() -> None:
            for thread in stages:
                thread.join()
            self.writers.close()
            self.failure = self.failure or self.writers.failure
            for staging in self.stagings:
                staging.close()
            self.out.put(None)

        for thread in [*stages, threading.Thread(target=close)]:
            thread.daemon = True
            thread.start()
        while (row := self.out.get()) is not None:
            yield row
        if self.failure is not None:
            raise self.failure

    def _halt(self) -> None:
        """Stop the run: no further chunk is computed, no further face written."""
        self.stop.set()
        if self.writers is not None:
            self.writers.halt()

    def _guard(self, stage, inbox: queue.Queue | None, *args) -> None:
        """Run a stage. An unexpected error stops the run (``rows`` re-raises it); the stage then
        keeps emptying its inbox up to its end marker, so that no other stage blocks."""
        try:
            stage(*args)
        except BaseException as exc:  # noqa: BLE001 (re-raised in the calling thread)
            self.failure = self.failure or exc
            self._halt()
            while inbox is not None and inbox.get() is not None:
                pass

    def _read(self, faces: Iterable[Face]) -> None:
        pending: list[Face] = []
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
                elif face.problem:
                    self.out.put({"id": face.id, "status": "failed", "reason": face.problem})
                else:
                    pending.append(face)
                    if len(pending) == self.per_chunk:
                        self._send(pending)
                        pending = []
            if pending and not self.stop.is_set():
                self._send(pending)
        finally:
            for _ in self.engines:
                self.chunks.put(None)

    def _send(self, pending: list[Face]) -> None:
        """Check a chunk's faces (together): the fittable ones go to the workers."""
        landmarks, ids = [f.landmarks for f in pending], [f.id for f in pending]
        problems = face_problems(landmarks, ids, self.config.param)
        batch = []
        for face, problem in zip(pending, problems, strict=True):
            if problem:
                self.out.put({"id": face.id, "status": "failed", "reason": problem})
            else:
                batch.append(face)
        if batch:
            self.chunks.put(batch)

    def _compute(self, engine: Backend) -> None:
        """Fit and evaluate chunks; chunk i goes to the writers once chunk i + 1 is launched."""
        staging = _Staging(engine, self.per_chunk, self.stop, self.writers.shared_memory)
        self.stagings.append(staging)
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
                np.array([f.landmarks for f in batch]),  # raises for mixed shapes, as np.stack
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
        """Wait for a chunk's maps and send its faces to the writers, a few faces a job."""
        try:
            maps = {kind: arrived() for kind, arrived in chunk.maps.items()}
        except BACKEND_ERRORS as exc:
            chunk.release()
            self._redo_alone(engine, staging, chunk.faces, exc)
            return
        result, faces = chunk.result, chunk.faces
        attributes = exr_attributes(result)
        drawn = surface.display_nets(result.nets) if self.options.needs_nets else None
        starts = range(0, len(faces), self.faces_per_job)
        lease = _Lease(len(starts), chunk.release)

        def on_done(written: Written) -> None:
            self.out.put(written)
            if written.disk_full is not None:
                self.disk_full = self.disk_full or DiskFullError(errno.ENOSPC, written.disk_full)
                self._halt()
            lease.done()

        for start in starts:
            end = min(start + self.faces_per_job, len(faces))
            part = faces[start:end]
            photos = [Photo(f.photo, f.landmarks) if f.photo is not None else None for f in part]
            job = WriteJob(
                first=start,
                ids=[face.id for face in part],
                stems=[face.stem for face in part],
                metrics=result.metric_columns(start, end),
                maps=maps,
                nets=drawn[start:end] if self.options.needs_nets else None,
                points=result.points[start:end] if self.options.needs_nets else None,
                attributes=attributes,
                photos=photos if any(p is not None for p in photos) else None,
            )
            self.writers.submit(job, on_done)

    def _redo_alone(self, engine, staging, batch: list[Face], exc: Exception) -> None:
        if len(batch) == 1:
            reason = f"backend {engine.name} failed: {exc}"
            self.out.put({"id": batch[0].id, "status": "failed", "reason": reason})
            return
        for face in batch:
            if (chunk := self._launch(engine, staging, [face])) is not None:
                self._hand_off(engine, staging, chunk)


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

    Maps arrive in ``BUFFERS_PER_WORKER`` HostBuffers per (grid, channel count), each for a
    whole chunk and allocated once (by ``backend.host_array`` when the backend has
    ``evaluate_async``: page-locked on GPUs); a buffer is reused once the writers are done with
    its chunk, and a worker waits while all are in use. ``shared``: the buffers are in shared
    memory (writer processes). A backend without ``evaluate_async`` evaluates synchronously:
    into a fresh array with writer threads, copied into a shared buffer for writer processes.
    """

    def __init__(self, engine: Backend, per_chunk: int, stop: threading.Event, shared: bool):
        self.engine, self.per_chunk, self.stop, self.shared = engine, per_chunk, stop, shared
        self.asynchronous = hasattr(engine, "evaluate_async") and hasattr(engine, "host_array")
        self.free: dict[tuple[int, int, int], queue.Queue] = {}
        self.buffers: list[HostBuffer] = []

    def evaluate(self, chunk: _Chunk, grid: GridSpec, channels: tuple[str, ...]):
        """Start evaluating ``chunk``'s maps; returns the callable that waits for them and
        returns (the buffer whose first rows hold them, (F, H, W, C), channels)."""
        result = chunk.result
        host = surface.needs_host(result.nets, channels)  # composed with the base on the host
        if not (self.asynchronous or self.shared):
            maps = _Fresh(
                surface.evaluate(
                    self.engine, result.nets, grid, channels, result.uncertainty_points
                )
            )
            return lambda: (maps, channels)
        buffer = self._take((grid.height, grid.width, channel_width(channels)))
        chunk.releases.append(functools.partial(self.free[buffer.array.shape[1:]].put, buffer))
        out = buffer.array[: len(result)]
        if host:
            out[...] = surface.evaluate(
                self.engine, result.nets, grid, channels, result.uncertainty_points
            )
            wait = no_wait
        elif self.asynchronous:
            wait = self.engine.evaluate_async(result.nets, grid, channels, out)
        else:
            out[...] = self.engine.evaluate(result.nets, grid, channels)
            wait = no_wait

        def arrived():
            wait()
            return buffer, channels

        return arrived

    def close(self) -> None:
        """Free the buffers (the run is over)."""
        for buffer in self.buffers:
            buffer.close()

    def _take(self, shape: tuple[int, int, int]) -> HostBuffer:
        if shape not in self.free:
            self.free[shape] = queue.Queue()
            host_array = self.engine.host_array if self.asynchronous else None
            for _ in range(BUFFERS_PER_WORKER):
                buffer = HostBuffer((self.per_chunk, *shape), self.shared, host_array)
                self.buffers.append(buffer)
                self.free[shape].put(buffer)
        free = self.free[shape]
        while True:
            try:
                return free.get(timeout=0.1)
            except queue.Empty:
                if self.stop.is_set():
                    raise _Stopped from None


@dataclass
class _Fresh:
    """Maps evaluated into a fresh array (F, H, W, C), as a buffer of writer threads."""

    array: np.ndarray


def exr_attributes(result: FitResult) -> dict:
    """The EXR header attributes that every face of a chunk shares."""
    return {
        "config": result.config.to_dict(),
        "software": f"bezier-batch {__version__}",
        "map": "depth" if result.config.param == "bbox" else "uv displacement",
        "units": "prepared landmark units (normalised image units / scale)",
        **(
            {
                "frame": "displacement in the aligned frame: position = R (s base + "
                "displacement) + t, metrics.alignment = [[s R, t], [0, 1]] (canonical cm -> "
                "prepared frame, row-major)"
            }
            if result.nets.alignment is not None
            else {}
        ),
    }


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
    otherwise; nothing when ``enabled`` is False; ``enabled`` called with the Summary on every
    update when it is a callable."""

    LOG_EVERY = 5.0

    def __init__(self, enabled: bool | Callable[[Summary], None] | None, total: int | None):
        self.callback = enabled if callable(enabled) else None
        self.enabled = self.callback is None and (True if enabled is None else bool(enabled))
        self.total = total
        self.started = self.last_log = time.perf_counter()
        self.bar = None
        if self.enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="face", desc="fitting", dynamic_ncols=True)

    def update(self, summary: Summary) -> None:
        if self.callback is not None:
            self.callback(summary)
        elif self.bar is not None:
            self.bar.update(summary.total - self.bar.n)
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

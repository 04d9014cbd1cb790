"""The batch pipeline: stream faces through fit, evaluate and the writers, with a manifest.

Data flows one way, through bounded queues so memory stays flat however many faces come::

    reader thread          faces -> skip done -> validate -> chunks   (failed rows go straight on)
    one worker per device  chunk -> backend.fit -> evaluate into a host buffer -> write jobs
    writers                job (a few faces) -> io.outputs.write_face (atomic files) -> rows
    calling thread         row -> manifest.jsonl (appended, flushed per face) -> progress
    store (--outputs zarr) chunk -> shard buffers (io.store.ShardSink) -> a shard whole on a
                           writer thread -> its rows, then its record in shards.jsonl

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

import contextlib
import errno
import functools
import hashlib
import inspect
import json
import math
import os
import queue
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import params, surface
from ._version import __version__
from .api import FitResult, fit_checked, split_channels
from .backends import Backend, get_backend, no_wait
from .config import CHANNELS, ConfigError, FitConfig, GridSpec
from .io import atomic, folder, manifest
from .io.exr import VECTORS
from .io.landmarks import DEFAULT_MAX_BYTES, LandmarkFileError, expand, image_paths, read
from .io.outputs import STORE, OutputOptions, write_contact_sheet, write_face
from .io.preview import Photo
from .io.report import write_report
from .io.store import RECORDS, STORE_NAME, ShardSink, StoreWriter
from .params import face_problems, outline_indices
from .reference import channel_width
from .writers import HostBuffer, WriteJob, Writer, Written, make_writers, pool_kind

DEFAULT_MEMORY_BUDGET = 1 << 30  # bytes of evaluated maps in flight
BUFFERS_PER_WORKER = 3  # chunks of maps per worker: arriving, being written, spare


class OutputError(OSError):
    """Writing the run's own files (manifest, config.json) failed: the run stops; the manifest
    keeps whole rows only and a re-run resumes."""


class DiskFullError(OutputError):
    """The output disk is full: the run stops; the manifest stays consistent."""


class RunInterrupted(KeyboardInterrupt):
    """The run stopped at Ctrl-C once the faces in progress were written; ``summary`` says
    what it did, and a re-run of the same command resumes."""

    def __init__(self, summary: Summary):
        done = summary.ok + summary.failed
        super().__init__(f"interrupted: {done} done; rerun the same command to resume")
        self.summary = summary


FINGERPRINT = "landmarks_blake2b"  # manifest field: the face's landmarks, to redo changed faces


def fingerprint(landmarks: np.ndarray) -> str:
    """32 hex digits of BLAKE2b over the landmarks as float64 (L, 3) in C order."""
    data = np.ascontiguousarray(landmarks, np.float64)  # hashed through the buffer, no copy
    return hashlib.blake2b(data, digest_size=16).hexdigest()


READ_BLOCK = 1024  # faces of a file converted and fingerprinted together by the reader
_hashers: list = []  # the pool that fingerprints blocks, made once (``fingerprints``)
_hashers_lock = threading.Lock()


def fingerprints(block: np.ndarray) -> list[str]:
    """``fingerprint`` of each face of a C-contiguous float64 (F, L, 3) block, hashed on a few
    threads (BLAKE2b runs without the GIL): the reader's largest cost a face otherwise."""
    parts = min(len(block) // 64, os.cpu_count() or 1, 8)
    if parts < 2:
        return [fingerprint(face) for face in block]
    with _hashers_lock:
        if not _hashers:
            from concurrent.futures import ThreadPoolExecutor

            _hashers.append(ThreadPoolExecutor(8, thread_name_prefix="fingerprint"))
    pieces = np.array_split(block, parts)
    return [sums for part in _hashers[0].map(fingerprints_of, pieces) for sums in part]


def fingerprints_of(block: np.ndarray) -> list[str]:
    """``fingerprint`` of each face of a C-contiguous float64 (F, L, 3) block, here."""
    return [hashlib.blake2b(face, digest_size=16).hexdigest() for face in block]


@dataclass(frozen=True)
class Face:
    """One face to process: ``landmarks`` (L, 3) as fitted (MediaPipe's normalised image
    coordinates, made isotropic where the file gives the ``image_size`` (width, height):
    ``params.isotropic``), or ``problem`` when it could not be read; ``photo`` its photograph,
    if known."""

    id: str
    landmarks: np.ndarray | None = None
    problem: str | None = None
    photo: Path | None = None
    stem: str = ""  # its outputs' file-name stem, given by the pipeline's reader
    source: str = ""  # where it was read: "file" or "file, face k" (for messages)
    fingerprint: str | None = None  # of its landmarks (``fingerprint``), given by the reader
    index: int = -1  # its place in the store (input order), given by the reader with a store
    image_size: tuple[int, int] | None = None  # its image's (width, height), where known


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
    inputs: Iterable[str | Path],
    images: str | Path | None = None,
    *,
    output: str | Path | None = None,
    max_input_bytes: int = DEFAULT_MAX_BYTES,
) -> Iterator[Face]:
    """Faces of landmark files and directories, one file at a time (``.npy`` memory-mapped).
    An unreadable file (any error while reading it, a file over ``max_input_bytes`` once
    loaded included) yields one failed Face named after it; so does each image in which the
    landmark extraction found no face. The run's own files in the ``output`` folder are never
    read. Photographs (for the preview's Fig. 1) come from the ``images`` folder, else from the
    paths kept in the landmark files."""
    for path in input_files(inputs, output):
        try:
            batch = read(path, max_bytes=max_input_bytes)
        except LandmarkFileError as exc:
            yield Face(Path(path).stem, problem=str(exc), source=str(path))
            continue
        for face_id, reason in batch.skipped.items():
            yield Face(face_id, problem=reason, source=str(path))
        photos = image_paths(batch, images)
        several, where, blank = len(batch.ids) > 1, str(path), Face("")
        for start in range(0, len(batch.ids), READ_BLOCK):  # a block: one copy, hashed together
            stop = start + READ_BLOCK
            block = batch.frame(slice(start, stop))
            sums = fingerprints(block)
            for k, (face_id, landmarks, photo, digest) in enumerate(
                zip(batch.ids[start:stop], block, photos[start:stop], sums, strict=True),
                start,
            ):
                source = f"{where}, face {k}" if several else where
                yield evolve(  # a Face, without the frozen __init__ a face
                    blank,
                    id=face_id,
                    landmarks=landmarks,
                    photo=photo,
                    source=source,
                    fingerprint=digest,
                    image_size=batch.image_size(k),
                )


def input_files(inputs: Iterable[str | Path], output: str | Path | None = None) -> list[Path]:
    """``expand(inputs)`` without the run's own files (config.json, manifest.jsonl, ...) in the
    ``output`` folder, which may be an input folder too."""
    paths = expand(list(inputs))
    if output is None:
        return paths
    return [p for p in paths if not folder.is_run_file(p, Path(output))]


def faces_from_array(
    landmarks: Sequence[np.ndarray], ids: Sequence[str] | None = None
) -> Iterator[Face]:
    """Faces of an (F, L, 3) array, a memory-mapped one included (ids default to the index)."""
    ids = ids if ids is not None else [str(i) for i in range(len(landmarks))]
    for face_id, face in zip(ids, landmarks, strict=True):
        yield Face(str(face_id), np.asarray(face, np.float64))


def count_faces(inputs: Iterable[str | Path], output: str | Path | None = None) -> int | None:
    """Faces in the inputs when cheap to know (every file an .npy: its header), else None."""
    total = 0
    for path in input_files(inputs, output):
        if path.suffix != ".npy":
            return None
        try:
            shape = np.load(path, mmap_mode="r").shape
        except Exception:  # noqa: BLE001 (an unreadable file becomes one failed row)
            total += 1
            continue
        total += shape[0] if len(shape) == 3 else 1
    return total


def safe_name(face_id: str) -> str:
    """A file-name stem for a face id: characters other than letters, digits, . _ - become _."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", face_id) or "_"


WINDOWS_RESERVED = frozenset(
    ["CON", "PRN", "AUX", "NUL", *(f"{port}{k}" for port in ("COM", "LPT") for k in range(1, 10))]
)
MAX_STEM = 255 - len("_position.exr")  # a face's longest file name stays within 255 bytes


class FileStems:
    """Gives each face a file-name stem that no other face of the directory uses.

    The stem is ``safe_name(id)``, unless that, or one of the texture layout's extra names
    (``<stem>_normal``, ``<stem>_position``: face "a" writes a_normal.exr), is taken by another
    face when compared case-insensitively ("Case" and "case" share files on macOS and Windows),
    is a name Windows reserves (CON, NUL, COM1, ... with any extension), is one of the run's own
    names (``folder.RUN_FILES`` and their stems: manifest, config, contact_sheet, report, ...),
    or is longer than MAX_STEM: then it is cut to fit and 8 hex digits of the id's SHA-1 are
    added before its first dot (so "a b" and "a_b" do not share files). Faces are named in
    input order, after the finished faces' files.
    """

    RESERVED = frozenset(
        name.lower() for file in folder.RUN_FILES for name in (file, Path(file).stem)
    )

    def __init__(self, options: OutputOptions, finished: dict[str, dict]):
        vectors = (
            [c for c in options.channels if c in VECTORS] if options.layout == "texture" else []
        )
        self.suffixes = ["", *(f"_{name}" for name in vectors)]
        self.owner: dict[str, str] = {}
        for face_id, row in finished.items():
            for name in row.get("files", []):
                self.owner[name.rsplit(".", 1)[0].lower()] = face_id

    def __call__(self, face_id: str) -> str:
        stem = safe_name(face_id)
        digest = hashlib.sha1(face_id.encode()).hexdigest()
        for length in (0, 8, 40):
            if length:  # before the first dot: "nul.txt" -> "nul-<hash>.txt"
                head, dot, tail = safe_name(face_id)[: MAX_STEM - length - 1].partition(".")
                stem = f"{head}-{digest[:length]}{dot}{tail}"
            if self._free(stem, face_id):
                break
        for suffix in self.suffixes:
            self.owner[(stem + suffix).lower()] = face_id
        return stem

    def _free(self, stem: str, face_id: str) -> bool:
        return (
            len(stem) <= MAX_STEM
            and stem.split(".")[0].upper() not in WINDOWS_RESERVED
            and stem.lower() not in self.RESERVED
            and all(self.owner.get((stem + s).lower(), face_id) == face_id for s in self.suffixes)
        )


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


def check_run_numbers(chunk: int, memory_budget: float, writers: int | None) -> None:
    """ConfigError unless ``chunk`` and ``writers`` (None: the CPU count) are whole numbers >= 1
    and ``memory_budget`` (bytes) a finite number >= 1."""
    for name, value, whole in (
        ("chunk", chunk, True),
        ("memory budget", memory_budget, False),
        ("writers", 1 if writers is None else writers, True),
    ):
        number = isinstance(value, int | float | np.integer | np.floating) and not isinstance(
            value, bool
        )
        if not number or (whole and value != int(value)) or not (1 <= value < math.inf):
            kind = "a whole number" if whole else "a finite number"
            raise ConfigError(f"{name} must be {kind} >= 1, got {value!r}")


def _locked(run_function):
    """``run`` with its numbers checked, then its output folder locked (``folder.FolderLock``)
    for the whole run: a second run into the folder is refused at once."""
    signature = inspect.signature(run_function)

    @functools.wraps(run_function)
    def locked(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        given = bound.arguments
        check_run_numbers(given["chunk"], given["memory_budget"], given["writers"])
        with folder.FolderLock(given["directory"]):
            return run_function(*args, **kwargs)

    return locked


@_locked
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

    Writes ``config.json`` (the effective configuration), ``manifest.jsonl`` and, at the end,
    ``report.html`` (``io.report``). ``writers``
    processes (``pool="process"``) or threads (``"thread"``) encode files (default: the CPU
    count; ``"auto"``: processes above ``writers.THREADS_UP_TO_CORES`` cores, else threads).
    ``writer`` is the per-face output function (benchmarks and tests swap it; with processes
    it must be a module-level function). ``progress``: None (a bar on a terminal, log lines
    otherwise), False (silent), or a callable given the Summary so far whenever rows arrive, in
    the calling thread (instead of the bar). Raises ConfigError when a number is not >= 1, when
    ``directory`` holds finished faces of another configuration or another tool's config.json or
    manifest.jsonl (use ``overwrite``); folder.FolderError when another run writes into it or it
    cannot be a writable folder; DiskFullError when the disk fills and OutputError when writing
    the manifest or config.json fails otherwise, RunInterrupted at Ctrl-C (in each case rows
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
    atomic.remove_partials(directory)
    store = None
    if STORE in options.outputs:
        store_options = options.store_options(len(outline_indices()))
        store = StoreWriter(directory / STORE_NAME, config, store_options, overwrite)
    keep = store.keep if store is not None else None
    finished = _prepare_directory(directory, config, options, engines, overwrite, keep)
    per_chunk = faces_per_chunk(options, chunk, memory_budget, len(engines))
    pipeline = _Pipeline(directory, config, options, engines, per_chunk, writer, finished)
    count = writers or os.cpu_count() or 1
    pipeline.store = store
    summary = Summary(directory, backends=[e.name for e in engines], writers=f"{count} {pool}")
    bar = Progress(progress, total)
    with manifest.Manifest(directory) as rows, _ctrl_c_stops(pipeline):
        for item in pipeline.rows(faces, pool, count):
            pipeline.record(item, rows, summary)
            bar.update(summary)
    bar.close(summary)
    return finish_run(directory, options, store, pipeline, summary, started)


def finish_run(directory: Path, options: OutputOptions, store, stage, summary, started: float):
    """The end of a run of either engine (``stage``: its pipeline or Ray driver, with
    ``read_all``, ``sink``, ``output_error`` and ``interrupted``): the store's arrays finished
    once every input was read, the contact sheet and report.html written; then the run's
    output error or RunInterrupted raised, else its Summary returned."""
    if store is not None and stage.read_all and stage.output_error is None:
        try:
            store.finish(stage.sink.total)
            if store.stale:  # faces left the store (renamed, fewer inputs): so do their rows
                kept = store.keep(manifest.latest(directory)).values()
                lines = "".join(map(manifest.line, kept))
                atomic.write_bytes(directory / manifest.NAME, lines.encode())
        except OSError as exc:
            stage.output_error = output_error(exc, store.path)
    if "preview" in options.outputs and stage.output_error is None:
        try:
            write_contact_sheet(directory, manifest.stream(directory))
        except OSError as exc:
            stage.output_error = output_error(exc, directory / "contact_sheet.png")
    if stage.output_error is None:
        try:
            write_report(directory)
        except OSError as exc:
            stage.output_error = output_error(exc, directory / "report.html")
    summary.seconds = time.perf_counter() - started
    if stage.output_error is not None:
        raise stage.output_error
    if stage.interrupted:
        raise RunInterrupted(summary)
    return summary


@contextlib.contextmanager
def _ctrl_c_stops(pipeline: _Pipeline) -> Iterator[None]:
    """While the run lasts, Ctrl-C stops it cleanly (``pipeline.interrupt``, in a thread of its
    own) instead of raising; a second Ctrl-C raises KeyboardInterrupt at once. Only where
    Ctrl-C is Python's default (the main thread, no handler of the caller's)."""
    ours = threading.current_thread() is threading.main_thread()
    if not ours or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return

    def stop(signum, frame) -> None:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        threading.Thread(target=pipeline.interrupt, daemon=True).start()

    signal.signal(signal.SIGINT, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def output_error(exc: OSError, path: Path) -> OutputError:
    """The run's error for an OSError while writing ``path``: DiskFullError when the disk is
    full, else OutputError."""
    if exc.errno == errno.ENOSPC:
        return DiskFullError(errno.ENOSPC, f"disk full while writing {path}")
    return OutputError(exc.errno, f"could not write {path}: {exc.strerror or exc}")


class _Pipeline:
    """The threads of one run, its writer pool and the bounded queues between them."""

    def __init__(self, directory, config, options, engines, per_chunk, writer, finished):
        self.directory, self.config, self.options = directory, config, options
        self.engines, self.per_chunk, self.writer = engines, per_chunk, writer
        self.done = {face_id: row.get(FINGERPRINT) for face_id, row in finished.items()}
        self.stems = FileStems(options, finished) if options.files else None  # names files
        self.stop = threading.Event()
        self.output_error: OutputError | None = None
        self.interrupted = False
        self.failure: BaseException | None = None
        self.writers = None
        self.stagings: list[_Staging] = []
        self.faces_per_job = per_chunk
        self.chunks: queue.Queue = queue.Queue(maxsize=len(engines) + 1)
        self.out: queue.Queue = queue.Queue()
        self.store: StoreWriter | None = None
        self.sink: ShardSink | None = None
        self.read_all = False  # the reader reached the input's end

    def rows(self, faces: Iterable[Face], pool: str, writers: int) -> Iterator[dict | Written]:
        """Run the pipeline with ``writers`` writers of ``pool``; yields the rows of faces that
        no writer gets (failed or skipped) and each writer job's ``Written`` as it ends."""
        self.writers = make_writers(pool, writers, self.directory, self.options, self.writer)
        self.faces_per_job = faces_per_job(self.per_chunk, writers)
        if self.store is not None:
            rows = not self.options.files
            self.sink = ShardSink(self.store, writers, rows, self._shard_done, self.stop.is_set)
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
            if self.sink is not None:
                self.sink.close()
                self.failure = self.failure or self.sink.failure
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

    def record(self, item: dict | Written, rows: manifest.Manifest, summary: Summary) -> None:
        """Write a row (or a job's rows) to the manifest and count it. When the manifest cannot
        be written, the run stops; the rows not written are not counted (a re-run redoes their
        faces)."""
        try:
            if isinstance(item, Written):
                rows.add_lines(item.lines)
            elif item["status"] != "skipped":
                rows.add(item)
        except OSError as exc:
            self.output_error = self.output_error or output_error(exc, rows.path)
            self._halt()
            return
        if isinstance(item, Written):
            summary.add_written(item)
            if item.commit is not None:  # a store shard: recorded once its rows are written
                item.commit()
        elif item["status"] == "skipped":
            summary.skipped += 1
        else:
            summary.add_row(item)

    def interrupt(self) -> None:
        """Ctrl-C: stop once the faces being written are written."""
        self.interrupted = True
        print(
            "stopping: finishing the faces being written (Ctrl-C again quits at once)",
            file=sys.stderr,
            flush=True,
        )
        self._halt()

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
        seen: dict[str, str] = {}  # id -> where it was read
        try:
            for face in faces:
                if self.stop.is_set():
                    break
                face = name_face(face, seen, self.stems)
                if isinstance(face, dict):  # a duplicate id
                    self.out.put(face)
                    continue
                for admitted in [face] if self.sink is None else self._admit(face):
                    pending = self._take(admitted, pending)
            else:
                self.read_all = self.sink is not None
                for face in self._admit(None) if self.sink is not None else []:
                    pending = self._take(face, pending)
            if pending and not self.stop.is_set():
                self._send(pending)
        finally:
            for _ in self.engines:
                self.chunks.put(None)

    def _finished(self, face: Face) -> bool:
        """Whether ``face`` is done: a finished row of the same landmarks."""
        return is_done(face, self.done)

    def _take(self, face: Face, pending: list[Face]) -> list[Face]:
        """Skip a finished face, record a bad one, or add it to ``pending`` (sent when full)."""
        if self._finished(face):
            self.out.put({"id": face.id, "status": "skipped"})
        elif face.problem:
            self._failed(face, face.problem)
        else:
            pending.append(face)
            if len(pending) == self.per_chunk:
                self._send(pending)
                return []
        return pending

    def _admit(self, face: Face | None) -> list[Face]:
        """The store's view of the next face (None: the input is over): faces of recorded shards
        that match the input are held until their shard is complete, then skipped (their
        failures recorded again), or redone for the per-face files they lack."""
        if face is not None:
            admitted = self.sink.admit(face, face.id, face.fingerprint)
        else:
            admitted = self.sink.end()
        faces = []
        for seat in admitted:
            face = evolve(seat.item, index=seat.index)
            if not seat.stored:
                self.done.pop(face.id, None)  # its shard is written anew
                faces.append(face)
            elif seat.reason is not None:
                self.out.put({"id": face.id, "status": "failed", "reason": seat.reason})
            elif not self.options.files or self._finished(face):
                self.out.put({"id": face.id, "status": "skipped"})
            else:
                faces.append(face)
        return faces

    def _failed(self, face: Face, reason: str) -> None:
        """A face that cannot be written: its failed row (and its place in the store)."""
        self.out.put({"id": face.id, "status": "failed", "reason": reason})
        if self.sink is not None and face.index >= 0:
            self.sink.failed(face.index, reason)

    def _shard_done(self, lines, shares, disk_full, commit) -> None:
        """A store shard is written (or the disk is full): its rows, then its record."""

        def record() -> None:
            try:
                commit()
            except OSError as exc:
                path = self.directory / RECORDS
                self.output_error = self.output_error or output_error(exc, path)
                self._halt()

        self.out.put(Written(lines, shares, commit=record if commit is not None else None))
        if disk_full is not None:
            self.output_error = self.output_error or DiskFullError(errno.ENOSPC, disk_full)
            self._halt()

    def _send(self, pending: list[Face]) -> None:
        """Check a chunk's faces (together): the fittable ones go to the workers."""
        batch, failed = check_chunk(pending, self.config.param)
        for face, problem in failed:
            self._failed(face, problem)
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
        try:
            return launch_chunk(engine, staging, batch, self.config, self.options)
        except BACKEND_ERRORS as exc:
            self._redo_alone(engine, staging, batch, exc)
            return None

    def _hand_off(self, engine: Backend, staging: _Staging, chunk: _Chunk) -> None:
        """Wait for a chunk's maps and send its faces to the writers, a few faces a job."""
        try:
            maps = {kind: arrived() for kind, arrived in chunk.maps.items()}
        except BACKEND_ERRORS as exc:
            chunk.release()
            self._redo_alone(engine, staging, chunk.faces, exc)
            return
        store_alone = self.sink is not None and not self.options.files
        jobs = [] if store_alone else write_jobs(chunk, maps, self.options, self.faces_per_job)
        lease = _Lease(len(jobs) + (self.sink is not None), chunk.release)
        if self.sink is not None:
            self._store(chunk.result, chunk.faces, maps, lease.done)

        def on_done(written: Written) -> None:
            self.out.put(written)
            if written.disk_full is not None:
                full = DiskFullError(errno.ENOSPC, written.disk_full)
                self.output_error = self.output_error or full
                self._halt()
            lease.done()

        for job in jobs:
            self.writers.submit(job, on_done)

    def _store(self, result: FitResult, faces: list[Face], maps: dict, release) -> None:
        """Hand a chunk's nets, metrics and maps to the store's shards (``release`` once they
        are copied and encoded)."""
        values, metrics = store_values(result, faces, maps, self.options)
        indices, ids = np.array([f.index for f in faces]), [f.id for f in faces]
        self.sink.put(indices, ids, values, metrics, release)

    def _redo_alone(self, engine, staging, batch: list[Face], exc: Exception) -> None:
        if len(batch) == 1:
            self._failed(batch[0], f"backend {engine.name} failed: {exc}")
            return
        for face in batch:
            if (chunk := self._launch(engine, staging, [face])) is not None:
                self._hand_off(engine, staging, chunk)


def store_values(
    result: FitResult, faces: list[Face], maps: dict, options: OutputOptions
) -> tuple[dict[str, np.ndarray], dict[str, list]]:
    """A fitted chunk's values of the store's arrays (name -> (n, ...), maps as float, from
    ``maps``: output kind -> (buffer, channels)) and its manifest metric columns."""
    n = len(faces)
    kind = STORE if STORE in maps else "exr"
    buffer, channels = maps.get(kind, (None, ()))
    views = split_channels(buffer.array[:n], channels) if buffer is not None else {}
    values = {
        "nets": result.nets.nets.reshape(n, result.nets.nets.shape[1], -1, 3),
        "outline": np.broadcast_to(result.nets.outline, (n, *result.nets.outline.shape[1:])),
        "smoothness": result.smoothness,
        **({"alignment": result.nets.alignment} if result.nets.alignment is not None else {}),
        **({"box": result.nets.box} if result.nets.box is not None else {}),
        "centroid": result.centroid,
        "scale": result.scale,
        "rmse": result.rmse,
        "max_error": result.max_error,
        "rmse_rel": result.rmse / result.extent,
        **{name: views[name] for name in options.channels},
    }
    metrics = {
        **result.metric_arrays,
        "normalise": [result.config.normalise] * n,
        FINGERPRINT: [f.fingerprint for f in faces],
    }
    return values, metrics


def name_face(face: Face, seen: dict[str, str], stems: FileStems | None) -> Face | dict:
    """A read face named for the run (its file stem and landmark fingerprint), or the failed
    row of a duplicate id. ``seen`` (id -> where it was read) and ``stems`` carry over from face
    to face, in input order; ``stems`` None: no files are written, the stem stays empty."""
    if face.id in seen:
        first, later = seen[face.id] or "an earlier input", face.source or "a later one"
        reason = (
            f"duplicate face id {face.id!r}: {first} and {later} both have it (the "
            "first is fitted): rename one file or give distinct ids"
        )
        return {"id": f"{face.id} (duplicate)", "status": "failed", "reason": reason}
    seen[face.id] = face.source
    sums = face.fingerprint
    if sums is None and face.landmarks is not None:
        sums = fingerprint(face.landmarks)
    return evolve(face, stem=stems(face.id) if stems is not None else "", fingerprint=sums)


def evolve(face: Face, **changes) -> Face:
    """``dataclasses.replace(face, **changes)`` without running the frozen ``__init__`` again
    (a field at a time through ``object.__setattr__``: several times slower, per face)."""
    new = object.__new__(Face)
    new.__dict__.update(face.__dict__, **changes)
    return new


def is_done(face: Face, done: dict[str, str | None]) -> bool:
    """Whether a named face is finished: ``done`` (id -> fingerprint of the finished faces)
    has it with the same landmarks (or a row from before fingerprints)."""
    return face.id in done and done[face.id] in (None, face.fingerprint)


def check_chunk(faces: list[Face], param: str) -> tuple[list[Face], list[tuple[Face, str]]]:
    """A chunk's faces checked together: (the fittable ones, (face, why) for the others)."""
    problems = face_problems([f.landmarks for f in faces], [f.id for f in faces], param)
    pairs = list(zip(faces, problems, strict=True))
    return [f for f, problem in pairs if not problem], [(f, p) for f, p in pairs if p]


def launch_chunk(
    engine: Backend, staging: _Staging, batch: list[Face], config: FitConfig, options: OutputOptions
) -> _Chunk:
    """Fit a chunk and start evaluating its maps into ``staging``'s buffers; raises one of
    BACKEND_ERRORS when the backend fails (its buffers then given back)."""
    chunk = _Chunk(batch)
    try:
        chunk.result = fit_checked(
            np.array([f.landmarks for f in batch]),  # raises for mixed shapes, as np.stack
            [f.id for f in batch],
            config,
            engine,
        )
        for kind, (grid, channels) in options.requests().items():
            chunk.maps[kind] = staging.evaluate(chunk, grid, channels)
    except BACKEND_ERRORS:
        chunk.release()
        raise
    return chunk


def photo_of(face: Face) -> Photo | None:
    """The preview's photograph of a face, with its landmarks back in MediaPipe's normalised
    image coordinates (``Photo``), or None without one."""
    if face.photo is None:
        return None
    if face.image_size is None:
        return Photo(face.photo, face.landmarks)
    return Photo(face.photo, face.landmarks / params.isotropic_factors(face.image_size))


def write_jobs(chunk: _Chunk, maps: dict, options: OutputOptions, per_job: int) -> list[WriteJob]:
    """A fitted chunk's write jobs of ``per_job`` faces; ``maps``: its arrived maps (output
    kind -> (buffer, channels))."""
    result, faces = chunk.result, chunk.faces
    attributes = exr_attributes(result)
    drawn = surface.display_nets(result.nets) if options.needs_nets else None
    jobs = []
    for start in range(0, len(faces), per_job):
        end = min(start + per_job, len(faces))
        part = faces[start:end]
        photos = [photo_of(f) for f in part]
        jobs.append(
            WriteJob(
                first=start,
                ids=[face.id for face in part],
                stems=[face.stem for face in part],
                metrics={
                    **result.metric_columns(start, end),
                    FINGERPRINT: [face.fingerprint for face in part],
                },
                maps=maps,
                nets=drawn[start:end] if options.needs_nets else None,
                points=result.points[start:end] if options.needs_nets else None,
                attributes=attributes,
                photos=photos if any(p is not None for p in photos) else None,
            )
        )
    return jobs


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
        **({"frame": _frame(result.nets)} if result.nets.alignment is not None else {}),
    }


def _frame(nets) -> str:
    """The EXR ``frame`` attribute of a canonical-base fit's maps."""
    alignment = "metrics.alignment = [[s R, t], [0, 1]] (canonical cm -> prepared frame, row-major)"
    if nets.box is not None:
        return (
            "prepared frame: the surface R (s base + displacement) + t rendered over the face's "
            f"x-y box, metrics.box = [lo_x, lo_y, hi_x, hi_y]; {alignment}"
        )
    position = "position = R (s base + displacement) + t"
    return f"displacement in the aligned frame: {position}, {alignment}"


def _prepare_directory(
    directory: Path,
    config: FitConfig,
    options: OutputOptions,
    engines: list,
    overwrite: bool,
    keep: Callable[[dict], dict] | None = None,
) -> set[str]:
    """Write config.json and compact the manifest; returns the finished rows (id -> row).

    Keeps one row per finished face (``ok`` with its files present, and kept by ``keep``: the
    store's recorded shards) and drops every other row: those faces are redone. With
    ``overwrite`` the manifest starts empty; without, another tool's config.json or
    manifest.jsonl is refused (folder.FolderError).
    """
    foreign = [] if overwrite else folder.foreign_files(directory)
    if foreign:
        raise folder.FolderError(
            f"-o {directory} holds {' and '.join(foreign)} that bezier-batch did not write: "
            "choose another -o, or pass --overwrite to replace them"
        )
    effective = {
        "format": folder.CONFIG_FORMAT,
        "software": f"bezier-batch {__version__}",
        "backends": [e.name for e in engines],
        "fit": config.to_dict(),
        "outputs": options.to_dict(),
        "grid_convention": "row i, column j: u = (j + 0.5) / W, v = 1 - (i + 0.5) / H",
        "frame": "x right, y up, z toward the camera; centred on the landmarks' centroid",
        "started": round(time.time(), 3),  # unix time; rows of earlier runs have an earlier "t"
    }
    finished = {} if overwrite else _finished_rows(directory)
    finished = keep(finished) if keep is not None else finished
    previous = directory / "config.json"
    if finished and previous.exists():
        old = json.loads(previous.read_text())
        new = json.loads(json.dumps(effective))
        if (old.get("fit"), old.get("outputs")) != (new["fit"], new["outputs"]):
            raise ConfigError(
                f"{directory} holds {len(finished)} faces made with another configuration "
                "(see its config.json): pass --overwrite to redo them, or choose another -o"
            )
    lines = "".join(json.dumps(row) + "\n" for row in finished.values())
    for path, data in (  # the manifest first: its rows never outlive their config.json
        (directory / manifest.NAME, lines.encode()),
        (previous, json.dumps(effective, indent=2).encode()),
    ):
        try:
            atomic.write_bytes(path, data)
        except OSError as exc:
            raise output_error(exc, path) from None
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

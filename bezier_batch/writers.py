"""The dispatcher's writers: a pool of threads or of processes that write faces' files.

A ``WriteJob`` holds a few faces of one chunk: their maps (rows of the chunk's host buffers),
nets, landmarks, metrics and the EXR attributes they share. ``ThreadWriters`` writes jobs in
threads of this process (OpenEXR releases the GIL while it compresses, but the Python around
each file holds it). ``ProcessWriters`` writes them in processes: maps travel through shared
memory (a job carries only the buffer's name), the rest pickled. Both call ``on_done(written)``
in this process when a job ends, with ``Written``: the manifest lines of the faces written,
the RMSE shares of the ok ones, the failed rows, and the message of a full disk, which stops
the run (the store's shards come back as ``Written`` too, with the commit that records them).
"""

from __future__ import annotations

import errno
import itertools
import multiprocessing
import multiprocessing.connection
import os
import pickle
import queue
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from .api import split_channels
from .config import ConfigError
from .io import manifest
from .io.outputs import FaceOutput, OutputOptions, face_problem
from .io.preview import Photo

WRITE_ATTEMPTS = 3
POOLS = ("auto", "process", "thread")
#: ``auto`` takes processes above this many cores; below, threads measured as fast or faster
THREADS_UP_TO_CORES = 4
Writer = Callable[[Path, FaceOutput, OutputOptions], list[str]]
OnDone = Callable[["Written"], None]


class HostBuffer:
    """A float32 host array (``array``) for a chunk's maps, in shared memory when ``shared``:
    then it pickles as a reference that a writer process attaches to (else it does not
    pickle). ``host_array(shape[, memory])`` makes the array (a backend's: page-locked on
    GPUs), else NumPy does."""

    def __init__(self, shape: tuple[int, ...], shared: bool, host_array=None):
        self.shm = None
        memory = None
        if shared:
            size = max(int(np.prod(shape)) * 4, 1)
            self.shm = shared_memory.SharedMemory(create=True, size=size)
            memory = self.shm.buf
        if host_array is not None:
            self.array = host_array(shape) if memory is None else host_array(shape, memory)
        elif memory is not None:
            self.array = np.ndarray(shape, np.float32, buffer=memory)
        else:
            self.array = np.empty(shape, np.float32)

    def __reduce__(self):
        if self.shm is None:
            raise TypeError("a HostBuffer outside shared memory stays in its process")
        return _attach, (self.shm.name, self.array.shape)

    def close(self) -> None:
        """Free the buffer; its shared memory is unlinked (and unmapped once no view of it is
        left)."""
        self.array = None
        if self.shm is not None:
            try:
                self.shm.close()
            except BufferError:  # a view still exists: the mapping goes with it
                pass
            self.shm.unlink()
            self.shm = None


_ATTACHED: dict[str, shared_memory.SharedMemory] = {}


def _attach(name: str, shape: tuple[int, ...]) -> _Attached:
    if name not in _ATTACHED:
        _ATTACHED[name] = shared_memory.SharedMemory(name=name)
    return _Attached(np.ndarray(shape, np.float32, buffer=_ATTACHED[name].buf))


@dataclass
class _Attached:
    """A HostBuffer as a writer process sees it."""

    array: np.ndarray


@dataclass(frozen=True)
class WriteJob:
    """Faces ``first``, ``first`` + 1, ... of a chunk, to write (columns, cheap to pickle).

    ``ids``, ``stems``: per face; ``metrics``: name -> one value per face; ``photos``: per face
    (or None: no photographs); ``maps``: output kind -> (the chunk's buffer (F, H, W, C),
    channels); ``nets`` (n, K, p+1, q+1, 3) and ``points`` (n, L, 3) of the job's n faces, or
    None when no output needs them (EXR maps alone: then a job pickles to a few hundred bytes a
    face); ``attributes``: the EXR attributes that the chunk's faces share.
    """

    first: int
    ids: list[str]
    stems: list[str]
    metrics: dict[str, list]
    maps: dict[str, tuple[HostBuffer, tuple[str, ...]]]
    nets: np.ndarray | None
    points: np.ndarray | None
    attributes: dict
    photos: list[Photo | None] | None = None

    def outputs(self) -> Iterator[FaceOutput]:
        views = {
            kind: split_channels(buffer.array, channels)
            for kind, (buffer, channels) in self.maps.items()
        }
        names = list(self.metrics)
        for n, values in enumerate(zip(*self.metrics.values(), strict=True)):
            index = self.first + n
            yield FaceOutput(
                id=self.ids[n],
                stem=self.stems[n],
                maps={k: {c: m[index] for c, m in ms.items()} for k, ms in views.items()},
                nets=self.nets[n] if self.nets is not None else None,
                landmarks=self.points[n] if self.points is not None else None,
                photo=self.photos[n] if self.photos is not None else None,
                attributes={
                    "face_id": self.ids[n],
                    "metrics": dict(zip(names, values, strict=True)),
                    **self.attributes,
                },
            )


@dataclass
class Written:
    """What a job wrote: its manifest ``lines`` (one a face written, in order), the RMSE share
    (``rmse_rel``) of each face written, the rows of its failed faces, and ``disk_full``: the
    message when the disk filled (the face being written then has no row: a re-run redoes
    it)."""

    lines: list[str]
    shares: list[float] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    disk_full: str | None = None
    commit: Callable[[], None] | None = None  # run once the lines are in the manifest (store)


def write_job(
    job: WriteJob,
    directory: Path,
    options: OutputOptions,
    writer: Writer,
    stopped: Callable[[], bool],
) -> Written:
    """Write a job's faces, each retried on I/O errors; stops early when ``stopped()``."""
    written = Written([])
    for face in job.outputs():
        if stopped():
            break
        row = _write_face(directory, face, options, writer)
        if row is None:
            written.disk_full = f"disk full while writing {face.id!r} into {directory}"
            break
        written.lines.append(manifest.line(row))
        if row["status"] == "ok":
            written.shares.append(row["rmse_rel"])
        else:
            written.failed.append(row)
    return written


def _write_face(directory, face: FaceOutput, options, writer) -> dict | None:
    """One face's row after up to WRITE_ATTEMPTS tries; None when the disk is full."""
    metrics = face.attributes["metrics"]
    if (problem := face_problem(face, options)) is not None:
        return {"id": face.id, "status": "failed", "reason": problem, **metrics}
    for attempt in range(1, WRITE_ATTEMPTS + 1):
        try:
            files = writer(directory, face, options)
            return {"id": face.id, "status": "ok", "reason": None, **metrics, "files": files}
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                return None
            if attempt == WRITE_ATTEMPTS:
                reason = f"write error after {WRITE_ATTEMPTS} attempts: {exc}"
                return {"id": face.id, "status": "failed", "reason": reason, **metrics}
            time.sleep(0.05 * 4**attempt)
        except Exception as exc:  # noqa: BLE001 (any other error fails this face only)
            reason = f"could not write its outputs: {type(exc).__name__}: {exc}"
            return {"id": face.id, "status": "failed", "reason": reason, **metrics}
    raise AssertionError("the last attempt returns")


class ThreadWriters:
    """``count`` threads writing jobs in this process."""

    shared_memory = False

    def __init__(self, count: int, directory: Path, options: OutputOptions, writer: Writer):
        self.directory, self.options, self.writer = directory, options, writer
        self.jobs: queue.Queue = queue.Queue(maxsize=2 * count)
        self.halted = threading.Event()
        self.failure: BaseException | None = None
        self.threads = [threading.Thread(target=self._serve, daemon=True) for _ in range(count)]
        for thread in self.threads:
            thread.start()

    def submit(self, job: WriteJob, on_done: OnDone) -> None:
        self.jobs.put((job, on_done))

    def halt(self) -> None:
        """Write no further face (the run is stopping)."""
        self.halted.set()

    def close(self) -> None:
        """Wait for the submitted jobs, then end the threads."""
        for _ in self.threads:
            self.jobs.put(None)
        for thread in self.threads:
            thread.join()

    def _serve(self) -> None:
        while (item := self.jobs.get()) is not None:
            job, on_done = item
            try:
                written = write_job(
                    job, self.directory, self.options, self.writer, self.halted.is_set
                )
            except BaseException as exc:  # noqa: BLE001 (reported by the pipeline)
                self.failure = self.failure or exc
                written = Written([])
            on_done(written)


class WriterDied(RuntimeError):
    """A writer process ended unexpectedly (killed, out of memory, crashed)."""


class ProcessWriters:
    """``count`` processes writing jobs; maps come through shared memory.

    Processes start from a fork server where the platform has one (fresh interpreters, no
    CUDA state inherited), else by spawning, and end when this process dies, even by kill -9.
    ``writer`` must be picklable (a module-level function).
    """

    shared_memory = True

    def __init__(self, count: int, directory: Path, options: OutputOptions, writer: Writer):
        try:
            pickle.dumps(writer)
        except (pickle.PicklingError, AttributeError, TypeError) as exc:
            raise ValueError(
                f"writer processes need a module-level writer function, got {writer!r} ({exc}); "
                "define it at module level or use the thread pool"
            ) from None
        methods = multiprocessing.get_all_start_methods()
        context = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
        if context.get_start_method() == "forkserver":
            context.set_forkserver_preload([__name__])
        self.jobs = context.Queue(maxsize=2 * count)
        self.results = context.Queue()
        self.halted = context.Event()
        self.failure: BaseException | None = None
        self.pending: dict[int, OnDone] = {}
        self.numbers = itertools.count()
        self.closing = threading.Event()
        self.processes = [
            context.Process(
                target=_serve,
                args=(self.jobs, self.results, self.halted, directory, options, writer),
                daemon=True,
            )
            for _ in range(count)
        ]
        for process in self.processes:
            process.start()
        self.collector = threading.Thread(target=self._collect, daemon=True)
        self.collector.start()

    def submit(self, job: WriteJob, on_done: OnDone) -> None:
        number = next(self.numbers)
        self.pending[number] = on_done
        while True:
            if self.failure is not None:
                self.pending.pop(number)(Written([]))
                return
            try:
                self.jobs.put((number, job), timeout=0.5)
                return
            except queue.Full:
                continue

    def halt(self) -> None:
        self.halted.set()

    def close(self) -> None:
        """Wait for the submitted jobs, then end the processes."""
        self.closing.set()
        self.results.put((None, None, None))  # wakes the collector
        self.collector.join()
        if self.failure is not None:
            for process in self.processes:
                process.kill()
            # a killed process may hold a queue's lock: send nothing more, wait for nothing
            self.jobs.cancel_join_thread()
            self.results.cancel_join_thread()
        else:
            for _ in self.processes:
                self.jobs.put(None)
        for process in self.processes:
            process.join()
        self.jobs.close()
        self.results.close()

    def _collect(self) -> None:
        """Hand each ended job to its ``on_done``; fails the pool when a process dies (then
        the jobs still out end without rows)."""
        checked = time.monotonic()
        while not (self.closing.is_set() and not self.pending):
            try:
                number, written, error = self.results.get(timeout=0.2)
            except queue.Empty:
                number = None
            else:
                if error is not None and self.failure is None:
                    self.failure = RuntimeError(f"a writer process failed: {error}")
                if (on_done := self.pending.pop(number, None)) is not None:
                    on_done(written or Written([]))
            if number is None or time.monotonic() - checked > 0.5:
                checked = time.monotonic()
                dead = [p for p in self.processes if p.exitcode is not None]
                if dead and self.failure is None:
                    self.failure = WriterDied(
                        f"writer process {dead[0].pid} ended with exit code {dead[0].exitcode}; "
                        "the faces it was writing have no manifest row: re-run to redo them"
                    )
            if self.failure is not None:
                for waiting in list(self.pending):
                    if (on_done := self.pending.pop(waiting, None)) is not None:
                        on_done(Written([]))


def _serve(jobs, results, halted, directory: Path, options: OutputOptions, writer: Writer) -> None:
    """A writer process: write jobs until the end marker."""
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the run in the parent
    while True:
        try:
            item = jobs.get()
        except (EOFError, OSError):
            return
        if item is None:
            return
        number, job = item
        try:
            results.put((number, write_job(job, directory, options, writer, halted.is_set), None))
        except BaseException:  # noqa: BLE001 (reported to the parent)
            results.put((number, None, traceback.format_exc(limit=4)))


def _die_with_parent() -> None:
    """End this process as soon as the process that started the pool dies (a run killed with
    kill -9 leaves no writer behind; the fork server then ends too)."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def pool_kind(pool: str) -> str:
    """``process`` or ``thread`` for a pool name of POOLS: ``auto`` is processes on machines of
    more than THREADS_UP_TO_CORES cores (16 writer threads are bound by the GIL at ~1 k faces/s),
    threads on smaller ones (2 cores: threads were as fast or faster, no start-up)."""
    if pool not in POOLS:
        raise ConfigError(f"writer pool must be one of {', '.join(POOLS)}, got {pool!r}")
    if pool == "auto":
        return "process" if (os.cpu_count() or 1) > THREADS_UP_TO_CORES else "thread"
    return pool


def make_writers(pool: str, count: int, directory: Path, options: OutputOptions, writer: Writer):
    """The writer pool ``pool`` (of POOLS) of ``count`` writers."""
    kind = ProcessWriters if pool_kind(pool) == "process" else ThreadWriters
    return kind(count, directory, options, writer)

"""The batch pipeline on a Ray cluster (Ray Data): ``run`` takes ``dispatch.run``'s arguments
and writes the same files, manifest and config.json.

    namer      inputs -> named faces (ids, stems; duplicates, unreadable files) -> blocks of
               descriptors: (file, face k) of ``FileInputs``, no landmarks (or the landmarks
               of Faces given in memory) -> with a store, one block per shard; each block
               handed on as soon as it is named (for ``FileInputs``, in a Ray Data read task
               on the cluster, beside the fitting; Faces in memory are named by the driver)
    Ray Data   the blocks, streamed -> map_batches(BlockFitter), an actor pool
    actors     one per GPU (or one per CPU): read the block's landmarks from its files, take
               their fingerprints, skip the faces (and store shards) already done, check, fit,
               evaluate, write files (and the block's store shard) atomically -> rows (and the
               shard's record); rows the namer made (duplicates, ...) passed through
    driver     the store's arrays grown over a block's shard (in steps), its rows ->
               manifest.jsonl (one row per face: a retried block's second rows dropped), then
               the shard's record -> shards.jsonl, as the local engine orders them

The namer decides what depends on the whole run in input order (ids, file stems, duplicates,
store slots) as the local engine's reader does; what needs the landmarks (their fingerprint:
is a finished face, or a recorded shard, the same input?) is decided in the actor by the local
engine's rule, so both engines name and skip faces alike and a run may resume with either. The
namer reads each file's ids only (an .npy is memory-mapped: none of its landmarks are read
there), so no landmarks pass through it, and the driver only records. A block travels as one
row of Ray Data (``_packed``: its table's Arrow IPC bytes), so that Ray Data hands it on whole
and at once. An actor holds its backend (compiled kernels) and a writer pool from
``__init__`` on. A worker that dies mid-block is restarted and its block retried (its files,
store shard included, are rewritten atomically, the same bytes; the driver records the shard
once), at most BLOCK_RETRIES times (counted by a small actor: Ray Data retries a dead actor's
task without bound); a face that fails deterministically gets a ``failed`` row inside the
actor, so no block is retried for it. Through Ray Client (``ray://``) the Dataset runs in an
actor on the cluster (Ray Data's executor needs a core worker, which a client lacks) and
streams the rows back. Needs ``pip install "bezier-batch[ray]"``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import functools
import itertools
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .. import dispatch
from ..backends import get_backend
from ..config import ConfigError, FitConfig
from ..dispatch import (
    BACKEND_ERRORS,
    DEFAULT_MEMORY_BUDGET,
    FINGERPRINT,
    DiskFullError,
    Face,
    FileStems,
    Progress,
    Summary,
    check_chunk,
    faces_per_chunk,
    faces_per_job,
    fingerprint,
    input_files,
    is_done,
    launch_chunk,
    name_face,
    store_values,
    write_jobs,
)
from ..io import atomic, manifest
from ..io.landmarks import DEFAULT_MAX_BYTES, LandmarkFileError, image_paths, read
from ..io.outputs import STORE, OutputOptions, write_face
from ..io.store import RECORDS, STORE_NAME, ShardFiles, StoreWriter, ok_lines
from ..native import dropping_native_stderr
from ..params import outline_indices
from ..writers import Writer, Written, make_writers, pool_kind

INSTALL = 'pip install "bezier-batch[ray]"'
#: reruns of a block whose worker died (killed, out of memory, a crash) before the run stops
BLOCK_RETRIES = 3
CLIENT_ATTEMPTS = 3  # tries to join through Ray Client (ray://) when its server fails to start
CLIENT_RETRY_S = 5.0
#: what a Ray Client join's ConnectionError says when the head's server failed to start ours
CLIENT_TRANSIENT = ("client server failed", "ZombieProcess")


class RayUnavailable(ConfigError):
    """Ray is not installed here."""


class WorkerDied(RuntimeError):
    """A block's worker died on every try (a crash, not a Python error): the run stops."""


def import_ray():
    """The ``ray`` module, or RayUnavailable saying how to install it."""
    try:
        import ray
        import ray.data  # noqa: F401 (the extra: ray[data])
    except ImportError as exc:
        raise RayUnavailable(
            f"--engine ray needs Ray Data ({exc.name or exc} is missing): {INSTALL}"
        ) from None
    return ray


class FileInputs:
    """Landmark files and folders (``dispatch.faces_from_files``'s arguments) for the Ray
    engine to read in its actors: the driver reads each file's ids only. Iterating it gives
    ``faces_from_files``'s Faces, so the local engine takes it too."""

    def __init__(
        self,
        inputs: Iterable[str | Path],
        images: str | Path | None = None,
        *,
        output: str | Path | None = None,
        max_input_bytes: int = DEFAULT_MAX_BYTES,
    ):
        self.inputs, self.images = list(inputs), images
        self.output, self.max_input_bytes = output, max_input_bytes

    def __iter__(self) -> Iterator[Face]:
        return dispatch.faces_from_files(
            self.inputs, self.images, output=self.output, max_input_bytes=self.max_input_bytes
        )

    def entries(self) -> Iterator[tuple[Face, tuple[str, int] | None]]:
        """``faces_from_files``'s Faces in its order, without landmarks, each with where its
        landmarks are: (file, face k), or None for a face that could not be read."""
        for path in input_files(self.inputs, self.output):
            try:
                batch = read(path, max_bytes=self.max_input_bytes)
            except LandmarkFileError as exc:
                yield Face(Path(path).stem, problem=str(exc), source=str(path)), None
                continue
            for face_id, reason in batch.skipped.items():
                yield Face(face_id, problem=reason, source=str(path)), None
            photos = image_paths(batch, self.images)
            several = len(batch.ids) > 1
            for k, (face_id, photo) in enumerate(zip(batch.ids, photos, strict=True)):
                source = f"{path}, face {k}" if several else str(path)
                yield Face(face_id, photo=photo, source=source), (str(path), k)


def _entries(faces: Iterable[Face]) -> Iterator[tuple[Face, object]]:
    """(a Face without landmarks, where they are: (file, k), the array itself, or None)."""
    if isinstance(faces, FileInputs):
        yield from faces.entries()
        return
    for face in faces:
        yield dataclasses.replace(face, landmarks=None), face.landmarks


@dispatch._locked
def run(
    faces: Iterable[Face],
    directory: str | Path,
    config: FitConfig | None = None,
    options: OutputOptions | None = None,
    *,
    backend: str = "numpy",
    devices: str | Sequence[str] | None = None,
    chunk: int = 256,
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
    writers: int | None = None,
    pool: str = "auto",
    overwrite: bool = False,
    progress: bool | Callable[[Summary], None] | None = None,
    total: int | None = None,
    writer: Writer = write_face,
    address: str | None = None,
    actors: int | None = None,
) -> Summary:
    """``dispatch.run`` on Ray: the same files, manifest rows and Summary; raises as it does.

    ``faces``: a ``FileInputs`` (its files are read in the actors, the driver reads their ids
    only) or any Faces (their landmarks go from the driver to the actors). ``address``: None
    starts a local Ray instance sized to this machine (and stops it at the end); ``auto`` or
    ``ray://HOST:PORT`` joins a running cluster; a Ray already initialised in this process is
    used as it is. ``actors``: how many (default: one per GPU of the cluster for a
    ``warp-cuda`` backend, or ``auto`` where the cluster has GPUs; else one per CPU).
    ``writers``: writers per actor (default: its CPUs); ``memory_budget``: per actor.
    ``devices`` is the local engine's: Ray places the actors, so it must stay None. ``total``
    is not needed: the driver counts the faces before fitting. The Summary has ``startup``
    too: ``first_block_s`` (from the call to the first block an actor finished),
    ``actor_born_s`` (from the call to each actor's ``__init__``) and ``actor_init_s`` (how
    long each ``__init__`` took), None before any block ran.
    """
    ray = import_ray()
    if devices is not None:
        raise ConfigError(
            "--devices picks the local engine's workers; with --engine ray the cluster's GPUs "
            "are used, one actor each (--actors N to use fewer)"
        )
    if not isinstance(backend, str):
        raise ConfigError("--engine ray takes a backend name (each actor makes its own)")
    if actors is not None and actors < 1:
        raise ConfigError(f"--actors must be >= 1, got {actors}")
    pool_kind(pool)  # checks the name
    started, wall = time.perf_counter(), time.time()
    config = config or FitConfig()
    options = options or OutputOptions()
    directory = Path(directory)
    atomic.remove_partials(directory)
    store = store_options = None
    if STORE in options.outputs:
        store_options = options.store_options(len(outline_indices()))
        store = StoreWriter(directory / STORE_NAME, config, store_options, overwrite)
    label = f"{backend} (ray)"
    finished = dispatch._prepare_directory(
        directory,
        config,
        options,
        [SimpleNamespace(name=label)],
        overwrite,
        store.keep if store is not None else None,
    )
    per_chunk = faces_per_chunk(options, chunk, memory_budget, 1)
    summary = Summary(directory, backends=[label])
    summary.startup = {"first_block_s": None, "actor_init_s": None, "actor_born_s": None}
    driver = _Driver(options, summary, store, wall)
    namer = _Namer(options, finished, per_chunk, store)
    with manifest.Manifest(directory) as rows:
        if isinstance(faces, FileInputs):  # named on the cluster, as the actors fit
            source: object = _NamedInputs(namer, faces)
        else:  # Faces in memory: named here, their landmarks in the blocks
            source = list(namer.blocks(faces))
        bar = Progress(progress, total)
        with _connected(ray, address, quiet=progress is False) as client:
            plan = _plan(ray, backend, actors, writers, pool)
            if isinstance(source, list):
                plan.actors = min(plan.actors, len(source))  # more would idle
            many = "s" if plan.actors > 1 else ""
            summary.backends = [f"{plan.backend} in {plan.actors} Ray actor{many}"]
            summary.writers = f"{plan.writers}-per-actor {plan.pool}"
            fitter = dict(
                directory=str(directory.resolve()),
                config=config,
                options=options,
                backend=plan.backend,
                writer=writer,
                writers=plan.writers,
                pool=plan.pool,
                per_chunk=per_chunk,
                store=store_options,
                max_input_bytes=getattr(faces, "max_input_bytes", DEFAULT_MAX_BYTES),
            )
            work = _Work(source, fitter, plan, quiet=progress is False)
            driver.fit(ray, work, client, rows, bar)
        bar.close(summary)
    return dispatch.finish_run(directory, options, store, driver, summary, started)


@dataclasses.dataclass
class _Work:
    """What the Dataset is made of: the blocks (Arrow tables, named by the driver) or a
    ``_NamedInputs`` (named in a read task), BlockFitter's arguments, the actor plan."""

    source: object
    fitter: dict
    plan: SimpleNamespace
    quiet: bool


@dataclasses.dataclass
class _Seen:
    """The driver's knowledge of a face to send: whether it is finished (and the landmarks'
    fingerprint its row has), and, for a face of a shard whose record has the block's ids, the
    record's fingerprint and failure reason for its slot."""

    finished: bool = False
    done_print: str | None = None
    stored: bool = False
    stored_print: str | None = None
    stored_reason: str | None = None
    stale: bool = False  # a recorded shard whose ids changed: written anew, its rows dropped


class _Namer:
    """Names the faces as the local engine does, in input order, and cuts them into blocks:
    ``blocks`` yields each block as an Arrow table (``_table``) as soon as it is named, so the
    first block can be fitted while the rest of the input is still being named. Holds what
    naming needs and nothing of the run's files: the finished rows (id -> row, for the resume
    rule and the stems), ``per_chunk`` and, with a store, its shard size and records; so it is
    pickled into a Ray Data read task and runs on the cluster (``_NamedInputs``). Faces that
    need no actor (duplicates, unreadable ones without a store, old rows without fingerprints)
    travel in the blocks as finished manifest lines (column ``row``); the last block ends with
    a marker row (no id) whose ``ends`` is the input's count of store slots."""

    def __init__(self, options, finished: dict, per_chunk: int, store: StoreWriter | None):
        self.options, self.finished, self.per_chunk = options, finished, per_chunk
        self.faces = store.faces if store is not None else None  # a shard's faces
        self.records = dict(store.records) if store is not None else None
        self.done = {face_id: row.get(FINGERPRINT) for face_id, row in finished.items()}

    def blocks(self, faces) -> Iterator:
        """The blocks of ``faces`` (a ``FileInputs`` or Faces) as Arrow tables: of
        ``per_chunk`` entries, or with a store each store shard (its faces in input order,
        unreadable ones included: they keep their slots), passed-through rows among them."""
        seen: dict[str, str] = {}
        stems = FileStems(self.options, self.finished)
        block, count = [], 0  # count: faces given store slots
        for face, where in _entries(faces):
            if face.id in seen:  # a duplicate id: name_face's failed row
                block.append((None, None, None, name_face(face, seen, stems)))
            else:  # name_face without a fingerprint (the actor takes it), in one step
                seen[face.id] = face.source
                slot = count if self.faces else -1
                stem = stems(face.id)
                face = Face(face.id, None, face.problem, face.photo, stem, face.source, None, slot)
                if self.faces is None:
                    block.append(self._take(face, where))
                else:
                    count += 1
                    block.append((face, where, None, None))
            if self.faces is None:
                full = len(block) >= self.per_chunk
            else:  # a shard is full once its last face has its slot
                full = block[-1][0] is not None and count % self.faces == 0
            if full:
                yield _packed(_table(self._seen(block)))
                block = []
        block.append((None, None, None, None))  # the marker: the input is over
        yield _packed(_table(self._seen(block), ends=count))

    def _take(self, face: Face, where) -> tuple:
        """A face to fit for its files: skipped when done (the actor compares the landmarks),
        failed when unreadable."""
        finished, done_print = face.id in self.done, self.done.get(face.id)
        if finished and done_print is None:  # is_done without landmarks; an old row: done
            return None, None, None, {"id": face.id, "status": "skipped"}
        if face.problem or where is None:
            return None, None, None, {"id": face.id, "status": "failed", "reason": face.problem}
        return face, where, _Seen(finished, done_print), None

    def _seen(self, block: list) -> list:
        """A store shard's faces with what the driver knows of them: with their record when the
        record has the same ids (the actor then compares the landmarks' fingerprints,
        ShardSink's rule), else to write anew (fitted even where done, as locally)."""
        faces = [face for face, _, _, row in block if row is None and face is not None]
        if self.faces is None or not faces:
            return block
        record = self.records.get(faces[0].index // self.faces)
        stored = record is not None and record["ids"] == [face.id for face in faces]
        prints = record.get("fingerprints") if stored else None
        out = []
        for face, where, _, row in block:
            seen = None
            if row is None and face is not None:
                seen = _Seen(stale=record is not None and not stored)
                if stored:
                    slot = face.index - record["first"]
                    seen = _Seen(
                        face.id in self.done,
                        self.done.get(face.id),
                        True,
                        prints[slot] if prints else None,
                        record.get("failed", {}).get(str(slot)),
                    )
            out.append((face, where, seen, row))
        return out


class _NamedInputs:
    """A Ray Data datasource of one read task that runs ``_Namer.blocks`` over a
    ``FileInputs`` on the cluster, its blocks streamed to the actors as they are named."""

    def __init__(self, namer: _Namer, inputs: FileInputs):
        self.namer, self.inputs = namer, inputs

    def datasource(self):
        from ray.data.block import BlockMetadata
        from ray.data.datasource import Datasource, ReadTask

        namer, inputs = self.namer, self.inputs

        class Named(Datasource):
            def estimate_inmemory_data_size(self):
                return None

            def get_read_tasks(self, parallelism, per_task_row_limit=None, data_context=None):
                meta = BlockMetadata(num_rows=None, size_bytes=None, exec_stats=None)
                return [ReadTask(lambda: namer.blocks(inputs), meta)]

        return Named()


class _Driver:
    """The driver's side of a run: records the actors' rows (one a face) and, with a store,
    grows its arrays over each written shard and records it."""

    def __init__(self, options, summary: Summary, store: StoreWriter | None, wall: float):
        self.options, self.summary, self.store, self.wall = options, summary, store, wall
        self.output_error: dispatch.OutputError | None = None
        self.interrupted = False
        self.recorded: set[str] = set()
        self.shards: set[int] = set()  # recorded in this run
        self.sink = SimpleNamespace(total=None)  # the store's face count (finish_run's)
        self.read_all = False  # the input was named to its end (its marker row came back)
        self.inits: dict[str, float] = {}

    def fit(self, ray, work: _Work, client: bool, rows, bar: Progress) -> None:
        """Fit the blocks on the actors; record each face's first row as it comes. Faces of
        blocks that ended without rows (the run stopped) stay without rows: a rerun does them."""
        batches = _remote_batches(ray, work) if client else _batches(ray, work)
        try:
            for batch in batches:
                died = next((m for m in batch.column("died").to_pylist() if m), None)
                if died is not None:
                    raise WorkerDied(died)
                if not self._record_block(batch, rows):
                    break
                bar.update(self.summary)
        except KeyboardInterrupt:
            self.interrupted = True
        except ray.exceptions.RayActorError as exc:  # an actor Ray could not replace
            raise WorkerDied(
                f"a Ray actor died for good ({exc}); the rows so far are kept and a rerun resumes"
            ) from exc
        finally:
            batches.close()

    def _record_block(self, batch, rows) -> bool:
        """Record a block's new rows (ids seen before are a retried block's: dropped), then,
        the arrays grown over them, its new shards; False when the run must stop (the disk is
        full, the manifest or the shard records cannot be written)."""
        self._timings(batch)
        if any(batch.column("stale").to_pylist()):
            self.store.stale = True
        ends = max(batch.column("ends").to_pylist())
        records = [json.loads(r) for rs in batch.column("record").to_pylist() for r in rs]
        records = [r for r in records if r["shard"] not in self.shards]
        written = Written([])
        for line in (line for lines in batch.column("line").to_pylist() for line in lines):
            row = json.loads(line)
            if row["id"] in self.recorded:
                continue
            self.recorded.add(row["id"])
            if row["status"] == "skipped":
                self.summary.skipped += 1
                continue
            written.lines.append(line)
            if row["status"] == "ok":
                written.shares.append(row["rmse_rel"])
            else:
                written.failed.append(row)
        try:
            for record in records:
                self.store.grow(record["shard"], record["count"])
        except OSError as exc:
            self.output_error = dispatch.output_error(exc, self.store.path)
            return False
        try:
            rows.add_lines(written.lines)
        except OSError as exc:
            self.output_error = dispatch.output_error(exc, rows.path)
            return False
        self.summary.add_written(written)
        try:
            for record in records:
                self.store.commit(record)
                self.shards.add(record["shard"])
        except OSError as exc:
            self.output_error = dispatch.output_error(exc, rows.path.parent / RECORDS)
            return False
        full = next((m for m in batch.column("disk_full").to_pylist() if m), None)
        if full is not None:
            self.output_error = DiskFullError(errno.ENOSPC, full)
            return False
        if ends >= 0:  # the input's last block: every face was named
            self.sink.total, self.read_all = ends, self.store is not None
        return True

    def _timings(self, batch) -> None:
        """The actors' start-up: the first block finished (from the run's start), each actor's
        ``__init__`` time."""
        startup = self.summary.startup
        first = min(batch.column("finished_at").to_pylist()) - self.wall
        if startup["first_block_s"] is None or first < startup["first_block_s"]:
            startup["first_block_s"] = first
        actors = batch.column("actor").to_pylist()
        inits, born = batch.column("init_s").to_pylist(), batch.column("born_at").to_pylist()
        self.inits.update(zip(actors, zip(inits, born, strict=True), strict=True))
        startup["actor_init_s"] = sorted(init for init, _ in self.inits.values())
        startup["actor_born_s"] = sorted(at - self.wall for _, at in self.inits.values())


def _batches(ray, work: _Work) -> Iterator:
    """The fitted blocks' rows as Arrow tables, as Ray Data gives them (the Dataset runs in
    this process)."""
    from ray.data import ActorPoolStrategy

    plan = work.plan
    attempts = ray.remote(num_cpus=0)(_Attempts).remote()
    try:
        with _data_context(work.quiet):  # before the Dataset is made: it keeps the context
            if isinstance(work.source, _NamedInputs):  # one read task, no CPU of its own
                dataset = ray.data.read_datasource(work.source.datasource(), num_cpus=0)
            else:
                dataset = ray.data.from_arrow(work.source)
            # Ray Data replaces a dead actor and reruns its task without bound (its defaults
            # since max_restarts / max_task_retries became ray_remote_args, deprecated in
            # 2.61): BlockFitter counts a block's tries in ``attempts`` and ends it after
            # BLOCK_RETRIES reruns
            fitted = dataset.map_batches(
                BlockFitter,
                fn_constructor_kwargs={**work.fitter, "attempts": attempts},
                batch_size=1,  # a row is a block (a shard, or per_chunk faces)
                batch_format="pyarrow",
                compute=ActorPoolStrategy(
                    size=plan.actors, max_concurrent_calls_per_actor=plan.calls_per_actor
                ),
                num_cpus=plan.cpus,
                num_gpus=plan.gpus,
            )
            yield from fitted.iter_batches(batch_size=None, batch_format="pyarrow")
    finally:
        ray.kill(attempts)


def _remote_batches(ray, work: _Work) -> Iterator:
    """``_batches`` run in a ``_Runner`` actor on the cluster (for a driver connected through
    Ray Client, whose process cannot run Ray Data's executor), handed back as they come."""
    runner = ray.remote(num_cpus=0, max_restarts=0)(_Runner).remote()
    try:
        ray.get(runner.start.remote(work))
        while True:
            for kind, item in ray.get(runner.take.remote()):
                if kind == "end":
                    return
                if kind == "error":
                    raise RuntimeError(f"the Ray Data run on the cluster failed: {item}")
                yield item
    finally:
        ray.kill(runner)


class _Runner:
    """Runs ``_batches`` on a thread of its actor; ``take`` hands back what has come."""

    def __init__(self):
        self.out: queue.Queue = queue.Queue(maxsize=16)

    def start(self, work: _Work) -> None:
        import ray

        def pump() -> None:
            try:
                for batch in _batches(ray, work):
                    self.out.put(("batch", batch))
                self.out.put(("end", None))
            except BaseException as exc:  # noqa: BLE001 (handed to the driver)
                self.out.put(("error", f"{type(exc).__name__}: {exc}"))

        threading.Thread(target=pump, name="ray-data", daemon=True).start()

    def take(self, wait: float = 1.0) -> list[tuple[str, object]]:
        items = []
        with contextlib.suppress(queue.Empty):
            items.append(self.out.get(timeout=wait))
            while len(items) < 8:
                items.append(self.out.get_nowait())
        return items


class _Attempts:
    """How many times each block has been started (a dead worker's block is started again)."""

    def __init__(self):
        self.counts: dict[str, int] = {}

    def start(self, key: str) -> int:
        self.counts[key] = self.counts.get(key, 0) + 1
        return self.counts[key]


_COLUMNS = ["id", "stem", "fingerprint", "source", "photo", "index", "problem"]


def _table(block: list, ends: int = -1):
    """A block of (face, where, _Seen, row) as an Arrow table: the faces' names and places,
    where their landmarks are (``path`` and ``position``, or ``landmarks``: each face's (L, 3)
    float64 values as a list, empty for one read in the actor), what the driver knows; or
    (no face) ``row``, a manifest line to pass through, or, for the marker row (no face, no
    row), ``ends``: the input's store slots."""
    import pyarrow as pa

    faces = [face or Face(row["id"] if row else "") for face, _, _, row in block]
    wheres = [w for _, w, _, _ in block]
    paths = [w[0] if isinstance(w, tuple) else None for w in wheres]
    positions = [w[1] if isinstance(w, tuple) else -1 for w in wheres]
    arrays = [
        np.ascontiguousarray(w, np.float64).ravel()
        if w is not None and not isinstance(w, tuple)
        else np.zeros(0)
        for w in wheres
    ]
    offsets = np.cumsum([0, *(a.size for a in arrays)], dtype=np.int64)
    seen = [s or _Seen() for _, _, s, _ in block]
    rows = [manifest.line(row) if row is not None else None for _, _, _, row in block]
    marker = [face is None and row is None for face, _, _, row in block]
    return pa.table(
        {
            "id": pa.array([None if m else f.id for f, m in zip(faces, marker, strict=True)]),
            "stem": [f.stem for f in faces],
            "fingerprint": pa.array([f.fingerprint for f in faces], pa.string()),
            "source": pa.array([f.source for f in faces], pa.string()),
            "photo": pa.array([str(f.photo) if f.photo else None for f in faces], pa.string()),
            "index": pa.array([f.index for f in faces], pa.int64()),
            "problem": pa.array([f.problem for f in faces], pa.string()),
            "path": pa.array(paths, pa.string()),
            "position": pa.array(positions, pa.int64()),
            "landmarks": pa.LargeListArray.from_arrays(offsets, np.concatenate(arrays)),
            "row": pa.array(rows, pa.string()),
            "ends": pa.array([ends if m else -1 for m in marker], pa.int64()),
            **{
                field.name: pa.array(
                    [getattr(s, field.name) for s in seen],
                    pa.bool_() if field.type in (bool, "bool") else pa.string(),
                )
                for field in dataclasses.fields(_Seen)
            },
        }
    )


def _packed(table):
    """A block's table as one row (its Arrow IPC bytes), so that Ray Data passes it whole."""
    import pyarrow as pa

    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as stream:
        stream.write_table(table)
    return pa.table({"block": pa.array([sink.getvalue().to_pybytes()], pa.large_binary())})


def _unpacked(batch) -> list:
    """The block tables of a batch of ``_packed`` rows."""
    import pyarrow as pa

    return [pa.ipc.open_stream(b.as_buffer()).read_all() for b in batch.column("block")]


class BlockFitter:
    """A Ray Data actor: its backend and writer pool, made once; called with a block (an Arrow
    table of ``_table``), it reads the faces' landmarks, takes their fingerprints, skips what
    is done, checks, fits, evaluates and writes the others (atomic files; with a store, each
    shard of the block whole) and returns their manifest lines (``line``, ``skipped`` ones
    included), the records of the shards written (``record``), when the disk filled
    ``disk_full``, ``stale`` (a recorded shard whose landmarks changed), ``died`` (the block's
    worker died too often: the run stops) and its timings (``actor``, ``init_s``,
    ``born_at``, ``finished_at``)."""

    def __init__(
        self,
        directory,
        config,
        options,
        backend,
        writer,
        writers,
        pool,
        per_chunk,
        store,
        max_input_bytes=DEFAULT_MAX_BYTES,
        attempts=None,
    ):
        began, self.born = time.perf_counter(), time.time()
        self.directory, self.config, self.options = Path(directory), config, options
        self.engine = get_backend(backend)
        self.writers = make_writers(pool, writers, self.directory, options, writer)
        self.per_chunk, self.per_job = per_chunk, faces_per_job(per_chunk, writers)
        self.store = (
            None if store is None else ShardFiles(self.directory / STORE_NAME, config, store)
        )
        self.max_input_bytes, self.attempts = max_input_bytes, attempts
        self.threads = writers
        self.encoding = ThreadPoolExecutor(writers, "encode")  # a shard's maps, as locally
        self.stop = threading.Event()
        self.computing = threading.Lock()
        self.local = threading.local()  # a staging per calling thread (calls may overlap)
        self.stagings: list[dispatch._Staging] = []
        self.reading = threading.Lock()
        self.file: tuple[str, object, str | None] | None = None  # the last file read
        self.name = f"{os.uname().nodename}:{os.getpid()}"
        self.init_s = time.perf_counter() - began

    def __call__(self, batch) -> dict[str, list]:
        """Each row of ``batch`` a block (``_packed``): one row of results each."""
        results = [self._fit_block(block) for block in _unpacked(batch)]
        return {key: [r[key] for r in results] for key in results[0]} if results else {}

    def _fit_block(self, block) -> dict:
        import pyarrow.compute as pc

        died = self._tried_too_often(block)
        passed = block.column("row").to_pylist()  # rows named already: passed through
        lines, records, full = [row for row in passed if row], [], ""
        stale = any(block.column("stale").to_pylist())
        ends = max(block.column("ends").to_pylist(), default=-1)
        faces = block.filter(pc.and_(pc.is_null(block.column("row")), pc.is_valid(block["id"])))
        if not died:
            for shard, items in itertools.groupby(self._items(faces), self._shard_of):
                written, record, full, changed = self._shard_block(list(items), shard)
                lines += written
                records += [record] if record else []
                stale = stale or changed
                if full:
                    self.writers.halt()
                    break
        return {
            "line": lines,
            "record": records,
            "disk_full": full,
            "stale": stale,
            "died": died,
            "ends": ends,
            "actor": self.name,
            "init_s": self.init_s,
            "born_at": self.born,
            "finished_at": time.time(),
        }

    def _tried_too_often(self, block) -> str:
        """Why the block must not run again (its worker died on every try), else ""."""
        if self.attempts is None or not len(block):
            return ""
        import ray

        key = block.column("id")[0].as_py()
        tries = ray.get(self.attempts.start.remote(key))
        if tries <= BLOCK_RETRIES + 1:
            return ""
        return (
            f"the Ray worker of the block from face {key!r} died {BLOCK_RETRIES + 1} times; the "
            "rows so far are kept and a rerun resumes: if a face crashes its backend, fit that "
            "block with --engine local to see which"
        )

    def _items(self, block) -> list[tuple[Face, _Seen]]:
        """The block's faces with their landmarks (read from their files here) and
        fingerprints, and what the driver knew of each."""
        landmarks = block.column("landmarks").combine_chunks()
        values, offsets = landmarks.values.to_numpy(), landmarks.offsets.to_numpy()
        names = [*_COLUMNS, "path", "position"]
        extra = [f.name for f in dataclasses.fields(_Seen)]
        columns = block.select(names + extra).to_pydict()
        items = []
        for k in range(len(offsets) - 1):
            row = {name: columns[name][k] for name in names}
            problem, points, size = row["problem"], None, None
            if problem is None and row["path"] is not None:
                points, problem, size = self._read(row["path"], row["position"], row["id"])
            elif problem is None:
                points = values[offsets[k] : offsets[k + 1]].reshape(-1, 3)
            face = Face(
                row["id"],
                points,
                problem=problem,
                photo=Path(row["photo"]) if row["photo"] is not None else None,
                stem=row["stem"],
                source=row["source"],
                fingerprint=fingerprint(points) if points is not None else None,
                index=row["index"],
                image_size=size,
            )
            items.append((face, _Seen(*(columns[name][k] for name in extra))))
        return items

    def _read(
        self, path: str, position: int, face_id: str
    ) -> tuple[np.ndarray | None, str | None, tuple[int, int] | None]:
        """Face ``position`` of the landmark file ``path`` (the last file read is kept: a
        block's faces come from one or a few files) and its image size, or why it cannot be
        read."""
        with self.reading:
            if self.file is None or self.file[0] != path:
                self.file = None  # the last one freed first
                try:
                    self.file = (path, read(path, max_bytes=self.max_input_bytes), None)
                except LandmarkFileError as exc:
                    self.file = (path, None, str(exc))
            _, batch, problem = self.file
        if batch is None:
            return None, problem, None
        if position >= len(batch.ids) or batch.ids[position] != face_id:
            problem = (
                f"{path} changed during the run: its face {position} is not {face_id!r} any "
                "more; rerun"
            )
            return None, problem, None
        return batch.frame(slice(position, position + 1))[0], None, batch.image_size(position)

    def _shard_of(self, item: tuple[Face, _Seen]) -> int | None:
        face = item[0]
        return face.index // self.store.faces if self.store and face.index >= 0 else None

    def _shard_block(self, items, shard: int | None) -> tuple[list[str], str, str, bool]:
        """A block's faces of one shard (or of none): the lines of faces already done (a
        finished face with the same landmarks; a recorded shard whose landmarks match its
        record, ShardSink's rule: its failures reported again, its faces' files made where
        missing), then ``_block`` for the others; also whether a recorded shard changed."""
        if shard is None:
            skipped, todo = [], []
            for face, seen in items:
                done = seen.finished and is_done(face, _done(face, seen))
                (skipped if done else todo).append(face)
            lines, record, full = self._block(todo, None)
            return [*map(_skipped, skipped), *lines], record, full, False
        stored = items[0][1].stored
        if stored and all(s.stored_print in (None, f.fingerprint) for f, s in items):
            lines, todo = [], []
            for face, seen in items:
                if seen.stored_reason is not None:
                    reason = seen.stored_reason
                    lines.append(
                        manifest.line({"id": face.id, "status": "failed", "reason": reason})
                    )
                elif not self.options.files or (seen.finished and is_done(face, _done(face, seen))):
                    lines.append(_skipped(face))
                elif face.problem:
                    lines.append(
                        manifest.line({"id": face.id, "status": "failed", "reason": face.problem})
                    )
                else:
                    todo.append(dataclasses.replace(face, index=-1))
            written, _, full = self._block(todo, None)
            return lines + written, "", full, False
        written, record, full = self._block([f for f, _ in items], shard)
        return written, record, full, stored  # a stored shard that changed: rewritten

    def _block(self, faces: list[Face], shard: int | None) -> tuple[list[str], str, str]:
        """Fit and write faces (all of ``shard``, or of no shard: None); returns their lines,
        the shard's record (JSON) and the disk-full message (then no shard is written)."""
        state = self.store.shard() if shard is not None else None
        first = shard * self.store.faces if shard is not None else 0
        lines: list[str] = []

        def failed(face: Face, reason: str) -> None:
            lines.append(manifest.line({"id": face.id, "status": "failed", "reason": reason}))
            if state is not None:
                state.fail(face.index - first, reason)

        for face in faces:
            if face.problem:
                failed(face, face.problem)
        fittable, bad = check_chunk([f for f in faces if not f.problem], self.config.param)
        for face, reason in bad:
            failed(face, reason)
        arrived: queue.Queue = queue.Queue()
        jobs = sum(
            self._fit(fittable[start : start + self.per_chunk], arrived, failed, state, first)
            for start in range(0, len(fittable), self.per_chunk)
        )
        written = [arrived.get() for _ in range(jobs)]
        if self.writers.failure is not None:  # a writer process died: stop, as locally
            raise self.writers.failure
        lines += [line for w in written for line in w.lines]
        full = next((w.disk_full for w in written if w.disk_full is not None), "")
        if state is None:
            return lines, "", full
        if not full:
            prints = [f.fingerprint for f in faces]
            record = self.store.write_shard(shard, [f.id for f in faces], prints, state)
            full = record if isinstance(record, str) else ""
        if full:  # no row without its shard
            return [], "", full
        return lines + state.lines, json.dumps(record), ""

    def _fit(self, faces: list[Face], arrived: queue.Queue, failed, state, first: int) -> int:
        """Fit and evaluate a chunk, gather it into the shard ``state`` (None: no store) and
        hand it to the writers (a chunk that fails is redone a face at a time); returns how
        many write jobs will put their Written into ``arrived``."""
        if not faces:
            return 0
        staging = self._staging()
        try:
            with self.computing:  # one chunk at a time on the backend; writes overlap
                chunk = launch_chunk(self.engine, staging, faces, self.config, self.options)
                try:
                    maps = {kind: wait() for kind, wait in chunk.maps.items()}
                except BACKEND_ERRORS:
                    chunk.release()
                    raise
        except BACKEND_ERRORS as exc:
            if len(faces) == 1:
                failed(faces[0], f"backend {self.engine.name} failed: {exc}")
                return 0
            return sum(self._fit([face], arrived, failed, state, first) for face in faces)
        if state is not None:
            values, metrics = store_values(chunk.result, faces, maps, self.options)
            at = np.arange(len(faces))
            slots = np.array([f.index - first for f in faces])
            fill = functools.partial(self._fill, state, slots, values)
            parts = np.array_split(at, min(len(at), self.threads))
            list(self.encoding.map(fill, parts))  # disjoint slots, as ShardSink encodes
            if not self.options.files:
                state.lines += ok_lines([f.id for f in faces], at, metrics)
                chunk.release()
                return 0
        jobs = write_jobs(chunk, maps, self.options, self.per_job)
        lease = dispatch._Lease(len(jobs), chunk.release)

        def on_done(written: Written) -> None:
            arrived.put(written)
            lease.done()

        for job in jobs:
            self.writers.submit(job, on_done)
        return len(jobs)

    def _staging(self) -> dispatch._Staging:
        if not hasattr(self.local, "staging"):
            shared = self.writers.shared_memory
            self.local.staging = dispatch._Staging(self.engine, self.per_chunk, self.stop, shared)
            self.stagings.append(self.local.staging)
        return self.local.staging

    def _fill(self, state, slots: np.ndarray, values: dict, at: np.ndarray) -> None:
        state.fill(self.store, at, slots[at], values)

    def __del__(self) -> None:
        self.encoding.shutdown()
        self.writers.close()
        for staging in self.stagings:
            staging.close()


def _plan(ray, backend: str, actors: int | None, writers: int | None, pool: str):
    """How many actors, on what: one per GPU for a CUDA backend (each sees its GPU as
    ``cuda:0``) with the node's CPUs shared among them as writers, else one per CPU."""
    resources = ray.cluster_resources()
    gpus, cpus = int(resources.get("GPU", 0)), max(1, int(resources.get("CPU", 1)))
    on_gpu = backend.startswith("warp-cuda") or (backend == "auto" and gpus > 0)
    if on_gpu and gpus == 0:
        raise ConfigError(
            f"--backend {backend} needs GPUs, but the Ray cluster has none: start its nodes "
            "with GPUs (ray start --num-gpus N), or pick a CPU backend (numpy, warp-cpu)"
        )
    if on_gpu:
        count = actors or gpus
        per_actor = max(1, cpus // gpus)
        return SimpleNamespace(
            backend="warp-cuda" if backend.startswith("warp-cuda") else backend,
            actors=count,
            gpus=1,
            cpus=per_actor,
            writers=writers or per_actor,
            pool=pool,
            calls_per_actor=2,  # one block computes while the other is written
        )
    return SimpleNamespace(
        backend=backend,
        actors=actors or cpus,
        gpus=None,
        cpus=1,
        writers=writers or 1,
        pool="thread" if pool == "auto" else pool,
        calls_per_actor=1,
    )


def _done(face: Face, seen: _Seen) -> dict[str, str | None]:
    """``is_done``'s finished faces, for one face the driver found finished."""
    return {face.id: seen.done_print}


def _skipped(face: Face) -> str:
    return manifest.line({"id": face.id, "status": "skipped"})


@contextlib.contextmanager
def _connected(ray, address: str | None, quiet: bool) -> Iterator[bool]:
    """Ray for the run: the one of this process if initialised, else a local instance
    (``address`` None, stopped at the end) or the cluster at ``address``; gives whether this
    process is a Ray Client (``ray://``). ``quiet`` silences Ray's logs."""
    started = not ray.is_initialized()
    if started:
        level = logging.ERROR if quiet else logging.WARNING
        saved_level = os.environ.get("RAY_BACKEND_LOG_LEVEL")
        if quiet:  # Ray's C++ side (this process's core worker, raylet, workers) says less
            os.environ["RAY_BACKEND_LOG_LEVEL"] = "fatal"
        # Ray's C++ logger announces the level it read from the environment, and a fresh
        # machine's first start the token it made, on descriptor 2
        announce = ("Set ray log level from environment variable", "authentication token")
        client = address is not None and address.startswith("ray://")
        try:
            with dropping_native_stderr(*announce) if quiet else contextlib.nullcontext():
                for attempt in range(CLIENT_ATTEMPTS if client else 1):
                    try:
                        ray.init(
                            address="local" if address is None else address,
                            log_to_driver=not quiet,
                            logging_level=level,
                            **({} if client else {"include_dashboard": False}),
                        )
                        break
                    except ConnectionError as exc:
                        # a head's client server can fail to start this client's server while
                        # the head is still coming up or busy (or see it die at its start, a
                        # zombie): seen on a loaded 2-core host
                        transient = any(text in str(exc) for text in CLIENT_TRANSIENT)
                        if attempt + 1 == CLIENT_ATTEMPTS or not transient:
                            raise
                        ray.shutdown()
                        time.sleep(CLIENT_RETRY_S)
        except ConnectionError as exc:
            raise ConfigError(
                f"--ray-address {address}: cannot join the Ray cluster ({exc})"
            ) from None
        finally:
            if saved_level is None:
                os.environ.pop("RAY_BACKEND_LOG_LEVEL", None)
            else:
                os.environ["RAY_BACKEND_LOG_LEVEL"] = saved_level
    try:
        yield _is_client(ray)
    finally:
        if started:
            ray.shutdown()


def _is_client(ray) -> bool:
    """Whether this process reaches Ray through Ray Client (``ray://``)."""
    try:
        from ray.util.client import ray as client
    except ImportError:  # pragma: no cover (part of Ray)
        return False
    return client.is_connected()


@contextlib.contextmanager
def _data_context(quiet: bool) -> Iterator[None]:
    """Ray Data's progress bars off while the Dataset runs (the run has its own); ``quiet``
    silences its logs too."""
    from ray.data import DataContext

    context = DataContext.get_current()
    saved = {
        "enable_progress_bars": context.enable_progress_bars,
        "print_on_execution_start": context.print_on_execution_start,
        "target_max_block_size": context.target_max_block_size,
    }
    context.enable_progress_bars = False
    context.print_on_execution_start = False
    # every block out of an operator at once, unmerged: a block of the run is one row (a
    # packed table), which a read task would otherwise gather up to 128 MB before handing on
    context.target_max_block_size = 1
    data_log, bars_log = logging.getLogger("ray.data"), logging.getLogger(_BARS_LOGGER)
    data_level = data_log.level
    data_log.setLevel(logging.ERROR if quiet else logging.WARNING)
    bars_log.addFilter(_no_bars_notice)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(context, name, value)
        data_log.setLevel(data_level)
        bars_log.removeFilter(_no_bars_notice)


_BARS_LOGGER = "ray.data._internal.progress"


def _no_bars_notice(record: logging.LogRecord) -> bool:
    """Drops Ray Data's notice that its progress bars are off (the run shows its own)."""
    return not record.getMessage().startswith("Progress bars disabled")

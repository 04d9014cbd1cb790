"""The batch pipeline on a Ray cluster (Ray Data): ``run`` takes ``dispatch.run``'s arguments
and writes the same files, manifest and config.json.

    driver     faces -> named (ids, stems, fingerprints), done faces skipped -> blocks
    Ray Data   a Dataset of the blocks (``chunk`` faces, or one store shard, each)
               -> map_batches(BlockFitter)
    actors     one per GPU (or one per CPU): check, fit, evaluate, write files (and the
               block's store shard) atomically -> rows (and the shard's record)
    driver     the store's arrays grown over a block's shard, its rows -> manifest.jsonl (one
               row per face: a retried block's second rows dropped), then the shard's record
               -> shards.jsonl, as the local engine orders them

The driver decides everything that depends on the whole run (ids, file stems, what is done), as
the local engine's reader does, so both engines name and skip faces alike and a run may resume
with either. An actor holds its backend (compiled kernels) and a writer pool from ``__init__``
on. A worker that dies mid-block is restarted and its block retried (its files, store shard
included, are rewritten atomically, the same bytes; the driver records the shard once); a face
that fails deterministically gets a ``failed`` row inside the actor, so no block is retried for
it. Needs ``pip install "bezier-batch[ray]"``.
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
import warnings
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
    is_done,
    launch_chunk,
    name_face,
    store_values,
    write_jobs,
)
from ..io import atomic, manifest
from ..io.outputs import STORE, OutputOptions, write_face
from ..io.store import RECORDS, STORE_NAME, ShardFiles, ShardSink, StoreWriter, ok_lines
from ..native import dropping_native_stderr
from ..params import outline_indices
from ..writers import Writer, Written, make_writers, pool_kind

INSTALL = 'pip install "bezier-batch[ray]"'
#: reruns of a block whose worker died (killed, out of memory, a crash) before the run stops
BLOCK_RETRIES = 3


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

    ``address``: None starts a local Ray instance sized to this machine (and stops it at the
    end); ``auto`` or ``ray://HOST:PORT`` joins a running cluster; a Ray already initialised in
    this process is used as it is. ``actors``: how many (default: one per GPU of the cluster
    for a ``warp-cuda`` backend, or ``auto`` where the cluster has GPUs; else one per CPU).
    ``writers``: writers per actor (default: its CPUs); ``memory_budget``: per actor.
    ``devices`` is the local engine's: Ray places the actors, so it must stay None. ``total``
    is not needed: the driver counts the faces before fitting.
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
    started = time.perf_counter()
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
    driver = _Driver(options, summary, store)
    with manifest.Manifest(directory) as rows:
        blocks = driver.read(faces, rows, finished, per_chunk)
        bar = Progress(progress, summary.total + sum(len(b) for b in blocks))
        bar.update(summary)
        if blocks and driver.output_error is None:
            with _connected(ray, address, quiet=progress is False):
                plan = _plan(ray, backend, actors, writers, pool)
                plan.actors = min(plan.actors, len(blocks))  # more would idle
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
                )
                driver.fit(ray, blocks, fitter, plan, rows, bar)
        bar.close(summary)
    return dispatch.finish_run(directory, options, store, driver, summary, started)


class _Driver:
    """The driver's side of a run: reads and names the faces, records the actors' rows and
    (with a store) grows its arrays over each written shard and records it."""

    def __init__(self, options: OutputOptions, summary: Summary, store: StoreWriter | None):
        self.options, self.summary, self.store = options, summary, store
        self.output_error: dispatch.OutputError | None = None
        self.interrupted = False
        self.recorded: set[str] = set()
        self.shards: set[int] = set()  # recorded in this run
        self.sink = None if store is None else ShardSink(store, 1, False, None, lambda: False)
        self.read_all = False  # the input was read to its end
        self.done: dict[str, str | None] = {}
        self.blocks: list[list[Face]] = []
        self.pending: list[Face] = []
        self.key: int | None = None
        self.per_chunk = 1

    def read(self, faces, rows, finished, per_chunk) -> list[list[Face]]:
        """Name every face as the local engine does; records the rows of faces that need no
        fitting (skipped, unreadable, duplicates) and returns the others in blocks: of
        ``per_chunk`` faces, or with a store each store shard to write whole (its faces in
        input order, unreadable ones included: they keep their slots)."""
        seen: dict[str, str] = {}
        stems = FileStems(self.options, finished)
        self.done = {face_id: row.get(FINGERPRINT) for face_id, row in finished.items()}
        self.per_chunk = per_chunk
        for face in faces:
            face = name_face(face, seen, stems)
            if isinstance(face, dict):  # a duplicate id
                found = [face]
            elif self.sink is None:
                found = self._take(face)
            else:
                seats = self.sink.admit(face, face.id, face.fingerprint)
                found = [row for seat in seats for row in self._seat(seat)]
            if not all(self._record_row(row, rows) for row in found):
                return []
        if self.sink is not None:
            found = [row for seat in self.sink.end() for row in self._seat(seat)]
            self.sink.close()
            if not all(self._record_row(row, rows) for row in found):
                return []
            self.read_all = True
        if self.pending:
            self.blocks.append(self.pending)
        return self.blocks

    def _take(self, face: Face) -> list[dict]:
        """A face to fit for its files: skipped when done, failed when unreadable."""
        if is_done(face, self.done):
            return [{"id": face.id, "status": "skipped"}]
        if face.problem:
            return [{"id": face.id, "status": "failed", "reason": face.problem}]
        self._add(face, None)
        return []

    def _seat(self, seat) -> list[dict]:
        """A face as the store admitted it, taken as the local engine takes it: a face of a
        shard to write goes to that shard's block; a recorded shard's faces are skipped
        (failures reported again), or fitted for the files they lack (``index`` -1: no shard)."""
        face = dataclasses.replace(seat.item, index=seat.index)
        if not seat.stored:
            self.done.pop(face.id, None)  # its shard is written anew
            self._add(face, seat.index // self.store.faces)
            return []
        if seat.reason is not None:
            return [{"id": face.id, "status": "failed", "reason": seat.reason}]
        if not self.options.files or is_done(face, self.done):
            return [{"id": face.id, "status": "skipped"}]
        return self._take(dataclasses.replace(face, index=-1))

    def _add(self, face: Face, key: int | None) -> None:
        """Add a face to the block of ``key`` (a shard, or None: blocks of ``per_chunk``)."""
        full = key is None and len(self.pending) == self.per_chunk
        if self.pending and (key != self.key or full):
            self.blocks.append(self.pending)
            self.pending = []
        self.key = key
        self.pending.append(face)

    def fit(self, ray, blocks, fitter: dict, plan: SimpleNamespace, rows, bar: Progress) -> None:
        """Fit the blocks on the actors; record each face's first row as it comes. Faces of
        blocks that ended without rows (the run stopped) stay without rows: a rerun does them."""
        from ray.data import ActorPoolStrategy

        dataset = ray.data.from_arrow([_table(block) for block in blocks])
        with warnings.catch_warnings():  # Ray 2.61 deprecates these for named ones it lacks yet
            warnings.filterwarnings("ignore", "`ray_remote_args` is deprecated")
            fitted = dataset.map_batches(
                BlockFitter,
                fn_constructor_kwargs=fitter,
                batch_size=None if self.store else max(len(b) for b in blocks),  # a shard whole
                batch_format="pyarrow",
                compute=ActorPoolStrategy(
                    size=plan.actors,
                    max_concurrent_calls_per_actor=plan.calls_per_actor,
                ),
                num_cpus=plan.cpus,
                num_gpus=plan.gpus,
                max_restarts=-1,  # a dead actor is replaced,
                max_task_retries=BLOCK_RETRIES,  # and its block retried, this many times
            )
        try:
            for batch in fitted.iter_batches(batch_size=None, batch_format="pyarrow"):
                if not self._record_block(batch, rows):
                    break
                bar.update(self.summary)
        except KeyboardInterrupt:
            self.interrupted = True
        except ray.exceptions.RayActorError as exc:
            raise WorkerDied(
                f"a block's Ray worker died {BLOCK_RETRIES + 1} times ({exc}); the rows so far "
                "are kept and a rerun resumes: if a face crashes its backend, fit that block "
                "with --engine local to see which"
            ) from exc

    def _record_block(self, batch, rows) -> bool:
        """Record a block's new rows (ids seen before are a retried block's: dropped), then,
        the arrays grown over them, its new shards; False when the run must stop (the disk is
        full, the manifest or the shard records cannot be written)."""
        records = [json.loads(r) for r in batch.column("record").to_pylist() if r]
        records = [r for r in records if r["shard"] not in self.shards]
        written = Written([])
        for line in batch.column("line").to_pylist():
            if not line:  # a block that wrote nothing: the disk filled
                continue
            row = json.loads(line)
            if row["id"] in self.recorded:
                continue
            self.recorded.add(row["id"])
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
        return True

    def _record_row(self, row: dict, rows) -> bool:
        if row["status"] == "skipped":
            self.summary.skipped += 1
            return True
        try:
            rows.add(row)
        except OSError as exc:
            self.output_error = dispatch.output_error(exc, rows.path)
            return False
        self.summary.add_row(row)
        return True


def _table(faces: list[Face]):
    """A block of faces as an Arrow table; ``landmarks``: each face's (L, 3) float64 values as
    a list (one buffer for the block)."""
    import pyarrow as pa

    arrays = [
        np.zeros(0) if f.landmarks is None else np.ascontiguousarray(f.landmarks, np.float64)
        for f in faces
    ]
    arrays = [a.ravel() for a in arrays]
    offsets = np.cumsum([0, *(a.size for a in arrays)], dtype=np.int64)
    return pa.table(
        {
            "id": [f.id for f in faces],
            "stem": [f.stem for f in faces],
            "fingerprint": [f.fingerprint for f in faces],
            "source": [f.source for f in faces],
            "photo": [str(f.photo) if f.photo is not None else None for f in faces],
            "index": pa.array([f.index for f in faces], pa.int64()),
            "problem": pa.array([f.problem for f in faces], pa.string()),
            "landmarks": pa.LargeListArray.from_arrays(offsets, np.concatenate(arrays)),
        }
    )


def _faces(table) -> list[Face]:
    landmarks = table.column("landmarks").combine_chunks()
    values, offsets = landmarks.values.to_numpy(), landmarks.offsets.to_numpy()
    names = ["id", "stem", "fingerprint", "source", "photo", "index", "problem"]
    columns = table.select(names).to_pydict()
    return [
        Face(
            face_id,
            values[start:end].reshape(-1, 3) if problem is None else None,
            problem=problem,
            photo=Path(photo) if photo is not None else None,
            stem=stem,
            source=source,
            fingerprint=sums,
            index=index,
        )
        for face_id, stem, sums, source, photo, index, problem, start, end in zip(
            *(columns[name] for name in names), offsets[:-1], offsets[1:], strict=True
        )
    ]


class BlockFitter:
    """A Ray Data actor: its backend and writer pool, made once; called with a block of faces
    (an Arrow table of ``_table``), it checks, fits, evaluates and writes them (atomic files;
    with a store, each shard of the block whole) and returns their manifest lines (``line``),
    the records of the shards written (``record``) and, when the disk filled, ``disk_full``."""

    def __init__(
        self, directory, config, options, backend, writer, writers, pool, per_chunk, store
    ):
        self.directory, self.config, self.options = Path(directory), config, options
        self.engine = get_backend(backend)
        self.writers = make_writers(pool, writers, self.directory, options, writer)
        self.per_chunk, self.per_job = per_chunk, faces_per_job(per_chunk, writers)
        self.store = (
            None if store is None else ShardFiles(self.directory / STORE_NAME, config, store)
        )
        self.threads = writers
        self.encoding = ThreadPoolExecutor(writers, "encode")  # a shard's maps, as locally
        self.stop = threading.Event()
        self.computing = threading.Lock()
        self.local = threading.local()  # a staging per calling thread (calls may overlap)
        self.stagings: list[dispatch._Staging] = []

    def __call__(self, block) -> dict[str, list[str]]:
        lines, records, full = [], [], ""
        for shard, faces in itertools.groupby(_faces(block), self._shard_of):
            written, record, full = self._block(list(faces), shard)
            lines += written
            records += [record] if record else []
            if full:
                self.writers.halt()
                break
        rows = max(len(lines), len(records), 1)
        return {
            "line": lines + [""] * (rows - len(lines)),
            "record": records + [""] * (rows - len(records)),
            "disk_full": [full] * rows,
        }

    def _shard_of(self, face: Face) -> int | None:
        return face.index // self.store.faces if self.store and face.index >= 0 else None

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


@contextlib.contextmanager
def _connected(ray, address: str | None, quiet: bool) -> Iterator[None]:
    """Ray for the run: the one of this process if initialised, else a local instance
    (``address`` None, stopped at the end) or the cluster at ``address``. Ray Data's progress
    bars are off (the run has its own); ``quiet`` silences Ray's logs too."""
    from ray.data import DataContext

    started = not ray.is_initialized()
    if started:
        level = logging.ERROR if quiet else logging.WARNING
        saved_level = os.environ.get("RAY_BACKEND_LOG_LEVEL")
        if quiet:  # Ray's C++ side (this process's core worker, raylet, workers) says less
            os.environ["RAY_BACKEND_LOG_LEVEL"] = "fatal"
        # Ray's C++ logger announces the level it read from the environment, on descriptor 2
        announce = "Set ray log level from environment variable"
        try:
            with dropping_native_stderr(announce) if quiet else contextlib.nullcontext():
                ray.init(
                    address="local" if address is None else address,
                    log_to_driver=not quiet,
                    logging_level=level,
                    include_dashboard=False,
                )
        finally:
            if saved_level is None:
                os.environ.pop("RAY_BACKEND_LOG_LEVEL", None)
            else:
                os.environ["RAY_BACKEND_LOG_LEVEL"] = saved_level
    context = DataContext.get_current()
    saved = {
        "enable_progress_bars": context.enable_progress_bars,
        "print_on_execution_start": context.print_on_execution_start,
    }
    context.enable_progress_bars = False
    context.print_on_execution_start = False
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
        if started:
            ray.shutdown()


_BARS_LOGGER = "ray.data._internal.progress"


def _no_bars_notice(record: logging.LogRecord) -> bool:
    """Drops Ray Data's notice that its progress bars are off (the run shows its own)."""
    return not record.getMessage().startswith("Progress bars disabled")

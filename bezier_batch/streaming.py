"""``bb.stream``: evaluated batches of faces on the device, prepared ahead of the consumer.

Two threads, each ``prefetch`` batches ahead of the next stage (bounded queues)::

    reader thread     source -> batches of landmarks (checked) or of stored nets
    device thread     batch -> fit (landmarks only) -> maps on the device (``device_maps``)
    calling thread    for batch in stream: use batch.maps (DLPack arrays)

So while the consumer holds batch i, the device thread computes batch i + 1 and the reader
reads batch i + 2: up to ``prefetch + 2`` batches of maps exist on the device at once (one more
on a GPU, where the device thread begins a batch before it hands on the one before).
"""

from __future__ import annotations

import queue
import threading
import weakref
from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .api import check_device_maps, fit_checked, start_device_maps
from .backends import Backend, get_backend
from .config import FitConfig, GridSpec, parse_channels
from .params import face_problems
from .reference import ControlNets

POLL_S = 0.05  # how often a thread blocked on a queue looks whether the stream was closed
STATUS_OK = 1  # a store's status of a face fitted without error


@dataclass(frozen=True)
class Batch:
    """One evaluated batch of B faces: ``ids`` (B,); ``index`` (B,) int64 their positions in
    the source (counting failed faces: a store's row, an array's index, the n-th face read from
    files); ``maps`` channel -> (B, H, W) or (B, H, W, 3) array on the backend's device (see
    ``FitResult.evaluate(device=True)``)."""

    ids: list[str]
    index: np.ndarray
    maps: dict


@dataclass(frozen=True)
class _Work:
    """A batch read from the source: landmarks (B, L, 3) float64 to fit, or stored nets."""

    ids: list[str]
    index: np.ndarray
    landmarks: np.ndarray | None = None
    nets: ControlNets | None = None


class _Prefetch:
    """Runs a generator on a daemon thread, at most ``depth`` items ahead of ``__next__``;
    its exception is raised by ``__next__``, after the items before it."""

    def __init__(self, items: Generator, depth: int, name: str):
        self._queue: queue.Queue = queue.Queue(depth)
        self._stop = threading.Event()
        self._done = False
        self.thread = threading.Thread(target=self._run, args=(items,), name=name, daemon=True)
        self.thread.start()

    def _run(self, items: Generator) -> None:
        try:
            for item in items:
                if not self._put(("item", item)):
                    return
            self._put(("end", None))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            self._put(("error", exc))
        finally:
            items.close()

    def _put(self, entry: tuple) -> bool:
        """Queue ``entry`` unless the consumer stops first; False when it stopped."""
        while not self._stop.is_set():
            try:
                self._queue.put(entry, timeout=POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def __iter__(self) -> _Prefetch:
        return self

    def __next__(self):
        while not self._done:
            try:
                kind, item = self._queue.get(timeout=POLL_S)
            except queue.Empty:
                self._done = self._stop.is_set()
                continue
            if kind == "item":
                return item
            self._done = True
            if kind == "error":
                raise item
        raise StopIteration

    def stop(self) -> None:
        self._stop.set()

    def join(self) -> None:
        if self.thread is not threading.current_thread():
            self.thread.join()


def _shut(stages: list[_Prefetch]) -> None:
    """Stop every stage, then wait for their threads (each ends after its current step)."""
    for stage in stages:
        stage.stop()
    for stage in stages:
        stage.join()


class Stream:
    """Iterator of ``Batch``es of a source's faces, in source order, each face once (made by
    ``stream``). ``failed``: (id, reason) of each face skipped so far (the reader runs ahead
    of the batches); ``config``: the FitConfig of the maps (a store's own). ``close()``,
    leaving a ``with`` block or dropping the stream stops its threads and waits for them."""

    def __init__(self, work: Generator[_Work], failed: list, config: FitConfig, evaluate, prefetch):
        self.failed, self.config = failed, config
        reader = _Prefetch(work, prefetch, "bezier-batch stream reader")
        self._device = _Prefetch(evaluate(reader), prefetch, "bezier-batch stream device")
        self._stages = [self._device, reader]
        self._shut = weakref.finalize(self, _shut, self._stages)

    def __iter__(self) -> Stream:
        return self

    def __next__(self) -> Batch:
        return next(self._device)

    def close(self) -> None:
        """Stop reading and evaluating, and wait for the threads to end."""
        self._shut()

    def __enter__(self) -> Stream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def threads(self) -> list[threading.Thread]:
        """The reader's and the device's threads (alive until the stream ends or is closed)."""
        return [stage.thread for stage in self._stages]


def stream(
    source,
    batch: int = 256,
    grid: GridSpec | int = 256,
    channels: str | Sequence[str] = ("depth", "mask"),
    backend: str | Backend = "auto",
    *,
    config: FitConfig | None = None,
    prefetch: int = 1,
) -> Stream:
    """Evaluated batches of faces, on the device, for a training loop::

        with bb.stream("faces.zarr", 256, 512, "depth,mask", "warp-cuda") as batches:
            for b in batches:
                depth = torch.from_dlpack(b.maps["depth"])  # (B, 512, 512), no copy

    ``source``: landmark files or folders (a path or a list of paths: fitted with ``config``),
    an (F, L, 3) landmarks array (memory-mapped ones too; fitted with ``config``), or a store
    (``bb.open_store``'s object or a ``.zarr`` path: its stored nets of the faces whose
    status is ok are evaluated, not refitted). A batch holds up to ``batch`` faces: fewer
    where faces failed (see ``Stream.failed``), where the landmark count changes, and at the
    end. ``prefetch`` batches wait ready in each queue. The backend needs ``device_maps``
    (warp-cuda, warp-cpu, numpy). Errors of the source or the backend are raised by the
    iteration, after the batches before them.
    """
    if not isinstance(batch, int | np.integer) or batch < 1:
        raise ValueError(f"batch must be a positive number of faces, got {batch!r}")
    if not isinstance(prefetch, int | np.integer) or prefetch < 1:
        raise ValueError(f"prefetch must be a positive number of batches, got {prefetch!r}")
    grid = grid if isinstance(grid, GridSpec) else GridSpec(grid)
    channels = parse_channels(channels)
    engine = get_backend(backend)
    check_device_maps(engine)
    failed: list[tuple[str, str]] = []
    work, config = _source_batches(source, int(batch), config, failed)

    def evaluate(items: Iterable[_Work]) -> Generator[Batch]:
        return _evaluated(items, engine, config, grid, channels)

    return Stream(work, failed, config, evaluate, int(prefetch))


def _source_batches(source, size: int, config: FitConfig | None, failed: list):
    """(generator of ``_Work``, the FitConfig of the maps) for a source (see ``stream``)."""
    if isinstance(source, str | Path) and Path(source).suffix == ".zarr":
        from .io.store import open_store  # the store's module, imported only where one is used

        source = open_store(source)
    if hasattr(source, "nets") and hasattr(source, "config"):
        if config is not None and config != source.config:
            raise ValueError(
                "a store's nets were fitted with its own configuration (store.config): leave "
                "config out to stream a store"
            )
        return _store_batches(source, size, failed), source.config
    config = config or FitConfig()
    if isinstance(source, str | Path) or (
        isinstance(source, list | tuple) and all(isinstance(s, str | Path) for s in source)
    ):
        from .dispatch import faces_from_files  # the dispatcher's reader, with its io imports

        paths = [source] if isinstance(source, str | Path) else list(source)
        missing = [str(p) for p in paths if not Path(p).exists()]
        if missing:
            raise FileNotFoundError(f"no such landmark file or folder: {', '.join(missing)}")
        faces = ((f.id, f.landmarks, f.problem) for f in faces_from_files(paths))
        return _landmark_batches(faces, size, config.param, failed), config
    shape = getattr(source, "shape", None)
    if shape is None or len(shape) != 3 or shape[-1] != 3:
        raise ValueError(
            "source must be landmark files or folders, an (F, L, 3) landmarks array, or a "
            f"store (bb.open_store), got {type(source).__name__} of shape {shape}"
        )
    return _landmark_batches(_array_faces(source, size), size, config.param, failed), config


def _array_faces(landmarks, size: int) -> Iterator[tuple[str, np.ndarray, None]]:
    """(id, (L, 3) float64, None) of each face of an (F, L, 3) array, read ``size`` at a time
    (a memory-mapped array is read a block at a time)."""
    for lo in range(0, len(landmarks), size):
        block = np.asarray(landmarks[lo : lo + size], np.float64)
        for offset, face in enumerate(block):
            yield str(lo + offset), face, None


def _landmark_batches(
    faces: Iterable[tuple[str, np.ndarray | None, str | None]], size: int, param: str, failed
) -> Generator[_Work]:
    """Batches of the fittable faces of (id, landmarks (L, 3), problem) in order; the others
    go to ``failed``. A batch ends at ``size`` faces or where the landmark shape changes."""
    pending: list[tuple[int, str, np.ndarray]] = []

    def checked() -> Iterator[_Work]:
        problems = face_problems([f for _, _, f in pending], [i for _, i, _ in pending], param)
        kept = []
        for entry, problem in zip(pending, problems, strict=True):
            if problem:
                failed.append((entry[1], problem))
            else:
                kept.append(entry)
        pending.clear()
        if kept:
            index = np.array([n for n, _, _ in kept], np.int64)
            yield _Work([i for _, i, _ in kept], index, np.array([f for _, _, f in kept]))

    for position, (face_id, landmarks, problem) in enumerate(faces):
        if problem:
            failed.append((face_id, problem))
            continue
        if pending and pending[0][2].shape != landmarks.shape:
            yield from checked()
        pending.append((position, face_id, landmarks))
        if len(pending) == size:
            yield from checked()
    if pending:
        yield from checked()


def _store_batches(store, size: int, failed) -> Generator[_Work]:
    """Batches of the stored nets of a store's ok faces, in order; the others go to ``failed``."""
    ids = list(store.ids)
    status = np.asarray(store.status)
    for index in np.flatnonzero(status != STATUS_OK):
        failed.append((ids[index], f"failed in the store (status {status[index]})"))
    ok = np.flatnonzero(status == STATUS_OK)
    for lo in range(0, ok.size, size):
        index = ok[lo : lo + size]
        contiguous = index[-1] - index[0] + 1 == index.size
        sel = slice(int(index[0]), int(index[-1]) + 1) if contiguous else index
        yield _Work([ids[i] for i in index], index.astype(np.int64), nets=store.nets(sel))


def _evaluated(
    work: Iterable[_Work], engine: Backend, config: FitConfig, grid: GridSpec, channels
) -> Generator[Batch]:
    """Each batch's maps on the device: stored nets evaluated, landmarks fitted first. Where
    the backend computes asynchronously (a GPU), batch i + 1 is begun before batch i is
    awaited and handed on, so the device never waits for this thread's Python."""
    pending = None  # (batch, wait) begun, not yet complete
    for item in work:
        try:
            if item.nets is None:
                fitted = fit_checked(item.landmarks, item.ids, config, engine)
                maps, wait = start_device_maps(
                    engine, fitted.nets, grid, channels, fitted.uncertainty_points
                )
            else:
                maps, wait = start_device_maps(engine, item.nets, grid, channels)
        finally:  # the batch before, also before an error
            yield from _awaited(pending)
        pending = (Batch(item.ids, item.index, maps), wait)
        if wait is None:
            yield from _awaited(pending)
            pending = None
    yield from _awaited(pending)


def _awaited(pending: tuple[Batch, Callable[[], None] | None] | None) -> Iterator[Batch]:
    """The begun batch, once complete (nothing for None)."""
    if pending is not None:
        batch, wait = pending
        if wait is not None:
            wait()
        yield batch

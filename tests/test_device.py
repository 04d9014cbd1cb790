"""Maps that stay on the device (``evaluate(device=True)``, DLPack) and ``bb.stream``."""

from __future__ import annotations

import gc
import sys
import threading
import time
import types
from dataclasses import replace

import numpy as np
import pytest

import bezier_batch as bb
from bezier_batch.dispatch import faces_from_files

ALL = ("depth", "position", "normal", "mask")
GRID = bb.GridSpec(24, 20)
KDL_CPU, KDL_CUDA = 1, 2  # DLPack device types


def fitted(backend, count=5, seed=3):
    return bb.fit(bb.synthetic_faces(count, seed=seed), bb.FitConfig(), backend=backend)


def as_host(array) -> np.ndarray:
    """numpy.from_dlpack of a CPU array; a copy of a GPU one (NumPy takes CPU DLPack only)."""
    return np.from_dlpack(array) if array.__dlpack_device__()[0] == KDL_CPU else array.numpy()


def test_device_maps_equal_evaluate(backend):
    """numpy.from_dlpack of device=True maps equals evaluate(); OpenCL refuses, saying why."""
    result = fitted(backend)
    if not hasattr(backend, "device_maps"):
        with pytest.raises(bb.BackendUnavailable, match="warp-cuda, warp-cpu or numpy"):
            result.evaluate(GRID, ALL, device=True)
        with pytest.raises(bb.BackendUnavailable, match="export no DLPack"):
            bb.stream(bb.synthetic_faces(2), 2, GRID, ALL, backend)
        return
    host = result.evaluate(GRID, "depth,mask")
    maps = result.evaluate(GRID, "depth,mask", device=True)
    assert list(maps) == ["depth", "mask"]
    for name in maps:
        np.testing.assert_array_equal(as_host(maps[name]), host[name])
    host = result.evaluate(GRID, ALL)
    maps = result.evaluate(GRID, ALL, device=True)
    for name in ALL:
        got = as_host(maps[name])
        assert got.shape == host[name].shape and got.dtype == host[name].dtype
        assert got.flags.c_contiguous
        scale = np.abs(host[name]).max()
        np.testing.assert_allclose(got, host[name], rtol=0, atol=1e-6 * scale)


def shared_maps(backend) -> tuple[dict, dict, bool]:
    """(device maps of depth and normal, their data pointers, whether on CUDA); checks they
    are Warp arrays (NumPy on numpy) on the backend's DLPack device."""
    if not hasattr(backend, "device_maps"):
        pytest.skip(f"{backend.name} leaves no maps on the device")
    maps = fitted(backend).evaluate(GRID, "depth,normal", device=True)
    on_cuda = getattr(getattr(backend, "device", None), "is_cuda", False)
    pointers = {}
    for name, array in maps.items():
        if backend.name == "numpy":
            assert isinstance(array, np.ndarray)
            pointers[name] = array.ctypes.data
        else:
            assert isinstance(array, backend.wp.array)
            pointers[name] = array.ptr
        assert array.__dlpack_device__()[0] == (KDL_CUDA if on_cuda else KDL_CPU)
    return maps, pointers, on_cuda


def test_numpy_and_torch_share_device_maps(backend):
    """numpy.from_dlpack (CPU) and torch.from_dlpack (where installed) of device maps share
    their memory: tensor.data_ptr() == warp_array.ptr."""
    maps, pointers, on_cuda = shared_maps(backend)
    for name, array in maps.items():
        if not on_cuda:
            assert np.from_dlpack(array).ctypes.data == pointers[name]
    torch = pytest.importorskip("torch")
    if on_cuda and not torch.cuda.is_available():
        pytest.skip("this torch has no CUDA")
    for name, array in maps.items():
        tensor = torch.from_dlpack(array)
        assert tensor.data_ptr() == pointers[name] and tensor.is_cuda == on_cuda
        assert tuple(tensor.shape) == tuple(as_host(array).shape)


def test_jax_shares_warp_maps(backend):
    """jax.dlpack.from_dlpack takes Warp's maps without a copy (JAX refuses strided arrays:
    hence one contiguous array per channel)."""
    if backend.name == "numpy":
        pytest.skip("JAX copies float64 NumPy maps to float32 unless jax_enable_x64")
    maps, pointers, on_cuda = shared_maps(backend)
    jax = pytest.importorskip("jax")
    if not any(d.platform == ("gpu" if on_cuda else "cpu") for d in jax.devices()):
        pytest.skip(f"this JAX has no {'GPU' if on_cuda else 'CPU'} device")
    for name, array in maps.items():
        assert jax.dlpack.from_dlpack(array).unsafe_buffer_pointer() == pointers[name]


class NetStore:
    """The store interface that ``stream`` reads (``bb.open_store``'s): ids, config, status
    (1 = ok) and nets(sel), over the nets of a real fit; records each ``nets`` selection."""

    def __init__(self, result: bb.FitResult, status: np.ndarray):
        self.ids, self.config, self.status = list(result.ids), result.config, status
        self._nets = result.nets
        self.selections = []

    def __len__(self) -> int:
        return len(self.ids)

    def nets(self, sel) -> bb.ControlNets:
        self.selections.append(sel)
        n = self._nets
        outline = n.outline if n.outline is None or len(n.outline) == 1 else n.outline[sel]
        return replace(n, nets=n.nets[sel], counts=n.counts[sel], cond=n.cond[sel], outline=outline)


class Counting:
    """A backend that counts its ``device_maps`` calls and can hold them until released."""

    def __init__(self, inner, hold: threading.Event | None = None):
        self.inner, self.name, self.calls, self.hold = inner, inner.name, 0, hold
        self.fit, self.evaluate_points = inner.fit, inner.evaluate_points

    def device_maps(self, nets, grid, channels):
        self.calls += 1
        if self.hold is not None:
            self.hold.wait()
        return self.inner.device_maps(nets, grid, channels)


def collect(batches) -> tuple[list[str], list[int], dict[str, list]]:
    ids, index, maps = [], [], {}
    for b in batches:
        assert len(b.ids) == len(b.index) and b.index.dtype == np.int64
        ids += b.ids
        index += b.index.tolist()
        for name, array in b.maps.items():
            maps.setdefault(name, []).append(as_host(array))
    return ids, index, {name: np.concatenate(parts) for name, parts in maps.items()}


def test_stream_array_every_face_once_in_order(backend):
    """An array (memory-mapped) streams each fittable face once, in order, in batches whose
    maps equal fit(...).evaluate of the same faces; bad faces are skipped and reported."""
    if not hasattr(backend, "device_maps"):
        pytest.skip(f"{backend.name} leaves no maps on the device")
    faces = bb.synthetic_faces(8, seed=5)
    faces[2, 7] = np.nan
    faces[6, :, 1] = 0.25  # degenerate: all y equal
    good = [0, 1, 3, 4, 5, 7]
    with bb.stream(faces, 3, GRID, "depth,mask,normal", backend) as batches:
        seen = list(batches)
    assert [b.ids for b in seen] == [["0", "1"], ["3", "4", "5"], ["7"]]
    assert [id for id, _ in batches.failed] == ["2", "6"]
    assert "NaN" in batches.failed[0][1] and "degenerate" in batches.failed[1][1]
    for b in seen:
        result = bb.fit(faces[b.index], backend=backend)
        device = result.evaluate(GRID, "depth,mask,normal", device=True)
        host = result.evaluate(GRID, "depth,mask,normal")
        for name, array in b.maps.items():
            np.testing.assert_array_equal(as_host(array), as_host(device[name]))
            scale = np.abs(host[name]).max()
            np.testing.assert_allclose(as_host(array), host[name], rtol=0, atol=1e-6 * scale)
    ids, index, _ = collect(seen)
    assert ids == [str(i) for i in good] and index == good


def test_stream_memmap_and_files(tmp_path):
    """A memory-mapped .npy and a folder of landmark files stream the same faces; an
    unreadable file is reported in ``failed``, not raised."""
    faces = bb.synthetic_faces(7, seed=11)
    np.save(tmp_path / "all.npy", faces)
    mapped = np.load(tmp_path / "all.npy", mmap_mode="r")
    whole = bb.fit(faces).evaluate(GRID, "depth")["depth"]
    ids, index, maps = collect(bb.stream(mapped, 4, GRID, "depth", "numpy"))
    assert ids == [str(i) for i in range(7)] and index == list(range(7))
    np.testing.assert_allclose(maps["depth"], whole, rtol=0, atol=1e-12)
    folder = tmp_path / "files"
    folder.mkdir()
    iris = np.concatenate([faces[4:], faces[4:, :10]], axis=1)  # 478 landmarks a face
    np.save(folder / "a.npy", faces[:4])
    np.save(folder / "b.npy", iris)
    (folder / "broken.npy").write_bytes(b"not an npy file")
    s = bb.stream([folder], 3, GRID, "depth", "numpy")
    seen = list(s)
    assert [len(b.ids) for b in seen] == [3, 1, 3]  # a batch ends where the landmark count does
    ids, index, maps = collect(seen)
    expected = [f.id for f in faces_from_files([folder]) if f.problem is None]
    assert ids == expected and len(ids) == 7
    assert index == [0, 1, 2, 3, 4, 5, 6]  # broken.npy sorts last: it is face 7 of the reader
    assert [face_id for face_id, _ in s.failed] == ["broken"]
    np.testing.assert_allclose(maps["depth"][:4], whole[:4], rtol=0, atol=1e-12)
    iris_depth = bb.fit(iris).evaluate(GRID, "depth")["depth"]
    np.testing.assert_allclose(maps["depth"][4:], iris_depth, rtol=0, atol=1e-12)
    with pytest.raises(FileNotFoundError, match="no such landmark file"):
        bb.stream(tmp_path / "missing", 2, GRID, "depth", "numpy")


def test_stream_store_evaluates_stored_nets(backend, monkeypatch):
    """A store streams its ok faces' stored nets (no fitting), equal to their evaluation."""
    if not hasattr(backend, "device_maps"):
        pytest.skip(f"{backend.name} leaves no maps on the device")
    result = fitted(backend, count=7)
    status = np.array([1, 1, 0, 1, 1, 1, 0], np.uint8)
    store = NetStore(result, status)
    counting = Counting(backend)
    counting.fit = None  # a store's faces are not refitted
    ids, index, maps = collect(bb.stream(store, 3, GRID, "depth,mask", counting))
    ok = [0, 1, 3, 4, 5]
    assert ids == [str(i) for i in ok] and index == ok and counting.calls == 2
    assert store.selections[0].tolist() == [0, 1, 3] and store.selections[1] == slice(4, 6)
    host = result.evaluate(GRID, "depth,mask")
    for name in maps:
        np.testing.assert_allclose(maps[name], host[name][ok], rtol=0, atol=1e-6)
    fake = types.SimpleNamespace(open_store=lambda path: store if path == "x.zarr" else None)
    monkeypatch.setitem(sys.modules, "bezier_batch.io.store", fake)  # a .zarr path opens it
    s = bb.stream("x.zarr", 2, GRID, "depth", backend)
    assert [b.ids for b in s] == [["0", "1"], ["3", "4"], ["5"]]
    assert s.failed == [
        ("2", "failed in the store (status 0)"),
        ("6", "failed in the store (status 0)"),
    ]
    assert s.config is result.config
    with pytest.raises(ValueError, match="leave config out"):
        bb.stream(store, 2, GRID, "depth", backend, config=bb.FitConfig(degree=(2, 2)))


def test_stream_prepares_next_batch_while_consumer_holds_one():
    """While the consumer holds batch 1, the device thread evaluates batch 2 and (one queued,
    prefetch=1) starts batch 3, and goes no further until the consumer takes more."""
    counting = Counting(bb.get_backend("numpy"))
    faces = bb.synthetic_faces(12, seed=2)
    with bb.stream(faces, 2, GRID, "depth", counting, prefetch=1) as s:
        first = next(s)
        deadline = time.monotonic() + 30
        while counting.calls < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert counting.calls == 3  # batch 1 held, batch 2 queued, batch 3 made, waiting
        time.sleep(0.3)  # room for a bound violation
        assert counting.calls == 3
        assert first.ids == ["0", "1"]
        assert [b.ids[0] for b in s] == ["2", "4", "6", "8", "10"]


class Deferred:
    """A backend that begins its maps (``start_device_maps``) and completes them in ``wait``,
    logging both, as a GPU does; ``fail_at``: the begin call that raises."""

    def __init__(self, inner, fail_at: int | None = None):
        self.inner, self.name, self.log, self.fail_at = inner, inner.name, [], fail_at
        self.fit, self.evaluate_points = inner.fit, inner.evaluate_points
        self.device_maps = inner.device_maps

    def start_device_maps(self, nets, grid, channels):
        begun = sum(entry[0] == "begin" for entry in self.log)
        if begun == self.fail_at:
            raise RuntimeError("the device failed")
        self.log.append(("begin", begun))
        maps = self.inner.device_maps(nets, grid, channels)
        return maps, lambda: self.log.append(("wait", begun))


def test_stream_begins_the_next_batch_before_handing_one_on():
    """On an asynchronous backend the device thread begins batch i + 1 before it awaits batch
    i and hands it on; batches stay whole and in order, and an error beginning a batch comes
    after the batches before it, each awaited."""
    faces = bb.synthetic_faces(7, seed=6)
    deferred = Deferred(bb.get_backend("numpy"))
    ids, _, maps = collect(bb.stream(faces, 3, GRID, "depth", deferred))
    assert ids == [str(i) for i in range(7)]
    np.testing.assert_allclose(maps["depth"], bb.fit(faces).evaluate(GRID, "depth")["depth"])
    assert deferred.log == [
        ("begin", 0), ("begin", 1), ("wait", 0), ("begin", 2), ("wait", 1), ("wait", 2)
    ]  # fmt: skip
    failing = Deferred(bb.get_backend("numpy"), fail_at=2)
    got = []
    with pytest.raises(RuntimeError, match="the device failed"):
        for b in bb.stream(faces, 3, GRID, "depth", failing):
            got += b.ids
    assert got == [str(i) for i in range(6)]
    assert failing.log == [("begin", 0), ("begin", 1), ("wait", 0), ("wait", 1)]


def test_stream_early_stop_ends_threads():
    """close(), leaving a with block and dropping the stream all end both threads, also
    while the device thread is busy and while it waits on a full queue."""
    faces = bb.synthetic_faces(20, seed=4)
    s = bb.stream(faces, 2, GRID, "depth", "numpy")
    next(s)
    threads = s.threads
    s.close()
    assert not any(t.is_alive() for t in threads)
    with pytest.raises(StopIteration):
        next(s)
    with bb.stream(faces, 2, GRID, "depth", "numpy") as s:
        for _ in s:
            break
    assert not any(t.is_alive() for t in s.threads)
    hold = threading.Event()
    s = bb.stream(faces, 2, GRID, "depth", Counting(bb.get_backend("numpy"), hold))
    threads = s.threads
    threading.Timer(0.2, hold.set).start()  # the device thread then ends its current batch
    del s  # and sees the stop: the stream's finalizer stops and joins both threads
    gc.collect()
    for t in threads:
        t.join(timeout=30)
    assert not any(t.is_alive() for t in threads)


class Failing:
    """An (F, 468, 3) array-like whose reads fail from face ``fail_at`` on."""

    def __init__(self, faces: np.ndarray, fail_at: int):
        self.faces, self.fail_at, self.shape = faces, fail_at, faces.shape

    def __len__(self) -> int:
        return len(self.faces)

    def __getitem__(self, sel: slice) -> np.ndarray:
        if sel.stop > self.fail_at:
            raise OSError("input/output error reading the landmarks")
        return self.faces[sel]


def test_stream_errors_reach_the_consumer(backend):
    """An error of the source or the backend is raised by the iteration after the batches
    before it; the stream then ends and its threads are gone."""
    if not hasattr(backend, "device_maps"):
        pytest.skip(f"{backend.name} leaves no maps on the device")
    s = bb.stream(Failing(bb.synthetic_faces(6), fail_at=4), 2, GRID, "depth", backend)
    got = []
    with pytest.raises(OSError, match="input/output error"):
        for b in s:
            got += b.ids
    assert got == ["0", "1", "2", "3"]  # read 2 faces at a time: faces 4, 5 fail
    assert list(s) == []
    for t in s.threads:
        t.join(timeout=30)
    assert not any(t.is_alive() for t in s.threads)
    result = fitted(backend, count=3)
    store = NetStore(replace(result, nets=replace(result.nets, outline=None)), np.ones(3, "u1"))
    s = bb.stream(store, 2, GRID, "depth,mask", backend)
    with pytest.raises(ValueError, match="needs the face outline"):
        next(s)
    s.close()
    with pytest.raises(ValueError, match="batch must be"):
        bb.stream(store, 0, GRID, "depth", backend)
    with pytest.raises(ValueError, match="an \\(F, L, 3\\) landmarks array"):
        bb.stream(np.zeros((3, 468)), 2, GRID, "depth", backend)

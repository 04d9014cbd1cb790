"""The dataset-scale dispatcher: thousands of faces, kills, bad faces, flat memory, workers."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

import bezier_batch as bb
from bezier_batch import dispatch
from bezier_batch.io import exr, manifest
from bezier_batch.io import landmarks as landmark_io
from bezier_batch.io.outputs import OutputOptions
from bezier_batch.params import isotropic
from bezier_batch.synth import write_synthetic

FIT = [sys.executable, "-m", "bezier_batch.cli", "fit"]
SMALL = ["--grid", "24", "--outputs", "exr", "--chunk", "128", "-q"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """2,000 synthetic faces with 20 bad ones mixed in (NaN, degenerate)."""
    path = tmp_path_factory.mktemp("data") / "faces.npy"
    write_synthetic(path, 2000, seed=7)
    faces = np.load(path, mmap_mode="r+")
    faces[100::100, 5, 0] = np.nan  # 19 faces with a NaN
    faces[1999, :, 0] = 0.5  # one degenerate face
    faces.flush()
    return path


def rows_of(directory: Path) -> list[dict]:
    return [json.loads(line) for line in (directory / "manifest.jsonl").read_text().splitlines()]


def check_complete(directory: Path, count: int, bad: set[str]) -> None:
    """Every face has exactly one row; ok faces have valid EXRs; bad ones failed with a reason."""
    rows = rows_of(directory)
    ids = [row["id"] for row in rows]
    assert len(ids) == len(set(ids)) == count
    for row in rows:
        if row["id"] in bad:
            assert row["status"] == "failed" and row["reason"], row
            continue
        assert row["status"] == "ok", row
        for name in row["files"]:
            with OpenEXR.File(str(directory / name), separate_channels=True) as exr:
                assert exr.channels()["Y"].pixels.shape == (24, 24)
    exrs = {p.name for p in directory.glob("*.exr")}
    assert exrs == {f"faces_{i}.exr" for i in range(count) if f"faces#{i}" not in bad}
    assert not list(directory.glob(".*partial"))


BAD = {f"faces#{i}" for i in range(100, 2000, 100)} | {"faces#1999"}


def test_two_thousand_faces_through_the_cli(dataset, tmp_path):
    out = tmp_path / "out"
    done = subprocess.run(
        [*FIT, str(dataset), "-o", str(out), *SMALL], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    check_complete(out, 2000, BAD)
    assert "1980 face(s)" in done.stdout and "20 failed" in done.stdout


def test_killed_runs_resume_to_a_complete_consistent_result(dataset, tmp_path):
    out = tmp_path / "out"
    rng = np.random.default_rng(3)
    command = [*FIT, str(dataset), "-o", str(out), *SMALL, "--pool", "process"]
    for _ in range(3):
        child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(1.0, 4.0))
        child.send_signal(signal.SIGKILL)
        child.wait()
    time.sleep(2.0)
    assert not orphaned_writers(), "writer processes outlived their killed run"
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    check_complete(out, 2000, BAD)


def orphaned_writers() -> list[int]:
    """Fork servers (and their writer processes) whose run has died: adopted by init."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            command = (proc / "cmdline").read_bytes()
            parent = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if b"multiprocessing.forkserver" in command and parent == 1:
            found.append(int(proc.name))
    return found


def peak_rss_kib(count: int, tmp_path: Path) -> int:
    path = tmp_path / f"faces{count}.npy"
    write_synthetic(path, count, seed=count)
    script = (
        "import resource, sys; from bezier_batch.cli import main; "
        f"code = main(['fit', {str(path)!r}, '-o', {str(tmp_path / f'o{count}')!r}, "
        "'--grid', '64', '--outputs', 'exr', '--chunk', '64', '-q']); "
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(code)"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    return int(done.stdout.strip().splitlines()[-1])


def test_memory_stays_flat_with_the_dataset_size(tmp_path):
    small, large = peak_rss_kib(500, tmp_path), peak_rss_kib(2000, tmp_path)
    assert large <= small + 40 * 1024, (small, large)  # 4x the faces, at most 40 MiB more


def test_several_workers_share_the_faces(tmp_path):
    faces = bb.synthetic_faces(300, seed=1)
    summary = dispatch.run(
        dispatch.faces_from_array(faces),
        tmp_path,
        options=OutputOptions(outputs=()),
        devices="cpu,cpu,cpu",
        chunk=16,
        progress=False,
    )
    assert summary.ok == 300 and summary.backends == ["numpy"] * 3
    reference = bb.fit(faces).rmse
    got = {row["id"]: row["rmse"] for row in manifest.read(tmp_path)}
    np.testing.assert_allclose([got[str(i)] for i in range(300)], reference, rtol=1e-12)


def test_worker_names():
    assert dispatch.worker_backends("numpy", None) == ["numpy"]
    assert dispatch.worker_backends("numpy", "cuda:0,cuda:1") == ["warp-cuda:0", "warp-cuda:1"]
    assert dispatch.worker_backends("warp-cuda", "cpu,opencl:Portable:0") == [
        "warp-cpu",
        "opencl:Portable:0",
    ]
    with pytest.raises(bb.ConfigError):
        dispatch.worker_backends("numpy", ",")


def test_chunks_follow_the_memory_budget():
    options = OutputOptions(outputs=("exr",), grid=bb.GridSpec(512), channels="all")
    per_face = 512 * 512 * 9 * 8  # 9 channel components (with uncertainty), float64
    assert dispatch.faces_per_chunk(options, 256, 10 * per_face * 3, workers=1) == 10
    assert dispatch.faces_per_chunk(options, 256, 10 * per_face * 3, workers=2) == 5
    assert dispatch.faces_per_chunk(options, 4, 1 << 40, workers=1) == 4
    assert dispatch.faces_per_chunk(OutputOptions(outputs=()), 64, 1, workers=1) == 64


class SlowCopies:
    """The NumPy backend with an ``evaluate_async`` whose copies land late, on another thread:
    it logs when each chunk is launched and waited for, and counts its host buffers."""

    name = "slow-copies"

    def __init__(self):
        self.inner = bb.get_backend("numpy")
        self.log: list[tuple[str, int]] = []
        self.buffers = 0
        self.pool = ThreadPoolExecutor(2)

    def fit(self, *args):
        return self.inner.fit(*args)

    def evaluate(self, *args):
        return self.inner.evaluate(*args)

    def evaluate_points(self, *args):
        return self.inner.evaluate_points(*args)

    def host_array(self, shape):
        self.buffers += 1
        return np.full(shape, np.nan, np.float32)

    def evaluate_async(self, nets, grid, channels, out):
        chunk = sum(event == "launch" for event, _ in self.log)
        self.log.append(("launch", chunk))

        def copy():
            time.sleep(0.01)
            out[...] = self.inner.evaluate(nets, grid, channels)

        copying = self.pool.submit(copy)

        def wait():
            self.log.append(("wait", chunk))
            copying.result()

        return wait


def test_maps_arrive_in_recycled_buffers_while_the_next_chunk_launches(tmp_path):
    faces = bb.synthetic_faces(90, seed=5)
    engine, written = SlowCopies(), {}

    def keep(directory, face, options):
        # the first chunk's last face is slow to write: later chunks must not take its buffer
        time.sleep(0.4 if face.id == "7" else 0.0)
        written[face.id] = {name: np.array(m) for name, m in face.maps["exr"].items()}
        return []

    options = OutputOptions(outputs=("exr",), grid=bb.GridSpec(20))
    summary = dispatch.run(
        dispatch.faces_from_array(faces),
        tmp_path,
        options=options,
        backend=engine,
        chunk=8,
        writers=3,
        progress=False,
        writer=keep,
        pool="thread",
    )
    assert summary.ok == 90
    assert engine.buffers == dispatch.BUFFERS_PER_WORKER  # 12 chunks through 3 buffers
    launched = [n for event, n in engine.log if event == "launch"]
    assert launched == list(range(12))
    for n in range(11):  # chunk n + 1 was launched before chunk n was waited for
        assert engine.log.index(("launch", n + 1)) < engine.log.index(("wait", n))
    want = bb.fit(faces).evaluate(20, ("depth", "mask"))
    for i in range(90):
        for name in ("depth", "mask"):
            np.testing.assert_allclose(written[str(i)][name], want[name][i], atol=1e-6)


def test_write_errors_are_retried_then_recorded(tmp_path):
    calls = {}

    def flaky(directory, face, options):
        calls[face.id] = calls.get(face.id, 0) + 1
        if face.id == "1" or (face.id == "2" and calls["2"] < 3):
            raise OSError(errno.EIO, "simulated I/O error")
        if face.id == "3":
            raise ModuleNotFoundError("No module named 'scipy'")
        return []

    summary = dispatch.run(
        dispatch.faces_from_array(bb.synthetic_faces(4)),
        tmp_path,
        progress=False,
        options=OutputOptions(outputs=("exr",), grid=bb.GridSpec(8)),
        writer=flaky,
        pool="thread",
    )
    rows = manifest.latest(tmp_path)
    assert rows["1"]["status"] == "failed" and "after 3 attempts" in rows["1"]["reason"]
    assert rows["2"]["status"] == "ok" and calls["2"] == 3
    assert rows["3"]["status"] == "failed" and "No module named 'scipy'" in rows["3"]["reason"]
    assert calls["3"] == 1  # not an I/O error: not retried
    assert (summary.ok, summary.failed) == (2, 2)


def test_a_full_disk_stops_the_run_with_a_consistent_manifest(tmp_path):
    written = []

    def fills_up(directory, face, options):
        if len(written) >= 5:
            raise OSError(errno.ENOSPC, "No space left on device")
        written.append(face.id)
        return []

    with pytest.raises(dispatch.DiskFullError, match="disk full"):
        dispatch.run(
            dispatch.faces_from_array(bb.synthetic_faces(40)),
            tmp_path,
            progress=False,
            options=OutputOptions(outputs=("exr",), grid=bb.GridSpec(8)),
            writer=fills_up,
            pool="thread",
            chunk=8,
            writers=1,
        )
    rows = manifest.read(tmp_path)
    assert sorted(r["id"] for r in rows) == sorted(written)
    assert all(r["status"] == "ok" for r in rows)
    # Space again: the same run resumes and finishes the rest.
    summary = dispatch.run(
        dispatch.faces_from_array(bb.synthetic_faces(40)),
        tmp_path,
        progress=False,
        options=OutputOptions(outputs=("exr",), grid=bb.GridSpec(8)),
        writer=lambda *a: [],
        pool="thread",
    )
    assert (summary.skipped, summary.ok) == (5, 35)
    assert len(manifest.read(tmp_path)) == 40


def test_another_configuration_is_refused_unless_overwriting(tmp_path, real_face):
    np.save(tmp_path / "face.npy", real_face)
    args = [
        "fit",
        str(tmp_path / "face.npy"),
        "-o",
        str(tmp_path / "o"),
        "--outputs",
        "exr",
        "--grid",
        "16",
        "-q",
    ]
    from bezier_batch.cli import main

    assert main(args) == 0
    assert main(args + ["--degree", "2"]) == 2
    assert main(args + ["--degree", "2", "--overwrite"]) == 0


def test_progress_logs_plain_lines_when_not_a_terminal(capsys, monkeypatch, tmp_path):
    monkeypatch.setattr(dispatch.Progress, "LOG_EVERY", 0.0)
    summary = dispatch.run(
        dispatch.faces_from_array(bb.synthetic_faces(3)),
        tmp_path,
        options=OutputOptions(outputs=()),
        total=3,
        progress=True,
    )
    err = capsys.readouterr().err
    assert summary.ok == 3 and "fitting: 3/3 faces (100.0%)" in err and "faces/s" in err


def test_progress_callable_sees_every_face_and_prints_nothing(capsys, tmp_path):
    faces = bb.synthetic_faces(7)
    faces[2, 5] = np.nan
    seen = []
    summary = dispatch.run(
        dispatch.faces_from_array(faces),
        tmp_path,
        options=OutputOptions(outputs=()),
        chunk=3,
        progress=lambda s: seen.append((s.ok, s.failed)),
    )
    assert summary.ok == 6 and capsys.readouterr().err == ""
    assert seen == sorted(seen) and seen[-1] == (6, 1)


def test_synth_command(tmp_path):
    from bezier_batch.cli import main

    assert main(["synth", "10", "-o", str(tmp_path / "s.npy"), "--seed", "4"]) == 0
    faces = np.load(tmp_path / "s.npy")
    assert faces.shape == (10, 468, 3) and np.isfinite(faces).all()
    assert bb.fit(faces).rmse.max() < 0.05


def test_duplicate_ids_are_recorded_not_merged(tmp_path, real_face):
    from bezier_batch.io.landmarks import write

    np.save(tmp_path / "a.npy", real_face)
    write(tmp_path / "a.csv", real_face[None] * 1.1, ids=["a"])
    summary = dispatch.run(
        dispatch.faces_from_files([tmp_path / "a.npy", tmp_path / "a.csv"]),
        tmp_path / "out",
        options=OutputOptions(outputs=()),
        progress=False,
    )
    rows = manifest.latest(tmp_path / "out")
    assert rows["a"]["status"] == "ok" and summary.failed == 1
    assert "duplicate face id 'a'" in rows["a (duplicate)"]["reason"]


def test_faces_whose_names_would_clash_get_files_of_their_own(tmp_path):
    ids = ["a", "a_normal", "a b", "a_b", "x/y", "x_y"]
    faces = bb.synthetic_faces(len(ids), seed=6)
    options = OutputOptions(outputs=("exr",), grid=bb.GridSpec(16), channels="depth,normal,mask")
    summary = dispatch.run(
        dispatch.faces_from_array(faces, ids), tmp_path, options=options, progress=False
    )
    assert summary.ok == len(ids)
    files = [name for row in summary.rows for name in row["files"]]
    assert len(files) == len(set(files)) == 2 * len(ids)  # depth + mask, and the normal map
    for row in summary.rows:
        for name in row["files"]:
            _, meta = exr.read(tmp_path / name)
            assert meta["face_id"] == row["id"], (name, row["id"])
    stems = {row["id"]: row["files"][0].removesuffix(".exr") for row in summary.rows}
    assert stems["a"] == "a" and stems["a b"] == "a_b" and stems["x/y"] == "x_y"
    assert stems["a_normal"].startswith("a_normal-") and stems["a_b"].startswith("a_b-")
    again = dispatch.run(
        dispatch.faces_from_array(faces[::-1], ids[::-1]), tmp_path, options=options, progress=False
    )  # resumed in another order
    assert again.skipped == len(ids)


def fails_on_face_1(directory, face, options):
    """A writer for the process pool: face "1" always hits an I/O error, the rest succeed."""
    if face.id == "1":
        raise OSError(errno.EIO, "simulated I/O error")
    return []


def full_from_face_20(directory, face, options):
    if int(face.id) >= 20:
        raise OSError(errno.ENOSPC, "No space left on device")
    return []


def dies_on_face_5(directory, face, options):
    if face.id == "5":
        os._exit(3)
    return []


def test_writer_processes_record_errors_and_stop_on_a_full_disk(tmp_path):
    faces = bb.synthetic_faces(40)
    options = OutputOptions(outputs=("exr",), grid=bb.GridSpec(8))
    run = dict(progress=False, options=options, chunk=8, writers=2, pool="process")
    summary = dispatch.run(
        dispatch.faces_from_array(faces[:4]), tmp_path / "a", writer=fails_on_face_1, **run
    )
    rows = manifest.latest(tmp_path / "a")
    assert rows["1"]["status"] == "failed" and "after 3 attempts" in rows["1"]["reason"]
    assert (summary.ok, summary.failed) == (3, 1)
    with pytest.raises(dispatch.DiskFullError, match="disk full"):
        dispatch.run(
            dispatch.faces_from_array(faces), tmp_path / "b", writer=full_from_face_20, **run
        )
    rows = manifest.read(tmp_path / "b")
    assert rows and all(r["status"] == "ok" and int(r["id"]) < 20 for r in rows)
    resumed = dispatch.run(dispatch.faces_from_array(faces), tmp_path / "b", **run)
    assert resumed.skipped == len(rows) and resumed.total == 40
    assert len(manifest.latest(tmp_path / "b")) == 40


def test_a_dead_writer_process_stops_the_run_and_a_rerun_completes(tmp_path):
    faces = bb.synthetic_faces(30)
    options = OutputOptions(outputs=("exr",), grid=bb.GridSpec(8))
    run = dict(progress=False, options=options, chunk=8, writers=2, pool="process")
    with pytest.raises(RuntimeError, match="exit code 3"):
        dispatch.run(dispatch.faces_from_array(faces), tmp_path, writer=dies_on_face_5, **run)
    assert "5" not in manifest.latest(tmp_path)
    summary = dispatch.run(dispatch.faces_from_array(faces), tmp_path, **run)
    rows = manifest.latest(tmp_path)
    assert summary.total == 30 and len(rows) == 30
    assert all(r["status"] == "ok" for r in rows.values())


def test_auto_pool_takes_processes_on_many_cores(monkeypatch):
    from bezier_batch import writers

    for cores, kind in ((2, "thread"), (4, "thread"), (16, "process")):
        monkeypatch.setattr(os, "cpu_count", lambda cores=cores: cores)
        assert writers.pool_kind("auto") == kind
    assert writers.pool_kind("thread") == "thread"
    with pytest.raises(ValueError, match="writer pool must be one of"):
        writers.pool_kind("fibres")


def test_writer_processes_need_a_module_level_writer(tmp_path):
    with pytest.raises(ValueError, match="module-level writer"):
        dispatch.run(
            dispatch.faces_from_array(bb.synthetic_faces(2)),
            tmp_path,
            progress=False,
            writer=lambda *a: [],
            pool="process",
        )


@pytest.mark.parametrize("pool", ["process", "thread"])
def test_both_pools_write_the_same_files(tmp_path, pool):
    segments = set(Path("/dev/shm").glob("psm_*"))
    faces = bb.synthetic_faces(12, seed=2)
    options = OutputOptions(outputs=("exr",), grid=bb.GridSpec(16), channels=("depth", "mask"))
    summary = dispatch.run(
        dispatch.faces_from_array(faces),
        tmp_path,
        options=options,
        chunk=5,
        writers=3,
        pool=pool,
        progress=False,
    )
    assert summary.ok == 12
    want = bb.fit(faces).evaluate(16, ("depth", "mask"))
    for i in range(12):
        channels, metadata = exr.read(tmp_path / f"{i}.exr")
        np.testing.assert_allclose(channels["Y"], want["depth"][i], atol=2e-3, rtol=2e-3)
        np.testing.assert_array_equal(channels["A"], want["mask"][i])
        assert metadata["face_id"] == str(i)
    assert set(Path("/dev/shm").glob("psm_*")) <= segments  # the shared buffers are unlinked


def test_a_file_with_image_sizes_is_fitted_isotropic_and_previewed_on_its_photo(tmp_path):
    # MediaPipe's x / W, y / H of a 2:3 portrait, made isotropic on reading; the preview's photo
    # panel gets the landmarks back as normalised, as it draws them
    raw = bb.synthetic_faces(3, seed=2)
    sizes = np.array([[400, 600], [600, 400], [500, 500]])
    source = tmp_path / "faces.npz"
    landmark_io.write(source, raw, ["tall", "wide", "square"], image_sizes=sizes)
    faces = list(dispatch.faces_from_files([source]))
    assert [f.image_size for f in faces] == [(400, 600), (600, 400), (500, 500)]
    np.testing.assert_array_equal(faces[2].landmarks, raw[2])
    photo = dispatch.photo_of(dispatch.evolve(faces[0], photo=tmp_path / "tall.png"))
    np.testing.assert_allclose(photo.landmarks, raw[0], rtol=1e-12)
    options = OutputOptions(outputs=())
    summary = dispatch.run(faces, tmp_path / "out", options=options, progress=False)
    assert summary.ok == 3
    rmse = {row["id"]: row["rmse"] for row in rows_of(tmp_path / "out")}
    expected = bb.fit(isotropic(raw, sizes)).rmse
    np.testing.assert_allclose([rmse[k] for k in ("tall", "wide", "square")], expected, rtol=1e-6)
    assert abs(rmse["tall"] - bb.fit(raw[:1]).rmse[0]) > 1e-3 * rmse["tall"]

"""The Ray engine (Ray Data) beside the local engine: the same outputs, a worker killed
mid-run, a driver killed mid-run, bad faces. One local Ray instance of 2 CPUs for the module."""

from __future__ import annotations

import contextlib
import functools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import OpenEXR
import pytest
import zarr

import bezier_batch as bb
from bezier_batch import dispatch
from bezier_batch.config import GridSpec
from bezier_batch.io import landmarks as landmark_io
from bezier_batch.io.outputs import OutputOptions, write_face
from bezier_batch.io.store import RECORDS, STORE_NAME, read_records
from bezier_batch.params import isotropic
from bezier_batch.synth import synthetic_faces

try:
    import ray
    import ray.data  # noqa: F401
except ImportError as exc:
    if os.environ.get("BEZIER_BATCH_REQUIRE_BACKENDS") == "1":
        raise
    pytest.skip(
        f'Ray Data is not installed ({exc}): pip install "bezier-batch[ray]"',
        allow_module_level=True,
    )

from bezier_batch.engines import ray_engine  # noqa: E402

OPTIONS = OutputOptions(outputs=("exr",), grid=GridSpec(32))
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # writers defined here
    yield
    ray.shutdown()


def rows_of(directory: Path) -> list[dict]:
    return [json.loads(line) for line in (directory / "manifest.jsonl").read_text().splitlines()]


def by_id(directory: Path) -> dict[str, dict]:
    rows = rows_of(directory)
    found = {row["id"]: row for row in rows}
    assert len(found) == len(rows), "a face has more than one row"
    return found


def faces_with_bad_ones(count: int) -> tuple[np.ndarray, set[str]]:
    faces = synthetic_faces(count, seed=5)
    faces[3, 7, 1] = np.nan
    faces[11, :, 0] = 0.5  # degenerate: every landmark on one line
    return faces, {"3", "11"}


def pixels(path: Path) -> dict[str, np.ndarray]:
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        return {name: channel.pixels.copy() for name, channel in exr.channels().items()}


def test_same_outputs_as_the_local_engine(tmp_path):
    faces, bad = faces_with_bad_ones(30)
    local, distributed = tmp_path / "local", tmp_path / "ray"
    dispatch.run(dispatch.faces_from_array(faces), local, options=OPTIONS, chunk=8, progress=False)
    summary = ray_engine.run(
        dispatch.faces_from_array(faces), distributed, options=OPTIONS, chunk=8, progress=False
    )
    assert (summary.ok, summary.failed) == (28, 2)
    expected, got = by_id(local), by_id(distributed)
    assert got.keys() == expected.keys() == {str(i) for i in range(30)}
    for face_id, row in expected.items():
        for field in ("status", "reason", "rmse", "max_error", "files", "landmarks_blake2b"):
            assert got[face_id].get(field) == row.get(field), (face_id, field)
        assert (row["status"] == "failed") == (face_id in bad)
        for name in row["files"]:
            a, b = pixels(local / name), pixels(distributed / name)
            assert a.keys() == b.keys() and all(np.array_equal(a[c], b[c]) for c in a)


def exit_once(marker: Path, directory: Path, face, options) -> list[str]:
    """A writer whose first call in the run ends its process (the Ray worker) at once."""
    try:
        marker.touch(exist_ok=False)
    except FileExistsError:
        return write_face(directory, face, options)
    os._exit(1)


def test_a_worker_killed_mid_block_is_retried_and_every_face_has_one_row(tmp_path):
    faces, bad = faces_with_bad_ones(40)
    marker, out = tmp_path / "killed", tmp_path / "out"
    summary = ray_engine.run(
        dispatch.faces_from_array(faces),
        out,
        options=OPTIONS,
        chunk=8,
        progress=False,
        writer=functools.partial(exit_once, marker),
    )
    assert marker.exists()  # a worker died
    assert (summary.ok, summary.failed) == (38, 2)
    rows = by_id(out)
    assert rows.keys() == {str(i) for i in range(40)}
    ok = {i for i, row in rows.items() if row["status"] == "ok"}
    assert ok == rows.keys() - bad
    assert {p.name for p in out.glob("*.exr")} == {f"{i}.exr" for i in ok}


DRIVER = """
import sys, time
from bezier_batch import dispatch
from bezier_batch.config import ConfigError, GridSpec
from bezier_batch.engines import ray_engine
from bezier_batch.io.outputs import OutputOptions, write_face
from bezier_batch.synth import synthetic_faces

def slow(directory, face, options):
    time.sleep(0.02)
    return write_face(directory, face, options)

ray_engine.run(
    dispatch.faces_from_array(synthetic_faces(160, seed=5)), sys.argv[1], chunk=8,
    options=OutputOptions(outputs=("exr",), grid=GridSpec(32)), progress=False, writer=slow,
    actors=1, address=sys.argv[2],
)
"""


def test_a_run_whose_driver_was_killed_resumes(tmp_path):
    out, script = tmp_path / "out", tmp_path / "driver.py"
    script.write_text(textwrap.dedent(DRIVER))
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    address = ray.get_runtime_context().gcs_address  # the driver joins this module's Ray
    driver = subprocess.Popen([sys.executable, str(script), str(out), address], env=env)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and driver.poll() is None:
        path = out / "manifest.jsonl"
        if path.exists() and len(path.read_bytes().splitlines()) >= 16:
            break
        time.sleep(0.05)
    assert driver.poll() is None, "the run ended before it could be killed"
    os.kill(driver.pid, signal.SIGKILL)  # Ray then ends the job's actors
    driver.wait()
    before = len(rows_of(out))
    assert 16 <= before < 160
    summary = ray_engine.run(
        dispatch.faces_from_array(synthetic_faces(160, seed=5)),
        out,
        options=OPTIONS,
        chunk=8,
        progress=False,
    )
    assert summary.skipped >= 16 and summary.ok + summary.skipped == 160
    rows = by_id(out)
    assert rows.keys() == {str(i) for i in range(160)}
    assert all(row["status"] == "ok" for row in rows.values())
    assert {p.name for p in out.glob("*.exr")} == {f"{i}.exr" for i in range(160)}
    assert not list(out.glob(".*partial"))


def test_bad_inputs_become_failed_rows_as_in_the_local_engine(tmp_path):
    inputs = tmp_path / "in"
    inputs.mkdir()
    faces, bad = faces_with_bad_ones(20)
    np.save(inputs / "faces.npy", faces)
    np.savez(inputs / "twice.npz", landmarks=faces[:2], ids=np.array(["faces#0", "x"]))
    (inputs / "broken.npy").write_bytes(b"not an array")
    (inputs / "few.csv").write_text("a," + ",".join(["0.5"] * 30) + "\n")
    summaries = {}
    for engine, run in (("local", dispatch.run), ("ray", ray_engine.run)):
        summaries[engine] = run(
            ray_engine.FileInputs([inputs]),  # Ray's actors read the files
            tmp_path / engine,
            options=OPTIONS,
            chunk=8,
            progress=False,
        )
    expected, got = by_id(tmp_path / "local"), by_id(tmp_path / "ray")
    assert got.keys() == expected.keys()
    assert {k: (r["status"], r["reason"]) for k, r in got.items()} == {
        k: (r["status"], r["reason"]) for k, r in expected.items()
    }
    failed = {k for k, r in got.items() if r["status"] == "failed"}
    assert {"broken", "a", "faces#0 (duplicate)"} | {f"faces#{i}" for i in bad} <= failed
    assert summaries["ray"].failed == summaries["local"].failed == len(failed)


def test_without_ray_the_engine_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ray_engine.RayUnavailable, match=r'pip install "bezier-batch\[ray\]"'):
        ray_engine.run(dispatch.faces_from_array(synthetic_faces(1)), tmp_path, progress=False)


def test_the_cli_runs_the_ray_engine(tmp_path, capsys):
    from bezier_batch.cli import main

    faces, sizes = synthetic_faces(12, seed=1), np.array([[400, 600]] * 6 + [[600, 400]] * 6)
    landmark_io.write(tmp_path / "faces.npz", faces, image_sizes=sizes)  # read isotropic
    common = [str(tmp_path / "faces.npz"), "-o", str(tmp_path / "out"), "--grid", "32", "-q"]
    assert main(["fit", *common, "--engine", "ray", "--chunk", "4"]) == 0
    assert "12 face(s)" in capsys.readouterr().out
    rmse = [by_id(tmp_path / "out")[f"faces#{k}"]["rmse"] for k in range(12)]
    np.testing.assert_allclose(rmse, bb.fit(isotropic(faces, sizes)).rmse, rtol=1e-6)
    assert main(["fit", *common, "--actors", "2"]) == 2
    assert "--actors need --engine ray" in capsys.readouterr().err


STORE = OutputOptions(outputs=("zarr",), grid=GridSpec(32), channels="all", shard_faces=8)


def stores_equal(a: Path, b: Path) -> None:
    """Every array of two stores (ids, status, nets, metrics, maps) and their shard records."""
    one, two = (zarr.open_group(p / STORE_NAME, mode="r") for p in (a, b))
    assert set(one.array_keys()) == set(two.array_keys())
    for name in one.array_keys():
        np.testing.assert_array_equal(one[name][:], two[name][:], err_msg=name)
    assert read_records(a / STORE_NAME) == read_records(b / STORE_NAME)


@pytest.fixture(scope="module")
def two_stores(tmp_path_factory):
    """30 faces (2 bad, 4 shards) into the store by the local engine and by Ray (a shard of 8
    fitted in chunks of 3)."""
    faces, _ = faces_with_bad_ones(30)
    local, distributed = (tmp_path_factory.mktemp(name) for name in ("local", "ray"))
    dispatch.run(dispatch.faces_from_array(faces), local, options=STORE, progress=False)
    summary = ray_engine.run(
        dispatch.faces_from_array(faces),
        distributed,
        options=STORE,
        chunk=3,
        writers=2,  # a chunk's maps encoded on two threads
        progress=False,
    )
    return faces, local, distributed, summary


def test_the_store_equals_the_local_engines(two_stores):
    faces, local, distributed, summary = two_stores
    assert (summary.ok, summary.failed) == (28, 2)
    stores_equal(local, distributed)
    store = bb.open_store(distributed)
    assert store.ids == [str(i) for i in range(30)]
    assert list(np.flatnonzero(store.status == 2)) == [3, 11]
    assert np.isnan(store.maps([3, 11], "depth")["depth"]).all()
    expected, got = by_id(local), by_id(distributed)
    assert got.keys() == expected.keys()
    for face_id, row in expected.items():
        for field in ("status", "reason", "rmse", "max_error", "files", "landmarks_blake2b"):
            assert got[face_id].get(field) == row.get(field), (face_id, field)


def test_a_rerun_skips_every_shard(two_stores):
    faces, _, distributed, _ = two_stores
    files = sorted((distributed / STORE_NAME).rglob("c/*/*"))
    before = {p: p.stat().st_mtime_ns for p in files}
    again = ray_engine.run(
        dispatch.faces_from_array(faces), distributed, options=STORE, chunk=3, progress=False
    )
    assert (again.ok, again.skipped, again.failed) == (0, 28, 2)  # failures reported again
    assert {p: p.stat().st_mtime_ns for p in files} == before
    assert len((distributed / RECORDS).read_text().splitlines()) == 4
    assert by_id(distributed).keys() == {str(i) for i in range(30)}


def test_a_worker_killed_mid_shard_writes_every_shard_once(tmp_path):
    faces, bad = faces_with_bad_ones(40)
    options = OutputOptions(outputs=("exr", "zarr"), grid=GridSpec(32), shard_faces=8)
    marker, out, local = tmp_path / "killed", tmp_path / "out", tmp_path / "local"
    summary = ray_engine.run(
        dispatch.faces_from_array(faces),
        out,
        options=options,
        chunk=4,
        progress=False,
        writer=functools.partial(exit_once, marker),
    )
    assert marker.exists()  # a worker died
    assert (summary.ok, summary.failed) == (38, 2)
    rows = by_id(out)
    assert rows.keys() == {str(i) for i in range(40)}
    assert {i for i, row in rows.items() if row["status"] == "ok"} == rows.keys() - bad
    records = [json.loads(line) for line in (out / RECORDS).read_text().splitlines()]
    assert sorted(r["shard"] for r in records) == list(range(5))  # each recorded once
    assert not list(out.rglob(".*partial"))
    dispatch.run(dispatch.faces_from_array(faces), local, options=options, progress=False)
    stores_equal(local, out)  # every shard whole and readable


def named(inputs, options=OPTIONS, per_chunk=4, finished=None, store=None) -> list:
    """The blocks (Arrow tables) that the Ray engine's namer makes of ``inputs``."""
    namer = ray_engine._Namer(options, finished or {}, per_chunk, store)
    return [t for packed in namer.blocks(inputs) for t in ray_engine._unpacked(packed)]


def test_the_namer_reads_ids_only():
    """Blocks of FileInputs carry (file, face k), no landmarks; ids and stems as locally; a
    duplicate travels as its failed row; the last block ends with the marker row."""
    faces = synthetic_faces(10, seed=2)
    with tempfile.TemporaryDirectory() as folder:
        np.save(Path(folder) / "a.npy", faces)
        np.savez(Path(folder) / "b.npz", landmarks=faces[:3], ids=np.array(["x", "a#1", "y"]))
        inputs = ray_engine.FileInputs([folder])
        tables = named(inputs)
        read_ids = [f.id for f in inputs]  # iterating it: faces_from_files's Faces
    assert all(len(t.column("landmarks").combine_chunks().values) == 0 for t in tables)
    rows = [r for t in tables for r in t.to_pylist()]
    ids = [r["id"] for r in rows if r["row"] is None and r["id"] is not None]
    assert ids == [f"a#{k}" for k in range(10)] + ["x", "y"]  # b's "a#1": a duplicate row
    assert read_ids == [*ids[:10], "x", "a#1", "y"]
    passed = [json.loads(r["row"]) for r in rows if r["row"] is not None]
    assert [(r["id"], r["status"]) for r in passed] == [("a#1 (duplicate)", "failed")]
    assert [r["ends"] for r in rows if r["id"] is None] == [0] and rows[-1]["id"] is None
    assert [len(t) for t in tables] == [4, 4, 4, 2]  # blocks of 4 entries, the marker last


def test_the_first_block_is_named_before_the_rest_of_the_input():
    """The namer hands a block on as soon as it is named: it has not read a face further."""

    def faces():
        yield from dispatch.faces_from_array(synthetic_faces(4, seed=1))
        raise AssertionError("the namer read past the first block")

    first = next(iter(ray_engine._Namer(OPTIONS, {}, 4, None).blocks(faces())))
    assert ray_engine._unpacked(first)[0].column("id").to_pylist() == ["0", "1", "2", "3"]


def test_the_namer_gives_store_slots_as_the_local_engine(tmp_path):
    """With a store, a block is a shard; ids, slots and the input's count (the marker's
    ``ends``) over several files, a duplicate and an unreadable file as the local engine
    names them."""
    inputs = tmp_path / "in"
    inputs.mkdir()
    faces = synthetic_faces(11, seed=4)
    np.save(inputs / "a.npy", faces[:7])
    np.savez(inputs / "b.npz", landmarks=faces[7:], ids=np.array(["p", "a#2", "q", "r"]))
    (inputs / "c.npy").write_bytes(b"not an array")
    options = OutputOptions(outputs=("zarr",), grid=GridSpec(32), shard_faces=4)
    dispatch.run(
        ray_engine.FileInputs([inputs]), tmp_path / "local", options=options, progress=False
    )
    store = bb.open_store(tmp_path / "local")
    tables = named(
        ray_engine.FileInputs([inputs]), options, 3, store=SimpleNamespace(faces=4, records={})
    )
    rows = [r for t in tables for r in t.to_pylist()]
    slotted = [r for r in rows if r["row"] is None and r["id"] is not None]
    assert [r["id"] for r in slotted] == store.ids
    assert [r["index"] for r in slotted] == list(range(len(store)))
    assert rows[-1]["ends"] == len(store) == 11  # 7 + 3 (a#2 is a duplicate) + c
    shards = [{r["index"] // 4 for r in t.to_pylist() if r["index"] >= 0} for t in tables]
    assert shards == [{0}, {1}, {2}]  # one shard a block (the marker with the last)


class GatedInputs(ray_engine.FileInputs):
    """FileInputs whose naming stops after ``first`` faces until an actor has written a face
    into ``out``: a run that names every face before fitting any cannot finish."""

    def __init__(self, inputs, out: Path, first: int):
        super().__init__(inputs)
        self.out, self.first = out, first

    def entries(self):
        for n, entry in enumerate(super().entries()):
            if n == self.first:
                deadline = time.monotonic() + 120
                while not any(self.out.glob("*.exr")):
                    if time.monotonic() > deadline:
                        raise TimeoutError("no face was fitted while the naming waited")
                    time.sleep(0.05)
            yield entry


def test_the_first_block_is_fitted_while_the_input_is_still_being_named(tmp_path):
    source = tmp_path / "faces.npy"
    np.save(source, synthetic_faces(24, seed=6))
    out = tmp_path / "out"
    summary = ray_engine.run(
        GatedInputs([source], out, first=8), out, options=OPTIONS, chunk=8, progress=False
    )
    assert summary.ok == 24 and by_id(out).keys() == {f"faces#{k}" for k in range(24)}


def test_streamed_store_reruns_redo_only_a_changed_shard(tmp_path):
    """FileInputs into EXR + the store: as the local engine; a rerun skips every shard; a face
    changed in its file has its shard (only) rewritten, equal to a fresh local run's."""
    faces, _ = faces_with_bad_ones(30)
    options = OutputOptions(outputs=("exr", "zarr"), grid=GridSpec(32), shard_faces=8)
    source = tmp_path / "in" / "faces.npy"
    source.parent.mkdir()
    np.save(source, faces)
    out = tmp_path / "ray"

    def ray_run():
        return ray_engine.run(
            ray_engine.FileInputs([source]), out, options=options, chunk=4, progress=False
        )

    def local_run(directory):
        return dispatch.run(
            dispatch.faces_from_files([source]), directory, options=options, progress=False
        )

    summary = ray_run()
    local_run(tmp_path / "local")
    assert (summary.ok, summary.failed) == (28, 2)
    stores_equal(tmp_path / "local", out)
    expected, got = by_id(tmp_path / "local"), by_id(out)
    assert got.keys() == expected.keys()
    for face_id, row in expected.items():
        for field in ("status", "reason", "rmse", "files", "landmarks_blake2b"):
            assert got[face_id].get(field) == row.get(field), (face_id, field)
    files = sorted((out / STORE_NAME).rglob("c/*/*")) + sorted(out.glob("*.exr"))
    before = {p: p.stat().st_mtime_ns for p in files}
    again = ray_run()
    assert (again.ok, again.skipped, again.failed) == (0, 28, 2)
    assert {p: p.stat().st_mtime_ns for p in files} == before
    faces[20] += 0.001  # shard 2 (faces 16 to 23)
    np.save(source, faces)
    changed = ray_run()
    assert (changed.ok, changed.skipped, changed.failed) == (8, 20, 2)
    rewritten = {p for p in files if p.stat().st_mtime_ns != before[p]}
    exr = {p.name for p in rewritten if p.suffix == ".exr"}
    assert exr == {f"faces_{k}.exr" for k in range(16, 24)}
    local_run(tmp_path / "fresh")
    stores_equal(tmp_path / "fresh", out)
    lines = (out / RECORDS).read_text().splitlines()
    shards = [json.loads(line)["shard"] for line in lines]
    assert sorted(shards) == [0, 1, 2, 2, 3] and shards[-1] == 2  # appended again
    assert by_id(out).keys() == expected.keys()


def crash(directory: Path, face, options) -> list[str]:
    """A writer that ends its process (the Ray worker) on every call."""
    os._exit(1)


def test_a_block_that_kills_its_worker_every_time_stops_the_run(tmp_path):
    with pytest.raises(ray_engine.WorkerDied, match="died 4 times"):
        ray_engine.run(
            dispatch.faces_from_array(synthetic_faces(4, seed=3)),
            tmp_path,
            options=OPTIONS,
            chunk=4,
            actors=1,
            progress=False,
            writer=crash,
        )


# -- joining a running cluster: a head started here (`ray start --head`), in its own folder --


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def head():
    """A Ray head of 3 CPUs with a Ray Client server (`ray start --head --block`, its files in
    a temporary folder, its processes in a session of their own: all ended afterwards)."""
    folder = Path(tempfile.mkdtemp(prefix="bb-ray-", dir="/tmp"))  # short: socket paths
    port, client_port = free_port(), free_port()
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("RAY_ADDRESS")},
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        "RAY_TMPDIR": str(folder),
    }
    command = [
        str(Path(sys.executable).with_name("ray")),
        "start",
        "--head",
        "--block",
        f"--port={port}",
        f"--ray-client-server-port={client_port}",
        "--num-cpus=3",  # this machine has 2: "3 Ray actors" ran there
        "--include-dashboard=false",
        "--disable-usage-stats",
        f"--temp-dir={folder}",
    ]
    log = open(folder / "head.log", "wb")  # noqa: SIM115 (closed below)
    process = subprocess.Popen(
        command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert process.poll() is None, (folder / "head.log").read_text()
            with socket.socket() as probe:
                if probe.connect_ex(("127.0.0.1", client_port)) == 0:
                    break
            time.sleep(0.25)
        else:
            pytest.fail(f"the Ray head did not start: {(folder / 'head.log').read_text()}")
        address = f"127.0.0.1:{port}"
        yield SimpleNamespace(address=address, client_port=client_port, env=env)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGTERM)  # `ray start --block` ends what it started
        try:
            process.wait(5)
        except subprocess.TimeoutExpired:
            pass
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)  # and whatever is left of its session
        process.wait()
        log.close()
        shutil.rmtree(folder, ignore_errors=True)


def fit_through(head, address: str, tmp_path: Path) -> None:
    """The CLI in a process of its own joins the head at ``address``: the same manifest and
    maps as the local engine here."""
    np.save(tmp_path / "faces.npy", synthetic_faces(12, seed=1))
    out, local = tmp_path / "out", tmp_path / "local"
    command = [sys.executable, "-m", "bezier_batch.cli", "fit", str(tmp_path / "faces.npy")]
    command += ["-o", str(out), "--grid", "32", "-q", "--engine", "ray", "--chunk", "4"]
    command += ["--backend", "numpy"]  # as dispatch.run below: bit-for-bit the same rows
    done = subprocess.run(
        [*command, "--ray-address", address],
        env=head.env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "in 3 Ray actors" in done.stdout  # on the head
    options = OutputOptions(grid=GridSpec(32))
    faces = dispatch.faces_from_files([tmp_path / "faces.npy"])
    dispatch.run(faces, local, options=options, chunk=4, progress=False)
    expected, got = by_id(local), by_id(out)
    assert got.keys() == expected.keys() == {f"faces#{k}" for k in range(12)}
    for face_id, row in expected.items():
        for field in ("status", "rmse", "max_error", "files", "landmarks_blake2b"):
            assert got[face_id].get(field) == row.get(field), (face_id, field)
        for name in row["files"]:
            a, b = pixels(local / name), pixels(out / name)
            assert a.keys() == b.keys() and all(np.array_equal(a[c], b[c]) for c in a)


def test_ray_client_address(head, tmp_path):
    """--ray-address ray://HOST:PORT: the Dataset runs in an actor on the cluster."""
    fit_through(head, f"ray://127.0.0.1:{head.client_port}", tmp_path)


def test_ray_address_auto(head, tmp_path):
    """--ray-address auto: the cluster Ray's own lookup finds, RAY_ADDRESS first (on a node
    of the cluster, `ray start`'s record would do; this machine may run other Ray instances,
    and auto without RAY_ADDRESS would pick one of them)."""
    head = SimpleNamespace(**{**vars(head), "env": {**head.env, "RAY_ADDRESS": head.address}})
    fit_through(head, "auto", tmp_path)


def test_ray_client_joins_again_when_its_server_failed_to_start(monkeypatch):
    """A head's client server that fails to start this client's server (a head still coming up,
    or a busy host) is tried again; other errors and the last try give the clean error."""
    monkeypatch.setattr(ray_engine, "CLIENT_RETRY_S", 0.0)

    class FakeRay:
        def __init__(self, failures, message="Starting Ray client server failed. See logs"):
            self.failures, self.message, self.calls = failures, message, 0

        def is_initialized(self):
            return False

        def init(self, **kwargs):
            self.calls += 1
            if self.calls <= self.failures:
                raise ConnectionError(f"Initialization failure from server: {self.message}")

        def shutdown(self):
            pass

    monkeypatch.setattr(ray_engine, "_is_client", lambda ray: True)
    zombie = "psutil.ZombieProcess: PID still exists but it's a zombie (pid=9593)"
    for flaky in (FakeRay(failures=2), FakeRay(failures=2, message=zombie)):
        with ray_engine._connected(flaky, "ray://127.0.0.1:1", quiet=False):
            pass
        assert flaky.calls == 3
    for fake in (FakeRay(failures=3), FakeRay(failures=1, message="no such host")):
        with pytest.raises(bb.ConfigError, match="cannot join the Ray cluster"):
            with ray_engine._connected(fake, "ray://127.0.0.1:1", quiet=False):
                pass
    assert fake.calls == 1  # a different error: no second try

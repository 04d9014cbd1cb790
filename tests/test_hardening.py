"""Issue 18, items 1-12: no data lost to concurrent runs, name clashes or a full disk; one bad
file never blocks a batch; every bad setting a clear error; plus fuzzing of every reader."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import bezier_batch as bb
from bezier_batch import dispatch
from bezier_batch.config import ConfigError
from bezier_batch.io import atomic, exr, folder, manifest
from bezier_batch.io import landmarks as landmark_io
from bezier_batch.io.landmarks import LandmarkFileError
from bezier_batch.io.outputs import OutputOptions

FIT = [sys.executable, "-m", "bezier_batch.cli", "fit"]
SMALL = ["--outputs", "exr", "--grid", "16", "--backend", "numpy", "-q"]
EXR_ONLY = OutputOptions(outputs=("exr",), grid=bb.GridSpec(16))


def fit_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*FIT, *args], capture_output=True, text=True, timeout=timeout)


def rows_of(directory: Path) -> list[dict]:
    return [json.loads(line) for line in (directory / "manifest.jsonl").read_text().splitlines()]


def assert_consistent(directory: Path) -> list[dict]:
    """Every manifest line is a whole row; every ok row's files exist."""
    rows = rows_of(directory)
    for row in rows:
        assert folder.ROW_FIELDS <= row.keys(), row
        if row["status"] == "ok":
            assert all((directory / name).exists() for name in row["files"]), row
    return rows


def assert_clean_error(done: subprocess.CompletedProcess, code: int, *words: str) -> None:
    assert done.returncode == code, (done.returncode, done.stderr)
    assert "Traceback" not in done.stderr and "terminate" not in done.stderr, done.stderr
    for word in words:
        assert word in done.stderr, (word, done.stderr)


def fit_ids(ids: list[str], directory: Path, channels: str) -> dispatch.Summary:
    """Fit synthetic faces of these ids into EXRs of these channels (8 x 8)."""
    options = OutputOptions(outputs=("exr",), grid=bb.GridSpec(8), channels=channels)
    faces = dispatch.faces_from_array(bb.synthetic_faces(len(ids)), ids)
    return dispatch.run(faces, directory, options=options, progress=False)


@pytest.fixture
def faces_file(tmp_path) -> Path:
    path = tmp_path / "faces.npy"
    np.save(path, bb.synthetic_faces(4, seed=3))
    return path


# --- 1. two runs into one folder ---------------------------------------------------------


def test_1_a_second_run_into_a_locked_folder_is_refused(tmp_path, faces_file):
    out = tmp_path / "out"
    with folder.FolderLock(out):  # as a first run holds it
        done = fit_cli(str(faces_file), "-o", str(out), *SMALL)
        assert_clean_error(done, 2, "another bezier-batch run is writing into this folder")
        with pytest.raises(folder.FolderError, match="another bezier-batch run"):
            dispatch.run(dispatch.faces_from_array(bb.synthetic_faces(1)), out, progress=False)
        assert not (out / "manifest.jsonl").exists()
    assert fit_cli(str(faces_file), "-o", str(out), *SMALL).returncode == 0  # released
    assert len(rows_of(out)) == 4 and (out / folder.LOCK_NAME).exists()


# --- 2. other tools' manifest.jsonl / config.json ----------------------------------------


@pytest.mark.parametrize(
    "name, text",
    [
        ("config.json", '{"learning_rate": 0.1}'),
        ("config.json", "not json"),
        ("manifest.jsonl", '{"step": 1, "loss": 0.5}\n'),
    ],
)
def test_2_files_the_tool_did_not_write_are_refused_unless_overwriting(
    tmp_path, faces_file, name, text
):
    out = tmp_path / "out"
    out.mkdir()
    (out / name).write_text(text)
    done = fit_cli(str(faces_file), "-o", str(out), *SMALL)
    assert_clean_error(done, 2, f"holds {name} that bezier-batch did not write", "--overwrite")
    assert (out / name).read_text() == text
    assert fit_cli(str(faces_file), "-o", str(out), *SMALL, "--overwrite").returncode == 0
    config = json.loads((out / "config.json").read_text())
    assert config["format"] == folder.CONFIG_FORMAT
    assert fit_cli(str(faces_file), "-o", str(out), *SMALL).returncode == 0  # its own: resumes


def test_2_own_files_of_a_release_before_the_marker_are_recognised(tmp_path):
    none = OutputOptions(outputs=())
    faces = bb.synthetic_faces(2)
    dispatch.run(dispatch.faces_from_array(faces), tmp_path, options=none, progress=False)
    config = json.loads((tmp_path / "config.json").read_text())
    del config["format"]
    (tmp_path / "config.json").write_text(json.dumps(config))
    with open(tmp_path / "manifest.jsonl", "a") as cut:
        cut.write('{"reason": null, "rmse"')  # a killed run's last line
    assert folder.foreign_files(tmp_path) == []
    again = dispatch.run(dispatch.faces_from_array(faces), tmp_path, options=none, progress=False)
    assert again.skipped == 2


# --- 3. stems: the run's names, case, Windows ---------------------------------------------


def test_3_stems_are_unique_ignoring_case_and_never_reserved(tmp_path):
    ids = ["contact_sheet", "Case", "case", "CON", "nul.txt", "Com1", "lpt9", "manifest", "report"]
    ids += ["config", "faces.zarr", "a", "A_normal", "plain"]
    summary = fit_ids(ids, tmp_path, "depth,normal,mask")
    assert summary.ok == len(ids)
    stems = {row["id"]: row["files"][0].removesuffix(".exr") for row in summary.rows}
    files = [name.lower() for row in summary.rows for name in row["files"]]
    assert len(files) == len(set(files))
    reserved = dispatch.WINDOWS_RESERVED
    for face_id, stem in stems.items():
        assert stem.split(".")[0].upper() not in reserved, stem
        assert stem.lower() not in dispatch.FileStems.RESERVED, stem
        if face_id not in ("Case", "a", "plain"):
            head, dot, tail = dispatch.safe_name(face_id).partition(".")
            assert stem.startswith(f"{head}-") and stem.endswith(dot + tail), (face_id, stem)
    assert stems["Case"] == "Case" and stems["a"] == "a" and stems["plain"] == "plain"
    assert stems["case"].startswith("case-") and stems["A_normal"].startswith("A_normal-")


# --- 4. disk full or unwritable while the manifest or config.json is written ---------------


@pytest.fixture
def small_disk(tmp_path):
    """A 2 MiB tmpfs (needs mount permission: root; else the test is skipped)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command here: the disk-full cases need a small tmpfs")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
    )
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip()}): needs root")
    yield mount
    subprocess.run(["umount", str(mount)], check=False)


def fill(disk: Path, leave: int) -> Path:
    """Fill ``disk`` up to ``leave`` free bytes with one file; returns it."""
    filler = disk / "filler"
    stat = os.statvfs(disk)
    filler.write_bytes(b"\0" * max(stat.f_bavail * stat.f_frsize - leave, 0))
    return filler


def test_4_a_full_disk_while_config_json_is_written_exits_3(tmp_path, small_disk, faces_file):
    fill(small_disk, 0)
    out = small_disk / "out"
    done = fit_cli(str(faces_file), "-o", str(out), *SMALL)
    assert_clean_error(done, 3, "disk full while writing", "run the same command again")
    assert not (out / "config.json").exists() and not list(out.glob(".*.partial"))


@pytest.mark.parametrize("outputs, count", [("none", 250), ("exr", 150)])
def test_4_a_full_disk_mid_run_exits_3_with_a_consistent_manifest(
    tmp_path, small_disk, outputs, count
):
    source = tmp_path / "many.npy"
    np.save(source, bb.synthetic_faces(count, seed=5))
    out = small_disk / "out"
    filler = fill(small_disk, 32 << 10)  # ~70 rows, or a few EXRs
    args = [str(source), "-o", str(out), "--outputs", outputs, "--grid", "48", "-q"]
    done = fit_cli(*args, "--chunk", "16", "--pool", "thread")
    assert_clean_error(done, 3, "disk full while writing", "run the same command again")
    rows = assert_consistent(out)
    assert 0 < len(rows) < count
    filler.unlink()
    assert fit_cli(*args).returncode == 0
    rows = assert_consistent(out)
    assert len(rows) == count and all(row["status"] == "ok" for row in rows)


class FailingFile:
    """A file whose write number ``fail_at`` writes 10 bytes, then fails with ``error``."""

    def __init__(self, real, fail_at: int, error: int):
        self.real, self.fail_at, self.error, self.writes = real, fail_at, error, 0

    def write(self, data):
        self.writes += 1
        if self.writes == self.fail_at:
            self.real.write(bytes(data[:10]))
            raise OSError(self.error, os.strerror(self.error))
        return self.real.write(data)

    def __getattr__(self, name):
        return getattr(self.real, name)


def test_4_any_manifest_write_error_exits_3_and_cuts_the_partial_row(tmp_path, monkeypatch):
    def opened(*args, **kwargs):
        return FailingFile(open(*args, **kwargs), fail_at=3, error=5)  # EIO

    monkeypatch.setattr(manifest, "open", opened, raising=False)
    with pytest.raises(dispatch.OutputError, match="could not write .*manifest.jsonl"):
        dispatch.run(
            dispatch.faces_from_array(bb.synthetic_faces(12)),
            tmp_path,
            options=OutputOptions(outputs=()),
            chunk=2,
            writers=1,
            pool="thread",
            progress=False,
        )
    rows = assert_consistent(tmp_path)  # whole rows only
    assert 0 < len(rows) < 12


# --- 5. one bad file never blocks a batch -------------------------------------------------


def npy_with_shape(shape: str) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.zeros((2, 3)))
    return buffer.getvalue().replace(b"(2, 3)", shape.encode().ljust(6))


def npz_claiming(shape: tuple[int, ...]) -> bytes:
    """A small .npz whose landmarks.npy header claims ``shape`` (float64)."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("landmarks.npy", header.getvalue() + bytes(64))
    return buffer.getvalue()


def test_5_bad_files_become_their_failed_rows(tmp_path, real_face):
    inputs = tmp_path / "in"
    inputs.mkdir()
    np.save(inputs / "good_a.npy", real_face)
    np.save(inputs / "good_b.npy", real_face * 1.05)
    (inputs / "deep.json").write_text("[" * 400 + "]" * 400)
    (inputs / "negative.npy").write_bytes(npy_with_shape("(-2, 3)"))
    (inputs / "overflow.npy").write_bytes(npy_with_shape("(99999999999999999999, 3)"))
    (inputs / "huge.npz").write_bytes(npz_claiming((10**9, 468, 3)))  # ~10 TiB
    landmark_io.write(inputs / "big_text.json", real_face[None] * 1.1)  # > --max-input-bytes
    landmark_io.write(inputs / "big_zip.npz", real_face[None] * 1.2)
    out = tmp_path / "out"
    done = fit_cli(str(inputs), "-o", str(out), *SMALL, "--max-input-bytes", "6000")
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    rows = {row["id"]: row for row in rows_of(out)}
    assert rows["good_a"]["status"] == rows["good_b"]["status"] == "ok"
    expected = {
        "deep": "nested too deeply",
        "negative": "negative dimensions",
        "overflow": "OverflowError",
        "huge": "uncompressed, over the limit",
        "big_text": "of .json text is over the",
        "big_zip": "uncompressed, over the limit of 6,000 bytes (--max-input-bytes)",
    }
    for name, problem in expected.items():
        assert rows[name]["status"] == "failed" and problem in rows[name]["reason"], rows[name]
    assert {k for k, r in rows.items() if r["status"] == "failed"} == set(expected)
    # all .npy inputs: the faces are counted first, bad headers included
    npys = sorted(str(p) for p in inputs.glob("*.npy"))
    done = fit_cli(*npys, "-o", str(tmp_path / "npy"), *SMALL)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    assert dispatch.count_faces(npys) == 4


def test_5_huge_text_is_refused_and_memory_errors_are_the_files_problem(tmp_path, monkeypatch):
    path = tmp_path / "big.csv"
    path.write_text("id,x0,y0,z0\n" + "a,1,2,3\n")
    monkeypatch.setattr(landmark_io, "TEXT_MAX_BYTES", 10)
    with pytest.raises(LandmarkFileError, match="convert it to .npy, .npz or .parquet"):
        landmark_io.read(path)
    monkeypatch.undo()

    def exhausted(path):
        raise MemoryError

    monkeypatch.setitem(landmark_io.READERS, ".csv", exhausted)
    with pytest.raises(LandmarkFileError, match="out of memory"):
        landmark_io.read(path)


# --- 6. the output path ------------------------------------------------------------------


def test_6_an_output_path_that_cannot_be_a_folder_exits_2(tmp_path, faces_file):
    a_file = tmp_path / "taken"
    a_file.write_text("x")
    for out, problem in ((a_file, "is a file, not a folder"), (a_file / "sub", "is a file, so")):
        done = fit_cli(str(faces_file), "-o", str(out), *SMALL)
        assert_clean_error(done, 2, problem)


def test_6_a_read_only_folder_exits_2(tmp_path, faces_file):
    out = tmp_path / "ro"
    out.mkdir()
    if os.geteuid() == 0:
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(out)], capture_output=True
        )
        if done.returncode:
            pytest.skip("root ignores permissions and cannot mount a read-only tmpfs here")
    else:
        out.chmod(0o555)
    try:
        done = fit_cli(str(faces_file), "-o", str(out), *SMALL)
        assert_clean_error(done, 2, "cannot write there", "choose a writable folder")
    finally:
        if os.geteuid() == 0:
            subprocess.run(["umount", str(out)], check=False)
        out.chmod(0o755)


# --- 7. numbers ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "option, value",
    [
        ("--writers", "-1"),
        ("--writers", "0"),
        ("--memory-budget", "nan"),
        ("--memory-budget", "0"),
        ("--memory-budget", "-1"),
        ("--memory-budget", "inf"),
        ("--chunk", "0"),
        ("--chunk", "-5"),
        ("--max-input-bytes", "0"),
    ],
)
def test_7_bad_numbers_exit_2_with_a_message(tmp_path, faces_file, option, value):
    done = fit_cli(str(faces_file), "-o", str(tmp_path / "out"), *SMALL, option, value)
    assert_clean_error(done, 2, f"argument {option}: must be a")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "setting",
    [{"writers": -1}, {"writers": 0}, {"memory_budget": float("nan")}, {"memory_budget": 0}]
    + [{"chunk": 0}, {"chunk": -5}, {"chunk": 2.5}, {"memory_budget": float("inf")}],
)
def test_7_run_checks_its_numbers(tmp_path, setting):
    with pytest.raises(ConfigError, match="must be a"):
        dispatch.run(dispatch.faces_from_array(bb.synthetic_faces(1)), tmp_path, **setting)
    assert not list(tmp_path.iterdir())


# --- 8. long ids, duplicates, BOM, empty ids ---------------------------------------------------


def test_8_ids_of_235_to_255_characters_work(tmp_path):
    ids = ["x" * 235, "y" * 250, "z" * 255, "é" * 200]
    summary = fit_ids(ids, tmp_path, "depth,position,mask")
    assert summary.ok == len(ids), summary.failures
    names = [name for row in summary.rows for name in row["files"]]
    assert len(set(names)) == 2 * len(ids) and max(len(n.encode()) for n in names) <= 255
    assert len(atomic.temp_name("é" * 250).encode()) <= 255
    assert atomic.temp_name("a" * 300) != atomic.temp_name("a" * 299 + "b")


def test_8_duplicate_ids_name_the_id_and_both_places(tmp_path, real_face):
    np.save(tmp_path / "a.npy", real_face)
    np.savez(tmp_path / "b.npz", landmarks=np.stack([real_face * 1.1] * 2), ids=["x", "a"])
    done = fit_cli(
        str(tmp_path / "a.npy"), str(tmp_path / "b.npz"), "-o", str(tmp_path / "o"), *SMALL
    )
    rows = {row["id"]: row for row in rows_of(tmp_path / "o")}
    reason = rows["a (duplicate)"]["reason"]
    assert "duplicate face id 'a'" in reason and "a.npy and " in reason, reason
    assert "b.npz, face 1" in reason, reason
    assert done.returncode == 0
    np.savez(tmp_path / "c.npz", landmarks=np.stack([real_face] * 3), ids=["p", "q", "p"])
    with pytest.raises(LandmarkFileError, match="id 'p' is given to face 0 and face 2"):
        landmark_io.read(tmp_path / "c.npz")


def test_8_bom_and_empty_ids_read_alike_in_every_format(tmp_path, real_face):
    faces = np.stack([real_face[:4], real_face[4:8] * 1.1])
    landmark_io.write(tmp_path / "w.csv", faces, ["a", "b"])
    data = (tmp_path / "w.csv").read_bytes().replace(b"\na,", b"\n,")  # an empty id
    (tmp_path / "w.csv").write_bytes(data)
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbf" + data)
    assert landmark_io.read(tmp_path / "bom.csv").ids == ["bom#0", "b"]
    np.savez(tmp_path / "w.npz", landmarks=faces, ids=["", "b"])
    (tmp_path / "w.json").write_text(json.dumps({"faces": faces.tolist(), "ids": ["", "b"]}))
    long = "id,index,x,y,z\n" + "".join(
        f"{face_id},{k},{x},{y},{z}\n"
        for face_id, face in zip(["", "b"], faces, strict=True)
        for k, (x, y, z) in enumerate(face)
    )
    (tmp_path / "long.csv").write_text(long)
    for name in ("w.csv", "w.npz", "w.json", "long.csv"):
        read = landmark_io.read(tmp_path / name)
        assert read.ids == [f"{Path(name).stem}#0", "b"], name
        np.testing.assert_allclose(read.landmarks, faces)


# --- 9. values that overflow half precision, non-finite maps and rmse ---------------------


def test_9_maps_beyond_half_precision_or_not_finite_fail_the_face(tmp_path, real_face):
    faces = np.stack([real_face, real_face * 1e6, real_face * 1e300])
    summary = dispatch.run(
        dispatch.faces_from_array(faces, ["fine", "large", "huge"]),
        tmp_path / "half",
        options=EXR_ONLY,
        progress=False,
    )
    rows = manifest.latest(tmp_path / "half")
    assert rows["fine"]["status"] == "ok" and summary.ok == 1
    assert "beyond half precision's 65504" in rows["large"]["reason"]
    assert "--dtype float" in rows["large"]["reason"]
    assert "RMSE is not finite" in rows["huge"]["reason"]
    assert not (tmp_path / "half" / "large.exr").exists()
    floats = OutputOptions(outputs=("exr",), grid=bb.GridSpec(16), dtype="float")
    dispatch.run(
        dispatch.faces_from_array(faces[1:2], ["large"]),
        tmp_path / "float",
        options=floats,
        progress=False,
    )
    channels, _ = exr.read(tmp_path / "float" / "large.exr")
    assert all(np.isfinite(values).all() for values in channels.values())


# --- 10. resume with a changed input --------------------------------------------------------


def test_10_faces_whose_landmarks_changed_are_redone(tmp_path):
    source = tmp_path / "faces.npy"
    faces = bb.synthetic_faces(3, seed=2)
    np.save(source, faces)
    out = tmp_path / "out"
    assert fit_cli(str(source), "-o", str(out), *SMALL).returncode == 0
    first = {row["id"]: row for row in rows_of(out)}
    assert first["faces#1"][dispatch.FINGERPRINT] == dispatch.fingerprint(faces[1])
    faces[1] *= 1.01
    np.save(source, faces)
    done = fit_cli(str(source), "-o", str(out), *SMALL[:-1])
    assert done.returncode == 0 and "2 already done" in done.stdout, done.stdout
    rows = manifest.latest(out)
    assert rows["faces#1"][dispatch.FINGERPRINT] == dispatch.fingerprint(faces[1])
    assert rows["faces#1"]["rmse"] != first["faces#1"]["rmse"]
    assert rows["faces#0"] == first["faces#0"]


# --- 11. -o inside the inputs ---------------------------------------------------------------


def test_11_the_runs_own_outputs_are_never_read_as_inputs(tmp_path, real_face):
    folder_ = tmp_path / "data"
    folder_.mkdir()
    np.save(folder_ / "face.npy", real_face)
    for _ in range(2):
        done = fit_cli(str(folder_), "-o", str(folder_), *SMALL[:-1])
        assert done.returncode == 0 and "0 failed" in done.stdout, (done.stdout, done.stderr)
    done = fit_cli(str(folder_ / "config.json"), str(folder_), "-o", str(folder_), *SMALL)
    assert done.returncode == 0, done.stderr
    assert [row["id"] for row in rows_of(folder_)] == ["face"]


# --- 12. Ctrl-C -----------------------------------------------------------------------------------


@pytest.mark.parametrize("pool", ["thread", "process"])
def test_12_ctrl_c_stops_cleanly_and_a_rerun_resumes(tmp_path, pool):
    source = tmp_path / "many.npy"
    np.save(source, bb.synthetic_faces(300, seed=9))
    out = tmp_path / "out"
    args = [*FIT, str(source), "-o", str(out), "--outputs", "exr", "--grid", "24", "-q"]
    args += ["--chunk", "32", "--writers", "2", "--pool", pool]
    running = subprocess.Popen(args, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and running.poll() is None:
        if (out / "manifest.jsonl").exists() and (out / "manifest.jsonl").stat().st_size:
            break
        time.sleep(0.05)
    running.send_signal(signal.SIGINT)
    _, err = running.communicate(timeout=120)
    assert running.returncode == 130, err
    assert "Traceback" not in err and "leaked" not in err, err
    assert "interrupted: " in err and "done; rerun the same command to resume" in err, err
    rows = assert_consistent(out)
    assert 0 < len(rows) < 300
    assert not list(out.glob(".*.partial"))
    done = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert len(assert_consistent(out)) == 300


# --- fuzzing: every reader, truncated and mutated files ---------------------------------------


def sample_files() -> dict[str, bytes]:
    """A small valid file of every format (two faces of five landmarks, ids, sizes, sources)."""
    faces = bb.synthetic_faces(2, seed=1)[:, :5]
    made = {}
    with tempfile.TemporaryDirectory() as directory:
        for suffix in landmark_io.SUFFIXES:
            path = Path(directory) / f"sample{suffix}"
            extra = {}
            if suffix != ".npy":
                extra = {"image_sizes": np.array([[640, 480], [800, 600]]), "sources": ["a", "b"]}
            landmark_io.write(path, faces, None if suffix == ".npy" else ["a", "b"], **extra)
            made[suffix] = path.read_bytes()
    return made


SAMPLES = sample_files()


@st.composite
def damaged(draw, suffix: str) -> bytes:
    """The sample of ``suffix`` truncated, with bytes overwritten, inserted or deleted."""
    data = bytearray(SAMPLES[suffix])
    for _ in range(draw(st.integers(1, 4))):
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        kind = draw(st.sampled_from(["truncate", "overwrite", "insert", "delete"]))
        if kind == "truncate":
            del data[at:]
        elif kind == "overwrite" and data:
            data[at : at + 4] = draw(st.binary(min_size=1, max_size=4))
        elif kind == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=8))
        else:
            del data[at : at + draw(st.integers(1, 16))]
    return bytes(data)


@pytest.mark.parametrize("suffix", landmark_io.SUFFIXES)
def test_fuzz_every_reader_raises_only_a_clear_error(tmp_path_factory, suffix):
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    path = tmp_path_factory.mktemp("fuzz") / f"face{suffix}"

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(data=damaged(suffix))
    def check(data: bytes) -> None:
        path.write_bytes(data)
        try:
            faces = landmark_io.read(path, max_bytes=1 << 20)
        except LandmarkFileError as exc:
            assert str(exc).startswith(f"{path}: ") and exc.problem
            return
        assert faces.landmarks.ndim == 3 and faces.landmarks.shape[2] == 3
        assert len(faces.ids) == len(faces.landmarks) == len(set(faces.ids))

    check()


def test_fuzzed_files_in_a_batch_become_failed_rows(tmp_path):
    """A folder of damaged files of every format beside a good face: the good face is fitted,
    each damaged file is a failed row or its faces (all rows; nothing raised)."""
    inputs = tmp_path / "in"
    inputs.mkdir()
    np.save(inputs / "good.npy", bb.synthetic_faces(1, seed=4)[0])
    rng = np.random.default_rng(11)
    for suffix, data in SAMPLES.items():
        for k in range(3):
            cut = bytearray(data[: int(rng.integers(1, len(data)))])
            if cut:
                cut[int(rng.integers(0, len(cut)))] ^= 0xFF
            (inputs / f"bad{k}{suffix}").write_bytes(bytes(cut))
    summary = dispatch.run(
        dispatch.faces_from_files([inputs]), tmp_path / "out", options=EXR_ONLY, progress=False
    )
    rows = manifest.latest(tmp_path / "out")
    assert rows["good"]["status"] == "ok"
    assert summary.failed >= 1 and all(row["reason"] for row in summary.failures)


def test_14_quiet_silences_ray_too(tmp_path, faces_file):
    """Item 14: with -q, the Ray engine prints the summary line and nothing of Ray's own (its
    C++ logger writes to file descriptor 2, which a subprocess sees)."""
    try:
        import ray  # noqa: F401
    except ImportError as exc:
        if os.environ.get("BEZIER_BATCH_REQUIRE_BACKENDS") == "1":
            pytest.fail(f"ray is required here: {exc}")
        pytest.skip(f"ray is not installed ({exc}): pip install 'bezier-batch[ray]'")
    out = tmp_path / "out"
    done = fit_cli(str(faces_file), "-o", str(out), "--engine", "ray", "--grid", "16", "-q")
    assert done.returncode == 0, done.stderr
    printed = [line for line in (done.stdout + done.stderr).splitlines() if line.strip()]
    assert len(printed) == 1 and printed[0].startswith("wrote "), printed

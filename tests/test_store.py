"""The Zarr dataset store: readers without this package, values, resume, kills, bad input."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

import bezier_batch as bb
from bezier_batch import dispatch
from bezier_batch.cli import main
from bezier_batch.io import exr, manifest
from bezier_batch.io.outputs import OutputOptions
from bezier_batch.io.store import (
    ID_BYTES,
    RECORDS,
    SHARD_WRITERS,
    STORE_NAME,
    WRITES_WAITING,
    StoreError,
    decode_ids,
    encode_ids,
    read_records,
)
from bezier_batch.synth import write_synthetic

ARRAYS = (
    *("ids", "status", "nets", "outline", "smoothness", "centroid", "scale"),
    *("rmse", "max_error", "rmse_rel"),
)
BAD = {3: np.nan, 11: np.inf}  # faces made unfittable


def faces_with_bad(count: int, seed: int = 0) -> np.ndarray:
    faces = bb.synthetic_faces(count, seed=seed)
    for index, value in BAD.items():
        faces[index, 7] = value
    return faces


def run_store(out: Path, faces: np.ndarray, **options) -> dispatch.Summary:
    values = {"outputs": ("zarr",), "grid": bb.GridSpec(32), "shard_faces": 8, **options}
    return dispatch.run(
        dispatch.faces_from_array(faces),
        out,
        options=OutputOptions(**values),
        progress=False,
        pool="thread",
        writers=2,
    )


@pytest.fixture(scope="module")
def exr_and_store(tmp_path_factory):
    """20 faces (2 bad) written as EXR (texture layout, all channels, half) and into the store."""
    out = tmp_path_factory.mktemp("both")
    run_store(out, faces_with_bad(20), outputs=("exr", "zarr"), channels="all")
    return out


def test_every_array_reads_with_zarr_tensorstore_and_xarray(exr_and_store):
    import tensorstore as ts
    import xarray as xr

    path = exr_and_store / STORE_NAME
    group = zarr.open_group(path, mode="r")
    names = (*ARRAYS, *bb.CHANNELS)
    assert set(group.array_keys()) == set(names)
    for name in names:
        values = group[name][:]
        assert values.shape[0] == 20, name
        if name == "ids":  # zero-padded UTF-8 (tensorstore has no Zarr v3 string type)
            assert values.dtype == np.uint8 and values.shape == (20, ID_BYTES)
            texts = [bytes(row).rstrip(b"\0").decode() for row in values]
            assert texts == [str(i) for i in range(20)] == bb.open_store(path).ids
        spec = {"driver": "zarr3", "kvstore": {"driver": "file", "path": str(path / name)}}
        read = ts.open(spec, read=True).result().read().result()
        np.testing.assert_array_equal(read, values, err_msg=name)
    dataset = xr.open_zarr(path, consolidated=False)
    assert dataset["depth"].dims == ("face", "y", "x")
    assert dataset["normal"].dims == ("face", "y", "x", "xyz")
    assert dataset["nets"].dims == ("face", "patch", "coefficient", "xyz")
    assert dataset.sizes["face"] == 20
    attributes = group.attrs["bezier_batch"]
    assert bb.FitConfig.from_dict(attributes["config"]) == bb.FitConfig()
    assert attributes["store"]["grid"] == [32, 32] and attributes["store"]["dtype"] == "half"


def test_stored_maps_equal_the_exr_files_of_the_same_faces(exr_and_store):
    store = bb.open_store(exr_and_store)
    rows = manifest.latest(exr_and_store)
    maps = store.maps(slice(None), "all")
    for index, face_id in enumerate(store.ids):
        if index in BAD:
            continue
        assert rows[face_id]["status"] == "ok"
        channels, _ = exr.read(exr_and_store / f"{face_id}.exr")
        np.testing.assert_array_equal(maps["depth"][index], channels["Y"].astype(np.float16))
        np.testing.assert_array_equal(maps["mask"][index], channels["A"])
        for name in ("normal", "position"):
            channels, _ = exr.read(exr_and_store / f"{face_id}_{name}.exr")
            vector = np.stack([channels[c] for c in "RGB"], axis=-1).astype(np.float16)
            np.testing.assert_array_equal(maps[name][index], vector)
        assert store.metrics(face_id)["rmse"][0] == pytest.approx(rows[face_id]["rmse"], 1e-12)


def test_failed_faces_have_nan_maps_status_failed_and_a_reason(exr_and_store):
    store = bb.open_store(exr_and_store)
    rows = manifest.latest(exr_and_store)
    bad = sorted(BAD)
    assert list(np.flatnonzero(store.status == 2)) == bad
    assert (store.status[[i for i in range(20) if i not in BAD]] == 1).all()
    maps = store.maps(bad, "depth,mask,normal")
    assert np.isnan(maps["depth"]).all() and np.isnan(maps["normal"]).all()
    assert (maps["mask"] == 0).all()
    assert np.isnan(store.read("nets", bad)).all()
    for index in bad:
        row = rows[str(index)]
        assert row["status"] == "failed" and "NaN or inf" in row["reason"]
        assert store.failures()[str(index)] == row["reason"]
    assert np.isnan(store.evaluate(bad, 16, "depth")["depth"]).all()


def test_nets_decode_at_a_new_grid_as_a_direct_fit(exr_and_store, backend):
    store = bb.open_store(exr_and_store)
    good = [0, 1, 2, 5, 19]
    direct = bb.fit(faces_with_bad(20)[good]).evaluate(64, "all")
    decoded = store.evaluate(good, 64, "all", backend=backend)
    for name in ("depth", "position", "normal"):
        scale = np.ptp(direct[name])
        np.testing.assert_allclose(decoded[name], direct[name], rtol=0, atol=1e-6 * scale)
    np.testing.assert_array_equal(decoded["mask"], direct["mask"])


def test_selections_by_index_slice_list_and_id_agree(exr_and_store):
    store = bb.open_store(exr_and_store)
    assert len(store) == 20 and store.index("7") == 7
    every = store.read("nets", slice(None))
    np.testing.assert_array_equal(store.read("nets", 7), every[7:8])
    np.testing.assert_array_equal(store.read("nets", "7"), every[7:8])
    np.testing.assert_array_equal(store.read("nets", [9, 2, 9]), every[[9, 2, 9]])
    np.testing.assert_array_equal(store.read("nets", ["9", "2"]), every[[9, 2]])
    np.testing.assert_array_equal(store.read("nets", slice(4, 12, 3)), every[4:12:3])
    nets = store.nets(["0", "1"])
    assert nets.nets.shape == (2, 16, 4, 4, 3) and nets.outline.shape == (2, 36, 2)
    with pytest.raises(KeyError, match="no face 'nope'"):
        store.index("nope")
    with pytest.raises(IndexError):
        store.read("nets", 20)


def test_nets_only_store_and_a_rerun_that_skips_every_shard(tmp_path):
    faces = faces_with_bad(20)
    summary = run_store(tmp_path, faces, channels="none")
    assert (summary.ok, summary.failed) == (18, 2)
    store = bb.open_store(tmp_path / STORE_NAME)
    assert store.channels == () and len(read_records(store.path)) == 3
    with pytest.raises(StoreError, match="evaluate"):
        store.maps(0, "depth")
    assert store.evaluate(0, 16, "depth,mask")["depth"].shape == (1, 16, 16)
    again = run_store(tmp_path, faces, channels="none")
    assert (again.ok, again.skipped, again.failed) == (0, 18, 2)  # failures re-reported
    rows = manifest.read(tmp_path)
    assert sorted(r["id"] for r in rows) == sorted(str(i) for i in range(20))


def test_a_shard_whose_faces_changed_is_written_anew(tmp_path):
    faces = bb.synthetic_faces(20)
    run_store(tmp_path, faces, channels="depth")
    before = bb.open_store(tmp_path).read("depth", slice(None))
    ids = [str(i) for i in range(20)]
    ids[9] = "renamed"  # shard 1 (faces 8..15) no longer matches its record
    summary = dispatch.run(
        dispatch.faces_from_array(faces[:18], ids[:18]),
        tmp_path,
        options=OutputOptions(
            outputs=("zarr",), grid=bb.GridSpec(32), channels="depth", shard_faces=8
        ),
        progress=False,
        pool="thread",
    )
    assert (summary.ok, summary.skipped) == (10, 8)  # shards 1 and 2 (now 2 faces) redone
    store = bb.open_store(tmp_path)
    assert store.ids == ids[:18] and len(store) == 18 and (store.status == 1).all()
    np.testing.assert_array_equal(store.read("depth", slice(None)), before[:18])
    assert sorted(r["id"] for r in manifest.read(tmp_path)) == sorted(ids[:18])


def test_sigkill_mid_run_then_rerun_gives_every_face_once(tmp_path):
    source = tmp_path / "faces.npy"
    write_synthetic(source, 400, seed=5)
    out = tmp_path / "out"
    command = [sys.executable, "-m", "bezier_batch.cli", "fit", str(source), "-o", str(out)]
    command += ["--outputs", "zarr", "--grid", "32", "--shard-faces", "16", "--chunk", "16", "-q"]
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    records = out / RECORDS
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and child.poll() is None:
        if records.exists() and records.read_text().count("\n") >= 3:
            break
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    recorded = read_records(out / STORE_NAME)
    assert 3 <= len(recorded) < 25, "the kill came too late to test a resume"
    check_consistent(out, killed=True)  # what a kill leaves: recorded shards count, readable
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert f"{len(recorded) * 16} already done" in done.stdout
    check_consistent(out)
    store = bb.open_store(out)
    assert len(store) == 400 and (store.status == 1).all()
    rows = manifest.read(out)
    assert sorted(r["id"] for r in rows) == sorted(f"faces#{i}" for i in range(400))
    assert store.ids == [f"faces#{i}" for i in range(400)]


def check_consistent(out: Path, killed: bool = False) -> None:
    """Every recorded shard is whole on disk and its faces have manifest rows; no partials.
    ``killed`` (the run was killed): a shard's rows reach the manifest before its record, so
    the shards between the two (at most those in flight) may have rows and no record yet: each
    whole on disk and redone by a re-run; and writes cut off leave their temporary files
    (hidden, ``.partial``), which a re-run removes. Otherwise rows and recorded faces are the
    same and no temporary file is left."""
    path = out / STORE_NAME
    group = zarr.open_group(path, mode="r")
    rows = manifest.latest(out)
    for shard, record in read_records(path).items():
        first, count = record["first"], record["count"]
        assert record["ids"] == decode_ids(group["ids"][first : first + count])
        assert (group["status"][first : first + count] == 1).all()
        assert np.isfinite(group["depth"][first : first + count]).all()
        assert all(rows[i]["status"] == "ok" for i in record["ids"]), shard
    stored = {i for r in read_records(path).values() for i in r["ids"]}
    assert stored <= set(rows)  # no recorded shard without its rows
    unrecorded = set(rows) - stored
    if not killed:
        assert not unrecorded  # no row without its shard recorded
    ids = decode_ids(group["ids"][:])
    shard_faces = group.attrs["bezier_batch"]["store"]["shard_faces"]
    index = {face: n for n, face in enumerate(ids)}
    shards = {index[face] // shard_faces for face in unrecorded}
    assert len(shards) <= WRITES_WAITING + SHARD_WRITERS, shards
    for face in unrecorded:  # written whole before their rows
        assert group["status"][index[face]] == 1 and rows[face]["status"] == "ok"
    partials = list(path.rglob(".*partial"))  # a kill mid-write leaves its temporary file
    assert not partials or killed, partials  # a re-run removes them


def test_a_store_of_another_configuration_is_refused(tmp_path):
    faces = bb.synthetic_faces(10)
    run_store(tmp_path, faces, channels="depth")
    with pytest.raises(bb.ConfigError, match="another configuration"):
        run_store(tmp_path, faces, channels="depth", grid=bb.GridSpec(16))
    with pytest.raises(bb.ConfigError, match="another configuration"):
        run_store(tmp_path, faces, channels="depth", store_codec="zstd")
    assert bb.open_store(tmp_path).grid == bb.GridSpec(32)  # untouched
    summary = dispatch.run(
        dispatch.faces_from_array(faces),
        tmp_path,
        options=OutputOptions(outputs=("zarr",), grid=bb.GridSpec(16), channels="depth"),
        progress=False,
        pool="thread",
        overwrite=True,
    )
    assert summary.ok == 10 and bb.open_store(tmp_path).grid == bb.GridSpec(16)


def test_a_store_path_that_is_a_file_or_not_a_store_is_refused(tmp_path):
    (tmp_path / STORE_NAME).write_text("not a store")
    with pytest.raises(bb.ConfigError, match="is a file"):
        run_store(tmp_path, bb.synthetic_faces(4))
    with pytest.raises(StoreError, match="is a file"):
        bb.open_store(tmp_path / STORE_NAME)
    with pytest.raises(StoreError, match="not a Zarr store"):
        bb.open_store(tmp_path / "missing.zarr")
    other = tmp_path / "other"
    (other / STORE_NAME).mkdir(parents=True)
    (other / STORE_NAME / "data.bin").write_bytes(b"x")
    with pytest.raises(StoreError, match="not a bezier-batch store"):
        run_store(other, bb.synthetic_faces(4))
    assert (other / STORE_NAME / "data.bin").exists()  # someone else's files are left alone


def test_channels_none_needs_the_store_alone():
    with pytest.raises(bb.ConfigError, match="--channels none"):
        OutputOptions(outputs=("exr", "zarr"), channels="none")
    with pytest.raises(bb.ConfigError, match="store codec"):
        OutputOptions(outputs=("zarr",), store_codec="gzip")


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs (root only), unmounted after the test."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {done.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_a_full_disk_stops_the_run_with_only_whole_shards_recorded(small_disk):
    faces = bb.synthetic_faces(40)
    options = {"channels": "all", "dtype": "float", "store_codec": "none", "grid": bb.GridSpec(48)}
    with pytest.raises(dispatch.DiskFullError, match="disk full"):
        run_store(small_disk, faces, shard_faces=4, **options)
    recorded = read_records(small_disk / STORE_NAME)
    assert 0 < len(recorded) < 10
    check_consistent(small_disk)
    store = bb.open_store(small_disk)
    assert (store.status == 1).sum() >= 4 * len(recorded)  # recorded shards are all there


def test_cli_export_and_info(exr_and_store, tmp_path, capsys):
    assert main(["info", str(exr_and_store / STORE_NAME)]) == 0
    printed = capsys.readouterr().out
    assert "20 faces: 18 ok, 2 failed, 0 not written" in printed
    assert "3: FAILED:" in printed and '"patches": [4, 4]' in printed
    out = tmp_path / "exported"
    assert main(["export", str(exr_and_store), "-o", str(out / "exr"), "--ids", "0", "3"]) == 0
    assert "3: skipped: not ok" in capsys.readouterr().err
    channels, metadata = exr.read(out / "exr" / "0.exr")
    assert metadata["face_id"] == "0" and channels["Y"].shape == (32, 32)
    command = ["export", str(exr_and_store), "-o", str(out / "npz"), "--to", "npz"]
    assert main([*command, "--grid", "64", "--ids", "1"]) == 0
    with np.load(out / "npz" / "1.npz") as npz:
        assert npz["depth"].shape == (64, 64) and str(npz["id"]) == "1"
        direct = bb.fit(faces_with_bad(20)[1:2]).evaluate(64, "depth")["depth"][0]
        np.testing.assert_allclose(npz["depth"], direct, atol=1e-6 * np.ptp(direct))
    command = ["export", str(exr_and_store), "-o", str(out / "png"), "--to", "png"]
    assert main([*command, "--ids", "2"]) == 0 and (out / "png" / "2.png").stat().st_size > 0
    assert main(["info", str(tmp_path / "nothing")]) == 2
    assert "not a Zarr store" in capsys.readouterr().err


def test_more_faces_redo_only_the_last_partial_shard(tmp_path):
    faces = bb.synthetic_faces(28)
    run_store(tmp_path, faces[:20], channels="depth")
    summary = run_store(tmp_path, faces, channels="depth")
    assert (summary.ok, summary.skipped) == (12, 16)  # shard 2 had 4 faces, now 8; shard 3 new
    store = bb.open_store(tmp_path)
    assert len(store) == 28 and (store.status == 1).all()
    assert sorted(r["id"] for r in manifest.read(tmp_path)) == sorted(str(i) for i in range(28))


def test_with_exr_a_missing_file_is_redone_and_the_store_kept(tmp_path):
    faces = bb.synthetic_faces(12)
    run_store(tmp_path, faces, outputs=("exr", "zarr"))
    shard = tmp_path / STORE_NAME / "depth" / "c" / "0" / "0" / "0"
    written = shard.stat().st_mtime_ns
    (tmp_path / "5.exr").unlink()
    summary = run_store(tmp_path, faces, outputs=("exr", "zarr"))
    assert (summary.ok, summary.skipped) == (1, 11)
    assert (tmp_path / "5.exr").exists() and shard.stat().st_mtime_ns == written
    assert sorted(r["id"] for r in manifest.read(tmp_path)) == sorted(str(i) for i in range(12))


def test_bb_stream_reads_a_real_store(exr_and_store):
    store = bb.open_store(exr_and_store)
    expected = store.evaluate(slice(None), 16, "depth,mask")
    with bb.stream(exr_and_store / STORE_NAME, 7, 16, "depth,mask", "numpy") as batches:
        seen = []
        for batch in batches:
            for name in ("depth", "mask"):
                got = np.asarray(batch.maps[name])
                np.testing.assert_allclose(got, expected[name][batch.index], atol=1e-6)
            seen += list(batch.index)
        failed = dict(batches.failed)
    assert seen == [i for i in range(20) if i not in BAD]
    assert set(failed) == {str(i) for i in BAD}


def test_a_face_with_other_landmarks_redoes_its_shard(tmp_path):
    faces = bb.synthetic_faces(16)
    run_store(tmp_path, faces, channels="depth")
    faces[3, :, 2] += 0.01  # same id, other landmarks
    summary = run_store(tmp_path, faces, channels="depth")
    assert (summary.ok, summary.skipped) == (8, 8)
    depth = bb.open_store(tmp_path).evaluate(3, 32, "depth")["depth"]
    expected = bb.fit(faces[3:4]).evaluate(32, "depth")["depth"]
    np.testing.assert_allclose(depth, expected, atol=1e-6 * np.ptp(expected))


def test_a_canonical_store_decodes_the_full_surface_with_its_alignment(tmp_path):
    """Canonical mode fits a displacement from the aligned canonical face: the store keeps each
    face's alignment and smoothness, and decodes position and normal of the whole surface."""
    config = bb.FitConfig(param="canonical")
    faces = bb.synthetic_faces(4, seed=5)
    dispatch.run(
        dispatch.faces_from_array(faces),
        tmp_path,
        config,
        OutputOptions(outputs=("zarr",), grid=bb.GridSpec(16), shard_faces=2),
        progress=False,
        pool="thread",
        writers=1,
    )
    store = bb.open_store(tmp_path)
    direct = bb.fit(faces, config)
    nets = store.nets(slice(None))
    assert nets.alignment is not None and nets.alignment.shape == (4, 4, 4)
    np.testing.assert_allclose(nets.alignment, direct.nets.alignment, rtol=0, atol=1e-12)
    np.testing.assert_allclose(nets.smoothness, direct.smoothness)
    want = direct.evaluate(24, "depth,position,normal,mask")
    got = store.evaluate(slice(None), 24, "depth,position,normal,mask")
    for name in ("depth", "position", "normal"):
        scale = np.ptp(want[name])
        np.testing.assert_allclose(got[name], want[name], rtol=0, atol=2e-6 * scale, err_msg=name)
    np.testing.assert_array_equal(got["mask"], want["mask"])


def test_ids_are_zero_padded_utf8_and_long_ones_cut_at_a_character():
    ids = ["", "a", "é face", "x" * ID_BYTES, "é" * ID_BYTES]
    values = encode_ids(ids)
    assert values.dtype == np.uint8 and values.shape == (5, ID_BYTES)
    assert bytes(values[2]).rstrip(b"\0") == "é face".encode()
    decoded = decode_ids(values)
    assert decoded[:4] == ids[:4]
    assert decoded[4] == "é" * (ID_BYTES // 2)  # two bytes a character: cut where one ends
    assert decode_ids(np.array(["a", "b"], dtype=object)) == ["a", "b"]  # format 1: strings


def test_manifest_rows_of_a_chunk_are_the_rows_made_one_at_a_time():
    from bezier_batch.io.store import ok_line, ok_lines

    count = 40
    rng = np.random.default_rng(3)
    rmse = rng.random(count)
    rmse[[1, 2, 3]] = np.nan, np.inf, -np.inf
    metrics = {
        "rmse": rmse,
        "max_error": rng.random(count).tolist(),
        "rmse_rel": rng.random(count) * 1e-30,
        "min_patch_landmarks": np.arange(count),
        "offsets": np.arange(count, dtype=np.int32) - 20,
        "sizes": np.arange(count, dtype=np.uint8),
        "flags": np.arange(count) % 2 == 0,
        "max_patch_cond": [float("nan")] + (rng.random(count - 1) * 1e20).tolist(),
        "alignment": np.r_[np.full((1, 16), np.nan), rng.random((count - 1, 16))],
        "normalise": ["none"] * count,
        "flag": [True, None] * (count // 2),
        dispatch.FINGERPRINT: [f'é"\\%s{i}' for i in range(count)],
    }
    ids = [f'face "{i}" % é\n' for i in range(count)]
    at = np.arange(0, count, 3)
    made = ok_lines(ids, at, metrics)
    for line, i in zip(made, at, strict=True):
        one = {k: v[i].tolist() if isinstance(v, np.ndarray) else v[i] for k, v in metrics.items()}
        alone = ok_line(ids[i], one)
        assert line.rsplit('"t": ', 1)[0] == alone.rsplit('"t": ', 1)[0]
        assert line.endswith("}\n") and json_keys(line) == json_keys(alone)


def json_keys(line: str) -> list[str]:
    import json

    return list(json.loads(line))


def test_the_reader_fingerprints_blocks_as_each_face_alone(tmp_path):
    faces = bb.synthetic_faces(300, seed=5)
    np.save(tmp_path / "faces.npy", faces.astype(np.float32))
    read = list(dispatch.faces_from_files([tmp_path / "faces.npy"]))
    assert [f.id for f in read] == [f"faces#{i}" for i in range(300)]
    for face, landmarks in zip(read, faces.astype(np.float32), strict=True):
        assert face.landmarks.dtype == np.float64 and not isinstance(face.landmarks, np.memmap)
        np.testing.assert_array_equal(face.landmarks, landmarks)
        assert face.fingerprint == dispatch.fingerprint(landmarks)
    assert dispatch.fingerprints(faces) == [dispatch.fingerprint(f) for f in faces]


def test_the_arrays_grow_in_steps_readable_mid_run_and_cut_at_the_end(tmp_path):
    """``grow`` rewrites the arrays' metadata a few times a run, not once a shard; a store read
    mid-run (its room past the written shards, status 0) reads with zarr, tensorstore and
    xarray; ``finish`` cuts it to the input's count without dropping rows; a store left grown
    by a killed run is cut on the rerun, its rows dropped (faces may have left)."""
    import tensorstore as ts
    import xarray as xr

    from bezier_batch.io.store import GROW_SHARDS, StoreWriter
    from bezier_batch.params import outline_indices

    options = OutputOptions(outputs=("zarr",), grid=bb.GridSpec(16), shard_faces=4)
    store_options = options.store_options(len(outline_indices()))
    path = tmp_path / STORE_NAME
    store = StoreWriter(path, bb.FitConfig(), store_options)
    sizes = []
    store.resize = lambda faces, resize=store.resize: (sizes.append(faces), resize(faces))
    shards = 3 * GROW_SHARDS
    for shard in range(shards):
        count = 2 if shard == shards - 1 else 4  # the last shard has 2 faces
        store.grow(shard, count)
        assert store.length >= 4 * shard + count
        if shard == 40:  # mid-run: room past the written shards
            assert store.length > 4 * shard + 4
            status = zarr.open_group(path, mode="r")["status"]
            assert status.shape[0] == store.length and not status[:].any()
            spec = {"driver": "zarr3", "kvstore": {"driver": "file", "path": str(path / "status")}}
            assert ts.open(spec, read=True).result().shape[0] == store.length
            assert xr.open_zarr(path, consolidated=False).sizes["face"] == store.length
    steps = [b - a for a, b in zip(sizes, sizes[1:], strict=False)]
    assert sizes[:4] == [4, 8, 16, 32] and max(steps) <= 4 * GROW_SHARDS
    assert len(sizes) < shards / 8
    store.finish(4 * shards - 2)
    assert zarr.open_group(path, mode="r")["status"].shape[0] == 4 * shards - 2
    assert not store.stale  # only the growth's room was cut
    fewer = StoreWriter(path, bb.FitConfig(), store_options)  # a rerun with fewer faces
    fewer.grow(0, 4)
    fewer.finish(10)
    assert fewer.stale and zarr.open_group(path, mode="r")["status"].shape[0] == 10


def test_a_chunk_with_bad_faces_stores_the_fit_of_its_good_faces_bitwise(tmp_path):
    """Bad faces in the middle of one chunk: failed rows with their reasons, and the good
    faces' rows and stored values those of fitting the good faces alone."""
    faces = faces_with_bad(20)
    good = [i for i in range(20) if i not in BAD]
    dispatch.run(
        dispatch.faces_from_array(faces),
        tmp_path,
        options=OutputOptions(outputs=("zarr",), channels="none"),
        backend="numpy",
        progress=False,
        pool="thread",
        writers=2,
    )
    direct = bb.fit(faces[good], ids=[str(i) for i in good])
    store, rows = bb.open_store(tmp_path), manifest.latest(tmp_path)
    assert list(np.flatnonzero(store.status == 2)) == sorted(BAD)
    for index in BAD:
        assert rows[str(index)]["status"] == "failed"
        assert "NaN or inf" in rows[str(index)]["reason"]
    for name, values in [
        ("nets", direct.nets.nets.reshape(len(good), direct.nets.nets.shape[1], -1, 3)),
        ("centroid", direct.centroid),
        ("scale", direct.scale),
        ("rmse", direct.rmse),
        ("max_error", direct.max_error),
        ("rmse_rel", direct.rmse / direct.extent),
    ]:
        stored = store.read(name, good)
        assert stored.tobytes() == values.astype(stored.dtype).tobytes(), name
    for k, index in enumerate(good):
        row = rows[str(index)]
        assert row["status"] == "ok" and row["reason"] is None
        metrics = direct.metrics(k)
        for name in ("rmse", "max_error", "rmse_rel", "extent", "min_patch_landmarks"):
            assert row[name] == metrics[name], (index, name)
        assert row[dispatch.FINGERPRINT] == dispatch.fingerprint(faces[index])

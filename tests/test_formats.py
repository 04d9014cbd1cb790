"""Landmark file formats: every format round-trips to the same arrays; malformed files give
errors naming the file and the line (CSV, JSON) or row (Parquet); directories mix formats."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from bezier_batch import surface
from bezier_batch.cli import main
from bezier_batch.io import landmarks as landmark_io
from bezier_batch.io.landmarks import LandmarkFileError


@pytest.fixture
def arrow():
    """(pyarrow, pyarrow.parquet); Parquet tests skip where pyarrow is missing."""
    reason = 'Parquet needs pyarrow: pip install ".[test]"'
    return pytest.importorskip("pyarrow", reason=reason), pytest.importorskip("pyarrow.parquet")


KEEPS = {  # what each format keeps besides the landmarks: ids, image sizes, sources, skipped
    ".npy": (False, False, False, False),
    ".npz": (True, True, True, True),
    ".csv": (True, True, True, False),
    ".json": (True, True, True, True),
    ".parquet": (True, True, True, True),
}


def _numbers(values) -> str:
    """CSV text of numbers that parses back to the same float64 values."""
    return ",".join(map(repr, np.asarray(values, np.float64).tolist()))


@pytest.fixture
def batch(real_face, rng):
    """(3, 468, 3): the astronaut and two perturbed copies (full float64 precision)."""
    return np.stack([real_face, real_face * 1.1, real_face + rng.normal(0, 1e-3, real_face.shape)])


@pytest.mark.parametrize("suffix", list(KEEPS))
def test_every_format_round_trips(tmp_path, batch, suffix, request):
    if suffix == ".parquet":
        request.getfixturevalue("arrow")
    meta = {
        "image_sizes": np.array([[512, 512], [640, 480], [1920, 1080]]),
        "sources": ["photos/a.png", "photos/b.jpg", "/abs/c.jpg"],
        "skipped": {"photos/empty.png": "no face found"},
    }
    path = tmp_path / f"faces{suffix}"
    landmark_io.write(path, batch, ["anna", "bob", "carla"], **meta)
    back = landmark_io.read(path)
    np.testing.assert_array_equal(np.asarray(back.landmarks), batch)
    assert back.landmarks.shape == (3, 468, 3)
    ids, sizes, sources, skipped = KEEPS[suffix]
    assert back.ids == (["anna", "bob", "carla"] if ids else ["faces#0", "faces#1", "faces#2"])
    if sizes:
        np.testing.assert_array_equal(back.image_sizes, meta["image_sizes"])
    else:
        assert back.image_sizes is None
    assert back.sources == (meta["sources"] if sources else None)
    assert back.skipped == (meta["skipped"] if skipped else {})
    one = tmp_path / f"single{suffix}"
    landmark_io.write(one, batch[0])
    assert landmark_io.read(one).ids == ["single"]
    np.testing.assert_array_equal(np.asarray(landmark_io.read(one).landmarks), batch[:1])


def test_npy_is_memory_mapped_and_other_dtypes_kept(tmp_path, batch):
    np.save(tmp_path / "f32.npy", batch.astype(np.float32))
    read = landmark_io.read(tmp_path / "f32.npy")
    assert isinstance(read.landmarks, np.memmap) and read.landmarks.dtype == np.float32
    assert read.ids == ["f32#0", "f32#1", "f32#2"]


def test_csv_long_form_any_row_order_with_or_without_header(tmp_path, batch, rng):
    rows = [
        (face_id, k, *batch[f, k]) for f, face_id in enumerate("abc") for k in range(batch.shape[1])
    ]
    order = rng.permutation(len(rows))
    order = order[np.argsort([rows[i][0] for i in order], kind="stable")]  # faces stay a, b, c
    lines = [",".join([r[0], str(r[1]), _numbers(r[2:])]) for r in (rows[i] for i in order)]
    (tmp_path / "long.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "header.csv").write_text("\n".join(["ID, index, x, y, z", *lines]) + "\n")
    for name in ("long.csv", "header.csv"):
        read = landmark_io.read(tmp_path / name)
        assert read.ids == ["a", "b", "c"]
        np.testing.assert_array_equal(read.landmarks, batch)


def test_csv_wide_header_maps_columns_by_name(tmp_path, batch):
    count = batch.shape[1]
    names = [f"{axis}{k}" for axis in "xyz" for k in range(count)]  # all x, then y, then z
    values = batch.transpose(0, 2, 1).reshape(3, -1)
    body = [f"{face_id},{_numbers(row)}" for face_id, row in zip("abc", values, strict=True)]
    (tmp_path / "by_name.csv").write_text("\n".join([",".join(["id", *names]), *body]) + "\n")
    np.testing.assert_array_equal(landmark_io.read(tmp_path / "by_name.csv").landmarks, batch)
    headless = [f"{i},{_numbers(face.ravel())}" for i, face in zip("abc", batch, strict=True)]
    (tmp_path / "headless.csv").write_text("\n".join(headless) + "\n")
    read = landmark_io.read(tmp_path / "headless.csv")
    assert read.ids == ["a", "b", "c"]
    np.testing.assert_array_equal(read.landmarks, batch)


def test_json_mediapipe_styles(tmp_path, batch):
    points = [[{"x": x, "y": y, "z": z, "visibility": 0.0} for x, y, z in face] for face in batch]
    (tmp_path / "faces.json").write_text(json.dumps(points, indent=1))
    (tmp_path / "one.json").write_text(json.dumps(points[0]))
    (tmp_path / "triples.json").write_text(json.dumps(batch.tolist()))
    read = landmark_io.read(tmp_path / "faces.json")
    assert read.ids == ["faces#0", "faces#1", "faces#2"]
    np.testing.assert_array_equal(read.landmarks, batch)
    assert landmark_io.read(tmp_path / "one.json").ids == ["one"]
    np.testing.assert_array_equal(landmark_io.read(tmp_path / "one.json").landmarks, batch[:1])
    np.testing.assert_array_equal(landmark_io.read(tmp_path / "triples.json").landmarks, batch)


def test_parquet_long_form_and_plain_lists(tmp_path, batch, arrow):
    pa, pq = arrow
    faces, count = len(batch), batch.shape[1]
    pq.write_table(
        pa.table(
            {
                "id": np.repeat(["a", "b", "c"], count),
                "index": np.tile(np.arange(count), faces),
                **{axis: batch[..., k].ravel() for k, axis in enumerate("xyz")},
            }
        ),
        tmp_path / "long.parquet",
    )
    pq.write_table(
        pa.table({"id": ["a", "b", "c"], "landmarks": batch.tolist()}), tmp_path / "lists.parquet"
    )
    for name in ("long.parquet", "lists.parquet"):
        read = landmark_io.read(tmp_path / name)
        assert read.ids == ["a", "b", "c"]
        np.testing.assert_array_equal(read.landmarks, batch)


def test_parquet_without_pyarrow_says_how_to_install(tmp_path, batch, monkeypatch, arrow):
    landmark_io.write(tmp_path / "faces.parquet", batch)
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    with pytest.raises(LandmarkFileError, match="pip install pyarrow") as caught:
        landmark_io.read(tmp_path / "faces.parquet")
    assert str(tmp_path / "faces.parquet") in str(caught.value)
    with pytest.raises(ImportError, match="pip install pyarrow"):
        landmark_io.write(tmp_path / "again.parquet", batch)


WIDE = "id,x0,y0,z0,x1,y1,z1\n"
MALFORMED = {
    "number.csv": (WIDE + "a,1,2,3,4,5,6\nb,1,2,3,4,oops,6\n", "line 3, column 6 (y1): 'oops'"),
    "fields.csv": (WIDE + "a,1,2,3,4,5,6\nb,1,2,3,4,5\n", "line 3: 6 fields, expected 7"),
    "repeat.csv": (WIDE + "a,1,2,3,4,5,6\n\na,1,2,3,4,5,6\n", "line 4: id 'a' repeats line 2"),
    "column.csv": ("id,x0,y0,z0,w0\na,1,2,3,4\n", "line 1, column 5: unknown column 'w0'"),
    "count.csv": ("a,1,2,3,4,5\n", "line 1: 6 fields"),
    "long_twice.csv": ("a,0,1,2,3\na,1,1,2,3\na,0,1,2,3\n", "line 3: landmark 0 of face 'a'"),
    "long_gap.csv": ("a,0,1,2,3\na,1,1,2,3\nb,0,1,2,3\n", "line 3: face 'b' lacks landmark(s) 1"),
    "long_index.csv": ("a,0,1,2,3\na,one,1,2,3\n", "line 2, column 2 (index)"),
    "syntax.json": ('[[{"x": 1, "y": 2, "z": 3},\n  {"x": 1 "y": 2}]]', "line 2, column 11"),
    "missing.json": ('[[{"x": 1, "y": 2, "z": 3},\n  {"x": 1, "y": 2}]]', "line 2 ([0][1]): z"),
    "uneven.json": ("[[[1, 2, 3]],\n [[1, 2, 3],\n  [4, 5, 6]]]", "line 2 ([1]): a face must be"),
    "text.json": (
        '{"x": 1,\n "y": "two"}',
        'line 1: expected a list of faces or an object with "faces"',
    ),
    "ids.json": ('{"faces": [[[1, 2, 3]]],\n "ids": ["a", "b"]}', "line 2 (['ids']): \"ids\""),
    "not_zip.npz": ("hello", "not an .npz archive"),
    "text.npy": ("hello", "not a readable .npy file"),
    "faces.txt": ("1,2,3", "unsupported format '.txt'"),
}


@pytest.mark.parametrize("name", list(MALFORMED))
def test_malformed_files_name_the_file_and_the_line(tmp_path, name):
    content, expected = MALFORMED[name]
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(LandmarkFileError) as caught:
        landmark_io.read(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: ") and expected in message, message


@pytest.mark.parametrize(
    "columns, expected",
    [
        ({"id": ["a", "b"], "landmarks": [[[1.0, 2, 3], [4, 5, 6]], [[1.0, 2, 3]]]}, "row 1"),
        ({"id": ["a", "b"], "landmarks": [[[1.0, 2, 3]], [[1.0, 2]]]}, "row 1 (counting"),
        ({"id": ["a", "b"], "landmarks": [[[1.0, 2, 3]], [[1.0, None, 3]]]}, "has a null"),
        ({"id": ["a", None], "landmarks": [[[1.0, 2, 3]], [[1.0, 2, 3]]]}, "row 1 (counting"),
        ({"id": ["a", "b"], "points": [1.0, 2.0]}, "expected columns id and landmarks"),
        ({"id": ["a", "a"], "index": [0, 0], "x": [1.0, 2], "y": [1.0, 2], "z": [1.0, 2]}, "row 1"),
    ],
)
def test_malformed_parquet_names_the_row(tmp_path, columns, expected, arrow):
    pa, pq = arrow
    path = tmp_path / "bad.parquet"
    pq.write_table(pa.table(columns), path)
    with pytest.raises(LandmarkFileError) as caught:
        landmark_io.read(path)
    assert str(caught.value).startswith(f"{path}: ") and expected in str(caught.value)


def test_write_validates_once(tmp_path, batch):
    with pytest.raises(LandmarkFileError, match="distinct ids"):
        landmark_io.write(tmp_path / "f.npz", batch, ["a", "a", "b"])
    with pytest.raises(LandmarkFileError, match=r"'image_sizes' must be \(3, 2\)"):
        landmark_io.write(tmp_path / "f.npz", batch, image_sizes=[[1, 2]])
    with pytest.raises(LandmarkFileError, match="cannot write '.txt'"):
        landmark_io.write(tmp_path / "f.txt", batch)
    assert not list(tmp_path.iterdir())


def test_directory_mixes_formats_and_fit_reads_them_all(tmp_path, batch, arrow):
    folder = tmp_path / "in"
    folder.mkdir()
    landmark_io.write(folder / "a.npy", batch[0])
    landmark_io.write(folder / "b.CSV", batch[:2], ["b1", "b2"])
    landmark_io.write(folder / "c.json", batch[2])
    landmark_io.write(folder / "d.parquet", batch[1:], ["d1", "d2"])
    landmark_io.write(folder / "e.npz", batch[:1], ["e1"])
    (folder / "notes.txt").write_text("not landmarks")
    (folder / "nested.json").mkdir()
    assert [p.name for p in landmark_io.expand([folder])] == [
        "a.npy",
        "b.CSV",
        "c.json",
        "d.parquet",
        "e.npz",
    ]
    out = tmp_path / "out"
    assert main(["fit", str(folder), "-o", str(out), "--outputs", "none", "-q"]) == 0
    rows = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    assert sorted(r["id"] for r in rows if r["status"] == "ok") == [
        "a",
        "b1",
        "b2",
        "c",
        "d1",
        "d2",
        "e1",
    ]


def test_image_paths_from_sources_or_an_images_folder(tmp_path, batch):
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("anna.png", "bob.JPG", "other.png"):
        (photos / name).write_bytes(b"")
    data = tmp_path / "data"
    data.mkdir()
    landmark_io.write(
        data / "faces.npz",
        batch,
        ["anna#0", "anna#1", "bob#0"],
        sources=["../photos/anna.png", "../photos/anna.png", "../photos/missing.png"],
    )
    faces = landmark_io.read(data / "faces.npz")
    assert landmark_io.image_paths(faces) == [
        data / "../photos/anna.png",
        data / "../photos/anna.png",
        None,
    ]
    by_id = landmark_io.read(_without_sources(tmp_path, batch))
    assert landmark_io.image_paths(by_id, photos) == [
        photos / "anna.png",
        photos / "anna.png",
        photos / "bob.JPG",
    ]
    assert landmark_io.image_paths(faces, tmp_path / "photos") == [
        photos / "anna.png",
        photos / "anna.png",
        photos / "bob.JPG",  # its recorded source is missing: found by the id's stem instead
    ]
    assert landmark_io.image_paths(by_id) == [None, None, None]
    with pytest.raises(NotADirectoryError, match="not a folder of images"):
        landmark_io.image_paths(faces, tmp_path / "nowhere")


def _without_sources(tmp_path, batch):
    path = tmp_path / "by_id.csv"
    landmark_io.write(path, batch, ["anna#0", "anna#1", "bob"])
    return path


def test_files_with_image_sizes_are_read_in_one_isotropic_frame(tmp_path, rng):
    # faces in the pixels of their photographs, as MediaPipe normalises them: x / W, y / H, z / W
    sizes = np.array([[640, 480], [300, 900], [512, 512]])
    pixels = rng.uniform(0, 300, (3, 468, 3))
    normalised = pixels / sizes[:, None, [0, 1, 0]]
    landmark_io.write(tmp_path / "sized.npz", normalised, image_sizes=sizes)
    back = landmark_io.read(tmp_path / "sized.npz")
    expected = pixels / sizes.max(axis=1)[:, None, None]  # one scale for every axis
    np.testing.assert_allclose(back.frame(), expected, rtol=1e-12)
    np.testing.assert_array_equal(back.frame(slice(2, 3))[0], normalised[2])  # square: as is
    np.testing.assert_array_equal(back.frame(slice(1, 2)), back.frame()[1:2])
    assert back.image_size(0) == (640, 480)
    landmark_io.write(tmp_path / "plain.npz", normalised)
    plain = landmark_io.read(tmp_path / "plain.npz")
    np.testing.assert_array_equal(plain.frame(), normalised)
    assert plain.image_size(0) is None


def _shape_error(moved: np.ndarray, target: np.ndarray) -> float:
    """RMS distance of (L, 3) landmarks from (L, 3) target after the best similarity, over the
    target's x-y extent."""
    alignment = surface.umeyama(moved, target[None])
    fitted = surface.compose(alignment, moved, np.zeros((1,) + moved.shape))[0]
    return float(np.sqrt(((fitted - target) ** 2).sum(-1).mean()) / np.ptp(target[:, :2], 0).max())


def test_mediapipe_landmarks_of_a_padded_photograph_keep_their_shape_read_isotropic():
    # MediaPipe on the astronaut and on it padded to 768 x 512 and 512 x 768 (tests/data): read
    # isotropic, the padded faces have the square one's shape up to MediaPipe's own variation;
    # taken as normalised they are squashed to 2/3 in x or in y
    found = landmark_io.read(Path(__file__).parent / "data" / "astronaut_padded.npz")
    square, raw, isotropic = found.frame()[0], np.asarray(found.landmarks), found.frame()
    for k in (1, 2):
        as_is, made = _shape_error(raw[k], square), _shape_error(isotropic[k], square)
        assert made < 0.04 and made < 0.9 * as_is, (found.ids[k], made, as_is)
    wide = raw[1] * [768, 512, 512] / 768  # z taken on y's scale: MediaPipe's is x's
    assert _shape_error(isotropic[1], square) < 0.8 * _shape_error(wide, square)

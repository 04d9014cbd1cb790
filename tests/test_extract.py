"""Landmarks from photographs through MediaPipe (the ``mediapipe`` extra).

mediapipe 0.10.21 pins numpy<2, so these tests run in an environment of their own:

    python3 -m venv mp-env && mp-env/bin/pip install ".[mediapipe]" pytest scikit-image
    BEZIER_BATCH_REQUIRE_MEDIAPIPE=1 mp-env/bin/python -m pytest tests/test_extract.py

Elsewhere they skip with the reason, unless BEZIER_BATCH_REQUIRE_MEDIAPIPE=1 (CI's extraction
environment) turns the skip into a failure.
"""

from __future__ import annotations

import importlib
import os
import sys

import numpy as np
import pytest

import bezier_batch as bb
from bezier_batch import extract as ex
from bezier_batch.cli import main
from bezier_batch.io import landmarks as landmark_io

ENVIRONMENT = 'python3 -m venv mp-env && mp-env/bin/pip install ".[mediapipe]" pytest scikit-image'


def _needed(module: str):
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        problem = f"{module} is not importable here ({exc}); extraction tests run in their own "
        if os.environ.get("BEZIER_BATCH_REQUIRE_MEDIAPIPE") == "1":
            pytest.fail(problem + "environment, and BEZIER_BATCH_REQUIRE_MEDIAPIPE=1 requires it")
        pytest.skip(problem + f"environment: {ENVIRONMENT}")


@pytest.fixture(scope="module")
def mesh():
    _needed("mediapipe")
    with ex.FaceMesh() as face_mesh:
        yield face_mesh


@pytest.fixture(scope="module")
def astronaut():
    """scikit-image's astronaut photograph, (512, 512, 3) uint8 RGB, public domain."""
    return _needed("skimage.data").astronaut()


def _save(path, pixels):
    from PIL import Image

    Image.fromarray(pixels).save(path)
    return path


def test_astronaut_gives_the_bundled_landmarks_inside_the_face(tmp_path, mesh, astronaut):
    (tmp_path / "photos").mkdir()
    photo = _save(tmp_path / "photos" / "astronaut.png", astronaut)
    out = tmp_path / "marks" / "faces.npz"
    out.parent.mkdir()
    assert main(["landmarks", str(photo), "-o", str(out)]) == 0
    faces = landmark_io.read(out)
    assert faces.ids == ["astronaut#0"] and faces.landmarks.shape == (1, 468, 3)
    # the float32 network's XNNPACK kernels differ by CPU in the last bits: 3.8e-6 between this
    # CI's CPU and the one that made the bundled file, 0.002 pixels of the 512^2 photograph
    np.testing.assert_allclose(
        faces.landmarks[0], bb.sample_faces()["astronaut"], rtol=0, atol=2e-5
    )
    np.testing.assert_array_equal(faces.image_sizes, [[512, 512]])
    assert faces.sources == ["../photos/astronaut.png"]
    assert [p.resolve() for p in landmark_io.image_paths(faces)] == [photo.resolve()]
    x, y = faces.landmarks[0, :, 0] * 512, faces.landmarks[0, :, 1] * 512  # pixels
    assert 150 < x.min() and x.max() < 300 and 50 < y.min() and y.max() < 200  # the face


def test_refine_adds_the_iris_landmarks(mesh, astronaut):
    with ex.FaceMesh(refine=True) as refined:
        faces = refined.landmarks(astronaut)
    assert faces.shape == (1, 478, 3)
    iris = faces[0, 468:, :2] * 512
    assert (190 < iris[:, 0]).all() and (iris[:, 0] < 260).all()  # both eyes, in pixels


def test_several_faces_per_image_counted_from_the_left(tmp_path, mesh, astronaut):
    crop = astronaut[0:256, 96:352]
    pair = _save(tmp_path / "pair.png", np.concatenate([crop, crop], axis=1))
    found = ex.extract([pair], mesh)
    assert found.ids == ["pair#0", "pair#1"] and found.landmarks.shape == (2, 468, 3)
    centre = found.landmarks[:, :, 0].mean(axis=1)
    assert centre[0] < 0.5 < centre[1]
    np.testing.assert_array_equal(found.image_sizes, [[512, 256], [512, 256]])


def test_images_without_a_face_are_recorded_with_the_reason(tmp_path, mesh, astronaut):
    folder = tmp_path / "photos"
    folder.mkdir()
    _save(folder / "astronaut.png", astronaut)
    _save(folder / "blank.png", np.full((128, 128, 3), 127, np.uint8))
    (folder / "broken.jpg").write_text("not an image")
    (folder / "notes.txt").write_text("ignored: not an image suffix")
    out = tmp_path / "faces.json"
    assert main(["landmarks", str(folder), str(tmp_path / "gone.png"), "-o", str(out)]) == 0
    faces = landmark_io.read(out)
    assert faces.ids == ["astronaut#0"]
    assert set(faces.skipped) == {"photos/blank.png", "photos/broken.jpg", "gone.png"}
    assert faces.skipped["photos/blank.png"].startswith("no face found")
    assert faces.skipped["photos/broken.jpg"].startswith("not a readable image")
    assert faces.skipped["gone.png"] == "no such file"
    nothing = tmp_path / "nothing.npz"
    assert main(["landmarks", str(folder / "blank.png"), "-o", str(nothing)]) == 1
    assert not nothing.exists()


def test_image_arrays_are_validated(mesh):
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8 RGB"):
        mesh.landmarks(np.zeros((64, 64), np.uint8))
    with pytest.raises(ValueError, match="max_faces"):
        ex.FaceMesh(max_faces=0)


def test_without_mediapipe_the_error_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "mediapipe", None)
    monkeypatch.setitem(sys.modules, "mediapipe.python", None)
    monkeypatch.setitem(sys.modules, "mediapipe.python.solutions", None)
    with pytest.raises(ex.ExtractionUnavailable, match=r'pip install "bezier-batch\[mediapipe\]"'):
        ex.FaceMesh()
    assert main(["landmarks", str(tmp_path / "a.png"), "-o", str(tmp_path / "f.npz")]) == 2
    err = capsys.readouterr().err
    assert "bezier-batch[mediapipe]" in err and "numpy<2" in err

"""The command line end to end, and its outputs read back by independent readers."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import OpenImageIO as oiio
import pytest
import trimesh
from PIL import Image

import bezier_batch as bb
from bezier_batch.cli import main
from bezier_batch.io import atomic, exr


def cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bezier_batch.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    done = cli("demo", "-o", str(out))
    assert done.returncode == 0, done.stderr
    assert "astronaut: RMSE" in done.stdout and str(out) in done.stdout
    return out


def test_demo_writes_every_output(demo_dir):
    rows = [json.loads(line) for line in (demo_dir / "manifest.jsonl").read_text().splitlines()]
    assert sorted(r["id"] for r in rows) == ["astronaut", "canonical"]
    for row in rows:
        assert row["status"] == "ok" and row["reason"] is None
        assert 0 < row["rmse"] <= row["max_error"]
        for name in row["files"]:
            assert (demo_dir / name).stat().st_size > 0
        assert {f"{row['id']}.exr", f"{row['id']}.glb", f"{row['id']}.png"} <= set(row["files"])
    assert (demo_dir / "contact_sheet.png").exists()  # the demo shows everything
    assert 'id="count-ok">2<' in (demo_dir / "report.html").read_text()
    config = json.loads((demo_dir / "config.json").read_text())
    assert config["fit"] == bb.FitConfig().to_dict()


def test_demo_exr_reads_in_openexr_and_openimageio(demo_dir, real_face):
    channels, attributes = exr.read(demo_dir / "astronaut.exr")
    assert set(channels) == {"Y", "A"} and channels["Y"].dtype == np.float16
    assert attributes["face_id"] == "astronaut"
    assert attributes["config"] == bb.FitConfig().to_dict()
    expected = bb.fit(real_face).evaluate(256, "depth,mask")
    np.testing.assert_allclose(
        channels["Y"], expected["depth"][0], atol=2e-3 * np.abs(expected["depth"]).max()
    )
    np.testing.assert_array_equal(channels["A"], expected["mask"][0])
    image = oiio.ImageInput.open(str(demo_dir / "astronaut.exr"))
    try:
        spec = image.spec()
        assert (spec.width, spec.height) == (256, 256)
        assert list(spec.channelnames) == ["Y", "A"]
        assert spec.getattribute("bezierbatch:face_id") == "astronaut"
        pixels = image.read_image(format="float")
    finally:
        image.close()
    np.testing.assert_array_equal(pixels[..., 0], channels["Y"].astype(np.float32))
    normal, _ = exr.read(demo_dir / "astronaut_normal.exr")
    assert set(normal) == {"R", "G", "B", "A"}


def test_demo_mesh_and_preview(demo_dir):
    scene = trimesh.load(demo_dir / "astronaut.glb")
    kinds = {name: type(g).__name__ for name, g in scene.geometry.items()}
    assert kinds == {
        "surface": "Trimesh",
        "control_net": "Path3D",
        "net_lines": "Path3D",
        "landmarks": "PointCloud",
    }
    assert len(scene.geometry["surface"].faces) > 1000
    assert len(scene.geometry["landmarks"].vertices) == 468
    with Image.open(demo_dir / "astronaut.png") as png:
        assert png.format == "PNG" and png.size == (1500, 500)  # Fig. 2, Fig. 3, depth
        assert np.asarray(png.convert("L")).std() > 10  # not a blank picture


def test_fit_options_reach_the_outputs(tmp_path, real_face):
    np.save(tmp_path / "face.npy", real_face)
    out = tmp_path / "out"
    code = main(
        [
            "fit",
            str(tmp_path / "face.npy"),
            "-o",
            str(out),
            "--patches",
            "3x5",
            "--degree",
            "2x4",
            "--param",
            "canonical",
            "--penalty",
            "bending",
            "--grid",
            "64x48",
            "--channels",
            "all",
            "--dtype",
            "float",
            "--layout",
            "compositing",
            "--compression",
            "piz",
            "--outputs",
            "exr,mesh",
            "--mesh-format",
            "ply",
            "-q",
        ]
    )
    assert code == 0
    channels, attributes = exr.read(out / "face.exr")
    assert set(channels) == {"Z", "A", "P.X", "P.Y", "P.Z", "N.X", "N.Y", "N.Z", "uncertainty.Y"}
    assert channels["Z"].shape == (64, 48) and channels["Z"].dtype == np.float32
    assert attributes["config"]["patches"] == [3, 5] and attributes["config"]["degree"] == [2, 4]
    assert attributes["config"]["penalty"] == "bending"
    assert attributes["map"] == "uv displacement"
    assert len(trimesh.load(out / "face.ply").faces) > 100
    assert not (out / "face.png").exists()


def test_rerun_resumes_and_overwrite_redoes(tmp_path, real_face):
    for k in range(3):
        np.save(tmp_path / f"face{k}.npy", real_face * (1 + 0.1 * k))
    out = tmp_path / "out"
    args = [
        "fit",
        *(str(tmp_path / f"face{k}.npy") for k in range(3)),
        "-o",
        str(out),
        "--outputs",
        "exr",
        "-q",
    ]
    assert main(args) == 0
    first = (out / "face1.exr").stat().st_mtime_ns
    (out / "face2.exr").unlink()
    (out / ".face0.exr.999.partial").write_bytes(b"half-written")
    assert main(args) == 0
    assert (out / "face1.exr").stat().st_mtime_ns == first  # skipped
    assert (out / "face2.exr").exists()  # redone
    assert not list(out.glob("*.partial"))
    latest = [json.loads(line)["id"] for line in (out / "manifest.jsonl").read_text().splitlines()]
    assert sorted(latest) == ["face0", "face1", "face2"]  # compacted: one row per face
    assert main(args + ["--overwrite"]) == 0
    assert (out / "face1.exr").stat().st_mtime_ns != first


def test_interrupted_write_keeps_the_old_file_and_leaves_no_partial(tmp_path):
    target = tmp_path / "map.exr"
    exr.write(target, {"depth": np.ones((4, 4)), "mask": np.ones((4, 4))})
    before = target.read_bytes()
    with pytest.raises(KeyboardInterrupt):
        with atomic.atomic_path(target) as temp:
            temp.write_bytes(b"half")
            raise KeyboardInterrupt
    assert target.read_bytes() == before
    assert list(tmp_path.iterdir()) == [target]


def test_info_lists_versions_and_backends():
    done = cli("info")
    assert done.returncode == 0, done.stderr
    assert "numpy" in done.stdout and "backends:" in done.stdout
    assert "numpy      available" in done.stdout


def test_help_teaches():
    done = cli("fit", "--help")
    assert done.returncode == 0
    for text in ("--patches", "--blend", "examples:", "manifest", "--strict", "canonical"):
        assert text in done.stdout


def test_fit_runs_on_the_fastest_backend_here_by_default(tmp_path, real_face):
    """No --backend: auto (warp-cuda, else warp-cpu, else opencl, else numpy), said in --help
    and in the summary line."""
    assert "auto (default" in cli("fit", "--help").stdout
    np.save(tmp_path / "face.npy", real_face)
    done = cli("fit", str(tmp_path / "face.npy"), "-o", str(tmp_path / "out"), "--outputs", "none")
    assert done.returncode == 0, done.stderr
    assert f"on {bb.get_backend('auto').name}," in done.stdout


def test_images_put_the_photograph_in_the_preview_and_a_contact_sheet_is_written(
    tmp_path, real_face
):
    photos = tmp_path / "photos"
    photos.mkdir()
    gradient = np.linspace(0, 255, 512 * 512 * 3).reshape(512, 512, 3).astype(np.uint8)
    Image.fromarray(gradient).save(photos / "astronaut.png")
    np.save(tmp_path / "astronaut.npy", real_face)
    np.save(tmp_path / "other.npy", real_face * 1.02)
    out = tmp_path / "out"
    args = ["fit", str(tmp_path / "astronaut.npy"), str(tmp_path / "other.npy"), "-o", str(out)]
    assert main([*args, "--images", str(photos), "--outputs", "preview", "-q"]) == 0
    with Image.open(out / "astronaut.png") as with_photo, Image.open(out / "other.png") as plain:
        assert with_photo.size[0] > plain.size[0]  # the extra Fig. 1 panel
    with Image.open(out / "contact_sheet.png") as sheet:
        assert sheet.size[0] > 0 and np.asarray(sheet.convert("L")).std() > 10


def test_smoothness_cv_from_the_cli_is_recorded_per_face(tmp_path, capsys):
    np.save(tmp_path / "faces.npy", bb.synthetic_faces(3, seed=2))
    common = [str(tmp_path / "faces.npy"), "-o", str(tmp_path / "out"), "--outputs", "none"]
    assert main(["fit", *common, "--param", "canonical", "--smoothness", "cv", "-q"]) == 0
    rows = [json.loads(line) for line in (tmp_path / "out" / "manifest.jsonl").open()]
    config = bb.FitConfig(param="canonical", smoothness="cv")
    expected = bb.fit(bb.synthetic_faces(3, seed=2), config).smoothness
    assert [row["smoothness"] for row in rows] == list(expected)
    with pytest.raises(SystemExit):
        main(["fit", *common, "--smoothness", "gcv"])
    assert "--smoothness must be a number, auto or cv, got 'gcv'" in capsys.readouterr().err

"""Every output read back by readers other than the ones that wrote it.

OpenImageIO reads every EXR variant (layout x pixel type x codec x data window); meshio and a
glTF 2.0 container parser written here read the meshes; Pillow the previews. Blender reads the
texture layout, the multilayer layout and the GLB scene when BEZIER_BATCH_BPY_PYTHON names a
Python that has bpy (``python3.11 -m venv ENV && ENV/bin/pip install bpy==5.0.1``).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess

import meshio
import numpy as np
import OpenImageIO as oiio
import pytest
import trimesh
from PIL import Image

import bezier_batch as bb
from bezier_batch.config import ConfigError
from bezier_batch.io import exr, mesh, preview
from bezier_batch.io.outputs import FaceOutput, OutputOptions, write_contact_sheet, write_face

GRID = bb.GridSpec(24, 32)
#: What each layout must call each map's components: written out here, not taken from io.exr.
NAMES = {
    "texture": {"depth": "Y", "mask": "A", "position": "RGB", "normal": "RGB", "uncertainty": "Y"},
    "compositing": {
        "depth": ["Z"],
        "mask": ["A"],
        "position": ["P.X", "P.Y", "P.Z"],
        "normal": ["N.X", "N.Y", "N.Z"],
        "uncertainty": ["uncertainty.Y"],
    },
    "multilayer": {
        "depth": ["depth.Z"],
        "mask": ["mask.A"],
        "position": ["position.X", "position.Y", "position.Z"],
        "normal": ["normal.X", "normal.Y", "normal.Z"],
        "uncertainty": ["uncertainty.Y"],
    },
}
OIIO_CODEC = {"htj2k": "htj2k32"}


@pytest.fixture(scope="module")
def fitted():
    """The astronaut in UV space (its mask leaves a margin, so a data window crops)."""
    return bb.fit(bb.sample_faces()["astronaut"], bb.FitConfig(param="canonical"), ids=["007"])


def face_output(result, options: OutputOptions, photo=None) -> FaceOutput:
    """What the dispatcher hands ``write_face`` for face 0 of ``result``."""
    maps = {
        kind: {name: values[0] for name, values in result.evaluate(grid, channels).items()}
        for kind, (grid, channels) in options.requests().items()
    }
    return FaceOutput(
        id=result.ids[0],
        stem=result.ids[0],
        maps=maps,
        nets=result.nets.nets[0],
        landmarks=result.points[0],
        attributes={
            "face_id": result.ids[0],
            "config": result.config.to_dict(),
            "metrics": result.metrics(0),
            "software": f"bezier-batch {bb.__version__}",
            "map": "uv displacement",
            "units": "prepared landmark units",
        },
        photo=photo,
    )


def oiio_subimages(path) -> list[tuple[oiio.ImageSpec, np.ndarray]]:
    """Every subimage's spec and its (h, w, C) float32 pixels over the data window."""
    out = []
    image = oiio.ImageInput.open(str(path))
    assert image, oiio.geterror()
    try:
        subimage = 0
        while image.seek_subimage(subimage, 0):
            spec = image.spec()
            pixels = image.read_image(subimage, 0, 0, spec.nchannels, oiio.FLOAT)
            out.append((spec, pixels.reshape(spec.height, spec.width, spec.nchannels)))
            subimage += 1
    finally:
        image.close()
    return out


@pytest.mark.parametrize("window", exr.DATA_WINDOWS)
@pytest.mark.parametrize("codec", list(exr.COMPRESSIONS))
@pytest.mark.parametrize("dtype", list(exr.DTYPES))
@pytest.mark.parametrize("layout", exr.LAYOUTS)
def test_every_exr_variant_reads_back_in_openimageio(
    tmp_path, fitted, layout, dtype, codec, window
):
    options = OutputOptions(
        outputs=("exr",),
        grid=GRID,
        channels="all",
        dtype=dtype,
        layout=layout,
        compression=codec,
        data_window=window,
    )
    face = face_output(fitted, options)
    maps = face.maps["exr"]
    files = write_face(tmp_path, face, options)
    expected_files = (
        ["007.exr", "007_position.exr", "007_normal.exr", "007_uncertainty.exr"]
        if layout == "texture"
        else ["007.exr"]
    )
    assert files == expected_files
    inside = np.argwhere(maps["mask"] > 0.5)
    (y0, x0), (y1, x1) = inside.min(0), inside.max(0)
    if window == "full":
        y0, x0, y1, x1 = 0, 0, GRID.height - 1, GRID.width - 1
    else:
        assert (y0, x0, y1, x1) != (0, 0, GRID.height - 1, GRID.width - 1)  # a real crop
    seen: dict[str, np.ndarray] = {}
    for name in files:
        subimages = oiio_subimages(tmp_path / name)
        assert len(subimages) == (len(maps) if layout == "multilayer" else 1)
        for spec, pixels in subimages:
            assert str(spec.format) == dtype
            assert spec.getattribute("compression") == OIIO_CODEC.get(codec, codec)
            assert (spec.full_x, spec.full_y, spec.full_width, spec.full_height) == (
                0,
                0,
                GRID.width,
                GRID.height,
            )
            assert (spec.x, spec.y, spec.width, spec.height) == (x0, y0, x1 - x0 + 1, y1 - y0 + 1)
            assert spec.getattribute("bezierbatch:face_id") == "007"
            assert json.loads(spec.getattribute("bezierbatch:config")) == fitted.config.to_dict()
            metrics = json.loads(spec.getattribute("bezierbatch:metrics"))
            assert metrics["rmse"] == pytest.approx(float(fitted.rmse[0]))
            assert spec.getattribute("bezierbatch:units") == "prepared landmark units"
            assert spec.getattribute("bezierbatch:software").startswith("bezier-batch")
            for i, channel in enumerate(spec.channelnames):
                seen[f"{name}:{channel}"] = pixels[..., i]
    held = {"007.exr": tuple(maps)}  # file -> the maps it holds
    if layout == "texture":
        held = {
            "007.exr": ("depth", "mask"),
            "007_position.exr": ("position", "mask"),
            "007_normal.exr": ("normal", "mask"),
            "007_uncertainty.exr": ("uncertainty", "mask"),
        }
    expected: dict[str, np.ndarray] = {}
    for file, map_names in held.items():
        for map_name in map_names:
            values = maps[map_name]
            planes = [values] if values.ndim == 2 else [values[..., i] for i in range(3)]
            for channel, plane in zip(NAMES[layout][map_name], planes, strict=True):
                expected[f"{file}:{channel}"] = plane.astype(exr.DTYPES[dtype])
    assert set(seen) == set(expected)
    lossy = codec == "pxr24" and dtype == "float"  # pxr24 keeps 15 of float's 23 mantissa bits
    for key, values in expected.items():
        want = values[y0 : y1 + 1, x0 : x1 + 1].astype(np.float32)
        if lossy:
            np.testing.assert_allclose(seen[key], want, rtol=2**-15, atol=0, err_msg=key)
        else:
            np.testing.assert_array_equal(seen[key], want, err_msg=key)


def test_read_places_the_data_window_and_returns_the_metadata(tmp_path, fitted):
    options = OutputOptions(
        outputs=("exr",), grid=GRID, channels="depth,normal", layout="multilayer",
        dtype="float", data_window="mask",
    )  # fmt: skip
    assert options.requests()["exr"][1] == ("depth", "normal", "mask")  # the window needs it
    face = face_output(fitted, options)
    assert write_face(tmp_path, face, options) == ["007.exr"]
    channels, metadata = exr.read(tmp_path / "007.exr")
    assert set(channels) == {"depth.Z", "normal.X", "normal.Y", "normal.Z"}
    window = exr.mask_window(face.maps["exr"]["mask"])
    x0, y0, x1, y1 = window
    assert metadata["exr"] == {
        "compression": exr.DEFAULT_COMPRESSION,
        "display_window": (0, 0, GRID.width - 1, GRID.height - 1),
        "data_window": window,
        "parts": {"depth": ["depth.Z"], "normal": ["normal.X", "normal.Y", "normal.Z"]},
    }
    depth = face.maps["exr"]["depth"].astype(np.float32)
    assert channels["depth.Z"].shape == GRID.shape and channels["depth.Z"].dtype == np.float32
    np.testing.assert_array_equal(
        channels["depth.Z"][y0 : y1 + 1, x0 : x1 + 1], depth[y0 : y1 + 1, x0 : x1 + 1]
    )
    outside = np.ones(GRID.shape, bool)
    outside[y0 : y1 + 1, x0 : x1 + 1] = False
    assert outside.any() and not channels["depth.Z"][outside].any()
    assert metadata["face_id"] == "007"  # a string stays a string
    assert metadata["config"] == fitted.config.to_dict()
    assert metadata["metrics"] == fitted.metrics(0)
    assert metadata["layout"] == "multilayer"
    assert metadata["channels"] == {
        "depth.Z": "depth",
        "normal.X": "normal.x",
        "normal.Y": "normal.y",
        "normal.Z": "normal.z",
    }
    assert "u = (j + 0.5) / W" in metadata["pixel"]


def test_bad_output_options_say_how_to_fix_them(fitted):
    with pytest.raises(ConfigError, match="data window must be one of full, mask"):
        OutputOptions(data_window="bbox")
    with pytest.raises(ConfigError, match="comma list of glb, ply, obj"):
        OutputOptions(mesh_format="glb,stl")
    with pytest.raises(ConfigError, match="layout must be one of texture, compositing"):
        OutputOptions(layout="nuke")
    maps = fitted.evaluate(GRID, "position,normal")
    with pytest.raises(ValueError, match="one vector map per file"):
        exr.exr_channels({k: v[0] for k, v in maps.items()}, "texture", "half")
    with pytest.raises(ValueError, match="not inside"):
        exr.write("never.exr", {"depth": maps["position"][0, ..., 0]}, data_window=(0, 0, 99, 0))


def glb_json(path) -> dict:
    """The JSON chunk of a binary glTF 2.0 file (its 12-byte header and first chunk)."""
    data = path.read_bytes()
    magic, gltf_version, length = struct.unpack_from("<4sII", data, 0)
    assert (magic, gltf_version, length) == (b"glTF", 2, len(data))
    chunk_length, chunk_type = struct.unpack_from("<I4s", data, 12)
    assert chunk_type == b"JSON"
    return json.loads(data[20 : 20 + chunk_length])


def test_meshes_load_in_trimesh_meshio_and_a_gltf_parser(tmp_path, fitted):
    options = OutputOptions(outputs=("mesh",), mesh_grid=bb.GridSpec(40), mesh_format="glb,ply,obj")
    face = face_output(fitted, options)
    assert write_face(tmp_path, face, options) == ["007.glb", "007.ply", "007.obj"]
    maps = face.maps["mesh"]
    surface = mesh.surface_mesh(maps["position"], maps["normal"], maps["mask"])
    vertices, triangles = len(surface.vertices), len(surface.faces)
    assert triangles > 500

    for fmt in ("ply", "obj"):
        loaded = trimesh.load(tmp_path / f"007.{fmt}", process=False)
        assert (len(loaded.vertices), len(loaded.faces)) == (vertices, triangles)
        other = meshio.read(tmp_path / f"007.{fmt}")
        assert len(other.points) == vertices
        assert [(c.type, len(c.data)) for c in other.cells] == [("triangle", triangles)]
        np.testing.assert_allclose(other.points, surface.vertices, atol=1e-6)
    ply = meshio.read(tmp_path / "007.ply").point_data
    normals = np.column_stack([ply["nx"], ply["ny"], ply["nz"]])
    np.testing.assert_allclose(normals, surface.vertex_normals, atol=1e-6)
    np.testing.assert_allclose(np.column_stack([ply["s"], ply["t"]]), surface.visual.uv)
    obj_data = meshio.read(tmp_path / "007.obj").point_data
    assert obj_data["obj:vt"].shape == (vertices, 2) and obj_data["obj:vn"].shape == (vertices, 3)
    assert "mtllib" not in (tmp_path / "007.obj").read_text()

    scene = trimesh.load(tmp_path / "007.glb")
    assert len(scene.geometry["surface"].faces) == triangles
    assert len(scene.geometry["landmarks"].vertices) == len(face.landmarks)

    gltf = glb_json(tmp_path / "007.glb")
    meshes = {gltf["meshes"][n["mesh"]]["name"]: gltf["meshes"][n["mesh"]] for n in gltf["nodes"]}
    assert set(meshes) == {"surface", "control_net", "net_lines", "landmarks"}
    accessors = gltf["accessors"]

    def primitive(name):
        (prim,) = meshes[name]["primitives"]
        return prim, accessors[prim["attributes"]["POSITION"]]["count"]

    prim, count = primitive("surface")
    assert prim["mode"] == 4 and count == vertices
    assert accessors[prim["indices"]]["count"] == 3 * triangles
    assert {"NORMAL", "TEXCOORD_0"} <= set(prim["attributes"])
    nets = face.nets
    k, rows, cols = nets.shape[:3]
    prim, count = primitive("control_net")
    assert prim["mode"] == 1 and count == 2 * k * ((rows - 1) * cols + rows * (cols - 1))
    prim, count = primitive("net_lines")
    assert prim["mode"] == 1 and count > 0 and count % 2 == 0 and "COLOR_0" in prim["attributes"]
    prim, count = primitive("landmarks")
    assert prim["mode"] == 0 and count == len(face.landmarks)


def png_size(path) -> tuple[int, int]:
    with Image.open(path) as png:
        assert png.format == "PNG"
        assert np.asarray(png.convert("L")).std() > 10  # not a blank picture
        return png.size


def test_previews_are_pngs_of_the_expected_size(tmp_path, fitted):
    options = OutputOptions(outputs=("preview",))
    raw = bb.sample_faces()["astronaut"]
    rows, cols = np.mgrid[0:300, 0:400]
    photo_path = tmp_path / "photo.png"
    gradient = np.stack([cols * 255 // 400, rows * 255 // 300, np.full_like(rows, 90)], -1)
    Image.fromarray(gradient.astype(np.uint8)).save(photo_path)
    face = face_output(fitted, options, photo=preview.Photo(photo_path, raw))
    assert write_face(tmp_path, face, options) == ["007.png"]
    size = preview.PANEL_PIXELS
    assert png_size(tmp_path / "007.png") == (4 * size, size)  # Fig. 1, 2, 3 and the depth

    maps = face.maps["preview"]
    (tmp_path / "fig2.png").write_bytes(preview.render(["landmarks"], maps, face.landmarks))
    assert png_size(tmp_path / "fig2.png") == (size, size)
    with pytest.raises(ValueError, match="photo=Photo"):
        preview.render(["photo"], maps, face.landmarks)
    with pytest.raises(ValueError, match="L >= 468"):
        preview.render(["photo"], maps, face.landmarks, photo=preview.Photo(gradient, raw[:10]))
    with pytest.raises(ValueError, match="unknown panels"):
        preview.render(["fig4"], maps, face.landmarks)

    mesh_options = OutputOptions(outputs=("mesh",), mesh_grid=bb.GridSpec(24))
    write_face(tmp_path, face_output(fitted, mesh_options), mesh_options)
    (tmp_path / "mesh.png").write_bytes(preview.render_mesh(tmp_path / "007.glb"))
    assert png_size(tmp_path / "mesh.png") == (size, size)

    rows = [
        {"id": "a", "status": "ok", "files": ["007.exr", "007.png"]},
        {"id": "b", "status": "failed", "files": ["fig2.png"]},
        {"id": "c", "status": "ok", "files": ["mesh.png"]},
        {"id": "d", "status": "ok", "files": ["gone.png"]},
    ]
    assert write_contact_sheet(tmp_path, rows) == "contact_sheet.png"
    with Image.open(tmp_path / "contact_sheet.png") as sheet:
        width, height = sheet.size
    assert width == 2 * 480 and height > 480  # two previews side by side, labels below
    assert write_contact_sheet(tmp_path, rows, limit=1) == "contact_sheet.png"
    with Image.open(tmp_path / "contact_sheet.png") as sheet:
        assert sheet.size[0] == 480
    assert write_contact_sheet(tmp_path, rows[1:2]) is None


BLENDER_SCRIPT = """
import json, sys
import bpy
import numpy as np

request = json.loads(sys.argv[-1])
out = {}
image = bpy.data.images.load(request["texture"])
image.colorspace_settings.is_data = True
image.alpha_mode = "CHANNEL_PACKED"
pixels = np.array(image.pixels[:], np.float32).reshape(image.size[1], image.size[0], -1)
np.save(request["pixels"], pixels[::-1])  # Blender's rows run bottom-up
out["texture"] = {"type": image.type, "size": list(image.size), "float": image.is_float}
layered = bpy.data.images.load(request["multilayer"])
node = bpy.data.node_groups.new("probe", "CompositorNodeTree").nodes.new("CompositorNodeImage")
node.image = layered
passes = {o.name: o.type for o in node.outputs if o.enabled}
out["multilayer"] = {"type": layered.type, "passes": passes}
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=request["glb"])
out["glb"] = {
    o.name: [len(o.data.vertices), len(o.data.edges), len(o.data.polygons)]
    for o in bpy.context.scene.objects
    if o.type == "MESH"
}
print("RESULT " + json.dumps(out))
"""


def test_blender_reads_the_texture_and_multilayer_maps_and_the_glb(tmp_path, fitted):
    python = os.environ.get("BEZIER_BATCH_BPY_PYTHON")
    if not python:
        pytest.skip(
            "Blender not tested: set BEZIER_BATCH_BPY_PYTHON to a Python with bpy "
            "(python3.11 -m venv ENV && ENV/bin/pip install bpy==5.0.1)"
        )
    texture = OutputOptions(outputs=("exr", "mesh"), grid=GRID, mesh_grid=bb.GridSpec(24))
    face = face_output(fitted, texture)
    write_face(tmp_path, face, texture)
    layered = OutputOptions(outputs=("exr",), grid=GRID, channels="all", layout="multilayer")
    (tmp_path / "layered").mkdir()
    write_face(tmp_path / "layered", face_output(fitted, layered), layered)
    request = {
        "texture": str(tmp_path / "007.exr"),
        "pixels": str(tmp_path / "blender.npy"),
        "multilayer": str(tmp_path / "layered" / "007.exr"),
        "glb": str(tmp_path / "007.glb"),
    }
    script = tmp_path / "probe.py"
    script.write_text(BLENDER_SCRIPT)
    done = subprocess.run(
        [python, str(script), json.dumps(request)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    (line,) = [x for x in done.stdout.splitlines() if x.startswith("RESULT ")]
    result = json.loads(line.removeprefix("RESULT "))

    assert result["texture"] == {"type": "IMAGE", "size": [GRID.width, GRID.height], "float": True}
    pixels = np.load(tmp_path / "blender.npy")
    depth = face.maps["exr"]["depth"].astype(np.float16).astype(np.float32)
    for channel in range(3):  # Y loads as grey: R = G = B = the map
        np.testing.assert_array_equal(pixels[..., channel], depth)
    np.testing.assert_array_equal(pixels[..., 3], face.maps["exr"]["mask"])

    assert result["multilayer"] == {
        "type": "MULTILAYER",
        "passes": {
            **{"depth": "VALUE", "position": "VECTOR", "normal": "VECTOR", "mask": "VALUE"},
            "uncertainty": "VALUE",  # "all" holds the uncertainty channel too
        },
    }
    scene = trimesh.load(tmp_path / "007.glb")
    surface = scene.geometry["surface"]
    assert set(result["glb"]) == {"surface", "control_net", "net_lines", "landmarks"}
    assert result["glb"]["surface"][0] == len(surface.vertices)
    assert result["glb"]["surface"][2] == len(surface.faces)
    assert result["glb"]["landmarks"][0] == len(face.landmarks)
    assert result["glb"]["net_lines"][1] > 0 and result["glb"]["net_lines"][2] == 0

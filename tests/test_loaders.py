"""Scene loaders on real files: the sample scenes, an OBJ folder with a manifest, PLY/OBJ files, bad input."""

from __future__ import annotations

import argparse
import json
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from vlmpose_core.scene import assets
from vlmpose_core.errors import SceneError, VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.geometry.pose import rotation_about_axis
from vlmpose_core.scene.model import Scene, SceneObject
from vlmpose_core.cli.scene_args import add_scene_arguments, scene_from_args
from vlmpose_core.scene.io import load_scene, sample_scene_path, save_scene_glb
from vlmpose_core.scene.visuals import texture_of

KITCHEN = ["table", "teapot", "bowl", "bottle", "box", "plate", "mug", "teacup", "marker", "spoon", "knife"]


# ----------------------------------------------------------------------------- sample scenes


def test_kitchen_has_its_named_objects_on_the_table(kitchen_scene):
    scene = kitchen_scene
    assert scene.names == KITCHEN
    assert scene.warnings == []
    assert scene.frame.to_json() == {"up": "+y", "front": "+z"}
    assert scene["table"].scenery and "table" not in scene.movable_names
    table_top = scene["table"].world_aabb()[1][1]
    for name in scene.movable_names:
        box = scene[name].world_aabb()
        assert box[0][1] == pytest.approx(table_top, abs=1e-6), f"{name} does not rest on the table"
        assert np.all(box[0][[0, 2]] > [-0.6, -0.4]) and np.all(box[1][[0, 2]] < [0.6, 0.4]), name
    mug = scene["mug"].world_aabb()
    assert mug[1][1] - mug[0][1] == pytest.approx(0.095, abs=1e-3)  # a 9.5 cm mug


def test_kitchen_objects_do_not_overlap(kitchen_scene):
    boxes = {n: kitchen_scene[n].world_aabb() for n in kitchen_scene.movable_names}
    names = list(boxes)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            lo = np.maximum(boxes[a][0], boxes[b][0])
            hi = np.minimum(boxes[a][1], boxes[b][1])
            assert np.any(hi[[0, 2]] <= lo[[0, 2]]), f"{a} and {b} overlap on the table"


def test_kitchen_semantic_axes_and_relations(kitchen_scene):
    scene = kitchen_scene
    assert scene["mug"].world_axis("handle") == pytest.approx([1, 0, 0])
    assert scene["teapot"].world_axis("spout") == pytest.approx([1, 0, 0])
    assert scene["teapot"].world_axis("handle") == pytest.approx([-1, 0, 0])
    assert scene["bottle"].world_axis("cap") == pytest.approx([0, 1, 0])
    assert scene["marker"].world_axis("cap") == pytest.approx([-1, 0, 0], abs=1e-9)  # lying, cap to the left
    centre = {n: scene[n].world_aabb().mean(axis=0) for n in scene.movable_names}
    right, front = scene.frame.right_vec, scene.frame.front_vec
    assert (centre["teapot"] - centre["mug"]) @ right < 0  # teapot left of the mug
    assert (centre["teapot"] - centre["mug"]) @ front < 0  # and behind it
    assert (centre["plate"] - centre["mug"]) @ right > 0
    # geometry is kept in the object frame; the node transform carries the placement
    assert scene["mug"].mesh.bounds[0][1] == pytest.approx(0.0, abs=1e-9)
    assert scene["mug"].pose[1, 3] == pytest.approx(table_top_of(scene))


def table_top_of(scene) -> float:
    return float(scene["table"].world_aabb()[1][1])


def test_position_and_rotation_scenes(sample_scene_paths):
    pos = load_scene(sample_scene_paths["tabletop_position"])
    assert pos.names == ["table", "box", "bowl", "ball", "mug", "cube", "can"]
    box, bowl, ball = (pos[n].world_aabb().mean(axis=0) for n in ("box", "bowl", "ball"))
    assert box[0] < 0 < bowl[0] and ball[2] > 0.15  # box left, bowl right, ball at the front
    rot = load_scene(sample_scene_paths["tabletop_rotation"])
    assert rot.names == ["table", "mug", "bottle", "teapot", "teacup", "marker"]
    assert abs(rot["mug"].world_axis("up")[1]) < 1e-9  # lying on its side
    assert rot["bottle"].world_axis("up") == pytest.approx([0, -1, 0])  # upside down
    assert rot["teapot"].world_axis("spout") == pytest.approx([0, 0, -1], abs=1e-9)  # spout toward the back
    assert rot["teacup"].world_axis("handle") == pytest.approx([0, 0, 1], abs=1e-9)  # handle toward the front
    for name in rot.movable_names:
        assert rot[name].world_aabb()[0][1] == pytest.approx(table_top_of(rot), abs=1e-6), name


def test_sample_scene_path_names_the_bundled_scenes():
    assert sample_scene_path("kitchen").name == "kitchen.glb"
    with pytest.raises(SceneError, match="no such sample scene; bundled scenes: kitchen"):
        sample_scene_path("garage")


def test_save_and_reload_keeps_names_poses_and_axes(kitchen_scene, tmp_path):
    moved = np.eye(4)
    moved[:3, :3] = rotation_about_axis("y", 90.0)
    moved[:3, 3] = [0.1, 0.75, -0.05]
    out = save_scene_glb(kitchen_scene, tmp_path / "final.glb", poses={"mug": moved})
    again = load_scene(out)
    assert again.names == kitchen_scene.names
    assert again["mug"].pose == pytest.approx(moved, abs=1e-9)
    assert again["teapot"].pose == pytest.approx(kitchen_scene["teapot"].pose, abs=1e-9)
    assert again["mug"].world_axis("handle") == pytest.approx([0, 0, -1], abs=1e-9)
    assert again["table"].scenery and not again["mug"].scenery
    assert again["mug"].world_aabb() == pytest.approx(kitchen_scene["mug"].world_aabb(moved), abs=1e-6)


def test_non_default_frame_and_point_clouds_round_trip(tmp_path):
    points = np.random.default_rng(0).uniform(-0.05, 0.05, (500, 3)).astype(np.float32)
    cloud = Scene(
        objects=[
            SceneObject("cloud", "points", np.eye(4), points=points, point_colors=np.full((500, 3), 200, np.uint8))
        ],
        frame=WorldFrame.z_up(),
    )
    again = load_scene(save_scene_glb(cloud, tmp_path / "cloud.glb"))
    assert again.frame == WorldFrame.z_up()
    assert again["cloud"].kind == "points" and again["cloud"].points.shape == (500, 3)
    assert load_scene(tmp_path / "cloud.glb", up="+y").frame == WorldFrame.y_up()  # flags win


# ----------------------------------------------------------------------------- OBJ folders and files

QUAD_OBJ = """mtllib {mtl}
v {x0} 0 0
v {x1} 0 0
v {x1} 0.1 0
v {x0} 0.1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
usemtl skin
f 1/1 2/2 3/3
f 1/1 3/3 4/4
"""


def _write_obj(folder: Path, stem: str, x0: float, texture: str | None, kd=(0.8, 0.5, 0.2)) -> None:
    (folder / f"{stem}.obj").write_text(QUAD_OBJ.format(mtl=f"{stem}.mtl", x0=x0, x1=x0 + 0.1))
    mtl = f"newmtl skin\nKd {kd[0]} {kd[1]} {kd[2]}\n" + (f"map_Kd {texture}\n" if texture else "")
    (folder / f"{stem}.mtl").write_text(mtl)


@pytest.fixture
def obj_folder(tmp_path) -> Path:
    """Authors' layout: a folder of .obj + .mtl + a PNG texture and a manifest.json naming them."""
    folder = tmp_path / "scene"
    folder.mkdir()
    checker = np.array([[[255, 0, 0], [0, 0, 255]], [[0, 255, 0], [255, 255, 0]]], np.uint8)
    Image.fromarray(checker).resize((16, 16), Image.NEAREST).save(folder / "crate_tex.png")
    _write_obj(folder, "obj_a", 0.3, "crate_tex.png")
    _write_obj(folder, "obj_b", -0.3, None, kd=(0.1, 0.6, 0.2))
    manifest = {
        "assets": [
            {"name": "sponge", "obj": "obj_b.obj", "mtl": "obj_b.mtl", "textures": []},
            {"name": "crate", "obj": "obj_a.obj", "mtl": "obj_a.mtl", "textures": ["crate_tex.png"]},
        ]
    }
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def test_obj_folder_with_manifest_uses_its_names_order_and_textures(obj_folder):
    scene = load_scene(obj_folder)
    assert scene.names == ["sponge", "crate"]
    assert scene.warnings == []
    crate = scene["crate"]
    assert crate.world_aabb() == pytest.approx(np.array([[0.3, 0, 0], [0.4, 0.1, 0]]))
    assert crate.pose[:3, 3] == pytest.approx([0.35, 0.0, 0.0])  # object frame at the bottom centre
    uv, image = texture_of(crate.mesh)
    assert uv.shape == (len(crate.mesh.vertices), 2) and image.size == (16, 16)
    sponge = scene["sponge"]
    assert texture_of(sponge.mesh) is None
    assert np.asarray(sponge.mesh.visual.vertex_colors)[0, :3] == pytest.approx([26, 153, 51], abs=2)


def test_obj_folder_without_manifest_is_named_by_file_stems(obj_folder):
    (obj_folder / "manifest.json").unlink()
    assert load_scene(obj_folder).names == ["obj_a", "obj_b"]


def test_missing_texture_warns_and_falls_back_to_flat_colour(obj_folder):
    (obj_folder / "crate_tex.png").unlink()
    scene = load_scene(obj_folder)
    assert any("crate_tex.png" in w and "not found" in w for w in scene.warnings), scene.warnings
    crate = scene["crate"]
    assert texture_of(crate.mesh) is None
    assert np.asarray(crate.mesh.visual.vertex_colors)[0, :3] == pytest.approx([204, 128, 51], abs=2)


def test_missing_gltf_texture_warns(tmp_path, obj_folder):
    mesh = trimesh.load(obj_folder / "obj_a.obj", process=False)
    out = trimesh.Scene()
    out.add_geometry(mesh, node_name="crate", geom_name="crate")
    files = out.export(file_type="gltf")
    header = json.loads(files["model.gltf"])
    header["images"] = [{"uri": "lost.png"}]  # an external texture that is not there
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "model.gltf").write_text(json.dumps(header))
    scene = load_scene(tmp_path / "model.gltf")
    assert scene.names == ["crate"]
    assert any("lost.png" in w for w in scene.warnings)
    assert scene["crate"].mesh.visual.kind == "vertex"


def test_single_file_split_into_components(tmp_path):
    a = trimesh.creation.box((0.05, 0.05, 0.05))
    b = trimesh.creation.box((0.05, 0.05, 0.05))
    b.apply_translation([0.2, 0, 0])
    path = tmp_path / "blocks.ply"
    trimesh.util.concatenate([a, b]).export(path)
    whole = load_scene(path)
    assert whole.names == ["blocks"]
    parts = load_scene(path, split=True)
    assert parts.names == ["blocks_1", "blocks_2"]
    assert parts["blocks_2"].world_aabb().mean(axis=0) == pytest.approx([0.2, 0, 0])
    assert parts["blocks_1"].pose[:3, 3] == pytest.approx([0, -0.025, 0])  # bottom centre, +y up
    assert load_scene(path, up="+z", split=True)["blocks_1"].pose[:3, 3] == pytest.approx([0, 0, -0.025])
    seams = trimesh.util.concatenate([a, b])
    seams.unmerge_vertices()  # every triangle has its own vertices, like an OBJ with uv seams
    obj_path = tmp_path / "seams.obj"
    obj_path.write_text(trimesh.exchange.obj.export_obj(seams, include_texture=False))
    assert load_scene(obj_path, split=True).names == ["seams_1", "seams_2"]


def test_ply_point_cloud_is_a_points_object(tmp_path):
    pts = np.random.default_rng(1).uniform(0, 0.1, (300, 3))
    cols = np.tile([[10, 200, 30, 255]], (300, 1)).astype(np.uint8)
    path = tmp_path / "cloud.ply"
    trimesh.PointCloud(pts, colors=cols).export(path)
    scene = load_scene(path)
    obj = scene["cloud"]
    assert obj.kind == "points" and obj.points.shape == (300, 3)
    assert obj.point_colors[0].tolist() == [10, 200, 30]
    assert obj.world_aabb() == pytest.approx(np.stack([pts.min(0), pts.max(0)]), abs=1e-6)


# ----------------------------------------------------------------------------- bad input


def _assert_one_line(exc: pytest.ExceptionInfo, path: Path, *words: str) -> None:
    text = str(exc.value)
    assert "\n" not in text and str(path) in text, text
    for word in words:
        assert word in text, text


def _assert_load_error(path: Path, *words: str) -> None:
    """Loading ``path`` fails with one line naming the file and every word in ``words``."""
    with pytest.raises(SceneError) as exc:
        load_scene(path)
    _assert_one_line(exc, path, *words)


def test_missing_file(tmp_path):
    path = tmp_path / "nothere.glb"
    _assert_load_error(path, "no such file")


def test_truncated_and_corrupt_glb(kitchen_path, tmp_path):
    data = kitchen_path.read_bytes()
    cut = tmp_path / "cut.glb"
    cut.write_bytes(data[: len(data) // 3])
    _assert_load_error(cut, "truncated", f"of {len(data)} bytes")
    junk = tmp_path / "junk.glb"
    junk.write_bytes(b"this is not a glb file at all, just text" * 4)
    _assert_load_error(junk, "not a binary glTF")
    bad_json = tmp_path / "bad.gltf"
    bad_json.write_text('{"asset": {"version": "2.0"}, "nodes": [')
    _assert_load_error(bad_json, "corrupt glTF JSON")


def test_glb_with_random_bytes_in_its_binary_chunk(kitchen_path, tmp_path):
    data = bytearray(kitchen_path.read_bytes())
    bin_start = 20 + struct.unpack("<I", data[12:16])[0] + 8  # header, JSON chunk, BIN chunk header
    data[bin_start:] = np.random.default_rng(0).integers(0, 256, len(data) - bin_start, dtype=np.uint8).tobytes()
    junk = tmp_path / "binjunk.glb"
    junk.write_bytes(bytes(data))
    _assert_load_error(junk, "corrupt", "re-export")


def test_corrupt_ply_and_empty_obj(tmp_path):
    ply = tmp_path / "broken.ply"
    ply.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\nend_header\n" + b"\0" * 8
    )
    _assert_load_error(ply, "cannot read PLY")
    empty = tmp_path / "empty.obj"
    empty.write_text("")
    _assert_load_error(empty, "empty")


def test_no_geometry(tmp_path):
    path = tmp_path / "nodes_only.gltf"
    path.write_text(
        json.dumps({"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"name": "lonely"}]})
    )
    _assert_load_error(path, "no geometry")
    comments = tmp_path / "comments.obj"
    comments.write_text("# nothing here\n")
    _assert_load_error(comments, "no geometry")
    folder = tmp_path / "empty_dir"
    folder.mkdir()
    _assert_load_error(folder, "no .obj files")


def test_nan_vertices(tmp_path):
    path = tmp_path / "nan.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    _assert_load_error(path, "'nan'", "NaN or infinite")
    scene = assets.tabletop_scene([assets.Placement("cube", 0, 0)], table=False)
    scene["cube"].mesh.vertices[0] = [np.inf, 0, 0]
    glb = save_scene_glb(scene, tmp_path / "inf.glb")
    _assert_load_error(glb, "'cube'", "NaN or infinite")
    files = trimesh.Scene(trimesh.creation.box((0.1, 0.1, 0.1))).export(file_type="gltf")
    header = json.loads(files["model.gltf"])
    header["nodes"][0]["matrix"] = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, float("nan"), 0, 0, 1]
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "model.gltf").write_text(json.dumps(header))
    with pytest.raises(SceneError) as exc:
        load_scene(tmp_path / "model.gltf")
    _assert_one_line(exc, tmp_path / "model.gltf", "NaN or infinite node transform")


def test_duplicate_names_get_a_suffix_and_a_warning(tmp_path):
    scene = assets.tabletop_scene([assets.Placement("mug", -0.2, 0), assets.Placement("cube", 0.2, 0, name="mux")])
    path = save_scene_glb(scene, tmp_path / "dupes.glb")
    data = path.read_bytes().replace(b'"name":"mux"', b'"name":"mug"')  # same length: the container stays valid
    path.write_bytes(data)
    loaded = load_scene(path)
    assert loaded.names == ["table", "mug", "mug_2"]
    assert loaded["mug_2"].world_aabb().mean(axis=0)[0] == pytest.approx(0.2)
    assert any("two objects are named 'mug'" in w and "mug_2" in w and str(path) in w for w in loaded.warnings)


def test_absurd_scale_warns_with_the_box_size(tmp_path, obj_folder):
    scene = load_scene(obj_folder)
    for obj in scene.objects:
        obj.mesh.apply_scale(1000.0)
        obj.pose[:3, 3] *= 1000.0
    path = save_scene_glb(scene, tmp_path / "millimetres.glb")
    loaded = load_scene(path)
    warning = next(w for w in loaded.warnings if "bounding box" in w)
    assert str(path) in warning and "700 x 100 x 0 m" in warning and "millimetres" in warning


def test_unsupported_format(tmp_path):
    path = tmp_path / "scene.fbx"
    path.write_bytes(b"\0" * 10)
    _assert_load_error(path, "unsupported scene format '.fbx'")


# ----------------------------------------------------------------------------- command line


def _parse(argv, **options):
    parser = argparse.ArgumentParser()
    add_scene_arguments(parser, **options)
    return parser.parse_args(argv)


def test_scene_arguments(kitchen_path, tmp_path):
    scene = scene_from_args(_parse(["--scene", str(kitchen_path)]))
    assert scene.names == KITCHEN
    parts = scene_from_args(_parse(["--scene", str(kitchen_path), "--split"], required=True))
    assert "table" in parts.names and "mug" not in parts.names  # the mug's body and handle are separate parts
    mug_parts = [n for n in parts.names if n.startswith("mug_")]
    assert len(mug_parts) == 2
    assert parts.aabb(mug_parts) == pytest.approx(scene["mug"].world_aabb(), abs=1e-6)
    zup = scene_from_args(_parse(["--scene", str(kitchen_path), "--up", "+z"]))
    assert zup.frame.to_json() == {"up": "+z", "front": "+x"}
    with pytest.raises(VlmposeError, match="no scene given; pass `scene`"):
        scene_from_args(_parse([]))
    with pytest.raises(VlmposeError, match="not both"):
        scene_from_args(_parse(["--scene", str(kitchen_path), "--rgbd", str(tmp_path)]))
    with pytest.raises(SceneError, match="no such RGB-D folder"):
        scene_from_args(_parse(["--rgbd", str(tmp_path / "nope")]))
    with pytest.raises(VlmposeError, match="axis 'sideways'"):
        scene_from_args(_parse(["--scene", str(kitchen_path), "--up", "sideways"]))


def test_glb_header_is_valid(kitchen_path):
    data = kitchen_path.read_bytes()
    assert data[:4] == b"glTF" and struct.unpack("<I", data[8:12])[0] == len(data)
    n = struct.unpack("<I", data[12:16])[0]
    header = json.loads(data[20 : 20 + n])
    mug = next(node for node in header["nodes"] if node["name"] == "mug")
    assert mug["extras"]["semantic_axes"]["handle"] == [1.0, 0.0, 0.0] and mug["extras"]["scenery"] is False
    table = next(node for node in header["nodes"] if node["name"] == "table")
    assert table["extras"]["scenery"] is True


def test_textures_survive_a_glb_round_trip(obj_folder, tmp_path):
    scene = load_scene(obj_folder)
    again = load_scene(save_scene_glb(scene, tmp_path / "textured.glb"))
    uv, image = texture_of(again["crate"].mesh)  # glTF gives a PBR material (baseColorTexture)
    assert image.size == (16, 16) and uv.shape[1] == 2
    assert np.asarray(image.convert("RGB"))[0, 0].tolist() == [255, 0, 0]
    assert again["crate"].world_aabb() == pytest.approx(scene["crate"].world_aabb(), abs=1e-6)


def test_nested_scaled_nodes_give_rigid_poses(tmp_path):
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    out = trimesh.Scene()
    parent = np.eye(4)
    parent[:3, :3] = 2.0 * rotation_about_axis("y", 90.0)  # scaled and turned group
    parent[:3, 3] = [1.0, 0.0, 0.0]
    out.graph.update(frame_to="group", frame_from=out.graph.base_frame, matrix=parent)
    child = np.eye(4)
    child[:3, 3] = [0.1, 0.0, 0.0]
    out.add_geometry(box, node_name="crate", geom_name="crate_mesh", parent_node_name="group", transform=child)
    path = tmp_path / "nested.glb"
    path.write_bytes(out.export(file_type="glb"))
    crate = load_scene(path)["crate"]
    R = crate.pose[:3, :3]
    assert R @ R.T == pytest.approx(np.eye(3), abs=1e-9)  # rigid: the scale went into the geometry
    assert crate.world_aabb() == pytest.approx(np.array([[0.9, -0.1, -0.3], [1.1, 0.1, -0.1]]), abs=1e-6)


def test_a_mesh_with_several_primitives_is_one_object(tmp_path):
    red = trimesh.creation.box((0.1, 0.1, 0.1))
    red.visual.vertex_colors = [200, 0, 0, 255]
    blue = trimesh.creation.box((0.1, 0.1, 0.1))
    blue.apply_translation([0.0, 0.1, 0.0])
    blue.visual.vertex_colors = [0, 0, 200, 255]
    out = trimesh.Scene()
    pose = np.eye(4)
    pose[:3, 3] = [0.3, 0.75, 0.0]
    out.add_geometry(red, node_name="lamp", geom_name="lamp_base", transform=pose)
    out.add_geometry(blue, node_name="shade", geom_name="lamp_shade", transform=pose)
    files = out.export(file_type="gltf")
    header = json.loads(files["model.gltf"])
    lamp = next(n for n in header["nodes"] if n["name"] == "lamp")
    shade = next(n for n in header["nodes"] if n["name"] == "shade")
    header["meshes"][lamp["mesh"]]["primitives"] += header["meshes"][shade["mesh"]]["primitives"]
    header["nodes"] = [lamp]
    header["scenes"][0]["nodes"] = [0]
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "model.gltf").write_text(json.dumps(header))
    scene = load_scene(tmp_path / "model.gltf")
    assert scene.names == ["lamp"]
    lamp_obj = scene["lamp"]
    assert lamp_obj.pose[:3, 3] == pytest.approx([0.3, 0.75, 0.0])
    assert lamp_obj.world_aabb() == pytest.approx(np.array([[0.25, 0.7, -0.05], [0.35, 0.9, 0.05]]), abs=1e-6)
    colours = {tuple(c[:3]) for c in np.asarray(lamp_obj.mesh.visual.vertex_colors)}
    assert {(200, 0, 0), (0, 0, 200)} <= colours


def test_open6dor_task_folder_goes_to_the_rgbd_loader(tmp_path):
    task = tmp_path / "task"
    task.mkdir()
    (task / "task_config_new5.json").write_text("{}")  # a task folder without its images
    with pytest.raises(VlmposeError) as exc:
        load_scene(task)
    text = str(exc.value)
    assert "\n" not in text and "task" in text and "no .obj files" not in text


def test_zero_size_object_is_refused_at_load_naming_it(tmp_path):
    folder = tmp_path / "crumbs"
    folder.mkdir()
    assets.build("mug").mesh.export(folder / "mug.obj")
    (folder / "crumb.obj").write_text("v 0.1 0.2 0.3\nv 0.1 0.2 0.3\nv 0.1 0.2 0.3\nf 1 2 3\n")
    _assert_load_error(folder, "object 'crumb' has no size", "one point")


@pytest.mark.parametrize("factor, word", [(1e-12, "too small"), (1e5, "too large")])
def test_scene_at_an_unusable_scale_is_refused_at_load(kitchen_scene, tmp_path, factor, word):
    for obj in kitchen_scene.objects:
        obj.mesh.apply_scale(factor)
        obj.pose[:3, 3] *= factor
    path = save_scene_glb(kitchen_scene, tmp_path / f"scaled_{factor:g}.glb")
    _assert_load_error(path, word, "re-export it in metres")


def test_small_but_usable_scene_still_loads_with_a_warning(kitchen_scene, tmp_path):
    for obj in kitchen_scene.objects:
        obj.mesh.apply_scale(1e-3)
        obj.pose[:3, 3] *= 1e-3
    scene = load_scene(save_scene_glb(kitchen_scene, tmp_path / "mm.glb"))
    assert scene.names == KITCHEN and any("smaller than 1 cm" in w for w in scene.warnings)


# ----------------------------------------------------------------------------- <scene>/mesh/*.obj


def _textured(asset_mesh: trimesh.Trimesh, shade: int) -> trimesh.Trimesh:
    """The mesh with planar uv and a small texture image (what textured demo meshes carry)."""
    v = np.asarray(asset_mesh.vertices)
    uv = (v[:, [0, 2]] - v[:, [0, 2]].min(0)) / np.ptp(v[:, [0, 2]], axis=0).clip(1e-9)
    image = Image.fromarray(np.full((8, 8, 3), shade, np.uint8))
    return trimesh.Trimesh(v, asset_mesh.faces, visual=trimesh.visual.TextureVisuals(uv=uv, image=image), process=False)


def _demo_layout(root: Path, sub: str = "mesh", manifest: str | None = "inner") -> Path:
    """A scene laid out like the paper authors' demo data, written with trimesh's OBJ export:
    ``<root>/<sub>/*.obj`` (+ .mtl + .png), one board OBJ with two textured materials, and a
    manifest.json inside ``<sub>/`` ("inner"), in ``<root>`` with bare file names ("outer"), or none."""
    folder = root / sub
    folder.mkdir(parents=True)
    top = _textured(assets.build("box", size=(0.4, 0.02, 0.4)).mesh, 200)
    rim = _textured(assets.build("box", size=(0.44, 0.01, 0.44)).mesh, 60)
    trimesh.Scene([top, rim]).export(folder / "board.obj")  # one OBJ, two usemtl materials
    for name, x in (("mug", -0.1), ("bowl", 0.1)):
        mesh = assets.build(name).mesh.copy()
        mesh.apply_translation([x, 0.02, 0.0])
        mesh.export(folder / f"{name}.obj")
    if manifest:
        entries = {"assets": [{"name": n, "kind": "piece", "obj": f"{n}.obj"} for n in ("board", "mug", "bowl")]}
        (folder if manifest == "inner" else root).joinpath("manifest.json").write_text(json.dumps(entries))
    return root


@pytest.mark.parametrize("sub, manifest", [("mesh", "inner"), ("mesh", None), ("meshes", None), ("mesh", "outer")])
def test_scene_folder_with_a_mesh_subfolder_loads(tmp_path, sub, manifest):
    root = _demo_layout(tmp_path / "demo", sub, manifest)
    scene = load_scene(root)
    expected = ["board", "mug", "bowl"] if manifest else ["board", "bowl", "mug"]
    assert scene.names == expected and scene.source == root
    mug = scene["mug"].world_aabb()
    assert mug[0][0] == pytest.approx(-0.14, abs=2e-3) and mug[0][1] == pytest.approx(0.02, abs=1e-6)
    assert texture_of(scene["board"].mesh) is not None


def test_folder_without_obj_files_names_the_subfolders_it_tried(tmp_path):
    (tmp_path / "scene" / "mesh").mkdir(parents=True)
    _assert_load_error(tmp_path / "scene", "no .obj files", "mesh/ or meshes/")


def test_render_of_a_demo_layout_scene_prints_no_numpy_warning(tmp_path):
    """A multi-material OBJ used to make trimesh take a median of no values (All-NaN slice) at load."""
    import subprocess
    import sys

    root = _demo_layout(tmp_path / "demo")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmpose_core.cli.main",
            "render",
            "--scene",
            str(root),
            "--views",
            "2",
            "--size",
            "64",
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Warning" not in proc.stderr, proc.stderr
    assert proc.stdout.strip().splitlines()[-1].startswith("render: 2 views 64x64")

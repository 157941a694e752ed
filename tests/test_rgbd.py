"""RGB-D frames -> point-cloud scenes: round trips through our renderer, masks, outliers, bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from vlmpose_core.scene import assets
from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.camera import Camera
from vlmpose_core.render.renderer import Renderer
from vlmpose_core.scene.rgbd import SegmentOptions, camera_of, load_rgbd, write_frame

W, H = 320, 240
OBJECTS = ("mug", "box", "ball")  # left to right in the rendered frame


def _mesh_scene():
    return assets.tabletop_scene(
        [assets.Placement("mug", -0.15, 0.0), assets.Placement("box", 0.1, -0.05), assets.Placement("ball", 0.05, 0.15)]
    )


def _write_frame(folder, view, *, depth="png", masks=None):
    return write_frame(folder, view.rgb, view.depth, view.camera, masks=masks, depth_format=depth)


@pytest.fixture(scope="module")
def rendered():
    """One 320x240 RGB-D view of a three-object table scene (mesh renderer) and its truth."""
    scene = _mesh_scene()
    top = assets.TABLE_TOP
    cam = Camera.look_at([0.05, top + 0.55, 0.7], [0.0, top, 0.0], width=W, height=H, hfov_deg=60)
    with Renderer(scene) as r:
        view = r.render([cam], number_views=False)[0]
    return scene, view


def _visible_centroid_world(view, index):
    """Centroid (3,) in the mesh scene's world of the pixels showing object ``index``, lifted."""
    cam = view.camera
    rows, cols = np.nonzero((view.ids == index) & (view.depth > 0))
    z = view.depth[rows, cols].astype(float)
    pc = np.stack([(cols - cam.cx) / cam.fx * z, (rows - cam.cy) / cam.fy * z, z], axis=1)
    return (pc @ cam.cam_to_world[:3, :3].T + cam.cam_to_world[:3, 3]).mean(axis=0)


def _to_mesh_world(scene, view, p):
    """(N, 3) points of the lifted scene's world -> the mesh scene's world (through the camera)."""
    to_world = np.asarray(scene.metadata["rgbd"]["camera_to_world"])
    T = view.camera.cam_to_world @ np.linalg.inv(to_world)
    return np.asarray(p, float) @ T[:3, :3].T + T[:3, 3]


def test_round_trip_without_masks_finds_each_object_within_1cm(rendered, tmp_path):
    mesh_scene, view = rendered
    scene = load_rgbd(_write_frame(tmp_path / "frame", view))
    movable = [o for o in scene.objects if not o.scenery]
    assert [o.name for o in movable] == ["object_1", "object_2", "object_3"]
    assert [o.name for o in scene.objects if o.scenery] == ["table"]
    for o in scene.objects:
        assert o.kind == "points" and o.points.dtype == np.float32 and o.point_colors.dtype == np.uint8
        assert o.points.shape == o.point_colors.shape and np.allclose(o.pose[:3, :3], np.eye(3))
        assert np.allclose(o.points.mean(axis=0), 0, atol=1e-4)  # object frame centred on the centroid
    truth = {name: _visible_centroid_world(view, mesh_scene.index(name)) for name in OBJECTS}
    found = {o.name: _to_mesh_world(scene, view, o.pose[:3, 3][None])[0] for o in movable}
    # named left to right: mug (x=-0.15), ball (x=0.05), box (x=0.10)
    for lifted, name in zip(("object_1", "object_2", "object_3"), ("mug", "ball", "box")):
        err = np.linalg.norm(found[lifted] - truth[name])
        assert err < 0.01, f"{lifted} ({name}) centroid off by {err * 100:.1f} cm"


def test_default_world_frame_has_the_table_normal_up_and_objects_resting_on_it(rendered, tmp_path):
    _, view = rendered
    scene = load_rgbd(_write_frame(tmp_path / "frame", view))
    assert scene.frame.to_json() == {"up": "+y", "front": "+z"}
    to_world = np.asarray(scene.metadata["rgbd"]["camera_to_world"])
    up_in_mesh_world = view.camera.cam_to_world[:3, :3] @ np.linalg.inv(to_world)[:3, :3] @ scene.frame.up_vec
    assert np.degrees(np.arccos(np.clip(up_in_mesh_world @ [0, 1, 0], -1, 1))) < 1.0
    table = scene["table"].world_vertices()
    assert np.abs(table[:, 1]).max() < 0.009  # the plane is y = 0
    lowest = {o.name: o.world_vertices()[:, 1].min() for o in scene.objects if not o.scenery}
    assert lowest["object_1"] < 0.015 and lowest["object_3"] < 0.015  # mug and box stand on the table
    assert lowest["object_2"] < 0.035  # the ball (r = 3.5 cm) touches it below its visible part
    # the camera is in front of the scene (+z) and above it (+y)
    assert to_world[1, 3] > 0.3 and to_world[2, 3] > 0.3


def test_explicit_up_axis_and_camera_to_world(rendered, tmp_path):
    _, view = rendered
    folder = _write_frame(tmp_path / "frame", view, depth="npy")
    z_up = load_rgbd(folder, up="+z")
    assert z_up.frame.to_json() == {"up": "+z", "front": "+x"}
    assert abs(z_up["table"].world_vertices()[:, 2]).max() < 0.009
    cam = json.loads((folder / "camera.json").read_text())
    cam["camera_to_world"] = view.camera.cam_to_world.tolist()
    (folder / "camera.json").write_text(json.dumps(cam))
    scene = load_rgbd(folder)
    assert scene.frame.to_json() == {"up": "+y", "front": "+z"}  # inferred from the table normal
    top = scene["table"].world_vertices()[:, 1]
    assert abs(np.median(top) - assets.TABLE_TOP) < 0.003  # in the given world, unchanged


def test_large_frames_are_lifted_on_a_pixel_grid(rendered, tmp_path):
    mesh_scene, view = rendered
    folder = _write_frame(tmp_path / "frame", view)
    full = load_rgbd(folder)
    assert SegmentOptions.from_options({"max_pixels": None}).max_pixels is None  # None: every pixel
    assert SegmentOptions.from_options({"dbscan_eps": None}).dbscan_eps == SegmentOptions().dbscan_eps
    sparse = load_rgbd(folder, max_pixels=W * H // 4)  # every 2nd row and column
    assert sparse.metadata["rgbd"]["pixel_stride"] == 2 and full.metadata["rgbd"]["pixel_stride"] == 1
    assert sparse.movable_names == full.movable_names
    for name in full.movable_names:
        assert 0.2 < len(sparse[name].points) / len(full[name].points) < 0.3
        assert np.linalg.norm(sparse[name].pose[:3, 3] - full[name].pose[:3, 3]) < 0.005


def test_masks_give_the_names_and_labels_png_too(rendered, tmp_path):
    mesh_scene, view = rendered
    masks = {name: view.ids == mesh_scene.index(name) for name in OBJECTS}
    scene = load_rgbd(_write_frame(tmp_path / "masked", view, masks=masks))
    assert sorted(scene.movable_names) == sorted(OBJECTS)
    assert scene.metadata["rgbd"]["segmentation"] == "masks"
    for name in OBJECTS:
        c = _to_mesh_world(scene, view, scene[name].pose[:3, 3][None])[0]
        assert np.linalg.norm(c - _visible_centroid_world(view, mesh_scene.index(name))) < 0.01
    folder = _write_frame(tmp_path / "labels", view)
    labels = np.zeros((H, W), np.uint8)
    for i, name in enumerate(OBJECTS, start=1):
        labels[masks[name]] = i * 10
    Image.fromarray(labels).save(folder / "labels.png")
    (folder / "labels.json").write_text(json.dumps({str(i * 10): f"the_{n}" for i, n in enumerate(OBJECTS, start=1)}))
    assert sorted(load_rgbd(folder).movable_names) == ["the_ball", "the_box", "the_mug"]


def _with_outliers(view, index, n=60, offset=0.35, seed=3):
    """Copy of the view's depth with ``n`` pixels of object ``index`` pushed ``offset`` m deeper."""
    rng = np.random.default_rng(seed)
    rows, cols = np.nonzero(view.ids == index)
    pick = rng.choice(len(rows), n, replace=False)
    depth = view.depth.copy()
    depth[rows[pick], cols[pick]] += offset
    return depth, (rows[pick], cols[pick])


def test_outliers_far_from_the_surface_are_removed(rendered, tmp_path):
    mesh_scene, view = rendered
    i = mesh_scene.index("mug")
    depth, _ = _with_outliers(view, i)
    noisy = type(view)(rgb=view.rgb, ids=view.ids, depth=depth, camera=view.camera, number=1)
    masks = {name: view.ids == mesh_scene.index(name) for name in OBJECTS}
    folder = _write_frame(tmp_path / "noisy", noisy, depth="npy", masks=masks)
    truth = _visible_centroid_world(view, i)

    def worst(scene):
        return np.linalg.norm(_to_mesh_world(scene, view, scene["mug"].world_vertices()) - truth, axis=1).max()

    kept = load_rgbd(folder, outlier="none")
    assert worst(kept) > 0.25  # the injected points are really there without the filter
    for mode in ("statistical", "radius", "both"):
        scene = load_rgbd(folder, outlier=mode)
        assert worst(scene) < 0.12, mode  # the mug is ~10 cm across
        assert scene["mug"].extras["outliers_removed"] >= 60
    # without masks the far points never join an object either
    free = load_rgbd(_write_frame(tmp_path / "noisy_free", noisy, depth="npy"))
    for o in free.objects:
        if not o.scenery:
            assert np.ptp(o.world_vertices(), axis=0).max() < 0.2


def test_sensor_like_noise_flying_pixels_and_dropouts(rendered, tmp_path):
    import scipy.ndimage as ndi

    mesh_scene, view = rendered
    rng = np.random.default_rng(0)
    d = view.depth.copy()
    hit = d > 0
    d[hit] += rng.normal(0, 0.0015, hit.sum()) * d[hit] ** 2  # 1.5 mm at 1 m, growing with z^2
    edge = hit & ((np.abs(ndi.sobel(view.depth, 0)) + np.abs(ndi.sobel(view.depth, 1))) > 0.05)
    mix = rng.uniform(0, 1, edge.sum())
    d[edge] = mix * d[edge] + (1 - mix) * ndi.uniform_filter(view.depth, 5)[edge]  # flying pixels at edges
    d[rng.uniform(size=d.shape) < 0.02] = 0  # dropouts
    noisy = type(view)(rgb=view.rgb, ids=view.ids, depth=d, camera=view.camera, number=1)
    scene = load_rgbd(_write_frame(tmp_path / "noisy", noisy))
    assert len(scene.movable_names) == 3
    for lifted, name in zip(("object_1", "object_2", "object_3"), ("mug", "ball", "box")):
        c = _to_mesh_world(scene, view, scene[lifted].pose[:3, 3][None])[0]
        assert np.linalg.norm(c - _visible_centroid_world(view, mesh_scene.index(name))) < 0.01, name


def test_lifted_scene_renders_back_like_the_input(rendered, tmp_path):
    mesh_scene, view = rendered
    scene = load_rgbd(
        _write_frame(tmp_path / "masked", view, masks={n: view.ids == mesh_scene.index(n) for n in OBJECTS})
    )
    with Renderer(scene) as r:
        back = r.render([camera_of(scene)], number_views=False)[0]
    for name in OBJECTS:
        a, b = view.ids == mesh_scene.index(name), back.ids == scene.index(name)
        iou = (a & b).sum() / (a | b).sum()
        assert iou > 0.7, f"{name}: IoU {iou:.2f} between input mask and re-rendered points"


# ----------------------------------------------------------------------------- bad input


def _one_line_error(folder, **kw) -> str:
    with pytest.raises(VlmposeError) as exc:
        load_rgbd(folder, **kw)
    msg = str(exc.value)
    assert "\n" not in msg and msg.strip() == msg
    return msg


@pytest.fixture()
def good(rendered, tmp_path):
    return _write_frame(tmp_path / "good", rendered[1])


def test_size_mismatch_between_colour_depth_masks_and_camera(good):
    Image.fromarray(np.zeros((H, W + 2, 3), np.uint8)).save(good / "color.png")
    assert "same size" in _one_line_error(good) and "322x240" in _one_line_error(good)
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(good / "color.png")
    (good / "masks").mkdir()
    Image.fromarray(np.full((H // 2, W // 2), 255, np.uint8)).save(good / "masks" / "cup.png")
    msg = _one_line_error(good)
    assert "masks/cup.png" in msg and "160x120" in msg
    shutil.rmtree(good / "masks")
    cam = json.loads((good / "camera.json").read_text())
    (good / "camera.json").write_text(json.dumps({**cam, "width": 640, "height": 480}))
    assert "640x480" in _one_line_error(good)


def test_all_zero_or_nan_depth(good):
    Image.fromarray(np.zeros((H, W), np.uint16)).save(good / "depth.png")
    assert "no valid pixel" in _one_line_error(good)
    (good / "depth.png").unlink()
    np.save(good / "depth.npy", np.full((H, W), np.nan, np.float32))
    assert "no valid pixel" in _one_line_error(good)


def test_depth_in_the_wrong_unit_warns_with_the_range(rendered, good):
    (good / "depth.png").unlink()
    np.save(good / "depth.npy", rendered[1].depth * 1000.0)  # millimetres where metres belong
    scene = load_rgbd(good)
    [warning] = [w for w in scene.warnings if "wrong unit" in w]
    lo = rendered[1].depth[rendered[1].depth > 0].min() * 1000
    assert f"{lo:.4g}" in warning and "metres" in warning


def test_empty_mask_and_other_folder_problems(good):
    (good / "masks").mkdir()
    Image.fromarray(np.zeros((H, W), np.uint8)).save(good / "masks" / "ghost.png")
    msg = _one_line_error(good)
    assert "masks/ghost.png is empty" in msg
    shutil.rmtree(good / "masks")
    Image.fromarray(np.zeros((H, W), np.uint8)).save(good / "depth8.png")
    (good / "depth.png").replace(good / "depth16.png")
    (good / "depth8.png").replace(good / "depth.png")
    assert "16-bit" in _one_line_error(good)
    (good / "depth16.png").replace(good / "depth.png")
    (good / "camera.json").unlink()
    assert "camera.json" in _one_line_error(good)
    assert "not a folder" in _one_line_error(good / "nowhere")
    with pytest.raises(VlmposeError, match="unknown RGB-D option"):
        SegmentOptions.from_options({"dbscan_epsilon": 0.1})
    with pytest.raises(VlmposeError, match="outlier filter"):
        SegmentOptions(outlier="median")


def test_every_object_of_the_kitchen_sample_is_found_within_1cm(kitchen_path, tmp_path):
    from vlmpose_core.scene.io import load_scene

    mesh_scene = load_scene(kitchen_path)
    lo, hi = mesh_scene.aabb(mesh_scene.movable_names)
    c, r = (lo + hi) / 2, np.linalg.norm(hi - lo)
    up = mesh_scene.frame.up_vec
    cam = Camera.look_at(c + mesh_scene.frame.front_vec * r * 0.6 + up * r * 0.7, c, up, width=W, height=H, hfov_deg=60)
    with Renderer(mesh_scene) as rr:
        view = rr.render([cam], number_views=False)[0]
    scene = load_rgbd(_write_frame(tmp_path / "kitchen", view))
    lifted = {o.name: _to_mesh_world(scene, view, o.pose[:3, 3][None])[0] for o in scene.objects if not o.scenery}
    visible = [n for n in mesh_scene.movable_names if (view.ids == mesh_scene.index(n)).sum() >= 100]
    assert len(visible) >= 8 and len(lifted) == len(visible)  # cutlery included: thin objects are not table
    for name in visible:
        truth = _visible_centroid_world(view, mesh_scene.index(name))
        err = min(np.linalg.norm(p - truth) for p in lifted.values())
        assert err < 0.01, f"{name}: nearest lifted object {err * 100:.1f} cm away"


def test_rgbd_options_reach_segmentation_from_the_command_line(good, tmp_path, capsys):
    from vlmpose_core.cli.main import main

    out = tmp_path / "views"
    assert (
        main(
            [
                "render",
                "--rgbd",
                str(good),
                "--rgbd-option",
                "outlier=radius",
                "--depth-scale",
                "1000",
                "--views",
                "2",
                "--size",
                "64",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert (out / "view_01.png").is_file()
    assert main(["render", "--rgbd", str(good), "--rgbd-option", "no_such_knob=1", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_such_knob" in err[0]
    assert main(["render", "--rgbd", str(good), "--rgbd-option", "outlier", "--out", str(out)]) == 1
    assert "KEY=VALUE" in capsys.readouterr().err


def _kitchen_frame(kitchen_path, tmp_path, name="kitchen", size=(W, H)):
    from vlmpose_core.scene.io import load_scene

    mesh_scene = load_scene(kitchen_path)
    lo, hi = mesh_scene.aabb(mesh_scene.movable_names)
    c, r = (lo + hi) / 2, np.linalg.norm(hi - lo)
    up = mesh_scene.frame.up_vec
    cam = Camera.look_at(
        c + mesh_scene.frame.front_vec * r * 0.6 + up * r * 0.7, c, up, width=size[0], height=size[1], hfov_deg=60
    )
    with Renderer(mesh_scene) as rr:
        view = rr.render([cam], number_views=False)[0]
    return mesh_scene, view, load_rgbd(_write_frame(tmp_path / name, view))


def test_a_moved_object_leaves_table_behind_not_a_hole_or_its_rim(kitchen_path, tmp_path):
    """After the mug moves, its old place (seen from the input camera) shows table: no background
    hole where it hid the table, and no ring of mug-coloured points left in the table."""
    mesh_scene, view, scene = _kitchen_frame(kitchen_path, tmp_path, size=(640, 480))  # 320x240 has no rim left
    mug_centre = _visible_centroid_world(view, mesh_scene.index("mug"))
    mug = min(
        (o for o in scene.objects if not o.scenery),
        key=lambda o: np.linalg.norm(_to_mesh_world(scene, view, o.pose[:3, 3][None])[0] - mug_centre),
    )
    cam = camera_of(scene)
    with Renderer(scene) as r:
        before = r.render([cam], number_views=False)[0]
        poses = {mug.name: mug.pose.copy()}
        poses[mug.name][:3, 3] += scene.frame.right_vec * 0.25  # well clear of its old place
        after = r.render([cam], number_views=False, poses=poses)[0]
    i_mug, i_table = scene.index(mug.name), scene.index("table")
    old_place = (before.ids == i_mug) & (after.ids != i_mug)
    assert old_place.sum() > 200
    hole = (after.ids[old_place] == -1).mean()
    assert hole < 0.02, f"{hole:.0%} of the mug's old place shows background (a hole in the table)"
    assert (after.ids[old_place] == i_table).mean() > 0.9
    rgb = after.rgb[old_place].astype(int)
    blue = rgb[:, 2] > rgb[:, 0] + 40  # the kitchen mug is blue; the table is brown (also in shadow)
    assert np.median(mug.point_colors[:, 2].astype(int) - mug.point_colors[:, 0]) > 40
    assert blue.mean() < 0.01, f"{blue.mean():.1%} of the old place is mug-coloured (its rim stayed)"


def test_an_rgbd_run_records_its_segmentation_settings_and_resumes_with_them(good, tmp_path, capsys):
    """``--rgbd-option`` reaches the session's scene spec (``rgbd_options``), so the session reopens the
    scene segmented the same way, and the same command resumes it."""
    import json

    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.cli.main import main

    out = tmp_path / "s"
    run = [
        "run",
        "--rgbd",
        str(good),
        "--rgbd-option",
        "outlier=radius",
        "--depth-scale",
        "1000",
        "--instruction",
        "move the first object to the left",
        "--views",
        "2",
        "--size",
        "64",
        "--max-iterations",
        "1",
        "--out",
        str(out),
    ]
    first = main(run)
    spec = json.loads((out / "session.json").read_text())["scene"]["spec"]
    assert spec["rgbd_options"] == {"outlier": "radius"} and spec["depth_scale"] == 1000
    assert spec["rgbd"] == str(good.resolve()) and spec["scene"] is None
    capsys.readouterr()
    assert main(run) == first  # the same command: the recorded settings match, the session resumes
    assert "holds a session recorded with" not in capsys.readouterr().err
    engine = Engine.open(out)  # the scene loaded again from the spec alone
    try:
        assert engine.scene.names and engine.session.header["scene"]["spec"] == spec
    finally:
        engine.close()

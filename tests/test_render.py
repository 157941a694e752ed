"""Renderer: real scenes, real EGL rendering, assertions on pixels, masks, depth and cameras."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import numpy as np
import pytest
import trimesh
from PIL import Image

from vlmpose_core.errors import VlmposeError
from vlmpose_core.scene.io import load_scene, sample_scene_path
from vlmpose_core.geometry.camera import Camera, intrinsics_from_lens
from vlmpose_core.render.framing import orbit_cameras
from vlmpose_core.render.renderer import Renderer
from vlmpose_core.scene.model import Scene, SceneObject

SIZE = 256


def _at(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = [x, y, z]
    return m


def _box(extents, rgb) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents)
    mesh.visual.face_colors = [*rgb, 255]
    return mesh


@pytest.fixture(scope="module")
def kitchen() -> Scene:
    return load_scene(sample_scene_path("kitchen"))


@pytest.fixture(scope="module")
def kitchen_renderer(kitchen):
    r = Renderer(kitchen)
    yield r
    r.close()


@pytest.fixture(scope="module")
def kitchen_views(kitchen, kitchen_renderer):
    return kitchen_renderer.render(orbit_cameras(kitchen, None, n_views=4, size=SIZE))


def _aabb_centre(scene, name, poses=None):
    box = scene[name].world_aabb(scene.pose_of(name, poses))
    return (box[0] + box[1]) / 2.0


def test_outputs_have_documented_shapes_and_ranges(kitchen, kitchen_views):
    v = kitchen_views[0]
    assert v.rgb.shape == (SIZE, SIZE, 3) and v.rgb.dtype == np.uint8
    assert v.ids.shape == (SIZE, SIZE) and v.ids.dtype == np.int32
    assert v.depth.shape == (SIZE, SIZE) and v.depth.dtype == np.float32
    assert [x.number for x in kitchen_views] == [1, 2, 3, 4]
    assert set(np.unique(v.ids)) <= set(range(-1, len(kitchen.objects)))
    assert (v.depth[v.ids == -1] == 0).all() and (v.depth[v.ids >= 0] > 0).all()
    # background is white-ish, objects are not
    assert v.rgb[v.ids == -1].mean() > 230
    assert v.rgb[v.ids == kitchen.index("mug")].mean() < 200


@pytest.mark.parametrize("name", ["mug", "teapot", "bowl", "plate", "box", "bottle"])
def test_mask_covers_projected_aabb_centre(kitchen, kitchen_views, name):
    v = kitchen_views[0]
    uv, _ = v.camera.project(_aabb_centre(kitchen, name)[None])
    c, r = np.round(uv[0]).astype(int)
    assert v.ids[r, c] == kitchen.index(name)


def test_depth_is_metric_along_camera_z(kitchen, kitchen_views):
    v = kitchen_views[1]
    mask = v.ids == kitchen.index("box")
    rows, cols = np.nonzero(mask)
    k = len(rows) // 2
    z = v.depth[rows[k], cols[k]]
    # lift the pixel back to world: it must lie on the box's surface (within its AABB, 5 mm slack)
    cam = v.camera
    p_cam = np.array([(cols[k] - cam.cx) / cam.fx * z, (rows[k] - cam.cy) / cam.fy * z, z])
    p_world = cam.cam_to_world[:3, :3] @ p_cam + cam.cam_to_world[:3, 3]
    box = kitchen["box"].world_aabb()
    assert (p_world > box[0] - 0.005).all() and (p_world < box[1] + 0.005).all()


def test_occluded_object_is_masked_out_where_hidden():
    scene = Scene(
        [
            SceneObject("front", "mesh", _at(0, 0, 0.3), mesh=_box([0.3, 0.3, 0.05], (200, 40, 40))),
            SceneObject("behind", "mesh", _at(0, 0, -0.3), mesh=_box([0.1, 0.1, 0.1], (40, 40, 200))),
        ]
    )
    cam = Camera.look_at([0, 0, 2.0], [0, 0, 0], [0, 1, 0], width=SIZE, height=SIZE)
    with Renderer(scene) as r:
        (seen,) = r.render([cam], number_views=False)
        (alone,) = r.render([cam], number_views=False, hidden=["front"])
    uv, _ = cam.project(_aabb_centre(scene, "behind")[None])
    c, row = np.round(uv[0]).astype(int)
    assert seen.ids[row, c] == 0 and not (seen.ids == 1).any()
    assert alone.ids[row, c] == 1
    assert seen.depth[row, c] == pytest.approx(2.0 - 0.325, abs=0.005)
    assert alone.depth[row, c] == pytest.approx(2.0 + 0.3 - 0.05, abs=0.005)


def test_poses_move_objects_without_reuploading(kitchen, kitchen_renderer):
    cam = orbit_cameras(kitchen, None, n_views=1, size=SIZE)[0]
    moved = kitchen.pose_of("mug").copy()
    moved[:3, 3] += kitchen.frame.right_vec * 0.15
    (before,) = kitchen_renderer.render([cam], number_views=False)
    (after,) = kitchen_renderer.render([cam], poses={"mug": moved}, number_views=False)
    i = kitchen.index("mug")
    assert np.nonzero(after.ids == i)[1].mean() > np.nonzero(before.ids == i)[1].mean() + 10
    with pytest.raises(VlmposeError, match="no object named 'cat'"):
        kitchen_renderer.render([cam], poses={"cat": moved})


def test_orbit_cameras_frame_every_focus_object(kitchen):
    for focus in (None, ["mug"], ["teapot", "plate", "knife"]):
        names = focus or kitchen.movable_names
        cams = orbit_cameras(kitchen, focus, n_views=10, size=SIZE)
        assert len(cams) == 10
        for cam in cams:
            for n in names:
                lo, hi = kitchen[n].world_aabb()
                corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
                uv, depth = cam.project(corners)
                assert (depth > 0).all()
                assert (uv >= 0).all() and (uv <= SIZE - 1).all(), (focus, n)


def test_orbit_view_one_looks_from_the_front_at_the_elevation(kitchen):
    cams = orbit_cameras(kitchen, ["mug"], n_views=4, size=SIZE, elevation_deg=20.0)
    centre = _aabb_centre(kitchen, "mug")
    offsets = [c.position - centre for c in cams]
    d0 = offsets[0] / np.linalg.norm(offsets[0])
    assert d0 @ kitchen.frame.front_vec == pytest.approx(np.cos(np.deg2rad(20)), abs=1e-6)
    assert d0 @ kitchen.frame.up_vec == pytest.approx(np.sin(np.deg2rad(20)), abs=1e-6)
    # view 2 (a quarter turn on) looks from the right; all views look at the centre
    assert offsets[1] @ kitchen.frame.right_vec > 0
    for cam in cams:
        uv, _ = cam.project(centre[None])
        assert np.allclose(uv[0], [cam.cx, cam.cy], atol=1e-6)


def test_camera_json_round_trip_and_lens():
    fx, fy, cx, cy = intrinsics_from_lens(70, 36, 1024, 1024)
    assert fx == pytest.approx(70 / 36 * 1024) and cx == pytest.approx(511.5)
    cam = Camera.look_at([1, 2, 3], [0, 0.5, 0], width=640, height=480, hfov_deg=60)
    back = Camera.from_json(json.loads(json.dumps(cam.to_json())))
    assert back == cam and hash(back) == hash(cam)
    assert back.fx == pytest.approx(320 / np.tan(np.deg2rad(30)))
    with pytest.raises(VlmposeError, match="camera entry is not valid"):
        Camera.from_json({"width": 10})


@pytest.mark.parametrize("material", ["pbr", "simple"])  # glTF and OBJ materials
def test_textures_are_sampled_the_right_way_up(material):
    # a quad facing +z, texture top half red, bottom half blue
    quad = trimesh.Trimesh(
        vertices=[[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]],
        faces=[[0, 1, 2], [0, 2, 3]],
        process=False,
    )
    image = np.zeros((8, 8, 3), np.uint8)
    image[:4] = (220, 20, 20)
    image[4:] = (20, 20, 220)
    if material == "pbr":
        mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(image))
    else:
        mat = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(image), diffuse=[204, 204, 204, 255])
    quad.visual = trimesh.visual.TextureVisuals(uv=[[0, 0], [1, 0], [1, 1], [0, 1]], material=mat)
    scene = Scene([SceneObject("poster", "mesh", np.eye(4), mesh=quad)])
    cam = Camera.look_at([0, 0, 2.5], [0, 0, 0], [0, 1, 0], width=SIZE, height=SIZE)
    with Renderer(scene) as r:
        (v,) = r.render([cam], number_views=False)
    top, bottom = v.rgb[SIZE // 2 - 20, SIZE // 2].astype(int), v.rgb[SIZE // 2 + 20, SIZE // 2].astype(int)
    assert top[0] > top[2] + 60, top
    assert bottom[2] > bottom[0] + 60, bottom


def test_objects_cast_shadows_on_the_table(kitchen, kitchen_renderer, kitchen_views):
    # hiding the bottle brightens table pixels that were in its shadow; lighting alone never would
    v = kitchen_views[0]
    (without,) = kitchen_renderer.render([v.camera], hidden=["bottle"])
    table = kitchen.index("table")
    both = (v.ids == table) & (without.ids == table)
    lum_with = v.rgb.astype(float).mean(axis=2)
    lum_without = without.rgb.astype(float).mean(axis=2)
    shadowed = both & (lum_with < 0.75 * lum_without)
    assert shadowed.sum() > 40
    # the shadow touches the bottle's base in the image (contact reads)
    rows, cols = np.nonzero(v.ids == kitchen.index("bottle"))
    base_row = rows.max()
    near = shadowed[max(base_row - 15, 0) : base_row + 15, max(cols.min() - 30, 0) : cols.max() + 30]
    assert near.sum() > 10


def test_point_clouds_render_as_closed_surfaces_with_ids():
    rng = np.random.default_rng(1)
    plane = np.c_[rng.uniform(-0.3, 0.3, 40000), rng.uniform(-0.3, 0.3, 40000), np.zeros(40000)].astype(np.float32)
    colors = np.tile(np.array([[30, 160, 60]], np.uint8), (len(plane), 1))
    scene = Scene([SceneObject("sheet", "points", np.eye(4), points=plane, point_colors=colors)])
    cam = Camera.look_at([0, 0, 1.5], [0, 0, 0], [0, 1, 0], width=SIZE, height=SIZE)
    with Renderer(scene) as r:
        (v,) = r.render([cam], number_views=False)
    uv, _ = cam.project(np.array([[-0.25, -0.25, 0], [0.25, 0.25, 0]]))
    (c0, r0), (c1, r1) = np.round(uv).astype(int)
    inner = v.ids[min(r0, r1) : max(r0, r1), min(c0, c1) : max(c0, c1)]
    assert (inner == 0).mean() > 0.97  # no see-through holes
    assert v.depth[SIZE // 2, SIZE // 2] == pytest.approx(1.5, abs=0.01)
    assert abs(int(v.rgb[SIZE // 2, SIZE // 2, 1]) - 160) < 10  # unlit: the cloud's own colour


def test_renderers_work_from_several_threads_at_once(kitchen):
    cams = orbit_cameras(kitchen, ["mug"], n_views=2, size=96)
    with Renderer(kitchen) as r:
        reference = r.render(cams)
    results, errors = {}, []

    def work(i):
        try:
            with Renderer(kitchen) as r:  # built and used on this worker thread
                for _ in range(2):
                    results[i] = r.render(cams)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(repr(exc))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for views in results.values():
        assert all(np.array_equal(a.ids, b.ids) and np.array_equal(a.rgb, b.rgb) for a, b in zip(views, reference))


def test_renderer_built_on_one_thread_renders_on_another(kitchen, kitchen_renderer):
    cams = orbit_cameras(kitchen, ["bowl"], n_views=1, size=96)
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("v", kitchen_renderer.render(cams)))
    t.start()
    t.join()
    assert (out["v"][0].ids == kitchen.index("bowl")).any()


def test_a_renderer_dropped_without_close_gives_its_gl_objects_back_at_the_next_render(kitchen):
    """The collector may finalize a forgotten renderer on any thread, in the middle of any code (a GL call of
    another renderer included): its finalizer only hands its objects over; the next render releases them."""
    import gc

    import moderngl

    cams = orbit_cameras(kitchen, ["mug"], n_views=1, size=64)
    dropped = Renderer(kitchen, warm_up=False)
    reference = dropped.render(cams)
    textures = [t for _main, _over, attachments in dropped._fbos.values() for t in attachments]
    dropped.itself = dropped  # a cycle: only the garbage collector can end it
    del dropped
    collector = threading.Thread(target=gc.collect)
    collector.start()
    collector.join()
    assert not any(isinstance(t.mglo, moderngl.InvalidObject) for t in textures)  # no GL call on that thread
    with Renderer(kitchen, warm_up=False) as r:
        (view,) = r.render(cams)
    assert all(isinstance(t.mglo, moderngl.InvalidObject) for t in textures)
    assert np.array_equal(view.ids, reference[0].ids)


def test_closed_renderer_says_so(kitchen):
    r = Renderer(kitchen, warm_up=False)
    r.close()
    with pytest.raises(VlmposeError, match="closed"):
        r.render(orbit_cameras(kitchen, None, n_views=1, size=32))


def test_missing_egl_gives_install_hint():
    code = "from vlmpose_core.render.gl import gl_context\ngl_context()"
    env = {"__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/egl.json", "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert proc.returncode != 0
    assert "libegl1 libegl-mesa0 libgl1-mesa-dri" in proc.stderr


def test_render_command_writes_views_masks_and_cameras(tmp_path, capsys, kitchen):
    from vlmpose_core.cli.main import main

    out = tmp_path / "out"
    rc = main(
        [
            "render",
            "--scene",
            str(sample_scene_path("kitchen")),
            "--views",
            "3",
            "--size",
            "128",
            "--focus",
            "mug",
            "plate",
            "--axes",
            "mug",
            "--out",
            str(out),
        ]
    )
    printed = capsys.readouterr().out.strip().splitlines()
    assert rc == 0
    assert printed[-1].startswith("render: 3 views 128x128 in ") and printed[-1].endswith(" s")
    for k in (1, 2, 3):
        assert Image.open(out / f"view_{k:02d}.png").size == (128, 128)
    mask = np.asarray(Image.open(out / "mask_01.png"))
    cams = [Camera.from_json(c) for c in json.loads((out / "cameras.json").read_text())["cameras"]]
    assert len(cams) == 3
    uv, _ = cams[0].project(_aabb_centre(kitchen, "mug")[None])
    c, r = np.round(uv[0]).astype(int)
    assert mask[r, c] == kitchen.index("mug") + 1
    names = [o["name"] for o in json.loads((out / "objects.json").read_text())["objects"]]
    assert names == kitchen.names


def test_render_command_rejects_unknown_focus(tmp_path, capsys):
    from vlmpose_core.cli.main import main

    rc = main(["render", "--scene", str(sample_scene_path("kitchen")), "--focus", "unicorn", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "unicorn" in err[0] and "mug" in err[0]


def test_z_up_scene_orbits_in_its_own_frame():
    from vlmpose_core.geometry.frame import WorldFrame

    scene = Scene(
        [
            SceneObject("ground", "mesh", _at(0, 0, -0.01), mesh=_box([1.0, 1.0, 0.02], (180, 180, 170)), scenery=True),
            SceneObject("tower", "mesh", _at(0, 0, 0.15), mesh=_box([0.05, 0.05, 0.3], (40, 90, 200))),
            SceneObject("cube", "mesh", _at(0, 0.2, 0.025), mesh=_box([0.05, 0.05, 0.05], (200, 90, 40))),
        ],
        frame=WorldFrame.z_up(),
    )
    cams = orbit_cameras(scene, None, n_views=4, size=SIZE)
    assert cams[0].position[0] > 0.2  # z-up default front is +x: view 1 looks from +x
    with Renderer(scene) as r:
        (v,) = r.render(cams[:1], number_views=False)
    rows, _ = np.nonzero(v.ids == 1)
    top_uv, _ = cams[0].project(np.array([[0, 0, 0.3]]))
    assert abs(rows.min() - top_uv[0, 1]) < 3  # the tower's top is up in the image
    _, cube_cols = np.nonzero(v.ids == 2)
    _, tower_cols = np.nonzero(v.ids == 1)
    assert cube_cols.mean() > tower_cols.mean()  # +y is right in the z-up frame


def test_bad_pose_is_one_clear_error(kitchen, kitchen_renderer):
    cam = orbit_cameras(kitchen, None, n_views=1, size=32)[0]
    with pytest.raises(VlmposeError, match="pose of 'mug' must be a finite 4x4"):
        kitchen_renderer.render([cam], poses={"mug": np.full((4, 4), np.nan)})

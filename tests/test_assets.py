"""The procedural object library and the sample-scene build script (real meshes, real files)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import trimesh

from vlmpose_core.scene import assets
from vlmpose_core.errors import VlmposeError

ROOT = Path(__file__).resolve().parents[1]


def _first_hit_height(mesh: trimesh.Trimesh, x: float, z: float, axis: int = 1) -> float:
    """Largest coordinate ``axis`` where the line through (x, z) (the other two coordinates) along
    that axis meets ``mesh``: for axis 1, where a ray cast straight down first hits (nan if it misses)."""
    tri = mesh.triangles  # (n, 3, 3)
    keep = [i for i in range(3) if i != axis]
    a, b, c = tri[:, 0][:, keep], tri[:, 1][:, keep], tri[:, 2][:, keep]
    p = np.array([x, z])
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    ok = np.abs(den) > 1e-15
    den = np.where(ok, den, 1.0)
    u = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    w = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    inside = ok & (u >= 0) & (w >= 0) & (u + w <= 1)
    if not inside.any():
        return float("nan")
    y = tri[:, 0, axis] + u * (tri[:, 1, axis] - tri[:, 0, axis]) + w * (tri[:, 2, axis] - tri[:, 0, axis])
    return float(y[inside].max())


@pytest.mark.parametrize("kind", sorted(assets.OBJECT_BUILDERS))
def test_every_builder_gives_a_coloured_mesh_resting_on_y0(kind):
    asset = assets.build(kind)
    mesh = asset.mesh
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 0
    assert np.isfinite(mesh.vertices).all()
    assert mesh.bounds[0][1] == pytest.approx(0.0, abs=1e-9)  # base on y = 0
    colors = np.asarray(mesh.visual.vertex_colors)
    assert colors.shape == (len(mesh.vertices), 4)
    assert "up" in asset.semantic_axes
    for vec in asset.semantic_axes.values():
        assert np.linalg.norm(vec) == pytest.approx(1.0)
    assert asset.scenery == (kind == "table")


def test_sizes_are_realistic_in_metres():
    height = {k: assets.build(k).mesh.extents[1] for k in ("mug", "teacup", "bottle", "teapot", "plate")}
    assert 0.08 <= height["mug"] <= 0.11
    assert height["teacup"] < height["mug"]
    assert 0.2 <= height["bottle"] <= 0.32
    assert 0.1 <= height["teapot"] <= 0.2
    assert height["plate"] < 0.03
    assert assets.build("table").mesh.bounds[1][1] == pytest.approx(assets.TABLE_TOP)


def test_mug_has_a_real_cavity_and_a_handle_on_plus_x():
    asset = assets.build("mug")
    mesh = asset.mesh
    top = mesh.bounds[1][1]
    # looking down the middle we see the floor inside the mug, not a lid
    assert _first_hit_height(mesh, 0.0, 0.0) < 0.2 * top
    # looking down the wall we hit the rim
    assert _first_hit_height(mesh, 0.0375, 0.0) == pytest.approx(top, abs=1e-3)
    # the handle sticks out toward +x only, and there is a gap between it and the body
    assert mesh.bounds[1][0] > 0.06 and mesh.bounds[0][0] == pytest.approx(-0.04, abs=1e-3)
    mid = 0.52 * top
    assert np.isnan(_first_hit_height(mesh, 0.055, mid, axis=2))  # see through the handle's loop from the front
    assert not np.isnan(_first_hit_height(mesh, 0.055, mid + 0.028, axis=2))  # but the loop itself is there
    assert asset.semantic_axes["handle"] == [1.0, 0.0, 0.0]


def test_bowl_and_teacup_are_open_vessels():
    for kind in ("bowl", "teacup"):
        mesh = assets.build(kind).mesh
        assert _first_hit_height(mesh, 0.0, 0.0) < 0.3 * mesh.bounds[1][1], kind


def test_teapot_spout_points_plus_x_and_rises():
    asset = assets.build("teapot")
    v = asset.mesh.vertices
    tip = v[np.argmax(v[:, 0])]
    assert tip[0] > 0.1 and tip[1] > 0.5 * asset.mesh.bounds[1][1]
    assert v[:, 0].min() < -0.1  # the handle on the other side
    assert asset.semantic_axes["spout"] == [1.0, 0.0, 0.0] and asset.semantic_axes["handle"] == [-1.0, 0.0, 0.0]


def test_bottle_and_marker_caps_have_their_own_colour_at_plus_y():
    for kind in ("bottle", "marker"):
        asset = assets.build(kind)
        v, c = asset.mesh.vertices, np.asarray(asset.mesh.visual.vertex_colors)
        top = v[:, 1] > 0.97 * v[:, 1].max()
        bottom = v[:, 1] < 0.03 * v[:, 1].max()
        assert not np.array_equal(c[top][0], c[bottom][0]), kind
        assert asset.semantic_axes["cap"] == [0.0, 1.0, 0.0]


def test_tabletop_scene_rests_objects_on_the_table_and_numbers_repeats():
    scene = assets.tabletop_scene(
        [
            assets.Placement("mug", -0.2, 0.1),
            assets.Placement("mug", 0.2, 0.1, yaw_deg=180.0),
            assets.Placement("bottle", 0.0, -0.2, rest="side"),
        ]
    )
    assert scene.names == ["table", "mug", "mug_2", "bottle"]
    assert scene["table"].scenery and scene.movable_names == ["mug", "mug_2", "bottle"]
    for name in scene.movable_names:
        box = scene[name].world_aabb()
        assert box[0][1] == pytest.approx(assets.TABLE_TOP, abs=1e-9), name
    centre = scene["mug"].world_aabb().mean(axis=0)
    assert centre[[0, 2]] == pytest.approx([-0.2, 0.1])
    assert scene["mug_2"].world_axis("handle") == pytest.approx([-1.0, 0.0, 0.0], abs=1e-9)
    assert scene["bottle"].world_axis("up") == pytest.approx([-1.0, 0.0, 0.0], abs=1e-9)  # lying on its side
    geometry = scene["bottle"].mesh.vertices
    assert geometry[:, 1].min() == pytest.approx(0.0)  # geometry stays in the object frame


def test_unknown_kind_and_rest_are_clear_errors():
    with pytest.raises(VlmposeError, match="unknown object kind 'spaceship'"):
        assets.tabletop_scene([assets.Placement("spaceship", 0, 0)])
    with pytest.raises(VlmposeError, match="unknown rest 'flying'"):
        assets.pose_on_table(assets.build("mug"), 0, 0, rest="flying")


def _build_module():
    spec = importlib.util.spec_from_file_location("build_sample_scenes", ROOT / "scripts" / "build_sample_scenes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_build_script_is_deterministic_and_committed_scenes_are_current(tmp_path):
    build = _build_module()
    first = {p.name: p.read_bytes() for p in build.build(tmp_path / "a")}
    second = {p.name: p.read_bytes() for p in build.build(tmp_path / "b")}
    assert first == second
    assert set(first) >= {"kitchen.glb", "tabletop_position.glb", "tabletop_rotation.glb"}
    for name, data in first.items():
        committed = ROOT / "sample_scenes" / name
        assert committed.read_bytes() == data, f"{committed} is stale; run python scripts/build_sample_scenes.py"


def test_a_placement_can_carry_a_full_pose(tmp_path):
    pose = np.eye(4)
    pose[:3, 3] = [0.1, 0.9, 0.0]  # held above the table
    scene = assets.tabletop_scene([assets.Placement("ball", 0, 0, pose=pose)])
    assert scene["ball"].pose == pytest.approx(pose)
    with pytest.raises(VlmposeError, match="pose must be a finite 4x4"):
        assets.tabletop_scene([assets.Placement("ball", 0, 0, pose=np.eye(3))])
    from vlmpose_core.scene.io import load_scene

    path = assets.write_tabletop_glb([assets.Placement("ball", 0, 0, pose=pose)], tmp_path / "ball.glb")
    assert load_scene(path)["ball"].pose == pytest.approx(pose)

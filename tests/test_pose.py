"""Eq. 4 and Eq. 5 through the engine: the target's pose after real loop steps, checked independently."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scripted_agent import NO, action, scripted_engine
from vlmpose_core.geometry.pose import axis_length


def _rot(axis: str, deg: float) -> np.ndarray:
    """Right-hand rotation about a world axis, via Rodrigues (independent of pose.py)."""
    k = {"x": np.array([1.0, 0, 0]), "y": np.array([0, 1.0, 0]), "z": np.array([0, 0, 1.0])}[axis]
    th = np.deg2rad(deg)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _expected_vertices(scene, name: str, steps, L: float, euler: bool = False) -> np.ndarray:
    """World vertices after each action, moved one by one about the current AABB centre (Eq. 5)."""
    v = scene[name].world_vertices()
    for a in steps:
        b = (v.min(axis=0) + v.max(axis=0)) / 2.0
        if euler:
            R = Rotation.from_euler("xyz", a["Rotation"], degrees=True).as_matrix()  # extrinsic x, then y, then z
        else:
            R = _rot(a["Dominant rotation axis"], a["Angle"])
        v = (v - b) @ R.T + b + L * np.asarray(a["Translation"], dtype=float)
    return v


def test_axis_length_cube_like_and_elongated(kitchen_scene):
    # cube-like: 2 min(B) > max(B) -> L = min(B) / 2; elongated: L = min(B)
    assert axis_length(np.array([0.1, 0.12, 0.15])) == pytest.approx(0.05)
    assert axis_length(np.array([0.02, 0.3, 0.05])) == pytest.approx(0.02)
    for name in ("mug", "knife"):
        box = kitchen_scene[name].world_aabb()
        B = box[1] - box[0]
        expected = B.min() if 2 * B.min() <= B.max() else B.min() / 2
        engine, _ = scripted_engine(kitchen_scene, {"evaluator": [NO], "proposer": [action()]}, target=name, related=())
        assert engine.axis_length == pytest.approx(expected)
    knife = kitchen_scene["knife"].world_aabb()
    kb = knife[1] - knife[0]
    assert 2 * kb.min() <= kb.max(), "the knife should be elongated"


def test_pose_after_several_actions_matches_eq5(kitchen_scene):
    steps = [
        action((0.5, 0.0, -0.25), "x", 30.0),
        action((0.0, 0.2, 0.0), "y", -45.0),
        action((-1.0, 0.0, 0.5), "z", 90.0),
        action((0.0, 0.0, 0.0), "x", -120.0),
    ]
    engine, agent = scripted_engine(kitchen_scene, {"evaluator": [NO], "proposer": steps}, max_iterations=4)
    result = engine.run()
    assert result.status == "max_iterations" and result.iterations == 4
    L = engine.axis_length
    got = kitchen_scene["mug"].world_vertices(result.final_pose)
    np.testing.assert_allclose(got, _expected_vertices(kitchen_scene, "mug", steps, L), atol=1e-9)
    # the rotation part is the product of the four rotations
    R = _rot("x", -120) @ _rot("z", 90) @ _rot("y", -45) @ _rot("x", 30) @ kitchen_scene["mug"].pose[:3, :3]
    np.testing.assert_allclose(result.final_pose[:3, :3], R, atol=1e-12)
    # the world-frame delta maps initial world points onto final ones
    init = kitchen_scene["mug"].world_vertices()
    moved = init @ result.delta[:3, :3].T + result.delta[:3, 3]
    np.testing.assert_allclose(moved, got, atol=1e-9)


def test_pose_in_euler_mode_matches_xyz_order(kitchen_scene):
    steps = [
        {"Target object": "", "Reasoning": "r", "Translation": [0.3, 0.0, 0.1], "Rotation": [20.0, -35.0, 50.0]},
        {"Target object": "", "Reasoning": "r", "Translation": [0.0, 0.0, -0.4], "Rotation": [-90.0, 0.0, 15.0]},
    ]
    engine, agent = scripted_engine(
        kitchen_scene, {"evaluator": [NO], "proposer_euler": steps}, euler=True, max_iterations=2
    )
    result = engine.run()
    assert all(r.kind == "proposer_euler" for r in agent.of_role("proposer"))
    got = kitchen_scene["mug"].world_vertices(result.final_pose)
    np.testing.assert_allclose(
        got, _expected_vertices(kitchen_scene, "mug", steps, engine.axis_length, euler=True), atol=1e-9
    )
    # x-y-z order matters: the other order gives a different pose
    wrong = Rotation.from_euler("zyx", [50.0, -35.0, 20.0], degrees=True).as_matrix()
    right = Rotation.from_euler("xyz", [20.0, -35.0, 50.0], degrees=True).as_matrix()
    assert not np.allclose(wrong, right)


def test_axis_length_of_a_flat_object_uses_its_other_edges():
    assert axis_length(np.array([0.1, 0.0, 0.1])) == pytest.approx(0.05)  # a square sheet: like a cube
    assert axis_length(np.array([0.3, 0.0, 0.02])) == pytest.approx(0.02)  # a strip: the short edge
    with pytest.raises(ValueError):
        axis_length(np.zeros(3))

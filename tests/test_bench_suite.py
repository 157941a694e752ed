"""The synthetic task suite: deterministic, parseable, laid out on the table, not pre-solved."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vlmpose_core.scene.assets import TABLE_TOP
from vlmpose_core.open6dor.criteria import position_success, rotation_success
from vlmpose_core.bench.suite import generate_suite, load_task, write_suite
from vlmpose_core.errors import VlmposeError
from vlmpose_core.truth.instructions import parse_instruction
from vlmpose_core.scene.io import load_scene

TRACKS = ("position", "rotation", "6dof")


@pytest.fixture(scope="module")
def suite():
    return generate_suite(42, seed=7)


def test_same_seed_same_suite_files(tmp_path):
    a = generate_suite(9, seed=3)
    b = generate_suite(9, seed=3)
    c = generate_suite(9, seed=4)
    assert [t.to_json() for t in a] == [t.to_json() for t in b]
    assert [t.to_json() for t in a] != [t.to_json() for t in c]
    da = write_suite(a, tmp_path / "a", seed=3, tracks=TRACKS, up="+z")
    db = write_suite(b, tmp_path / "b", seed=3, tracks=TRACKS, up="+z")
    for x, y in zip(da, db):
        assert (x / "scene.glb").read_bytes() == (y / "scene.glb").read_bytes()
        assert (x / "task.json").read_text() == (y / "task.json").read_text()
    # a task does not depend on how many tasks were asked for
    assert generate_suite(3, seed=3)[2].to_json() == a[2].to_json()


def test_tracks_and_levels_are_all_covered(suite):
    seen = {(t.track, t.level) for t in suite}
    assert {
        ("position", 0),
        ("position", 1),
        ("rotation", 0),
        ("rotation", 1),
        ("rotation", 2),
        ("6dof", 0),
        ("6dof", 1),
    } <= seen
    tags = {t.tags.get("position") for t in suite} | {t.tags.get("rotation") for t in suite}
    for tag in (
        "left",
        "right",
        "front",
        "behind",
        "top",
        "between",
        "center",
        "upright",
        "upside_down",
        "side",
        "handle_left",
        "spout_toward",
        "cap_front",
        "upright_handle_right",
        "lying_cap_right",
    ):
        assert tag in tags, tag
    assert len({t.instruction for t in suite}) == len(suite)


def test_every_instruction_parses_to_the_task_target(suite):
    for t in suite:
        scene = t.scene
        parts = {o.name: list(o.semantic_axes) for o in scene.objects}
        goal = parse_instruction(t.instruction, scene.movable_names, scenery=["table"], parts=parts)
        assert goal.target == t.target, (t.task_id, t.instruction)
        if t.position is not None:
            assert set(t.position.references) <= set(goal.related) or t.position.relation == "center", t.instruction
        if "We also need to specify the rotation" in t.instruction:
            assert goal.orientations, t.instruction


def test_initial_state_never_satisfies_the_goal_and_objects_rest_on_the_table(suite):
    for t in suite:
        scene = t.scene
        assert scene.frame.to_json() == {"up": "+z", "front": "+x"}
        tgt = scene[t.target]
        if t.position is not None:
            refs = [t.initial_centers[r] for r in t.position.references]
            assert not position_success(t.position.relation, t.initial_centers[t.target], refs, scene.frame)
        if t.rotation is not None:
            assert not rotation_success(t.rotation.deviation_deg(tgt.pose[:3, :3])), t.task_id
        boxes = {}
        for o in scene.objects:
            if o.scenery:
                continue
            box = o.world_aabb()
            assert box[0][2] == pytest.approx(TABLE_TOP, abs=1e-6), (t.task_id, o.name)  # resting on the top
            boxes[o.name] = box
        names = list(boxes)
        for i, a in enumerate(names):  # footprints do not overlap
            for b in names[i + 1 :]:
                A, B = boxes[a], boxes[b]
                overlap = all(A[0][k] < B[1][k] and B[0][k] < A[1][k] for k in (0, 1))
                assert not overlap, (t.task_id, a, b)


def test_side_relations_leave_room_for_the_target_before_the_table_edge():
    words = {"left": "left", "right": "right", "front": "front", "behind": "back"}
    checked = 0
    for t in generate_suite(60, seed=3):
        if t.position is None or t.position.relation not in words:
            continue
        frame, scene = t.scene.frame, t.scene
        d = frame.direction(words[t.position.relation])
        table = scene.aabb([o.name for o in scene.objects if o.scenery])
        ref = scene[t.position.references[0]].world_aabb()
        room = (table[1] @ d - ref[1] @ d) if d.sum() > 0 else (table[0] @ d - ref[0] @ d)
        widest = max(
            np.ptp(scene[t.target].world_aabb(), axis=0) @ np.abs(frame.right_vec),
            np.ptp(scene[t.target].world_aabb(), axis=0) @ np.abs(frame.front_vec),
        )
        assert room >= widest, (t.task_id, room, widest)
        checked += 1
    assert checked >= 5


def test_written_task_loads_back_with_frame_axes_and_goal(tmp_path):
    tasks = generate_suite(3, seed=11, up="+y")
    dirs = write_suite(tasks, tmp_path, seed=11, tracks=TRACKS, up="+y")
    assert json.loads((tmp_path / "suite.json").read_text())["tasks"] == [t.task_id for t in tasks]
    for d, t in zip(dirs, tasks):
        back = load_task(d)
        assert back.to_json() == t.to_json()
        scene = load_scene(d / "scene.glb")
        assert scene.frame.to_json() == {"up": "+y", "front": "+z"}
        assert "table" in scene and scene["table"].scenery
        for o in t.scene.objects:
            assert np.allclose(scene[o.name].pose, o.pose, atol=1e-6)
            assert set(scene[o.name].semantic_axes) == set(o.semantic_axes)


def test_bad_suite_arguments_are_clear_errors():
    with pytest.raises(VlmposeError, match="unknown track"):
        generate_suite(3, tracks=["position", "dance"])
    with pytest.raises(VlmposeError, match="at least 1"):
        generate_suite(0)

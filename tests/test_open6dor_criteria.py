"""The Open6DOR-compatible evaluator: hand-made cases, Open6DOR V2 folders, the physical check."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from vlmpose_core.scene.assets import Placement, tabletop_scene
from vlmpose_core.open6dor.criteria import (
    PositionGoal,
    RotationConstraint,
    RotationGoal,
    position_success,
    rotation_success,
    score_goal,
)
from vlmpose_core.open6dor.evaluate import score_task_folder
from vlmpose_core.bench.physical import physical_check
from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.geometry.pose import rotation_about_axis

Z = WorldFrame.z_up()  # +x front, +y right, +z up (Open6DOR)
Y = WorldFrame.y_up()  # +x right, +y up, +z front
REF = [0.5, 0.0, 0.1]


@pytest.mark.parametrize(
    "relation, ok, bad, edge",
    [
        ("left", [0.5, -0.2, 0.1], [0.5, 0.2, 0.1], [0.9, 0.0, 0.1]),  # left = -y; same y is a failure
        ("right", [0.5, 0.2, 0.1], [0.5, -0.2, 0.1], [0.1, 0.0, 0.5]),
        ("front", [0.7, 0.0, 0.1], [0.3, 0.0, 0.1], [0.5, 0.3, 0.1]),  # front = +x
        ("behind", [0.3, 0.0, 0.1], [0.7, 0.0, 0.1], [0.5, -0.3, 0.1]),
    ],
)
def test_side_relations_are_strict(relation, ok, bad, edge):
    assert position_success(relation, ok, [REF], Z) is True
    assert position_success(relation, bad, [REF], Z) is False
    assert position_success(relation, edge, [REF], Z) is False  # equal along the relation's axis


def test_top_is_not_below_and_equal_height_counts():
    assert position_success("top", [0.9, 0.3, 0.2], [REF], Z) is True
    assert position_success("top", [0.5, 0.0, 0.1], [REF], Z) is True  # equal: "not below"
    assert position_success("top", [0.5, 0.0, 0.0999], [REF], Z) is False


def test_between_is_strictly_inside_either_horizontal_range():
    a, b = [0.3, -0.2, 0.1], [0.3, 0.2, 0.1]  # same x: only the y range is open
    assert position_success("between", [0.6, 0.0, 0.1], [a, b], Z) is True
    assert position_success("between", [0.3, 0.25, 0.1], [a, b], Z) is False
    assert position_success("between", [0.3, 0.2, 0.1], [a, b], Z) is False  # on the edge
    c, d = [0.2, 0.0, 0.1], [0.6, 0.0, 0.1]  # same y: the x range
    assert position_success("between", [0.4, 0.5, 0.1], [c, d], Z) is True
    assert position_success("between", [0.6, 0.5, 0.1], [c, d], Z) is False


def test_center_needs_both_horizontal_ranges_strictly():
    others = [[0.2, -0.2, 0.1], [0.6, -0.1, 0.1], [0.4, 0.3, 0.1]]
    assert position_success("center", [0.4, 0.0, 0.5], others, Z) is True
    assert position_success("center", [0.4, 0.3, 0.1], others, Z) is False  # y on the edge
    assert position_success("center", [0.7, 0.0, 0.1], others, Z) is False  # x outside


def test_relations_follow_the_world_frame():
    # y-up: right is +x, front is +z
    assert position_success("left", [-0.1, 0, 0], [[0, 0, 0]], Y) is True
    assert position_success("front", [0, 0, 0.1], [[0, 0, 0]], Y) is True
    assert position_success("top", [0, 0.1, 0], [[0, 0, 0]], Y) is True
    assert position_success("top", [0, 0, 0.1], [[0, 0.01, 0]], Y) is False


def test_bad_relation_input_is_one_clear_error():
    with pytest.raises(VlmposeError, match="unknown position relation"):
        position_success("under", [0, 0, 0], [REF], Z)
    with pytest.raises(VlmposeError, match="needs two reference"):
        position_success("between", [0, 0, 0], [REF], Z)


def test_rotation_deviation_just_under_and_over_45_degrees():
    upright = RotationGoal("upright", (RotationConstraint("up", (0, 0, 1), (0, 0, 1)),))
    for angle, ok in ((44.9, True), (45.1, False)):
        dev = upright.deviation_deg(rotation_about_axis("x", angle))
        assert dev == pytest.approx(angle, abs=1e-6)
        assert rotation_success(dev) is ok
    # free spin about the goal axis: any yaw keeps an upright object upright
    assert upright.deviation_deg(rotation_about_axis("z", 170.0)) == pytest.approx(0.0, abs=1e-6)


def test_perpendicular_and_combined_goals():
    side = RotationConstraint("up", (0, 0, 1), (0, 0, 1), "perpendicular")
    assert side.deviation_deg(rotation_about_axis("x", 90)) == pytest.approx(0.0, abs=1e-9)
    assert side.deviation_deg(np.eye(3)) == pytest.approx(90.0)
    goal = RotationGoal(
        "upright, handle left",
        (RotationConstraint("up", (0, 0, 1), (0, 0, 1)), RotationConstraint("handle", (1, 0, 0), (0, -1, 0))),
    )
    # handle (+x) turned to -y by -90 deg about z: both hold
    assert goal.deviation_deg(rotation_about_axis("z", -90)) == pytest.approx(0.0, abs=1e-9)
    # handle right instead: the combined deviation is the worse constraint
    assert goal.deviation_deg(rotation_about_axis("z", 90)) == pytest.approx(180.0)
    score = score_goal(
        PositionGoal("left", ("plate",)),
        goal,
        frame=Z,
        target_center=[0.5, -0.3, 0.1],
        reference_centers=[REF],
        final_rotation=rotation_about_axis("z", 90),
    )
    assert (score.position_success, score.rotation_success, score.success) == (True, False, False)


# ----------------------------------------------------------------------------- Open6DOR V2 folders


def _quat_about(axis: str, deg: float) -> list[float]:
    v = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis]
    h = np.radians(deg) / 2
    return [*(np.sin(h) * np.asarray(v, float)).tolist(), float(np.cos(h))]


def _write_task(
    root, name, *, tag, target_position, transform, init_target_quat=(0, 0, 0, 1), track_dir="task_refine_6dof"
):
    d = root / track_dir / tag / name
    (d / "output").mkdir(parents=True)
    config = {
        "position_tag": tag,
        "rot_tag_level": 0,
        "target_obj_name": "mug",
        "rotation_instruction": "Place the mug upright on the table.",
        "init_obj_pos": [
            [0.5, 0.0, 0.1, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0],
            [0.4, 0.2, 0.1, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0],
            [0.6, 0.1, 0.1, *init_target_quat, 0, 0, 0, 0, 0, 0],
        ],
        # upright = the object's z (in the goal orientation) on world z
        "anno_target": {
            "annotation": {"upright": {"quat": [[0, 0, 0, 1], _quat_about("z", 90)], "axis": "z", "stage": 1}}
        },
    }
    (d / "task_config_new5.json").write_text(json.dumps(config))
    if target_position is not None:
        (d / "output" / "result.json").write_text(
            json.dumps({"target_position": target_position, "transform_matrix": np.asarray(transform).tolist()})
        )
    return d


def test_open6dor_folder_scores_position_rotation_and_both(tmp_path):
    # the target starts tipped 60 deg about x; the prediction turns it back by -60 + 44 deg
    tipped = _quat_about("x", 60)
    good = _write_task(
        tmp_path,
        "good",
        tag="left",
        target_position=[0.5, -0.1, 0.1],
        transform=rotation_about_axis("x", -16),
        init_target_quat=tipped,
    )
    line = score_task_folder(good)
    assert line["track"] == "6dof"
    assert line["rotation_deviation_deg"] == pytest.approx(44.0, abs=1e-3)
    assert (line["position_success"], line["rotation_success"], line["success"]) == (True, True, True)
    over = _write_task(
        tmp_path,
        "over",
        tag="left",
        target_position=[0.5, -0.1, 0.1],
        transform=rotation_about_axis("x", -14.5),
        init_target_quat=tipped,
    )
    line = score_task_folder(over)
    assert line["rotation_deviation_deg"] == pytest.approx(45.5, abs=1e-3)
    assert (line["rotation_success"], line["success"]) == (False, False)
    edge = _write_task(tmp_path, "edge", tag="left", target_position=[0.9, 0.0, 0.1], transform=np.eye(3))
    line = score_task_folder(edge)
    assert (line["position_success"], line["rotation_success"], line["success"]) == (False, True, False)


def test_open6dor_missing_or_bad_prediction_is_a_failure_with_a_reason(tmp_path):
    missing = _write_task(tmp_path, "missing", tag="right", target_position=None, transform=None)
    line = score_task_folder(missing)
    assert line["success"] is False and "result.json does not exist" in line["error"]
    bad = _write_task(tmp_path, "bad", tag="right", target_position=[0.5, 0.3, 0.1], transform=np.ones((3, 3)))
    line = score_task_folder(bad)
    assert line["success"] is False and "not a rotation" in line["error"]


def test_vlmpose_evaluate_prints_one_json_line_per_task(tmp_path):
    _write_task(
        tmp_path,
        "a_between",
        tag="between",
        target_position=[0.45, 0.1, 0.1],
        transform=np.eye(3),
        track_dir="task_refine_pos",
    )
    _write_task(
        tmp_path,
        "b_center",
        tag="center",
        target_position=[0.9, 0.1, 0.1],
        transform=np.eye(3),
        track_dir="task_refine_pos",
    )
    _write_task(
        tmp_path,
        "c_rot",
        tag="top",
        target_position=[0, 0, 0],
        transform=rotation_about_axis("y", 120),
        track_dir="task_refine_rot",
    )
    proc = subprocess.run(
        [sys.executable, "-m", "vlmpose_core.cli.main", "evaluate", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(x) for x in proc.stdout.splitlines()]
    by_task = {x["task"]: x for x in lines}
    assert set(by_task) == {"a_between", "b_center", "c_rot"}
    for x in lines:
        assert {"position_success", "rotation_success", "success", "rotation_deviation_deg"} <= set(x)
    assert by_task["a_between"]["success"] is True and by_task["a_between"]["rotation_success"] is None
    assert by_task["b_center"]["success"] is False
    assert by_task["c_rot"]["position_success"] is None
    assert by_task["c_rot"]["rotation_deviation_deg"] == pytest.approx(120.0, abs=1e-3)
    assert "position: 1/2" in proc.stderr

    proc = subprocess.run(
        [sys.executable, "-m", "vlmpose_core.cli.main", "evaluate", str(tmp_path / "nothing")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1 and "is not a folder" in proc.stderr and "Traceback" not in proc.stderr


# ----------------------------------------------------------------------------- physical check


def test_physical_check_flags_floating_sunken_and_interpenetrating_targets():
    scene = tabletop_scene([Placement("mug", 0.0, 0.0), Placement("box", 0.3, 0.0)])
    assert physical_check(scene, "mug").ok is True
    poses = scene.initial_poses()
    lifted = poses["mug"].copy()
    lifted[1, 3] += 0.05
    check = physical_check(scene, "mug", {"mug": lifted})
    assert check.ok is False and check.supported is False
    sunk = poses["mug"].copy()
    sunk[1, 3] -= 0.02
    check = physical_check(scene, "mug", {"mug": sunk})
    assert check.ok is False and check.penetrating == "table" and check.above_support is False
    into_box = poses["mug"].copy()
    into_box[0, 3] += 0.25
    check = physical_check(scene, "mug", {"mug": into_box})
    assert check.ok is False and check.penetrating == "box"
    off = poses["mug"].copy()
    off[0, 3] += 2.0
    assert physical_check(scene, "mug", {"mug": off}).within_table is False


def test_open6dor_single_object_rotation_full_axis_and_unannotated_tasks(tmp_path):
    d = tmp_path / "task_refine_rot" / "upright" / "solo"
    (d / "output").mkdir(parents=True)
    config = {
        "rot_tag_level": 2,
        "rotation_instruction": "the cap of the bottle points right.",
        "init_obj_pos": [[0.5, 0.0, 0.1, 0, 0, 0, 1]],
        "anno_target": {"annotation": {"cap": {"quat": _quat_about("z", 30), "axis": "n", "stage": 1}}},
    }
    (d / "task_config_new5.json").write_text(json.dumps(config))
    (d / "output" / "result.json").write_text(
        json.dumps({"target_position": [0, 0, 0], "transform_matrix": rotation_about_axis("z", 70).tolist()})
    )
    line = score_task_folder(d)
    assert (line["track"], line["level"]) == ("rotation", 2)
    assert line["rotation_deviation_deg"] == pytest.approx(40.0, abs=1e-3)  # full orientation, not one axis
    assert line["success"] is True
    config["rotation_instruction"] = "lying flat."  # no annotation phrase occurs in it: skipped, as the reference does
    (d / "task_config_new5.json").write_text(json.dumps(config))
    line = score_task_folder(d)
    assert line["success"] is None and line["rotation_success"] is None and "skips" in line["note"]


def test_toward_goal_is_aimed_from_the_final_position():
    goal = RotationGoal("spout toward the cup", (RotationConstraint("spout", (1, 0, 0), (1, 0, 0), toward="cup"),))
    # the teapot moved: the cup is now to its +y side, so the spout must point +y, not the stored +x
    aimed = goal.aimed(Z, [0.5, -0.3, 0.1], {"cup": [0.5, 0.2, 0.15]})
    assert aimed.deviation_deg(rotation_about_axis("z", 90)) == pytest.approx(0.0, abs=1e-6)
    assert goal.deviation_deg(rotation_about_axis("z", 90)) == pytest.approx(90.0)
    assert RotationGoal.from_json(goal.to_json()) == goal

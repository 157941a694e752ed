"""`vlmpose evaluate --rules reference|corrected`: the reference evaluator's behaviour where we depart from it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from test_open6dor_criteria import _quat_about, _write_task
from vlmpose_core.cli.main import main as cli_main
from vlmpose_core.geometry.pose import rotation_about_axis


def evaluate(root, rules: str, capsys) -> tuple[dict[str, dict], str]:
    assert cli_main(["evaluate", str(root), "--rules", rules]) == 0
    captured = capsys.readouterr()
    lines = [json.loads(x) for x in captured.out.splitlines()]
    return {line["task"]: line for line in lines}, captured.err


def test_each_documented_departure_flips_the_verdict_it_names(tmp_path, capsys):
    tipped = _quat_about("x", 60)  # 45.5 degrees off after the move: int() truncation passes it
    _write_task(
        tmp_path,
        "truncated",
        tag="left",
        target_position=[0.5, -0.1, 0.1],
        transform=rotation_about_axis("x", -14.5),
        init_target_quat=tipped,
    )
    # refs at x 0.5 / 0.4, y 0.0 / 0.2; the target's y is between, its x is outside both ranges
    _write_task(
        tmp_path,
        "typo",
        tag="between",
        target_position=[0.3, 0.1, 0.1],
        transform=np.eye(3),
        track_dir="task_refine_pos",
    )
    _write_task(tmp_path, "missing", tag="behind", target_position=None, transform=None)  # origin is behind x=0.5
    skipped = _write_task(tmp_path, "skipped", tag="left", target_position=[0.5, 0.3, 0.1], transform=np.eye(3))
    config = json.loads((skipped / "task_config_new5.json").read_text())
    config["rotation_instruction"] = "lying flat."  # no annotation phrase: the rotation is skipped
    (skipped / "task_config_new5.json").write_text(json.dumps(config))
    full = tmp_path / "task_refine_rot" / "cap" / "delta"
    (full / "output").mkdir(parents=True)
    turned = _quat_about("z", 90)  # starts where the goal is; no move: final == goal, delta == identity
    (full / "task_config_new5.json").write_text(
        json.dumps(
            {
                "rot_tag_level": 1,
                "rotation_instruction": "the cap of the bottle points right.",
                "init_obj_pos": [[0.5, 0.0, 0.1, *turned]],
                "anno_target": {"annotation": {"cap": {"quat": turned, "axis": "n", "stage": 1}}},
            }
        )
    )
    (full / "output" / "result.json").write_text(
        json.dumps({"target_position": [0, 0, 0], "transform_matrix": np.eye(3).tolist()})
    )

    corrected, err_c = evaluate(tmp_path, "corrected", capsys)
    reference, err_r = evaluate(tmp_path, "reference", capsys)
    assert {line["rules"] for line in corrected.values()} == {"corrected"}
    assert {line["rules"] for line in reference.values()} == {"reference"}
    verdicts = {name: (corrected[name]["success"], reference[name]["success"]) for name in corrected}
    assert verdicts == {
        "truncated": (False, True),
        "typo": (True, False),
        "missing": (False, True),
        "skipped": (None, None),
        "delta": (True, False),
    }
    assert (
        corrected["truncated"]["rotation_deviation_deg"]
        == reference["truncated"]["rotation_deviation_deg"]
        == pytest.approx(45.5, abs=1e-3)
    )
    assert reference["delta"]["rotation_deviation_deg"] == pytest.approx(90.0, abs=1e-3)
    assert "result.json does not exist" in corrected["missing"]["error"] and reference["missing"]["error"] is None
    assert "as the reference does" in reference["missing"]["note"]
    # the reference's own rates: 6-DoF position counts every task twice, the skipped rotation too
    e = 1e-5
    assert (
        f"6dof (reference rules): all acc {2 / (2 + e):.4f}, pos acc {4 / (6 + e):.4f}, rot acc {2 / (2 + e):.4f}"
        in err_r
    )
    assert f"position (reference rules): all acc {0:.4f}, level2 acc {0:.4f}" in err_r
    assert "6dof: 0/2 succeeded (0.0%, corrected rules)" in err_c


def test_reference_rules_read_tags_as_written_and_matrices_as_scipy_does(tmp_path, capsys):
    # found by benchmarks/reference_side_by_side.py against the reference code: its position track
    # knows `behind` but not `back`, every track matches tags as written, and scipy refuses a
    # matrix whose determinant is not positive (the 180-degrees-about-x fallback), while it
    # projects a scaled rotation onto the rotation
    for tag in ("back", "Left"):
        _write_task(
            tmp_path,
            f"pos-{tag}",
            tag=tag,
            target_position=[0.4, -0.1, 0.1],
            transform=np.eye(3),
            track_dir="task_refine_pos",
        )
    _write_task(tmp_path, "6dof-back", tag="back", target_position=[0.4, 0.0, 0.1], transform=np.eye(3))
    _write_task(tmp_path, "zeros", tag="left", target_position=[0.5, -0.1, 0.1], transform=np.zeros((3, 3)))
    _write_task(tmp_path, "scaled", tag="left", target_position=[0.5, -0.1, 0.1], transform=1.5 * np.eye(3))
    corrected, _ = evaluate(tmp_path, "corrected", capsys)
    reference, _ = evaluate(tmp_path, "reference", capsys)
    verdicts = {name: (corrected[name]["success"], reference[name]["success"]) for name in corrected}
    assert verdicts == {
        "pos-back": (True, False),
        "pos-Left": (True, False),
        "6dof-back": (True, True),
        "zeros": (False, False),
        "scaled": (False, True),
    }
    assert reference["pos-back"]["level"] is None and corrected["pos-back"]["level"] == 0
    # identity: the target's z stays up (0 degrees); 180 about x turns it down (180 degrees)
    assert reference["zeros"]["rotation_deviation_deg"] == pytest.approx(180.0, abs=1e-3)
    assert reference["scaled"]["rotation_deviation_deg"] == pytest.approx(0.0, abs=1e-3)
    assert "not a rotation" in corrected["zeros"]["error"] and "not a rotation" in corrected["scaled"]["error"]

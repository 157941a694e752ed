"""The geometric truth on every step and in result.json: per constraint what holds and by how much, a failure
class per run, and result.json rewritten when it changes (a verdict flip included).

The kitchen scene: the mug starts 42.7 cm short of being right of the plate (clearance -42.7 cm) and is
already left of it; L (the mug's axis length) is 4 cm, so +1 unit along x moves it 4 cm to the right.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from openai_server import Reply, openai_server  # noqa: F401  (fixture: loopback OpenAI-compatible server)
from scripted_agent import NO, YES, action
from vlmpose_core.cli.main import main as cli_main
from command_lines import MUG_BY_PLATE, SMALL_VIEWS, run_argv

RIGHT = "put the mug to the right of the plate"
LEFT = "put the mug to the left of the plate"
FIXTURE = Path(__file__).parent / "fixtures" / "session_v1"


def run_vlm(kitchen_path, out, server, instruction, *replies, iterations=5, extra=()) -> dict:
    """``vlmpose run`` through litellm against the loopback server answering ``replies`` in order."""
    server.script(*(Reply(json.dumps(r)) if isinstance(r, dict) else r for r in replies))
    code = cli_main(
        run_argv(
            kitchen_path,
            instruction,
            out,
            "--model",
            "openai/test-vlm",
            "--api-base",
            server.url,
            *MUG_BY_PLATE,
            *SMALL_VIEWS,
            "--max-iterations",
            str(iterations),
            *extra,
        )
    )
    assert code in (0, 1)
    return json.loads((out / "result.json").read_text())


def steps_of(out: Path) -> list[dict]:
    return [e for e in map(json.loads, (out / "steps.jsonl").read_text().splitlines()) if e["event"] == "step"]


def constraint(truth: dict, kind: str) -> dict:
    return next(c for c in truth["constraints"] if c["kind"] == kind)


def test_a_yes_the_geometry_refutes_is_a_false_yes_with_its_clearance(kitchen_path, tmp_path, openai_server):
    result = run_vlm(kitchen_path, tmp_path / "out", openai_server, RIGHT, YES)
    assert result["status"] == "faithful" and result["failure"] == "false_yes"
    truth = result["truth"]
    assert truth["faithful"] is False and "clearance -42.7 cm" in truth["reason"]
    relation = constraint(truth, "relation")
    assert relation["name"] == "right of plate" and relation["ok"] is False
    assert relation["values"]["clearance_cm"] == pytest.approx(-42.7, abs=0.05) and relation["objects"] == ["plate"]
    assert {c["kind"] for c in truth["constraints"]} >= {"relation", "contact", "support"}
    (evaluate,) = steps_of(tmp_path / "out")
    assert evaluate["kind"] == "evaluate" and evaluate["answer"]["Faithfulness"] == "Yes"
    assert evaluate["truth"]["faithful"] is False and evaluate["truth"]["constraints"] == truth["constraints"]


def test_proposer_and_apply_steps_record_the_distance_before_and_after(kitchen_path, tmp_path, openai_server):
    result = run_vlm(kitchen_path, tmp_path / "out", openai_server, RIGHT, NO, action((3, 0, 0), "z", 0), iterations=1)
    assert result["status"] == "max_iterations" and result["failure"] == "iteration_limit"
    evaluate, propose, apply = steps_of(tmp_path / "out")
    before = evaluate["truth"]["distance"]
    assert before == pytest.approx((42.7 - 0.4) / 4, abs=0.01)  # short of the -0.4 cm allowed, in units of L
    # 3 units (12 cm) closer on the relation, but now 2 cm into the plate (0.4 cm allowed): + 1.6 / 4
    after = before - 3 + (2.0 - 0.4) / 4
    for step in (propose, apply):
        assert step["truth"]["distance"] == before
        assert step["distance_after"] == pytest.approx(after, abs=0.01)
    truth = result["truth"]
    assert truth["distance"] == apply["distance_after"]
    assert constraint(truth, "relation")["values"]["clearance_cm"] == pytest.approx(-42.7 + 12, abs=0.05)
    contact = constraint(truth, "contact")
    assert contact["text"] == "it interpenetrates the plate" and contact["values"]["depth_cm"] == pytest.approx(2.0)


def test_going_on_past_a_true_scene_is_a_false_no(kitchen_path, tmp_path, openai_server):
    result = run_vlm(kitchen_path, tmp_path / "out", openai_server, LEFT, NO, action((0, 0, 0), "z", 0), iterations=1)
    assert result["status"] == "max_iterations" and result["failure"] == "false_no"
    assert steps_of(tmp_path / "out")[0]["truth"]["faithful"] is True and result["truth"]["reason"] is None


def test_actions_that_end_farther_from_the_goal_are_a_regress(kitchen_path, tmp_path, openai_server):
    result = run_vlm(kitchen_path, tmp_path / "out", openai_server, RIGHT, NO, action((-2, 0, 0), "z", 0), iterations=1)
    assert result["failure"] == "regress"
    _, propose, apply = steps_of(tmp_path / "out")
    assert apply["distance_after"] > apply["truth"]["distance"] and propose["distance_after"] == apply["distance_after"]


def test_coming_back_to_a_pose_it_left_is_an_oscillation(kitchen_path, tmp_path, openai_server):
    there, back = action((1, 0, 0), "z", 0), action((-1, 0, 0), "z", 0)
    result = run_vlm(kitchen_path, tmp_path / "out", openai_server, RIGHT, NO, there, NO, back, NO, there, iterations=3)
    assert result["status"] == "max_iterations" and result["failure"] == "oscillation"


def _revisits_by_definition(poses, radius, turn) -> bool:
    def near(a, b):
        angle = np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1.0, 1.0)))
        return bool(np.linalg.norm(a[:3, 3] - b[:3, 3]) <= radius and angle <= turn)

    return any(
        near(poses[i], poses[j]) and not all(near(poses[i], poses[m]) for m in range(i + 1, j))
        for j in range(2, len(poses))
        for i in range(j - 1)
    )


def test_the_oscillation_check_is_its_definition():
    """The check runs on every result.json write (and, before, on each redraw of the viewer's status line):
    it is now O(N^2) in numpy instead of comparing every pair of poses with every pose between them (about
    a second per call in a 300-step run); here it must still say what that definition says."""
    from scipy.spatial.transform import Rotation

    from vlmpose_core.engine.results import revisits

    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(0, 9))
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, :3, 3] = rng.integers(0, 3, (n, 3)) * 0.05  # on a coarse grid: revisits happen
        poses[:, :3, :3] = Rotation.from_euler("z", rng.integers(0, 3, (n, 1)) * 20.0, degrees=True).as_matrix()
        assert revisits(poses, 0.06, 10.0) == _revisits_by_definition(poses, 0.06, 10.0)


def test_a_run_that_ends_faithful_and_true_has_no_failure(kitchen_path, tmp_path):
    out = tmp_path / "out"
    assert cli_main(run_argv(kitchen_path, RIGHT, out, "--model", "heuristic", *MUG_BY_PLATE, *SMALL_VIEWS)) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "faithful" and result["truth"]["faithful"] is True and result["failure"] is None
    assert all(c["ok"] for c in result["truth"]["constraints"])


def test_an_error_run_is_an_error_and_an_instruction_without_a_goal_is_unknown(kitchen_path, tmp_path, openai_server):
    result = run_vlm(
        kitchen_path, tmp_path / "bad", openai_server, RIGHT, Reply("no json here"), extra=("--reasks", "0")
    )
    assert result["status"] == "error" and result["failure"] == "error"
    result = run_vlm(kitchen_path, tmp_path / "vague", openai_server, "make the mug look nice", YES)
    assert result["status"] == "faithful" and result["failure"] is None
    assert result["truth"]["faithful"] is None and "cannot interpret the instruction" in result["truth"]["reason"]
    (evaluate,) = steps_of(tmp_path / "vague")
    assert evaluate["truth"]["faithful"] is None and evaluate["truth"]["reason"] == result["truth"]["reason"]


def test_result_json_follows_a_verdict_flip_and_the_next_steps(kitchen_path, tmp_path):
    """The viewer flips a verdict with Engine.override: result.json must not keep saying faithful."""
    from vlmpose_core.agents.registry import Engine

    out = tmp_path / "out"
    assert (
        cli_main(
            run_argv(
                kitchen_path,
                RIGHT,
                out,
                "--model",
                "heuristic",
                *MUG_BY_PLATE,
                *SMALL_VIEWS,
                "--max-iterations",
                "8",
            )
        )
        == 0
    )
    path = out / "result.json"
    assert json.loads(path.read_text())["status"] == "faithful"
    engine = Engine.open(out)
    try:
        engine.override(NO, by="person")  # the last Yes becomes a No: the run goes on
        flipped = json.loads(path.read_text())
        assert flipped["status"] == "stopped" and "next step would be propose" in flipped["error"]
        assert flipped["failure"] == "false_no" and flipped["truth"]["faithful"] is True  # a No to a true scene
        engine.step()  # the proposer answers
        after = json.loads(path.read_text())
        assert "next step would be apply" in after["error"]
        engine.run()
        final = json.loads(path.read_text())
        assert final == engine.result().to_json() and final["iterations"] == flipped["iterations"] + 1
    finally:
        engine.close()


def test_a_session_recorded_without_truth_opens_resumes_and_gets_its_truth(tmp_path):
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.scene.io import load_scene, sample_scene_path

    copy = tmp_path / "session"
    shutil.copytree(FIXTURE, copy)
    lines = (copy / "steps.jsonl").read_text().splitlines(keepends=True)
    assert not any("truth" in json.loads(line) for line in lines)
    (copy / "steps.jsonl").write_text("".join(lines[:-1]))  # the last evaluation is to run again
    engine = Engine.open(copy, scene=load_scene(sample_scene_path("tabletop_position")))
    try:
        assert engine.result().truth is not None  # derived for steps recorded without it
        engine.run()
    finally:
        engine.close()
    result = json.loads((copy / "result.json").read_text())
    assert result["status"] == "faithful" and result["truth"]["faithful"] is True and result["failure"] is None
    steps = steps_of(copy)
    assert "truth" not in steps[2] and steps[-1]["kind"] == "evaluate" and steps[-1]["truth"]["faithful"] is True


def test_compare_prints_both_sessions_by_iteration_and_marks_the_first_divergence(
    kitchen_path, tmp_path, openai_server, capsys
):
    step = action((3, 0, 0), "z", 0)
    run_vlm(kitchen_path, tmp_path / "A", openai_server, RIGHT, NO, step, NO, step, YES)
    run_vlm(kitchen_path, tmp_path / "B", openai_server, RIGHT, NO, step, YES)
    capsys.readouterr()
    assert cli_main(["compare", str(tmp_path / "A"), str(tmp_path / "B")]) == 0
    out = capsys.readouterr().out
    rows = {
        line.split("|")[2].strip(): [c.strip() for c in line.split("|")[1:-1]]
        for line in out.splitlines()
        if line.startswith("| ") and "---" not in line and " it " not in line
    }
    assert set(rows) == {"sel", "1", "2", "3"}
    one = rows["1"]
    assert one[0] == "" and one[2] == one[7] == "No"  # the same first iteration: not marked
    assert one[3] == one[8] == "no: right of plate, clearance -42.66 cm, offset 2 cm"
    assert one[4] == one[9] == "t [3, 0, 0], 0 deg about z" and int(one[5]) > 0 and float(one[6]) >= 0
    two = rows["2"]
    assert two[0] == ">>" and (two[2], two[7]) == ("No", "Yes")
    assert rows["3"][0] == "" and rows["3"][7] == "–"  # B ended at iteration 2
    assert "first divergence (>>): iteration 2, verdict" in out
    assert "failure false_yes" in out  # B stopped on a Yes the geometry refutes

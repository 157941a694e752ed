"""Session folders: round trip, resume after a kill mid-step, replay, result.json, and no key on disk."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from openai_server import openai_server  # noqa: F401  (fixture: loopback OpenAI-compatible server)
from scripted_agent import NO, ROLES, YES, action, scripted_engine
from vlmpose_core.cli.main import main as cli_main
from vlmpose_core.errors import VlmposeError
from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.session import Session
from vlmpose_core.engine.session_header import SESSION_VERSION
from waiting import wait_until
from command_lines import MUG_BY_PLATE, run_argv

TESTS = Path(__file__).resolve().parent


def test_round_trip_reopens_the_same_state(kitchen_scene, tmp_path):
    engine, agent = scripted_engine(
        kitchen_scene,
        {"evaluator": [NO, NO, YES], "proposer": [action((0.5, 0, 0), "z", 20)]},
        session_dir=tmp_path / "s",
    )
    result = engine.run()
    header = json.loads((tmp_path / "s" / "session.json").read_text())
    assert header["version"] == SESSION_VERSION == 3
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES})
    assert [r.to_json() for r in reopened.steps] == [r.to_json() for r in engine.steps]
    np.testing.assert_allclose(reopened.pose, result.final_pose)
    assert reopened.status == "faithful" and reopened.result().to_json() == result.to_json()
    ev = reopened.steps[0]
    assert "Is the current scene faithful" in ev.user and ev.raw and ev.attempts[0]["prompt_tokens"] == 10
    # images are PNG files with the pixels the model saw
    sent = agent.of_role("evaluator")[0].images
    session = Session.open(tmp_path / "s")
    for name, image in zip(ev.image_files, sent):
        assert (tmp_path / "s" / "images" / name).read_bytes()[:4] == b"\x89PNG"
        np.testing.assert_array_equal(session.read_image(name), image.pixels)
    assert (
        reopened.steps[2].pose_before == reopened.steps[1].pose_after
        and reopened.steps[2].pose_after != reopened.steps[2].pose_before
    )


def test_damaged_last_line_and_unknown_version(kitchen_scene, tmp_path):
    engine, agent = scripted_engine(
        kitchen_scene,
        {"evaluator": [NO], "proposer": [action((0.5, 0, 0))]},
        session_dir=tmp_path / "s",
        max_iterations=1,
    )
    engine.run()
    events = tmp_path / "s" / "steps.jsonl"
    with events.open("ab") as fh:
        fh.write(b'{"event": "step", "index": 3, "kin')  # a write cut short
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES})
    assert len(reopened.steps) == 3 and reopened.status == "max_iterations"
    header = json.loads((tmp_path / "s" / "session.json").read_text())
    header["version"] = 99
    (tmp_path / "s" / "session.json").write_text(json.dumps(header))
    with pytest.raises(VlmposeError, match="version 99"):
        Engine.open(tmp_path / "s", scene=kitchen_scene)
    with pytest.raises(VlmposeError, match="not a vlmpose session"):
        Engine.open(tmp_path / "nothing")


def test_replay_agent_repeats_a_recorded_session(kitchen_scene, tmp_path):
    engine, _ = scripted_engine(
        kitchen_scene,
        {"evaluator": [NO, NO, YES], "proposer": [action((0.5, 0, 0), "y", 40), action((0, 0, -0.3), "x", -15)]},
        session_dir=tmp_path / "rec",
    )
    recorded = engine.run()
    replay = Engine.create(
        kitchen_scene,
        engine.instruction,
        model=f"replay:{tmp_path / 'rec'}",
        config=engine.config,
        target="mug",
        related=["plate"],
    )
    again = replay.run()
    assert again.status == "faithful" and again.iterations == 2
    np.testing.assert_allclose(again.final_pose, recorded.final_pose)
    # a longer run than recorded runs out of answers: a clear step error
    longer = Engine.create(
        kitchen_scene,
        engine.instruction,
        model=f"replay:{tmp_path / 'rec'}",
        config=engine.config,
        target="mug",
        related=["plate"],
    )
    longer.set_agent("evaluator", f"replay:{tmp_path / 'rec'}")
    longer.step(answer=NO)  # a person answers the first evaluation: the replay queue is now one behind
    result = longer.run()
    assert result.status == "error" and "no more recorded proposer answers" in result.error


def _run_cli(*argv: str) -> int:
    return cli_main(["run", *argv])


def test_result_json_schema_and_no_key_written(kitchen_path, tmp_path, monkeypatch, openai_server):
    from openai_server import Reply

    secret = "sk-test-THIS-MUST-NOT-BE-WRITTEN-42"
    monkeypatch.setenv("FAKE_VLM_KEY", secret)
    openai_server.script(Reply(json.dumps(NO)), Reply(json.dumps(action((0.5, 0, 0), "z", 30))), Reply(json.dumps(YES)))
    out = tmp_path / "out"
    code = _run_cli(
        "--scene",
        str(kitchen_path),
        "--instruction",
        "put the mug to the left of the plate",
        "--model",
        "openai/test-vlm",
        "--api-base",
        openai_server.url,
        "--api-key-env",
        "FAKE_VLM_KEY",
        "--target",
        "mug",
        "--related",
        "plate",
        "--views",
        "2",
        "--size",
        "128",
        "--out",
        str(out),
    )
    assert code == 0
    assert openai_server.chat_requests  # the real litellm path was used
    result = json.loads((out / "result.json").read_text())
    assert set(result) == {
        "status",
        "error",
        "instruction",
        "model",
        "target",
        "related",
        "iterations",
        "initial_pose",
        "final_pose",
        "delta",
        "axis_length",
        "models",
        "calls",
        "truth",
        "failure",
    }
    assert result["status"] == "faithful" and result["error"] is None and result["iterations"] == 1
    assert result["model"] == "openai/test-vlm" and result["target"] == "mug" and result["related"] == ["plate"]
    init, final, delta = (np.array(result[k]) for k in ("initial_pose", "final_pose", "delta"))
    assert init.shape == final.shape == delta.shape == (4, 4)
    np.testing.assert_allclose(delta @ init, final, atol=1e-9)
    assert isinstance(result["axis_length"], float) and result["axis_length"] > 0
    assert [c["role"] for c in result["calls"]] == ["evaluator", "proposer", "evaluator"]
    for call in result["calls"]:
        assert set(call) == {"role", "model", "seconds", "prompt_tokens", "completion_tokens", "cost_usd"}
        assert call["prompt_tokens"] == 100 and call["seconds"] >= 0
    header = json.loads((out / "session.json").read_text())
    assert header["models"]["evaluator"]["options"]["api_key_env"] == "FAKE_VLM_KEY"
    for path in out.rglob("*"):
        if path.is_file():
            data = path.read_bytes()
            assert secret.encode() not in data, path
            assert b"authorization" not in data.lower(), path


def test_engine_never_writes_key_options(kitchen_scene, tmp_path):
    secret = "sk-inline-secret-777"
    engine = Engine.create(
        kitchen_scene,
        "put the mug to the left of the plate",
        model="heuristic",
        agent_options={
            "api_key_env": "SOME_VAR",
            "api_key": secret,
            "authorization": f"Bearer {secret}",
            "timeout": 5.0,
        },
        target="mug",
        related=["plate"],
        session_dir=tmp_path / "s",
    )
    engine.stop()
    text = "".join(p.read_text() for p in (tmp_path / "s").rglob("*") if p.is_file())
    assert secret not in text and "SOME_VAR" in text and '"timeout": 5.0' in text


def test_bad_run_input_is_one_clear_line(kitchen_path, tmp_path, capsys):
    code = _run_cli(
        "--scene", str(kitchen_path), "--instruction", "x", "--target", "saucer", "--out", str(tmp_path / "o")
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err[-1].startswith("vlmpose run: error: no object named 'saucer'")


def _spec(path: Path, **extra) -> Path:
    spec = {"answers": {"evaluator": [NO], "proposer": [action((0.3, 0, 0), "z", 15)]}, **extra}
    path.write_text(json.dumps(spec))
    return path


def test_resume_after_kill_mid_step(kitchen_path, tmp_path):
    marker = tmp_path / "marker"
    spec = _spec(tmp_path / "answers.json", delay=60.0, marker=str(marker), slow={"role": "proposer", "call": 1})
    out = tmp_path / "out"
    argv = [
        sys.executable,
        str(TESTS / "scripted_agent.py"),
        *run_argv(
            kitchen_path,
            "put the mug to the left of the plate",
            out,
            "--model",
            f"scripted:{spec}",
            *MUG_BY_PLATE,
            "--views",
            "2",
            "--size",
            "128",
            "--max-iterations",
            "3",
        ),
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    try:
        wait_until(lambda: marker.exists() or proc.poll() is not None, 60, what="the marker or the run's end")
        assert marker.exists(), proc.stderr.read().decode() if proc.poll() is not None else "no marker"
        assert marker.read_text().strip() == "proposer 1"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    before = (out / "steps.jsonl").read_text().splitlines()
    assert [json.loads(x)["kind"] for x in before if json.loads(x)["event"] == "step"] == [
        "evaluate",
        "propose",
        "apply",
        "evaluate",
    ]
    assert not (out / "result.json").exists()
    _spec(tmp_path / "answers.json")  # the rerun answers at once
    rerun = subprocess.run(argv, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    assert "resuming the session" in rerun.stderr and "at step 4" in rerun.stderr
    assert "step 4 propose (iteration 2/3) [scripted:" in rerun.stderr  # progress on stderr
    after = (out / "steps.jsonl").read_text().splitlines()
    assert after[: len(before)] == before  # nothing done before the kill was lost or redone
    kinds = [json.loads(x)["kind"] for x in after if json.loads(x)["event"] == "step"]
    assert kinds == ["evaluate", "propose", "apply"] * 3
    assert [json.loads(x)["index"] for x in after if json.loads(x)["event"] == "step"] == list(range(9))
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "max_iterations" and result["iterations"] == 3


def test_step_error_exits_non_zero_and_a_rerun_retries_it(kitchen_path, tmp_path, capsys):
    spec = tmp_path / "answers.json"
    spec.write_text(json.dumps({"answers": {"evaluator": [NO], "proposer": ["I would move it a bit to the left"]}}))
    out = tmp_path / "out"
    argv = (
        "--scene",
        str(kitchen_path),
        "--instruction",
        "put the mug to the left of the plate",
        "--model",
        f"scripted:{spec}",
        "--target",
        "mug",
        "--related",
        "plate",
        "--views",
        "2",
        "--size",
        "128",
        "--max-iterations",
        "1",
        "--out",
        str(out),
    )
    assert _run_cli(*argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("vlmpose run: error: the answer is not a JSON object")
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "error" and result["error"].startswith("the answer is not a JSON object")
    _spec(spec)
    assert _run_cli(*argv) == 0
    engine = Engine.open(out, scene=None)
    assert engine.status == "max_iterations" and set(engine.branch_heads()) == {0, 1}
    assert engine.steps[1].error and engine.chain()[-1].kind == "apply"


def test_open6dor_task_gets_its_prediction(sample_scene_paths, tmp_path):
    from vlmpose_core.scene.io import load_scene
    from open6dor_fixture import make_task_folder

    scene = load_scene(sample_scene_paths["tabletop_position"])
    task = make_task_folder(
        tmp_path / "task", scene, target="box", references=["bowl"], position_tag="left", size=(360, 240)
    )
    code = _run_cli(
        "--scene",
        str(task),
        "--instruction",
        "put the box to the left of the bowl",
        "--model",
        "heuristic",
        "--views",
        "2",
        "--size",
        "128",
        "--max-iterations",
        "1",
        "--out",
        str(tmp_path / "o"),
    )
    assert code == 0
    prediction = json.loads((task / "output" / "result.json").read_text())
    result = json.loads((tmp_path / "o" / "result.json").read_text())
    np.testing.assert_allclose(prediction["target_position"], np.array(result["final_pose"])[:3, 3], atol=1e-6)


def test_a_second_process_cannot_write_the_same_session(kitchen_scene, tmp_path):
    engine, _ = scripted_engine(kitchen_scene, {"evaluator": [YES]}, session_dir=tmp_path / "s")
    engine.step()
    code = (
        "import sys; from vlmpose_core.engine.session import Session; s = Session.open(sys.argv[1]); "
        "s.append({'event': 'stop', 'branch': 0, 'head': 0})"
    )
    busy = subprocess.run([sys.executable, "-c", code, str(tmp_path / "s")], capture_output=True, text=True)
    assert busy.returncode != 0 and "another process is writing the session" in busy.stderr
    engine.close()  # the lock goes with the writer; now the other process may write
    free = subprocess.run([sys.executable, "-c", code, str(tmp_path / "s")], capture_output=True, text=True)
    assert free.returncode == 0, free.stderr
    assert Engine.open(tmp_path / "s", scene=kitchen_scene).status == "stopped"

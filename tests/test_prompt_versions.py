"""Prompt versions: every step names the content hashes of the templates its prompt was filled from."""

from __future__ import annotations

import json

from scripted_agent import NO, ROLES, YES, action, scripted_engine
from vlmpose_core.engine.engine import Engine
from vlmpose_core.engine.prompts import default_template, template_version


def test_steps_name_the_versions_of_the_templates_they_used(kitchen_scene, tmp_path):
    engine, agent = scripted_engine(kitchen_scene, {"evaluator": [NO, YES], "proposer": [action((0.5, 0, 0))]},
                                    session_dir=tmp_path / "s")
    engine.set_template("evaluator", default_template("evaluator") + "\nBe strict.\n")
    engine.run()
    first, propose, apply, second = engine.steps
    shipped = {name: template_version(default_template(name)) for name in
               ("proposer", "axes_overlay", "axes_text", "memory_evaluation", "memory_action")}
    edited = template_version(default_template("evaluator") + "\nBe strict.\n")
    assert first.prompt_versions == {"evaluator": edited, "axes_text": shipped["axes_text"]}  # no memory yet
    assert propose.prompt_versions == {"proposer": shipped["proposer"], "axes_overlay": shipped["axes_overlay"]}
    assert apply.prompt_versions == {}
    assert second.prompt_versions == {"evaluator": edited, "axes_text": shipped["axes_text"],
                                      "memory_evaluation": shipped["memory_evaluation"],
                                      "memory_action": shipped["memory_action"]}
    assert edited != template_version(default_template("evaluator")) and len(edited) == 12
    lines = [json.loads(x) for x in (tmp_path / "s" / "steps.jsonl").read_text().splitlines()]
    steps = [e for e in lines if e["event"] == "step"]
    assert [e["v"] for e in steps] == [2] * 4 and steps[0]["prompt_versions"] == first.prompt_versions


def test_a_version_2_session_without_prompt_versions_still_opens(kitchen_scene, tmp_path):
    engine, agent = scripted_engine(kitchen_scene, {"evaluator": [NO, YES], "proposer": [action((0.5, 0, 0))]},
                                    session_dir=tmp_path / "s")
    engine.run()
    path = tmp_path / "s" / "steps.jsonl"
    old = []
    for line in path.read_text().splitlines():  # as the format-2 writer before versions wrote them
        event = json.loads(line)
        if event["event"] == "step":
            event.pop("prompt_versions")
            event["v"] = 1
        old.append(json.dumps(event))
    path.write_text("\n".join(old) + "\n")
    assert json.loads((tmp_path / "s" / "session.json").read_text())["version"] == 2
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES})
    assert [r.prompt_versions for r in reopened.steps] == [{}] * 4
    assert [r.answer for r in reopened.steps] == [r.answer for r in engine.steps]
    assert reopened.status == "faithful"

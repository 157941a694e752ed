"""Prompt versions: every step names the content hashes of the templates its prompt was filled from,
and the session keeps each text once, so `vlmpose prompts list --show` prints the exact text a step used."""

from __future__ import annotations

import json

import pytest

from scripted_agent import NO, ROLES, YES, ScriptedAgent, action, scripted_engine
from vlmpose_core.cli.main import main as cli_main
from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.prompts import default_template, template_version
from vlmpose_core.engine.events import StepEvent


@pytest.mark.parametrize("preset", ["paper", "default"])
def test_steps_name_the_versions_of_the_templates_they_used(kitchen_scene, tmp_path, preset):
    engine, agent = scripted_engine(
        kitchen_scene,
        {"evaluator": [NO, YES], "proposer": [action((0.5, 0, 0))]},
        session_dir=tmp_path / "s",
        preset=preset,
    )
    engine.set_template("evaluator", default_template("evaluator", preset) + "\nBe strict.\n")
    engine.run()
    first, propose, apply, second = engine.steps
    shipped = {
        name: template_version(default_template(name, preset))
        for name in (
            "proposer",
            "axes_overlay",
            "axes_text",
            "memory_evaluation",
            "memory_action",
            "unit",
            "relation_rules",
        )
    }
    # the default preset's one unit and its relation rules, in both roles
    unit = {} if preset == "paper" else {"unit": shipped["unit"], "relation_rules": shipped["relation_rules"]}
    edited = template_version(default_template("evaluator", preset) + "\nBe strict.\n")
    assert first.prompt_versions == {"evaluator": edited, "axes_text": shipped["axes_text"], **unit}  # no memory yet
    assert propose.prompt_versions == {"proposer": shipped["proposer"], "axes_overlay": shipped["axes_overlay"], **unit}
    assert apply.prompt_versions == {}
    assert second.prompt_versions == {
        "evaluator": edited,
        "axes_text": shipped["axes_text"],
        **unit,
        "memory_evaluation": shipped["memory_evaluation"],
        "memory_action": shipped["memory_action"],
    }
    assert edited != template_version(default_template("evaluator", preset)) and len(edited) == 12
    lines = [json.loads(x) for x in (tmp_path / "s" / "steps.jsonl").read_text().splitlines()]
    steps = [e for e in lines if e["event"] == "step"]
    assert [e["v"] for e in steps] == [StepEvent.model_fields["v"].default] * 4 and steps[0][
        "prompt_versions"
    ] == first.prompt_versions


def test_a_version_2_session_without_prompt_versions_still_opens(kitchen_scene, tmp_path):
    engine, agent = scripted_engine(
        kitchen_scene, {"evaluator": [NO, YES], "proposer": [action((0.5, 0, 0))]}, session_dir=tmp_path / "s"
    )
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
    header_path = tmp_path / "s" / "session.json"
    header = json.loads(header_path.read_text())
    spec = header["scene"].pop("spec", None)  # format 2 named the scene options as the command line did
    if spec is not None:
        header["scene"]["args"] = {
            **{k: v for k, v in spec.items() if k != "rgbd_options"},
            "rgbd_option": spec.get("rgbd_options", []),
        }
    header_path.write_text(json.dumps({**header, "version": 2}))
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES})
    assert [r.prompt_versions for r in reopened.steps] == [{}] * 4
    assert [r.answer for r in reopened.steps] == [r.answer for r in engine.steps]
    assert reopened.status == "faithful"


STRICT = default_template("evaluator") + "\nBe strict.\n"


def _events(path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_each_template_text_is_kept_once_before_its_first_step_and_shows_by_version(kitchen_scene, tmp_path, capsys):
    engine, agent = scripted_engine(
        kitchen_scene, {"evaluator": [NO, YES, YES], "proposer": [action((0.5, 0, 0))]}, session_dir=tmp_path / "s"
    )
    engine.set_template("evaluator", STRICT)
    engine.run()
    engine.set_template("evaluator", default_template("evaluator") + "\nNow lenient.\n")  # in use now, never used
    events = _events(tmp_path / "s" / "steps.jsonl")
    texts = [(i, e) for i, e in enumerate(events) if e["event"] == "template_text"]
    used = {v for e in events if e["event"] == "step" for v in e["prompt_versions"].values()}
    assert (
        sorted(e["version"] for _, e in texts) == sorted(used) and len(used) == 8
    )  # each once (with the unit and the relation rules)
    for i, e in texts:
        assert template_version(e["text"]) == e["version"]
        first_step = next(
            j for j, s in enumerate(events) if s["event"] == "step" and e["version"] in s["prompt_versions"].values()
        )
        assert i < first_step and events[first_step]["prompt_versions"][e["name"]] == e["version"]
    strict = template_version(STRICT)
    assert engine.template_texts[strict] == STRICT

    # reopened: the same texts; a step that reuses them writes none again, a new text is written once
    engine.close()
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES})
    assert reopened.template_texts == engine.template_texts
    reopened.set_template("evaluator", STRICT)
    reopened.rewind(3)
    reopened.step()
    assert len(_events(tmp_path / "s" / "steps.jsonl")) == len(events) + 3  # set_template, branch, the step only
    reopened.set_template("evaluator", STRICT + "Twice.\n")
    reopened.rewind(3)
    reopened.step()
    added = [e for e in _events(tmp_path / "s" / "steps.jsonl")[len(events) + 3 :] if e["event"] == "template_text"]
    assert [(e["name"], e["text"]) for e in added] == [("evaluator", STRICT + "Twice.\n")]
    reopened.close()

    # the CLI prints the exact text a step used, not the one in use now
    assert cli_main(["prompts", "list", str(tmp_path / "s"), "--show", strict]) == 0
    shown = capsys.readouterr()
    assert shown.out == STRICT and f"template 'evaluator', version {strict}" in shown.err
    assert cli_main(["prompts", "list", str(tmp_path / "s"), "--show", "0123456789ab"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no template text of version 0123456789ab" in err


def test_a_session_without_template_texts_opens_and_shows_only_shipped_versions(kitchen_scene, tmp_path, capsys):
    engine, agent = scripted_engine(
        kitchen_scene, {"evaluator": [NO, YES], "proposer": [action((0.5, 0, 0))]}, session_dir=tmp_path / "s"
    )
    engine.set_template("evaluator", STRICT)
    engine.run()
    engine.close()
    path = tmp_path / "s" / "steps.jsonl"
    kept = [line for line in path.read_text().splitlines() if json.loads(line)["event"] != "template_text"]
    path.write_text("\n".join(kept) + "\n")  # as written before texts were kept
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES})
    assert reopened.template_texts == {} and reopened.status == "faithful"
    assert [r.prompt_versions for r in reopened.steps] == [r.prompt_versions for r in engine.steps]
    reopened.close()
    assert cli_main(["prompts", "list", str(tmp_path / "s"), "--show", template_version(STRICT)]) == 1
    assert "sessions recorded before texts were kept" in capsys.readouterr().err
    shipped = template_version(default_template("proposer"))
    assert cli_main(["prompts", "list", str(tmp_path / "s"), "--show", shipped]) == 0
    assert capsys.readouterr().out == default_template("proposer")


def test_a_kept_text_with_a_redacted_key_says_it_differs_from_what_the_model_saw(kitchen_scene, tmp_path, capsys):
    """Sessions never hold a key, so a key-shaped string in a template is redacted in the kept text;
    --show says so rather than passing that text off as the version the step names."""
    keyed = default_template("evaluator") + "\nNever print sk-proj-abcdefghijklmnopqrstuvwxyz0123456789ABCD.\n"
    from scripted_agent import small_config

    prompts = tmp_path / "prompts"
    prompts.mkdir()
    (prompts / "evaluator.txt").write_text(keyed)  # a template folder (--prompts), read as written
    agent = ScriptedAgent({"evaluator": [YES]})
    engine = Engine.create(
        kitchen_scene,
        "put the mug to the left of the plate",
        model="scripted",
        agents={r: agent for r in ROLES},
        config=small_config(),
        target="mug",
        related=["plate"],
        session_dir=tmp_path / "s",
        prompt_dir=prompts,
    )
    engine.run()
    assert engine.steps[0].prompt_versions["evaluator"] == template_version(keyed)
    engine.close()
    assert "sk-proj-" not in (tmp_path / "s" / "steps.jsonl").read_text()
    version = template_version(keyed)
    assert cli_main(["prompts", "list", str(tmp_path / "s"), "--show", version]) == 0
    shown = capsys.readouterr()
    assert "sk-proj-" not in shown.out and template_version(shown.out) != version
    assert "differs from the one the model saw where a key-shaped string was redacted" in shown.err
    assert cli_main(["prompts", "list", str(tmp_path / "s"), "--show", template_version(STRICT)]) == 1
    capsys.readouterr()

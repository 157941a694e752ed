"""The event log is the engine's state: what a live engine did, a reopened one shows exactly.

Every command of the engine records one typed event and applies it with the one reducer
(``events.apply_event``); reopening applies the same events. These tests drive a real engine
on the kitchen scene (real renderer, tiny images) and compare it with its reopened twin.
"""

from __future__ import annotations

import json
import random
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from vlmpose_core.engine import events
from vlmpose_core.engine.agent import Agent
from vlmpose_core.errors import VlmposeError
from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from vlmpose_core.scene.io import load_scene, sample_scene_path
from vlmpose_core.engine.vocab import ROLES

FIXTURE = Path(__file__).parent / "fixtures" / "session_v1"
DOCS = Path(__file__).resolve().parents[1] / "docs" / "ARCHITECTURE.md"


class RandomAgent(Agent):
    """Plays every role with seeded random (valid) answers; only ``respond`` is written (the base class parses)."""

    def __init__(self, seed: int, name: str = "random", yes: float = 0.3) -> None:
        self.rng = random.Random(seed)
        self.name, self.yes = name, yes

    def respond(self, request):
        n = len(request.images)
        if request.kind == "view_choice":
            return {"Image number": self.rng.randint(1, n), "Reasoning": "any view"}
        if request.kind == "target_selection":
            labels = sorted(request.state.labels)
            target = self.rng.choice(labels)
            return {"Target label": target, "Related labels": [x for x in labels if x != target][:1]}
        if request.kind == "evaluator":
            return {
                "Faithfulness": "Yes" if self.rng.random() < self.yes else "No",
                "Image number": self.rng.randint(1, n),
            }
        t = [round(self.rng.uniform(-1, 1), 3) for _ in range(3)]
        if request.kind == "proposer_euler":
            return {"Translation": t, "Rotation": [self.rng.choice([0, 15, -30]) for _ in range(3)]}
        return {
            "Translation": t,
            "Dominant rotation axis": self.rng.choice("xyz"),
            "Angle": self.rng.choice([0, 20, -45]),
        }


def snapshot(engine: Engine) -> dict:
    """Everything a user can see of an engine's state, as plain data."""
    result = engine.result().to_json()
    for call in result["calls"]:
        call.pop("seconds")
    return {
        "steps": [r.to_json() for r in engine.steps],
        "branches": [(b.branch, b.base, b.from_step) for b in engine.branches],
        "position": (engine.branch, engine.head),
        "stops": dict(engine._log_state.stops),
        "step_templates": dict(engine._log_state.step_templates),
        "models": engine.models,
        "templates": dict(engine.prompts.overrides),
        "config": engine.config.to_json(),
        "renames": dict(engine._log_state.renames),
        "abandoned": [r.index for r in engine.abandoned],
        "template_texts": engine.template_texts,
        "names": list(engine.scene.names),
        "chain": [r.index for r in engine.chain()],
        "status": engine.status,
        "error": engine.error,
        "target": engine.target,
        "pose": None if engine.pose is None else np.round(engine.pose, 12).tolist(),
        "next": engine.next_step(),
        "result": result,
    }


def reopened(engine: Engine, agent: Agent) -> Engine:
    engine.close()
    return Engine.open(
        engine.session_dir, scene=load_scene(sample_scene_path("kitchen")), agents={r: agent for r in ROLES}
    )


def new_engine(tmp_path: Path, agent: Agent, **kw) -> Engine:
    config = LoopConfig(views=2, size=64, max_iterations=3)
    return Engine.create(
        load_scene(sample_scene_path("kitchen")),
        "put the mug to the left of the plate",
        agents={r: agent for r in ROLES},
        config=config,
        session_dir=tmp_path / "s",
        **kw,
    )


@pytest.mark.parametrize(
    "command",
    [
        "step",
        "override",
        "rewind",
        "checkout",
        "stop",
        "resume",
        "set_agent",
        "set_template",
        "step_templates",
        "config",
        "rename",
        "abandoned",
    ],
)
def test_each_event_type_replays_to_the_same_state(tmp_path, command):
    agent = RandomAgent(1, yes=0.0)
    engine = new_engine(tmp_path, agent, target="mug", related=["plate"])
    if command == "rename":
        engine.rename_object("plate", "dish")
    for _ in range(2):
        engine.step()
    if command == "override":
        engine.override({"Translation": [0.2, 0, 0], "Dominant rotation axis": "z", "Angle": 15})  # before apply
    elif command == "rewind":
        engine.rewind(1)
    elif command == "checkout":
        engine.rewind(1)
        engine.checkout(0)
    elif command in ("stop", "resume"):
        engine.stop("paused by the test")
        if command == "resume":
            assert engine.resume()
    elif command == "set_agent":
        engine.set_agent("evaluator", RandomAgent(2, name="second", yes=0.0))
    elif command == "set_template":
        engine.set_template("evaluator", engine.template("evaluator") + "\nBe strict.")
    elif command == "step_templates":
        engine.set_step_templates({"proposer": engine.template("proposer") + "\nSmall moves only."})
    elif command == "config":
        engine.set_config(max_iterations=4)
    elif command == "abandoned":
        engine._record(events.AbandonedEvent(step=engine.steps[-1].to_json()))
        engine.stop("abandoned by the test")
    live = snapshot(engine)
    assert snapshot(reopened(engine, agent)) == live
    kinds = [json.loads(line)["event"] for line in (tmp_path / "s" / "steps.jsonl").read_text().splitlines()]
    assert {"rewind": "branch"}.get(command, command) in kinds  # the command wrote its own event


def test_two_hundred_random_commands_replay_to_the_same_state(tmp_path):
    rng = random.Random(7)
    agent = RandomAgent(3)
    engine = new_engine(tmp_path, agent)
    applied, refused = 0, 0
    for _ in range(200):
        command = rng.choice(
            ["step"] * 6
            + [
                "override",
                "rewind",
                "checkout",
                "stop",
                "resume",
                "set_agent",
                "set_template",
                "step_templates",
                "config",
                "continue",
                "rename",
            ]
        )
        try:
            if command == "step":
                engine.step()
            elif command == "override":
                head = engine.steps[engine.head] if engine.head is not None else None
                if head is not None and head.kind == "evaluate":
                    engine.override({"Faithfulness": rng.choice(["Yes", "No"]), "Image number": 1})
                else:
                    engine.override({"Translation": [0.1, 0, 0], "Dominant rotation axis": "y", "Angle": 10})
            elif command == "rewind":
                engine.rewind(rng.randrange(max(len(engine.steps), 1)))
            elif command == "checkout":
                engine.checkout(rng.randrange(len(engine.branches)))
            elif command == "stop":
                engine.stop("random stop")
            elif command == "resume":
                engine.resume()
            elif command == "set_agent":
                engine.set_agent(rng.choice(list(ROLES) + ["all"]), RandomAgent(rng.randrange(99), name=agent.name))
            elif command == "set_template":
                engine.set_template("evaluator", rng.choice([None, engine.template("evaluator") + "\nLook twice."]))
            elif command == "step_templates":
                engine.set_step_templates(rng.choice([None, {"evaluator": "Is it right? {instruction}"}]))
            elif command == "config":
                engine.set_config(max_iterations=rng.randint(1, 4), euler=rng.random() < 0.3)
            elif command == "continue":
                engine.continue_run()
            elif command == "rename":
                engine.rename_object(rng.choice(engine.scene.movable_names), f"thing {rng.randrange(5)}")
            applied += 1
        except VlmposeError:
            refused += 1  # a command the state does not allow: nothing is recorded
    assert applied > 120 and len(engine.steps) > 40 and len(engine.branches) > 3
    live = snapshot(engine)
    assert snapshot(reopened(engine, agent)) == live


def test_version_1_session_resumes_and_finishes(tmp_path):
    copy = tmp_path / "v1"
    shutil.copytree(FIXTURE, copy)
    lines = (copy / "steps.jsonl").read_text().splitlines(keepends=True)
    (copy / "steps.jsonl").write_text("".join(lines[:-1]))  # as if the process died before the last evaluation
    engine = Engine.open(copy, scene=load_scene(sample_scene_path("tabletop_position")))
    assert engine.next_step()[0] == "evaluate" and engine.config.views == 3 and engine.config.size == 96
    records = list(engine.stream())
    assert [r.kind for r in records] == ["evaluate"] and engine.status == "faithful"
    engine.close()
    again = Engine.open(copy, scene=load_scene(sample_scene_path("tabletop_position")))
    assert [r.kind for r in again.chain()][-2:] == ["apply", "evaluate"] and again.status == "faithful"
    assert json.loads((copy / "session.json").read_text())["version"] == 1  # the header is not rewritten


@pytest.mark.parametrize(
    "damage, words",
    [
        (lambda rec: {**rec, "index": "abc"}, "index"),
        (lambda rec: {"event": "override", "step": 99, "answer": {"Faithfulness": "Yes"}}, "step 99"),
        (lambda rec: {**rec, "kind": "dance"}, "kind"),
    ],
)
def test_a_damaged_event_is_one_line_naming_the_file_and_line(tmp_path, damage, words):
    copy = tmp_path / "v1"
    shutil.copytree(FIXTURE, copy)
    path = copy / "steps.jsonl"
    lines = path.read_text().splitlines()
    lines[2] = json.dumps(damage(json.loads(lines[2])))
    path.write_text("\n".join(lines) + "\n")
    before = path.read_bytes()
    with pytest.raises(VlmposeError) as info:
        Engine.open(copy, scene=load_scene(sample_scene_path("tabletop_position")))
    message = str(info.value)
    assert "\n" not in message and "steps.jsonl line 3" in message and words in message
    assert path.read_bytes() == before


def test_unknown_event_types_are_skipped(tmp_path):
    copy = tmp_path / "v1"
    shutil.copytree(FIXTURE, copy)
    with open(copy / "steps.jsonl", "a") as fh:
        fh.write(json.dumps({"event": "from_the_future", "v": 9}) + "\n")
    engine = Engine.open(copy, scene=load_scene(sample_scene_path("tabletop_position")))
    assert engine.status == "faithful"


def test_a_custom_agent_is_named_in_records_and_result(tmp_path):
    class Nodder(Agent):  # no name, no boilerplate: the class name is the model name
        def respond(self, request):
            return {"Faithfulness": "Yes", "Image number": 1, "Reasoning": "fine"}

    engine = Engine.create(
        load_scene(sample_scene_path("kitchen")),
        "put the mug to the left of the plate",
        agents={"evaluator": Nodder()},
        config=LoopConfig(views=2, size=64),
        target="mug",
        related=["plate"],
        session_dir=tmp_path / "s",
    )
    result = engine.run()
    assert engine.chain()[-1].model == "Nodder"
    assert result.model == "Nodder" and result.models == {"evaluator": ["Nodder"]}
    engine.write_result()
    written = json.loads((tmp_path / "s" / "result.json").read_text())
    assert written["model"] == "Nodder" and written["models"] == {"evaluator": ["Nodder"]}
    assert json.loads((tmp_path / "s" / "session.json").read_text())["models"]["evaluator"]["model"] == "Nodder"


def test_result_names_the_models_actually_called_per_role(tmp_path):
    engine = new_engine(tmp_path, RandomAgent(4, name="first", yes=0.0), target="mug", related=["plate"])
    engine.step()  # evaluate, by "first"
    engine.set_agent("all", "heuristic")
    engine.set_agent("evaluator", RandomAgent(5, name="second", yes=0.0))
    result = engine.run()
    assert result.models["evaluator"][:2] == ["first", "second"]
    assert set(result.models) <= {"evaluator", "proposer"}
    assert "view_choice" not in result.models  # the target was given: selection never called a model


def test_architecture_doc_lists_every_event_type():
    text = DOCS.read_text()
    section = text[text.index("## Session events") :]
    section = section[: section.index("\n## ", 3)] if "\n## " in section[3:] else section
    documented = set(re.findall(r"^\| `([a-z_]+)` \|", section, re.M))
    assert documented == set(events.EVENT_TYPES)


def test_live_and_reopened_agree_on_options_keys_and_custom_agents(tmp_path, monkeypatch):
    """What is not written (a key option, a Path) stays live only; an echoed key is redacted live too."""
    monkeypatch.setenv("FAKE_PROVIDER_API_KEY", "sk-test-0123456789abcdefghijklmnop")

    class Echo(RandomAgent):
        def respond(self, request):
            answer = super().respond(request)
            return {**answer, "Reasoning": "my key is sk-test-0123456789abcdefghijklmnop"}

    agent = Echo(8, yes=0.0)
    engine = new_engine(tmp_path, agent, target="mug", related=["plate"])
    engine.set_agent("proposer", Echo(9, name="other", yes=0.0), api_key="sk-live-secret-value-123456789012", timeout=7)
    engine.step(), engine.step()
    assert "sk-test" not in engine.steps[0].answer.reasoning  # applied as written: redacted
    live = snapshot(engine)
    again = reopened(engine, agent)
    assert snapshot(again) == live
    assert again.agent("evaluator") is agent  # the caller's agents are kept through a replayed set_agent
    assert "api_key" not in again.models["proposer"]["options"]
    assert "sk-live" not in (tmp_path / "s" / "steps.jsonl").read_text()


def test_a_scene_renamed_before_a_reset_reopens_from_a_fresh_load(tmp_path):
    """The viewer's Reset makes a new engine on the renamed scene (``engine.scene``): the new session
    records the loaded names and the renames, so it reopens from the file (and from the renamed scene)."""
    scene = load_scene(sample_scene_path("kitchen"))
    first = Engine.create(
        scene, "put the cup to the left of the dish", config=LoopConfig(views=2, size=64), session_dir=tmp_path / "a"
    )
    first.rename_object("mug", "cup")
    first.rename_object("plate", "dish")
    first.close()
    renamed = first.scene
    second = Engine.create(
        renamed,
        "put the cup to the left of the dish",
        config=LoopConfig(views=2, size=64),
        target="cup",
        related=["dish"],
        session_dir=tmp_path / "b",
    )
    second.run()
    live = snapshot(second)
    second.close()
    fresh = Engine.open(tmp_path / "b", scene=load_scene(sample_scene_path("kitchen")))
    assert snapshot(fresh) == live and fresh.target == "cup"
    fresh.close()
    in_place = Engine.open(tmp_path / "b", scene=renamed)  # the renamed scene itself
    assert in_place.target == "cup" and "cup" in in_place.scene.names and "cup" in renamed.names


def test_swapped_names_before_a_reset_record_the_target_the_user_meant(tmp_path):
    scene = load_scene(sample_scene_path("kitchen"))
    mug_pose = scene["mug"].pose.copy()
    first = Engine.create(
        scene, "put the plate left of the mug", config=LoopConfig(views=2, size=64), session_dir=tmp_path / "a"
    )
    for old, new in (("mug", "tmp"), ("plate", "mug"), ("tmp", "plate")):
        first.rename_object(old, new)
    first.close()
    second = Engine.create(
        first.scene,
        "put the plate left of the mug",
        config=LoopConfig(views=2, size=64),
        target="plate",
        related=["mug"],
        session_dir=tmp_path / "b",
    )  # plate: the loaded mug
    assert second.target == "plate" and second.given_related == ["mug"]
    second.close()
    fresh = Engine.open(tmp_path / "b", scene=load_scene(sample_scene_path("kitchen")))
    assert fresh.target == "plate" and fresh.given_related == ["mug"]
    np.testing.assert_allclose(fresh.scene["plate"].pose, mug_pose)
    fresh.close()


@pytest.mark.parametrize("changes", [{"views": "abc"}, {"bogus": 1}, {"size": None}, {"max_iterations": 2.5}])
def test_bad_config_changes_are_refused_in_one_line_and_not_recorded(tmp_path, changes):
    engine = new_engine(tmp_path, RandomAgent(1))
    before = (tmp_path / "s" / "steps.jsonl").read_bytes()
    with pytest.raises(VlmposeError) as info:
        engine.set_config(**changes)
    assert "\n" not in str(info.value) and next(iter(changes)) in str(info.value)
    assert (tmp_path / "s" / "steps.jsonl").read_bytes() == before


def test_an_emptied_api_base_is_removed_from_the_role(tmp_path):
    engine = new_engine(tmp_path, RandomAgent(1))
    engine.set_agent("evaluator", "heuristic", api_base="http://127.0.0.1:1234/v1")
    assert engine.models["evaluator"]["options"]["api_base"] == "http://127.0.0.1:1234/v1"
    engine.set_agent("evaluator", "heuristic", api_base=None)  # the viewer's API base field left empty
    assert "api_base" not in engine.models["evaluator"]["options"]
    assert "api_base" not in engine.agent_options("evaluator")
    assert "api_base" not in reopened(engine, RandomAgent(1)).models["evaluator"]["options"]


def test_what_a_reader_holds_is_never_changed_by_later_events(tmp_path):
    """A reader on another thread (the viewer) holds the step list, a record or the prompts while the engine
    goes on: each event makes new state, so what it holds stays as it was; records cannot be edited."""
    import dataclasses

    engine = Engine.create(
        load_scene(sample_scene_path("kitchen")),
        "put the mug to the left of the plate",
        config=LoopConfig(views=2, size=64, max_iterations=1),
        target="mug",
        related=["plate"],
        session_dir=tmp_path / "s",
    )
    steps, prompts = engine.steps, engine.prompts
    first = engine.step()  # evaluate
    assert steps == [] and engine.steps == [first]  # the list held before the step is that moment's
    engine.set_template("evaluator", engine.template("evaluator") + "\nLook twice.")
    assert "Look twice." not in prompts.text("evaluator", engine.config.preset)  # the PromptSet held: unchanged
    assert "Look twice." in engine.template("evaluator")
    engine.override({"Faithfulness": "No" if first.faithful else "Yes", "Image number": 1, "Reasoning": "by hand"})
    assert engine.steps[0].overridden and not first.overridden  # the record held keeps its answer
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.error = "edited"  # type: ignore[misc]
    reopened = Engine.open(tmp_path / "s")
    assert reopened.steps[0].to_json() == engine.steps[0].to_json()
    reopened.close()
    engine.close()

"""The engine's protocol on the real kitchen scene and the real renderer, with scripted answers."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from scripted_agent import NO, ROLES, YES, ScriptedAgent, action, scripted_engine, small_config
from vlmpose_core.errors import StepError, VlmposeError
from vlmpose_core.agents.registry import Engine
from vlmpose_core.render.renderer import Renderer


def test_stops_on_yes_without_calling_the_proposer(kitchen_scene):
    engine, agent = scripted_engine(kitchen_scene, {"evaluator": [NO, YES], "proposer": [action((0.5, 0, 0))]})
    records = list(engine.stream())
    assert [r.kind for r in records] == ["evaluate", "propose", "apply", "evaluate"]
    result = engine.result()
    assert result.status == "faithful" and result.iterations == 1
    assert [c["role"] for c in result.calls] == ["evaluator", "proposer", "evaluator"]
    assert engine.pending() is None and engine.done


def test_max_iterations_ends_after_last_action_without_evaluating(kitchen_scene):
    engine, agent = scripted_engine(
        kitchen_scene, {"evaluator": [NO], "proposer": [action((0.1, 0, 0))]}, max_iterations=2
    )
    result = engine.run()
    assert result.status == "max_iterations" and result.iterations == 2
    assert len(agent.of_role("evaluator")) == 2 and len(agent.of_role("proposer")) == 2
    assert engine.chain()[-1].kind == "apply"
    # the optional final check evaluates the last pose once more
    engine2, agent2 = scripted_engine(
        kitchen_scene,
        {"evaluator": [NO, NO, YES], "proposer": [action((0.1, 0, 0))]},
        max_iterations=2,
        final_check=True,
    )
    assert engine2.run().status == "faithful"
    assert len(agent2.of_role("evaluator")) == 3 and len(agent2.of_role("proposer")) == 2


def test_selection_names_target_and_related_from_labels(kitchen_scene):
    agent = ScriptedAgent(
        {
            "view_choice": [{"Image number": 2, "Reasoning": "clear"}],
            "target_selection": [{"Target label": 2, "Related labels": [1], "Reasoning": "r"}],
            "evaluator": [YES],
        }
    )
    engine = Engine.create(
        kitchen_scene,
        "move the bowl next to the teapot",
        agents={r: agent for r in ROLES},
        config=small_config(views=3),
    )
    pending = engine.pending()
    assert pending.kind == "select_view" and len(pending.images) == 3
    assert pending.request.limits.n_images == 3 and "1 to 3" in pending.prompt
    engine.step()
    pending = engine.pending()
    assert pending.kind == "select_target" and len(pending.images) == 1 and pending.labels
    labels = dict(pending.labels)
    engine.run()
    assert engine.target == labels[2] and engine.related == [labels[1]]
    # the selection camera is the chosen view's camera
    chosen = engine.steps[0].cameras[1]
    np.testing.assert_allclose(engine.steps[1].cameras[0]["cam_to_world"], chosen["cam_to_world"])


def test_unknown_target_is_one_clear_error(kitchen_scene):
    with pytest.raises(VlmposeError, match="no object named 'saucer'.*its objects are: table, teapot"):
        scripted_engine(kitchen_scene, {}, target="saucer")


def test_an_override_leaves_the_record_a_reader_holds_as_it_was(kitchen_scene):
    engine, _ = scripted_engine(
        kitchen_scene, {"evaluator": [NO], "proposer": [action((1, 0, 0), "z", 10)]}, max_iterations=1
    )
    engine.step()
    proposed = engine.step()  # e.g. what the viewer drew
    overridden = engine.override(action((0, 0, -1), "y", -90, reasoning="typed by a person"))
    assert proposed.override is None and list(proposed.answer.translation) == [1.0, 0.0, 0.0]
    assert overridden is engine.steps[proposed.index] and overridden is not proposed
    assert list(overridden.answer.translation) == [0.0, 0.0, -1.0]
    assert list(overridden.override.replaced.translation) == [1.0, 0.0, 0.0]


def test_override_replaces_the_applied_action_and_is_recorded(kitchen_scene, tmp_path):
    engine, agent = scripted_engine(
        kitchen_scene,
        {"evaluator": [NO], "proposer": [action((1, 0, 0), "z", 10)]},
        max_iterations=1,
        session_dir=tmp_path / "s",
    )
    engine.step()  # evaluate
    engine.step()  # propose (model says +x)
    mine = action((0, 0, -1), "y", -90, reasoning="typed by a person")
    rec = engine.override(mine)
    assert list(rec.override.replaced.translation) == [1.0, 0.0, 0.0]
    applied = engine.step()
    assert applied.kind == "apply" and list(applied.answer.translation) == [0.0, 0.0, -1.0]
    # the pose moved by the person's action: -L along z, -90 degrees about y
    init = kitchen_scene["mug"].pose
    box = kitchen_scene["mug"].world_aabb()
    b = (box[0] + box[1]) / 2
    ry = np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]])  # -90 degrees about y: +x goes to +z
    expected_origin = ry @ (init[:3, 3] - b) + b + np.array([0, 0, -engine.axis_length])
    np.testing.assert_allclose(engine.pose[:3, 3], expected_origin, atol=1e-9)
    np.testing.assert_allclose(engine.pose[:3, :3], ry @ init[:3, :3], atol=1e-9)
    memory = engine.memory()
    assert "replaced by a person: yes" in memory[-1].text and "typed by a person" in memory[-1].text
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES})
    assert list(reopened.steps[1].override.answer.translation) == [0.0, 0.0, -1.0]
    np.testing.assert_allclose(reopened.pose, engine.pose)


def test_override_of_a_pending_apply_and_of_a_verdict(kitchen_scene):
    engine, _ = scripted_engine(kitchen_scene, {"evaluator": [NO], "proposer": [action((1, 0, 0))]})
    engine.step()
    engine.override(YES)  # a person says the scene is already fine
    assert engine.pending() is None and engine.status == "faithful"
    engine2, _ = scripted_engine(kitchen_scene, {"evaluator": [NO], "proposer": [action((1, 0, 0))]})
    engine2.step(), engine2.step()
    assert engine2.pending().kind == "apply" and list(engine2.pending().action.translation) == [1.0, 0.0, 0.0]
    rec = engine2.step(answer=action((0, 0.5, 0)))
    assert rec.override.by == "person" and list(rec.override.replaced.translation) == [1.0, 0.0, 0.0]
    assert engine2.pose[1, 3] == pytest.approx(kitchen_scene["mug"].pose[1, 3] + 0.5 * engine2.axis_length)


def test_rewind_opens_a_branch_and_keeps_the_old_one(kitchen_scene, tmp_path):
    engine, agent = scripted_engine(
        kitchen_scene,
        {"evaluator": [NO], "proposer": [action((1, 0, 0))]},
        max_iterations=2,
        session_dir=tmp_path / "s",
    )
    first = engine.run()
    old_pose = first.final_pose.copy()
    branch = engine.rewind_to_iteration(2)
    assert branch == 1 and engine.iterations == 1
    agent.answers["proposer"] = [action((0, 0, 1))]
    agent._count["proposer"] = 0
    second = engine.run()
    assert second.iterations == 2
    assert not np.allclose(second.final_pose, old_pose)
    heads = engine.branch_heads()
    assert set(heads) == {0, 1}
    np.testing.assert_allclose(engine.chain(heads[0])[-1].pose_after, old_pose)
    # both branches survive a reopen, and the current one is the new branch
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES})
    assert reopened.branch == 1 and set(reopened.branch_heads()) == {0, 1}
    np.testing.assert_allclose(reopened.pose, second.final_pose)
    reopened.checkout(0)
    np.testing.assert_allclose(reopened.pose, old_pose)


def test_no_multiview_sends_the_selection_view_only(kitchen_scene):
    agent = ScriptedAgent(
        {
            "view_choice": [{"Image number": 2, "Reasoning": "clear"}],
            "target_selection": [{"Target label": 1, "Related labels": [], "Reasoning": "r"}],
            "evaluator": [NO],
            "proposer": [action((0.5, 0, 0))],
        }
    )
    engine = Engine.create(
        kitchen_scene,
        "move it",
        agents={r: agent for r in ROLES},
        config=small_config(views=3, multiview=False, max_iterations=2),
    )
    engine.run()
    evals = agent.of_role("evaluator")
    assert len(evals) == 2 and all(len(r.images) == 1 for r in evals)
    chosen = engine.steps[0].cameras[1]["cam_to_world"]
    for r in evals:
        np.testing.assert_allclose(r.state.cameras[0].cam_to_world, chosen)
    # the default sends K views
    engine2, agent2 = scripted_engine(kitchen_scene, {"evaluator": [YES]}, views=3)
    engine2.run()
    assert len(agent2.of_role("evaluator")[0].images) == 3


@pytest.mark.parametrize("preset", ["paper", "default"])
def test_no_axes_sends_no_overlay_and_the_axis_text(kitchen_scene, preset):
    from vlmpose_core.render.overlay import camera_side, view_caption

    runs = {}
    for axes in (True, False):
        engine, agent = scripted_engine(
            kitchen_scene,
            {"evaluator": [NO], "proposer": [action((0.5, 0, 0))]},
            max_iterations=1,
            axes=axes,
            preset=preset,
        )
        engine.run()
        runs[axes] = (engine, agent.of_role("proposer")[0])
    engine, req = runs[False]
    # the default preset's caption "1 · front" (its close-up comes second)
    captions = None if preset == "paper" else [view_caption(1, camera_side(req.state.cameras[0], engine.frame))]
    plain = (
        Renderer(kitchen_scene)
        .render([req.state.cameras[0]], poses={"mug": kitchen_scene["mug"].pose}, captions=captions)[0]
        .rgb
    )
    np.testing.assert_array_equal(req.images[0].pixels, plain)
    assert "not drawn on" in req.system and "red arrow" not in req.system
    engine_ax, req_ax = runs[True]
    assert not np.array_equal(req_ax.images[0].pixels, plain)
    assert "red arrow is +x" in req_ax.system and "exactly 1 unit long" in req_ax.system


def test_memory_turns_and_no_memory(kitchen_scene):
    engine, agent = scripted_engine(
        kitchen_scene, {"evaluator": [NO], "proposer": [action((0.5, 0, 0), reasoning="go right")]}, max_iterations=2
    )
    engine.run()
    second_eval = agent.of_role("evaluator")[1]
    assert [m.role for m in second_eval.memory] == ["evaluator", "proposer"]
    assert "go right" in second_eval.memory[1].text and "faithful = No" in second_eval.memory[0].text
    assert len(agent.of_role("proposer")[1].memory) == 2
    engine2, agent2 = scripted_engine(
        kitchen_scene, {"evaluator": [NO], "proposer": [action((0.5, 0, 0))]}, max_iterations=2, memory=False
    )
    engine2.run()
    assert all(r.memory == () for r in agent2.requests)


class _Failing(ScriptedAgent):
    def answer(self, request):
        if request.role == "proposer" and len(self.of_role("proposer")) >= 1:
            err = StepError("proposer step failed: the server answered 500 three times")
            err.attempts = []
            self.requests.append(request)
            raise err
        return super().answer(request)


def test_step_error_ends_the_run_and_keeps_earlier_steps(kitchen_scene):
    agent = _Failing({"evaluator": [NO], "proposer": [action((0.5, 0, 0))]})
    engine = Engine.create(
        kitchen_scene,
        "put the mug left of the plate",
        agents={r: agent for r in ROLES},
        config=small_config(),
        target="mug",
        related=["plate"],
    )
    records = list(engine.stream())
    assert [r.kind for r in records] == ["evaluate", "propose", "apply", "evaluate", "propose"]
    assert records[-1].error.startswith("proposer step failed")
    result = engine.result()
    assert result.status == "error" and "500" in result.error and result.iterations == 1


def test_human_agent_waits_for_the_person(kitchen_scene):
    engine = Engine.create(
        kitchen_scene,
        "put the mug left of the plate",
        model="human",
        config=small_config(),
        target="mug",
        related=["plate"],
    )
    assert list(engine.stream()) == []
    pending = engine.pending()
    assert pending.waits_for_person and engine.status == "waiting" and pending.kind == "evaluate"
    with pytest.raises(VlmposeError, match="waits for a person"):
        engine.step()
    rec = engine.step(answer={"Faithfulness": "Yes", "Image number": 2, "Reasoning": "fine"})
    assert rec.model == "person" and rec.override.by == "person"
    assert engine.status == "faithful"


def test_change_model_between_steps_is_recorded(kitchen_scene, tmp_path):
    engine, agent = scripted_engine(
        kitchen_scene,
        {"evaluator": [NO], "proposer": [action((0.5, 0, 0))]},
        max_iterations=1,
        session_dir=tmp_path / "s",
    )
    engine.step()
    other = ScriptedAgent({"proposer": [action((0, 0, 0.5), reasoning="second model")]}, name="other-model")
    engine.set_agent("proposer", other)
    rec = engine.step()
    assert rec.model == "other-model" and rec.answer.reasoning == "second model"
    assert not agent.of_role("proposer") and len(other.requests) == 1
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={"evaluator": agent, "proposer": other})
    assert reopened.models["proposer"]["model"] == "other-model" and reopened.steps[1].model == "other-model"
    with pytest.raises(VlmposeError, match="unknown role 'judge'"):
        engine.set_agent("judge", "heuristic")


def test_rewind_before_selection_and_stop(kitchen_scene):
    agent = ScriptedAgent(
        {
            "view_choice": [{"Image number": 1, "Reasoning": "a"}, {"Image number": 2, "Reasoning": "b"}],
            "target_selection": [{"Target label": 1, "Related labels": [], "Reasoning": "r"}],
            "evaluator": [NO],
            "proposer": [action((0.5, 0, 0))],
        }
    )
    engine = Engine.create(kitchen_scene, "move it", agents={r: agent for r in ROLES}, config=small_config(views=2))
    engine.step(), engine.step(), engine.step()
    engine.stop()
    assert engine.status == "stopped" and engine.pending() is None
    assert engine.result().status == "stopped" and engine.result().error == "stopped by the user"
    engine.rewind(0)
    assert engine.pending().kind == "select_view" and engine.target is None and engine.branch == 1
    rec = engine.step()
    assert rec.answer.image_number == 2 and rec.parent is None
    assert len(engine.steps) == 4 and engine.branch_heads() == {0: 2, 1: 3}


def test_step_templates_apply_to_one_step_and_are_recorded(kitchen_scene, tmp_path):
    from vlmpose_core.engine.prompts import default_template

    engine, agent = scripted_engine(
        kitchen_scene, {"evaluator": [NO], "proposer": [action((0.5, 0, 0))]}, session_dir=tmp_path / "s"
    )
    first = engine.step()
    edited = default_template("evaluator") + "\nEXTRA RULE: be strict.\n"
    engine.rewind(first.index)
    rec = engine.step(templates={"evaluator": edited})
    assert "EXTRA RULE" in rec.system + rec.user and rec.templates == {"evaluator": edited}
    assert "EXTRA RULE" in agent.requests[-1].system + agent.requests[-1].user
    assert engine.prompts.text("evaluator") == default_template("evaluator")  # the template in use is unchanged
    engine.step(), engine.step()  # propose, apply
    later = engine.step()  # the next evaluation uses the template in use again
    assert later.kind == "evaluate" and "EXTRA RULE" not in later.system + later.user and later.templates == {}
    with pytest.raises(VlmposeError, match="no_such_field"):
        engine.set_step_templates({"evaluator": "{no_such_field}"})
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES})
    assert reopened.steps[rec.index].templates == {"evaluator": edited}
    assert reopened.prompts.text("evaluator") == default_template("evaluator")


class _BlockingAgent:
    """Answers like ``inner`` but each call waits until ``release`` is set (a model call in flight)."""

    def __init__(self, inner) -> None:
        self.inner, self.name = inner, "blocking"
        self.release, self.started = threading.Event(), threading.Event()
        self.returned = 0
        self.thread: threading.Thread | None = None  # the thread the call runs on

    def answer(self, request):
        self.thread = threading.current_thread()
        self.started.set()
        self.release.wait(60)
        self.returned += 1
        return self.inner.answer(request)


def test_stop_abandons_the_call_in_flight_and_the_session_resumes(kitchen_scene, tmp_path):
    engine, agent = scripted_engine(
        kitchen_scene, {"evaluator": [NO], "proposer": [action((0.5, 0, 0))]}, session_dir=tmp_path / "s"
    )
    engine.step()  # evaluate
    slow = _BlockingAgent(agent)
    engine.set_agent("proposer", slow)
    out: dict = {}

    def worker():
        try:
            out["rec"] = engine.step()
        except Exception as exc:  # noqa: BLE001
            out["exc"] = exc

    t = threading.Thread(target=worker)
    t.start()
    assert slow.started.wait(10) and engine.running
    assert engine.state().chain[-1].kind == "evaluate"  # reads while the call is in flight do not block
    assert engine.request_stop("stopped by the user")
    t.join(30)
    assert not t.is_alive() and slow.returned == 0  # the step ended while its model call was still blocked
    from vlmpose_core.engine.steps import StepAbandoned

    assert isinstance(out.get("exc"), StepAbandoned) and not engine.running
    assert engine.status == "stopped" and len(engine.steps) == 1 and engine.pending() is None
    slow.release.set()  # the late answer arrives and is dropped
    slow.thread.join(30)  # the call's thread has handed its answer over and ended
    assert not slow.thread.is_alive() and slow.returned == 1
    assert len(engine.steps) == 1 and engine.state().chain[-1].kind == "evaluate"
    events = [json.loads(ln) for ln in (tmp_path / "s" / "steps.jsonl").read_text().splitlines()]
    abandoned = [e for e in events if e["event"] == "abandoned"]
    assert len(abandoned) == 1 and abandoned[0]["step"]["kind"] == "propose"
    assert abandoned[0]["step"]["error"].startswith("abandoned")
    assert not engine.request_stop()  # nothing in flight now
    # reopened: the same stopped state; resume runs the abandoned step again
    reopened = Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES})
    assert reopened.status == "stopped" and len(reopened.steps) == 1
    assert reopened.resume() and reopened.pending().kind == "propose"
    reopened.set_agent("proposer", agent)  # the recorded "blocking" model is this test's object
    rec = reopened.step()
    assert rec.kind == "propose" and rec.index == 1 and rec.parent == 0 and list(rec.answer.translation) == [0.5, 0, 0]
    kept = abandoned[0]["step"]["image_files"]  # the abandoned attempt's images are not overwritten
    assert kept and not set(kept) & set(rec.image_files)
    assert all((tmp_path / "s" / "images" / name).is_file() for name in kept + rec.image_files)
    assert Engine.open(tmp_path / "s", scene=kitchen_scene, agents={r: agent for r in ROLES}).status == "running"


def test_rename_object_before_the_first_step(kitchen_scene, tmp_path):
    from vlmpose_core.scene.io import load_scene

    agent = ScriptedAgent(
        {
            "view_choice": [{"Image number": 1, "Reasoning": "a"}],
            "target_selection": [{"Target label": 1, "Related labels": [2], "Reasoning": "r"}],
        }
    )
    engine = Engine.create(
        kitchen_scene, "move it", agents={r: agent for r in ROLES}, config=small_config(), session_dir=tmp_path / "s"
    )
    with pytest.raises(VlmposeError, match="already an object named 'plate'"):
        engine.rename_object("mug", "plate")
    engine.rename_object("mug", "cup")
    assert "cup" in engine.scene.names and "mug" not in engine.scene.names
    engine.step()
    rec = engine.step()
    assert "cup" in rec.labels.values() and "mug" not in rec.labels.values()
    with pytest.raises(VlmposeError, match="before the first step"):
        engine.rename_object("cup", "mug")
    reopened = Engine.open(tmp_path / "s", scene=load_scene(kitchen_scene.source), agents={r: agent for r in ROLES})
    assert "cup" in reopened.scene.names and reopened.steps[1].labels == rec.labels


def test_reads_from_another_thread_see_whole_changes(kitchen_scene):
    """The viewer reads the engine from viser's threads while the worker steps, rewinds and overrides."""
    import threading

    engine, agent = scripted_engine(
        kitchen_scene, {"evaluator": [NO], "proposer": [action((0.2, 0, 0), "y", 15)]}, max_iterations=4
    )
    stop, errors, reads = threading.Event(), [], [0]

    def reader():
        while not stop.is_set():
            try:
                st = engine.state()
                chain = engine.chain()
                records = engine.records()
                assert all(r.index < len(records) for r in chain) and engine.template("evaluator")
                if st.chain and st.chain[-1].pose_after is not None:
                    np.testing.assert_allclose(st.pose, st.chain[-1].pose_after)
                engine.pose, engine.axis_length, engine.iterations
                reads[0] += 1
            except Exception as exc:  # noqa: BLE001 - reported below
                errors.append(exc)
                return

    t = threading.Thread(target=reader)
    t.start()
    try:
        for _ in range(3):
            for _ in range(3):
                engine.step()
            engine.rewind(engine.chain()[-2].index)
        engine.checkout(0)
        engine.run()
    finally:
        stop.set()
        t.join(5)
    assert not errors, errors[0]
    assert reads[0] > 0 and engine.status == "max_iterations"


@pytest.mark.parametrize("preset", ["paper", "default"])
def test_the_proposer_image_carries_the_supporting_view_number(kitchen_scene, preset):
    from scripted_agent import NO, YES, action, scripted_engine

    no_on_view_2 = {**NO, "Image number": 2}
    engine, agent = scripted_engine(
        kitchen_scene,
        {"evaluator": [no_on_view_2, YES], "proposer": [action((0.5, 0, 0))]},
        views=3,
        size=128,
        preset=preset,
    )
    engine.run()
    evaluation, proposal = agent.of_role("evaluator")[0], agent.of_role("proposer")[0]
    assert ("its view 2" if preset == "paper" else "its view 2 · back-right") in proposal.user
    shown = proposal.images[0]  # the default preset adds a close-up after it
    corner = (slice(0, 24), slice(0, 24))  # the number box in the top-left corner
    same_as_2 = np.array_equal(shown.pixels[corner], evaluation.images[1].pixels[corner])
    same_as_1 = np.array_equal(shown.pixels[corner], evaluation.images[0].pixels[corner])
    assert same_as_2 and not same_as_1


def test_rewind_checkout_and_override_wait_for_a_running_step(kitchen_scene):
    import pytest
    from scripted_agent import NO, ROLES, ScriptedAgent, action, small_config
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.agents.registry import Engine

    called, release = threading.Event(), threading.Event()

    class HeldProposer(ScriptedAgent):
        def answer(self, request):
            if request.role == "proposer":
                called.set()
                release.wait(60)
            return super().answer(request)

    agent = HeldProposer({"evaluator": [NO], "proposer": [action((1, 0, 0))]})
    engine = Engine.create(
        kitchen_scene,
        "put the mug left of the plate",
        agents={r: agent for r in ROLES},
        config=small_config(max_iterations=2),
        target="mug",
        related=["plate"],
    )
    engine.step()  # evaluate
    worker = threading.Thread(target=engine.step)  # propose, held in its model call until released
    worker.start()
    try:
        assert called.wait(30) and engine.running
        for change in (lambda: engine.rewind(0), lambda: engine.checkout(0), lambda: engine.override(NO)):
            with pytest.raises(VlmposeError, match="a step is running"):
                change()
    finally:
        release.set()
        worker.join(30)
    assert not worker.is_alive()
    assert [r.kind for r in engine.chain()] == ["evaluate", "propose"] and engine.branch == 0
    assert engine.rewind(0) == 1  # once it has landed, rewinding works


def test_a_stop_that_comes_too_late_says_so(kitchen_scene):
    from scripted_agent import NO, ROLES, ScriptedAgent, action, small_config
    from vlmpose_core.agents.registry import Engine

    agent = ScriptedAgent({"evaluator": [NO], "proposer": [action((0.5, 0, 0))]})
    engine = Engine.create(
        kitchen_scene,
        "put the mug left of the plate",
        agents={r: agent for r in ROLES},
        config=small_config(),
        target="mug",
        related=["plate"],
    )
    run_step = engine._runner._step

    def late_stop(flight, *args):
        rec = run_step(flight, *args)
        engine.late = engine.request_stop("late stop")  # the answer has landed already
        return rec

    engine._runner._step = late_stop
    engine.step()
    assert engine.late is False and not engine.running  # the caller learns it must stop the run itself
    assert engine.status == "running" and [r.kind for r in engine.chain()] == ["evaluate"]


def test_swapped_names_survive_a_reopen(kitchen_path, tmp_path):
    from vlmpose_core.scene.io import load_scene
    from vlmpose_core.agents.registry import Engine

    engine = Engine.create(
        load_scene(kitchen_path),
        "put the mug left of the plate",
        session_dir=tmp_path / "s",
        scene_args={"scene": str(kitchen_path)},
    )
    mug_pose = engine.scene["mug"].pose.copy()
    engine.rename_object("mug", "tmp")
    engine.rename_object("plate", "mug")
    engine.rename_object("tmp", "plate")
    engine.close()
    again = Engine.open(tmp_path / "s")
    try:
        np.testing.assert_allclose(again.scene["plate"].pose, mug_pose)  # the old mug is now called plate
    finally:
        again.close()

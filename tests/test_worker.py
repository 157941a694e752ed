"""The viewer's engine worker: Stop pressed while the next step is still being prepared starts no model call;
Pause during an auto-run lets the step in flight finish and starts no other."""

import json
import threading
import time

from scripted_agent import NO, ROLES, ScriptedAgent, action
from waiting import wait_until
from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from vlmpose_viewer.commands import Step, Stop
from vlmpose_viewer.worker import EngineWorker


def test_stop_while_the_views_render_starts_no_model_call(kitchen_scene, tmp_path):
    agent = ScriptedAgent({"evaluator": [NO], "proposer": [action((0.5, 0, 0))]}, delay=5.0)
    root = tmp_path / "s"

    def make():
        return Engine.create(
            kitchen_scene,
            "put the mug left of the plate",
            model="scripted",
            agents={r: agent for r in ROLES},
            config=LoopConfig(views=10, size=768),
            target="mug",
            related=["plate"],
            session_dir=root,
        )

    worker = EngineWorker(make, lambda event: None)
    worker.start()
    wait_until(lambda: worker.engine is not None, 30, interval=0.02, what="the engine")
    worker.engine.set_template("evaluator", worker.engine.template("evaluator") + "\n(edited)")  # next views not ready
    started = time.monotonic()
    worker.post(Step())
    wait_until(lambda: worker.queued == 0, 10, interval=0.005, what="the worker taking the step")
    worker.post(Stop())  # the 10 evaluator views are rendering now; no model call is in flight yet
    assert worker.wait_idle(30)
    elapsed = time.monotonic() - started
    try:
        assert agent.of_role("evaluator") == []  # the model was never asked
        assert elapsed < 4.0, elapsed  # not the 5 s the call would have taken
        events = [json.loads(line)["event"] for line in (root / "steps.jsonl").read_text().splitlines()]
        assert "step" not in events and events[-1] == "stop" and worker.engine.status == "stopped"
    finally:
        worker.close()


class GatedAgent(ScriptedAgent):
    """A scripted agent whose proposer call waits until the test lets it answer (``go``); ``asked``: it was called."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.asked, self.go = threading.Event(), threading.Event()

    def answer(self, request):
        if request.role == "proposer":
            self.asked.set()
            assert self.go.wait(30), "the test never let the proposer answer"
        return super().answer(request)


def test_pause_during_an_auto_run_stops_after_the_step_in_flight(kitchen_scene, tmp_path):
    from vlmpose_viewer.commands import Pause, Run
    from vlmpose_viewer.events import Busy, Idle, Succeeded

    agent = GatedAgent({"evaluator": [NO], "proposer": [action((0.5, 0, 0))]})
    events: list = []
    worker = EngineWorker(
        lambda: Engine.create(
            kitchen_scene,
            "put the mug left of the plate",
            model="scripted",
            agents={r: agent for r in ROLES},
            config=LoopConfig(views=2, size=64),
            target="mug",
            related=["plate"],
            session_dir=tmp_path / "s",
        ),
        events.append,
    )
    worker.start()
    try:
        wait_until(lambda: worker.engine is not None, 30, interval=0.02, what="the engine")
        worker.post(Run())
        wait_until(agent.asked.is_set, 30, interval=0.01, what="the proposer's call in flight")
        worker.post(Pause())  # the proposal is in flight: it finishes, the apply after it does not start
        agent.go.set()
        assert worker.wait_idle(30)
        engine = worker.engine
        assert [r.kind for r in engine.chain()] == ["evaluate", "propose"]
        assert engine.pending().kind == "apply" and engine.status != "stopped"  # paused, not stopped
        assert worker.paused and not worker.auto
        assert Busy("propose", auto=True) in events and Busy("apply", auto=True) not in events
        assert sum(isinstance(e, Succeeded) for e in events) == 2 and events[-2] == Idle(auto=False)
    finally:
        agent.go.set()
        worker.close()


def test_a_stop_pressed_while_no_loop_runs_does_not_block_the_next_run(kitchen_scene, tmp_path):
    """Stop pressed while the loop could not start (its failure is said) leaves nothing behind: once Reset has
    made an engine, Step runs a step (it used to do nothing, silently, for ever)."""
    from vlmpose_core.errors import VlmposeError
    from vlmpose_viewer.commands import Reset
    from vlmpose_viewer.events import Notice

    agent = ScriptedAgent({"evaluator": [NO], "proposer": [action((0.5, 0, 0))]})
    events: list = []

    def broken():
        raise VlmposeError("the scene cannot be loaded")

    def working():
        return Engine.create(
            kitchen_scene,
            "put the mug left of the plate",
            model="scripted",
            agents={r: agent for r in ROLES},
            config=LoopConfig(views=2, size=64),
            target="mug",
            related=["plate"],
            session_dir=tmp_path / "s",
        )

    worker = EngineWorker(broken, events.append)
    worker.start()
    try:
        assert worker.wait_idle(30) and worker.engine is None
        worker.post(Stop())  # no loop to stop: said, and forgotten
        assert worker.wait_idle(30)
        assert any(isinstance(e, Notice) and e.error and "Stop failed" in e.title for e in events)
        worker.post(Reset(working))
        wait_until(lambda: worker.engine is not None, 30, interval=0.02, what="the engine of the Reset")
        worker.post(Step())
        assert worker.wait_idle(30)
        assert [r.kind for r in worker.engine.chain()] == ["evaluate"]
    finally:
        worker.close()

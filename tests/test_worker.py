"""The viewer's engine worker: Stop pressed while the next step is still being prepared starts no model call."""

import json
import time

from scripted_agent import NO, ROLES, ScriptedAgent, action
from waiting import wait_until
from vlmpose_core.agents.registry import Engine
from vlmpose_core.engine.records import LoopConfig
from vlmpose_viewer.worker import EngineWorker


def test_stop_while_the_views_render_starts_no_model_call(kitchen_scene, tmp_path):
    agent = ScriptedAgent({"evaluator": [NO], "proposer": [action((0.5, 0, 0))]}, delay=5.0)
    root = tmp_path / "s"

    def make():
        return Engine.create(kitchen_scene, "put the mug left of the plate", model="scripted",
                             agents={r: agent for r in ROLES}, config=LoopConfig(views=10, size=768),
                             target="mug", related=["plate"], session_dir=root)

    worker = EngineWorker(make, lambda kind, data: None)
    worker.start()
    wait_until(lambda: worker.engine is not None, 30, interval=0.02, what="the engine")
    worker.engine.set_template("evaluator", worker.engine.template("evaluator") + "\n(edited)")  # next views not ready
    started = time.monotonic()
    worker.post("step")
    wait_until(lambda: worker._queue.empty(), 10, interval=0.005, what="the worker taking the step")
    worker.post("stop")  # the 10 evaluator views are rendering now; no model call is in flight yet
    assert worker.wait_idle(30)
    elapsed = time.monotonic() - started
    try:
        assert agent.of_role("evaluator") == []  # the model was never asked
        assert elapsed < 4.0, elapsed  # not the 5 s the call would have taken
        events = [json.loads(line)["event"] for line in (root / "steps.jsonl").read_text().splitlines()]
        assert "step" not in events and events[-1] == "stop" and worker.engine.status == "stopped"
    finally:
        worker.close()

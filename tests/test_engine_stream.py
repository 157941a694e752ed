"""``Engine.stream(should_continue)``: a caller (the viewer's Pause) ends a run between steps, through the
engine's own loop."""

from __future__ import annotations

from scripted_agent import NO, YES, action, scripted_engine


def test_should_continue_ends_the_stream_before_the_step_it_refuses(kitchen_scene):
    engine, agent = scripted_engine(kitchen_scene, {"evaluator": [NO, YES], "proposer": [action((0.5, 0, 0))]})
    asked: list[str] = []

    def should_continue(pending) -> bool:
        asked.append(pending.kind)
        return len(asked) <= 2  # the evaluation and the proposal; not the apply

    records = list(engine.stream(should_continue))
    assert [r.kind for r in records] == ["evaluate", "propose"]
    assert asked == ["evaluate", "propose", "apply"]  # asked with each step, its inputs ready
    assert len(engine.steps) == 2 and engine.pending().kind == "apply"  # the refused step waits, not run
    assert [r.kind for r in engine.stream()] == ["apply", "evaluate"]  # the run goes on from there
    assert engine.result().status == "faithful" and len(agent.of_role("evaluator")) == 2

"""A scripted Agent for tests: fixed answers per role, in order, with an optional delay.

Used in-process (``ScriptedAgent({...})``) and as a drop-in ``vlmpose`` entry point for
subprocess tests: ``python tests/scripted_agent.py run ... --model scripted:answers.json``
registers the ``scripted`` agent (answers from a JSON file ``{role: [answer, ...]}``,
optional ``"delay": seconds`` per call and ``"marker": path`` touched when a call starts)
and then runs the real ``vlmpose`` command line.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Mapping

from vlmpose_core.agents.registry import register_agent
from vlmpose_core.engine.agent import AgentReply, AgentRequest, Attempt
from vlmpose_core.engine.answers import parse_answer


class ScriptedAgent:
    """Answers role ``r`` with ``answers[r][n]`` on its n-th request (the last one repeats).

    Every request is kept in ``requests`` so tests can check what the engine sent.
    """

    def __init__(
        self,
        answers: Mapping[str, list[Any]],
        *,
        name: str = "scripted",
        delay: float = 0.0,
        marker: str | None = None,
        slow: Mapping[str, Any] | None = None,
    ) -> None:
        self.name = name
        self.answers = {role: list(items) for role, items in answers.items()}
        self.delay = float(delay)
        self.marker = marker
        self.slow = dict(slow) if slow else None  # {"role": r, "call": n}: only that call sleeps ``delay``
        self.requests: list[AgentRequest] = []
        self._count: dict[str, int] = {}

    def answer(self, request: AgentRequest) -> AgentReply:
        self.requests.append(request)
        role = request.role
        items = self.answers.get(role) or self.answers.get(request.kind)
        if not items:
            raise AssertionError(f"scripted agent has no answers for role {role}")
        n = self._count.get(role, 0)
        self._count[role] = n + 1
        item = items[min(n, len(items) - 1)]
        raw = item if isinstance(item, str) else json.dumps(item)
        is_slow = self.slow is None or (self.slow["role"] == role and self.slow["call"] == n)
        if self.marker and is_slow:
            Path(self.marker).write_text(f"{role} {n}\n")
        if self.delay and is_slow:
            time.sleep(self.delay)
        parsed = parse_answer(request.kind, raw, request.limits)
        return AgentReply(
            answer=parsed,
            raw=raw,
            attempts=[Attempt(raw=raw, seconds=self.delay, prompt_tokens=10, completion_tokens=5)],
            model=self.name,
        )

    def of_role(self, role: str) -> list[AgentRequest]:
        return [r for r in self.requests if r.role == role]


ROLES = ("view_choice", "target_selection", "evaluator", "proposer")
NO = {"Faithfulness": "No", "Image number": 1, "Reasoning": "not there yet"}
YES = {"Faithfulness": "Yes", "Image number": 1, "Reasoning": "looks right"}


def action(t=(0.0, 0.0, 0.0), axis="z", angle=0.0, reasoning="scripted move") -> dict:
    """A proposer answer in wire format."""
    return {
        "Target object": "",
        "Reasoning": reasoning,
        "Translation": list(t),
        "Dominant rotation axis": axis,
        "Angle": angle,
    }


def small_config(**changes):
    """LoopConfig with tiny renders (fast tests)."""
    from vlmpose_core.engine.records import LoopConfig

    base = dict(views=2, size=128, max_iterations=3)
    base.update(changes)
    return LoopConfig(**base)


def scripted_engine(scene, answers, *, target="mug", related=("plate",), session_dir=None, **config):
    """(Engine, ScriptedAgent) on ``scene`` with every role played by one scripted agent."""
    from vlmpose_core.agents.registry import Engine

    agent = ScriptedAgent(answers)
    engine = Engine.create(
        scene,
        "put the mug to the left of the plate",
        model="scripted",
        agents={r: agent for r in ROLES},
        config=small_config(**config),
        target=target,
        related=list(related) if target else [],
        session_dir=session_dir,
    )
    return engine, agent


@register_agent("scripted")
def _make_scripted(name: str, arg: str | None = None, **_options: Any) -> ScriptedAgent:
    spec = json.loads(Path(arg).read_text())  # read at creation: a rerun may change it
    return ScriptedAgent(
        spec["answers"], name=name, delay=spec.get("delay", 0.0), marker=spec.get("marker"), slow=spec.get("slow")
    )


if __name__ == "__main__":
    from vlmpose_core.cli.main import main

    sys.exit(main(sys.argv[1:]))

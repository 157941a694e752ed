"""The ``human`` agent: every role waits for a person's answer instead of a model.

It never answers by itself. The engine sees ``waits_for_person`` and reports the pending
step as waiting (``PendingStep.waits_for_person``, ``Engine.status == "waiting"``); the
caller (the viewer) supplies the person's answer with ``Engine.step(answer=...)``, which is
recorded as an override by ``"person"``.
"""

from __future__ import annotations

from typing import Any

from vlmpose_core.errors import StepError
from vlmpose_core.engine.agent import Agent, AgentReply, AgentRequest


class HumanAgent(Agent):
    """Stands for a person at the viewer; ``answer`` is never meant to be called."""

    waits_for_person = True

    def __init__(self, name: str = "human", **_ignored: Any) -> None:
        self.name = name

    def answer(self, request: AgentRequest) -> AgentReply:
        raise StepError(
            f"the {request.role} step waits for a person's answer (model 'human'); "
            "answer it in the viewer, or choose a `model`"
        )


def make_human(name: str = "human", arg: str | None = None, **options: Any) -> HumanAgent:
    return HumanAgent(name=name)

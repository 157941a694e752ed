"""The ``replay:<session dir>`` agent: answers with a saved session's recorded answers, in order.

For each role it keeps a queue of the answers the saved session *applied* on its current
branch (a person's override included, since that is what shaped the run), oldest first;
each request for that role takes the next one. The answer is parsed again against the new
request's limits, so a replay against a changed setup fails clearly instead of silently.
Running out of answers for a role is a :class:`~vlmpose_core.errors.StepError`.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path
from typing import Any

from vlmpose_core.engine.answers import parse_answer
from vlmpose_core.errors import AnswerError, StepError, VlmposeError
from vlmpose_core.engine.agent import Agent, AgentReply, AgentRequest, Attempt

_ROLE_OF_KIND = {
    "select_view": "view_choice",
    "select_target": "target_selection",
    "evaluate": "evaluator",
    "propose": "proposer",
}


def recorded_answers(session_dir: str | Path) -> dict[str, list[tuple[str, str | None]]]:
    """Role -> [(raw text to replay, model that gave it)] along the session's current branch; a session
    whose events do not fit is one line (it may come from elsewhere)."""
    root = Path(session_dir).expanduser()
    try:
        return _answers_of(root)
    except (KeyError, ValueError, TypeError, AttributeError) as exc:
        raise VlmposeError(
            f"replay:{root}: its steps.jsonl does not hold a session's events ({type(exc).__name__}: "
            f"{str(exc)[:120]}); replay another session folder"
        ) from None


def _answers_of(root: Path) -> dict[str, list[tuple[str, str | None]]]:
    from vlmpose_core.engine.session import Session

    session = Session.open(root)
    steps: dict[int, dict] = {}
    branch, head = 0, None
    bases = {0: None}
    for event in session.events():
        kind = event.get("event")
        if kind == "step":
            steps[int(event["index"])] = dict(event)
            branch, head = int(event["branch"]), int(event["index"])
        elif kind == "override":
            rec = steps[int(event["step"])]
            rec["answer"], rec["override"] = event["answer"], {"by": event.get("by"), "answer": event["answer"]}
        elif kind == "branch":
            branch, head = int(event["branch"]), event.get("base")
            bases[branch] = head
        elif kind == "checkout":
            branch, head = int(event["branch"]), event.get("head")
    chain = []
    while head is not None:
        chain.append(steps[head])
        head = steps[head].get("parent")
    answers: dict[str, list[tuple[str, str | None]]] = {r: [] for r in _ROLE_OF_KIND.values()}
    for rec in reversed(chain):
        if rec.get("kind") == "apply" and rec.get("override") and rec.get("answer") and answers["proposer"]:
            # a person replaced the action at the apply step: that action is what shaped the run
            answers["proposer"][-1] = (json.dumps(rec["answer"]), "person")
            continue
        role = _ROLE_OF_KIND.get(rec.get("kind"))
        if role is None or rec.get("error") or rec.get("answer") is None:
            continue
        raw = rec.get("raw") if not rec.get("override") and rec.get("raw") else json.dumps(rec["answer"])
        answers[role].append((raw, rec.get("model")))
    return answers


class ReplayAgent(Agent):
    """Answers each role from a recorded session, in the recorded order."""

    def __init__(self, name: str, session_dir: str | Path) -> None:
        self.name = name
        self.session_dir = Path(session_dir).expanduser()
        self._queues = {role: deque(items) for role, items in recorded_answers(self.session_dir).items()}
        self._used = {role: 0 for role in self._queues}

    def answer(self, request: AgentRequest) -> AgentReply:
        role = request.role
        queue = self._queues.get(role)
        if not queue:
            raise StepError(
                f"replay of {self.session_dir} has no more recorded {role} answers "
                f"(it recorded {self._used.get(role, 0)}); the new run asked for more"
            )
        raw, _model = queue.popleft()
        self._used[role] += 1
        try:
            parsed = parse_answer(request.kind, raw, request.limits)
        except AnswerError as exc:
            raise StepError(
                f"recorded {role} answer #{self._used[role]} of {self.session_dir} does not fit this request: {exc}"
            ) from None
        return AgentReply(answer=parsed, raw=raw, attempts=[Attempt(raw=raw, seconds=0.0)], model=self.name)


def make_replay(name: str, arg: str | None = None, **_options: Any) -> ReplayAgent:
    if not arg:
        raise VlmposeError("'replay' needs a session folder: `model` replay:<session dir>")
    return ReplayAgent(name=name, session_dir=arg)

"""The Override tab's state: what a person may answer or override now, and the answer skeleton they start from."""

from __future__ import annotations

import json
from typing import Any

from vlmpose_core.engine.answers import skeleton
from vlmpose_core.engine.vocab import step_answer_kind


def override_state(engine) -> dict[str, Any]:
    """What the Override tab may do now: {"action", "verdict", "answer": wire | None, "text"}.

    Read without preparing (rendering) the next step: a redraw never waits for a render."""
    nxt = engine.next_step()
    next_kind = None if nxt is None else nxt[0]
    head = engine.steps[engine.head] if engine.head is not None else None
    if next_kind is not None and engine.waiting_for_person:
        kind = next_kind
        return {
            "action": kind == "propose",
            "verdict": kind == "evaluate",
            "answer": None,
            "person": True,
            "text": f"**The {kind.replace('_', ' ')} step waits for your answer.** "
            + {
                "propose": "Set t̂ / axis / angle (or drag the target) and press **Override action**.",
                "evaluate": "Choose the verdict and the supporting view, then **Override verdict**.",
            }.get(kind, "Type the answer as JSON below and press **Send answer**."),
        }
    if head is not None and head.kind == "propose" and head.error is None and next_kind == "apply":
        return {
            "action": True,
            "verdict": False,
            "answer": head.answer,
            "person": False,
            "text": "The proposer's action is **not applied yet**: edit it (or drag the target) and press "
            "**Override action** to apply your version, or press Step to apply it as it is.",
        }
    if head is not None and head.kind == "evaluate" and head.error is None and next_kind is not None:
        return {
            "action": False,
            "verdict": True,
            "answer": head.answer,
            "person": False,
            "text": "The last verdict has not taken effect yet: you may override it.",
        }
    return {
        "action": False,
        "verdict": False,
        "answer": None,
        "person": False,
        "text": "_Nothing to override now: an action can be edited after the proposer answers and before "
        "it is applied; a verdict right after the evaluation._",
    }


def answer_stub(engine) -> str:
    """A JSON answer skeleton for the step waiting for a person (shown in the answer box)."""
    nxt = engine.next_step()
    kind = None if nxt is None else step_answer_kind(nxt[0], euler=engine.config.euler)
    return json.dumps(skeleton(kind)) if kind is not None and engine.waiting_for_person else ""

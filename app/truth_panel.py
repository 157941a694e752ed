"""Each step's verdict beside the geometric truth of the scene it judged (no viser, no threads).

The truth of a step is what the engine recorded (``StepRecord.truth``, a
:class:`vlmpose_core.truth.state.SceneTruth`), or for a step recorded before truth was kept what
``Engine.step_truth`` computes; callers hand it in (``truth_of(rec)``), so this module never
computes geometry itself.

An evaluation's verdict agrees with the truth (✓), contradicts it (✗: a wrong verdict), or the
truth is unknown (?: e.g. an instruction the checks cannot parse).
"""

from __future__ import annotations

import html
from typing import Any, Callable, Iterable

from vlmpose_core.engine.answers import Evaluation

AGREES, WRONG, UNKNOWN = "✓", "✗", "?"
TruthOf = Callable[[Any], Any]
"""A step record -> its SceneTruth (or None)."""


def verdict_mark(rec: Any, truth: Any) -> str | None:
    """✓ / ✗ / ? for an evaluation's verdict against ``truth``; None for a step that gave no verdict."""
    if rec.kind != "evaluate" or not isinstance(rec.answer, Evaluation):
        return None
    if truth is None or truth.faithful is None:
        return UNKNOWN
    return AGREES if bool(truth.faithful) == rec.answer.faithful else WRONG


def verdict_with_truth(rec: Any, truth: Any) -> str:
    """'No ✓', 'Yes ✗', 'Yes ?' for an evaluation ('' for any other step)."""
    mark = verdict_mark(rec, truth)
    return "" if mark is None else f"{rec.answer.faithfulness} {mark}"


def is_wrong_verdict(rec: Any, truth: Any) -> bool:
    """True when the evaluation's verdict contradicts the geometry of the scene it judged."""
    return verdict_mark(rec, truth) == WRONG


def first_wrong(records: Iterable[Any], truth_of: TruthOf) -> Any:
    """The first record (oldest first) whose verdict is wrong, or None."""
    return next((rec for rec in records if is_wrong_verdict(rec, truth_of(rec))), None)


def measurement_text(values: dict[str, float]) -> str:
    """``{"clearance_cm": -3.1, "error_deg": 62}`` -> ``clearance -3.1 cm, error 62°``."""
    out = []
    for key, value in values.items():
        if key.endswith("_cm"):
            out.append(f"{key[:-3].replace('_', ' ')} {value:g} cm")
        elif key.endswith("_deg"):
            out.append(f"{key[:-4].replace('_', ' ')} {value:g}°")
        else:
            out.append(f"{key.replace('_', ' ')} {value:g}")
    return ", ".join(out)


def distance_text(value: float | None) -> str:
    return "unknown" if value is None else f"{value:.3f}"


def truth_html(rec: Any, truth: Any) -> str:
    """The Truth section of a step's details: the verdict beside the truth, each constraint (holds?, its
    measurement in cm / degrees, the objects), and for a proposal or an apply step the distance to the goal
    before and after its action. '' for a step whose state has no truth (view and target selection)."""
    if rec.kind not in ("evaluate", "propose", "apply"):
        return ""
    if truth is None:
        return "<div style='font-size:0.8em'><b>Truth:</b> not recorded for this step</div>"
    parts = [
        f"<div style='font-size:0.8em'><b>Truth</b> of the scene this step saw: {html.escape(truth_word(truth))}</div>"
    ]
    mark = verdict_mark(rec, truth)
    if mark is not None:
        agree = {
            AGREES: "agrees with the geometry",
            WRONG: "contradicts the geometry (a wrong verdict)",
            UNKNOWN: "cannot be checked",
        }[mark]
        colour = {AGREES: "#1a7f37", WRONG: "#b00020", UNKNOWN: "#666"}[mark]
        parts.append(
            f"<div style='font-size:0.8em;color:{colour}'><b>Verdict:</b> {rec.answer.faithfulness} "
            f"{mark} — {agree}</div>"
        )
    if rec.kind in ("propose", "apply"):
        parts.append(
            f"<div style='font-size:0.8em'><b>Distance to the goal:</b> before "
            f"{distance_text(truth.distance)} · after {distance_text(rec.distance_after)} (axis units)</div>"
        )
    elif truth.distance is not None:
        parts.append(
            f"<div style='font-size:0.8em'><b>Distance to the goal:</b> {distance_text(truth.distance)} "
            "(axis units)</div>"
        )
    if truth.constraints:
        head = "".join(
            f"<th style='text-align:left;padding:1px 3px'>{h}</th>"
            for h in ("constraint", "holds?", "measurement", "objects")
        )
        rows = []
        for c in truth.constraints:
            colour = "#1a7f37" if c.ok else "#b00020"
            cells = (
                f"<td style='padding:1px 3px'>{html.escape(c.name)}</td>"
                f"<td style='padding:1px 3px;color:{colour}'>{'yes' if c.ok else 'no'}</td>"
                f"<td style='padding:1px 3px'>{html.escape(measurement_text(c.values))}</td>"
                f"<td style='padding:1px 3px'>{html.escape(', '.join(objects_of(rec, c)))}</td>"
            )
            rows.append(f"<tr>{cells}</tr>")
        parts.append(
            "<table style='border-collapse:collapse;font-size:0.75em;width:100%;overflow-wrap:anywhere'>"
            f"<thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"
        )
    return "".join(parts)


def objects_of(rec: Any, constraint: Any) -> list[str]:
    """The objects a constraint is about: the target first, then the objects it is measured against."""
    names = [rec.target] if rec.target else []
    return names + [n for n in constraint.objects if n not in names]


def truth_word(truth: Any) -> str:
    """'holds', 'does not hold: <first failing>', or 'unknown: <why>'."""
    if truth.faithful is None:
        return f"unknown: {truth.reason}"
    return "the instruction holds" if truth.faithful else f"the instruction does not hold: {truth.reason}"

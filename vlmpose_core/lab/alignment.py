"""Two runs aligned by iteration: what each did (verdict, truth, action, tokens, seconds) and where they first part.

One alignment for every reader: ``vlmpose compare A B`` prints it as a table and the viewer's Compare
tab (``vlmpose-viewer --session A --compare B``, or two branches of one session) shows it. Iteration 0
is selection (the target chosen). Two runs' same iteration differ in verdict, truth or action (actions
within the prompt lab's tolerances agree), or only one run has it; the first such iteration is the
first divergence. Only reads: nothing is written.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence


@dataclass
class Iteration:
    """What one run did in one iteration (0: selection)."""

    number: int
    verdict: str | None = None
    truth: Any = None  # a SceneTruth of the judged scene, or None
    action: Any = None  # the applied answer (typed), or the target name for selection
    tokens: int | None = None
    seconds: float = 0.0


@dataclass
class AlignedRow:
    """One iteration of both runs: ``a`` / ``b`` (None: that run has no such iteration), what differs
    (None: they agree) and whether this is the first divergence."""

    number: int
    a: Iteration | None
    b: Iteration | None
    differs: str | None
    first: bool = False


def iterations_of(engine, chain: Sequence[Any] | None = None) -> dict[int, Iteration]:
    """Iteration number -> :class:`Iteration` on ``chain`` (default: ``engine``'s current chain)."""
    chain = list(engine.chain() if chain is None else chain)
    out: dict[int, Iteration] = {}
    for rec in chain:
        it = out.setdefault(rec.iteration, Iteration(rec.iteration))
        use = rec.usage()
        if use["prompt_tokens"] is not None or use["completion_tokens"] is not None:
            it.tokens = (it.tokens or 0) + (use["prompt_tokens"] or 0) + (use["completion_tokens"] or 0)
        it.seconds += float(use["seconds"] if use["seconds"] is not None else rec.seconds)
        if rec.kind == "evaluate":
            it.verdict = "error" if rec.error else (None if rec.answer is None else rec.answer.faithfulness)
            it.truth = engine.step_truth(rec)
        elif rec.kind == "apply":
            it.action = rec.answer
        elif rec.kind == "select_target" or (rec.iteration == 0 and rec.target is not None):
            it.action = rec.target
        if rec.error and rec.kind != "evaluate":
            it.verdict = it.verdict or "error"
    first = next((rec for rec in chain if rec.target is not None), None)
    if 0 not in out and first is not None:  # a target given on the command line: no selection steps
        out[0] = Iteration(0, action=first.target)
    return dict(sorted(out.items()))


def _measure(key: str, value: float) -> str:
    """``clearance_cm -3.1`` -> ``clearance -3.1 cm``; ``error_deg 62`` -> ``error 62 deg``."""
    for suffix, unit in (("_cm", " cm"), ("_deg", " deg")):
        if key.endswith(suffix):
            return f"{key[: -len(suffix)].replace('_', ' ')} {value:g}{unit}"
    return f"{key.replace('_', ' ')} {value:g}"


def truth_words(truth) -> str:
    """``yes``, ``unknown``, or ``no: <first failing constraint>, <its measurements> (+N more)``."""
    if truth is None:
        return ""
    if truth.faithful is None:
        return "unknown"
    failing = [c for c in truth.constraints if not c.ok]
    if not failing:
        return "yes"
    first = failing[0]
    values = ", ".join(_measure(k, v) for k, v in first.values.items() if not k.endswith(("ratio", "fraction")))
    more = f" (+{len(failing) - 1} more)" if len(failing) > 1 else ""
    return f"no: {first.name}" + (f", {values}" if values else "") + more


def action_words(action) -> str:
    from vlmpose_core.engine.answers import EulerProposal

    if action is None:
        return ""
    if isinstance(action, str):
        return f"target {action}"
    t = ", ".join(f"{x:g}" for x in action.translation)
    if isinstance(action, EulerProposal):
        return f"t [{t}], euler [{', '.join(f'{x:g}' for x in action.rotation)}]"
    return f"t [{t}], {action.angle:g} deg about {action.dominant_rotation_axis}"


def differs(a: Iteration | None, b: Iteration | None) -> str | None:
    """What differs between two runs' same iteration (verdict, truth, action, missing), or None."""
    from vlmpose_core.lab.compare import answers_agree

    if a is None or b is None:
        return f"only {'A' if b is None else 'B'} has this iteration"
    if a.verdict != b.verdict:
        return "verdict"
    if truth_words(a.truth) != truth_words(b.truth):
        return "truth"
    if isinstance(a.action, str) or isinstance(b.action, str):
        return None if a.action == b.action else "target"
    if (a.action is None) != (b.action is None) or (
        a.action is not None and not answers_agree("proposer", a.action, b.action)
    ):
        return "action"
    return None


def align(a: dict[int, Iteration], b: dict[int, Iteration]) -> tuple[list[AlignedRow], AlignedRow | None]:
    """Both runs' iterations side by side, oldest first, and the first divergence (None: they agree)."""
    rows, first = [], None
    for n in sorted(set(a) | set(b)):
        row = AlignedRow(n, a.get(n), b.get(n), differs(a.get(n), b.get(n)))
        if row.differs is not None and first is None:
            row.first, first = True, row
        rows.append(row)
    return rows, first


def iteration_cells(it: Iteration | None) -> list[str]:
    """One run's cells of a row: verdict, truth, action, tokens, seconds (five dashes when it has none)."""
    if it is None:
        return ["–"] * 5
    return [
        it.verdict or "",
        truth_words(it.truth),
        action_words(it.action),
        "" if it.tokens is None else str(it.tokens),
        f"{it.seconds:.1f}",
    ]


def divergence_words(first: AlignedRow | None, mark: str = "") -> str:
    """The line under a comparison: where the runs first part (``first`` of :func:`align`; ``mark``: how the
    table marks that row), or that they never do."""
    if first is None:
        return "no divergence: every iteration agrees in verdict, truth and action"
    where = "selection" if first.number == 0 else f"iteration {first.number}"
    return f"first divergence{mark}: {where}, {first.differs}"

"""`vlmpose compare SESSION_A SESSION_B`: two sessions side by side, one row per iteration.

Each row holds, for A and for B, the evaluator's verdict, the geometric truth of the scene it judged
(``yes``, or ``no`` with the first failing constraint and its measurements; recorded on the step, or
computed for a session recorded before truth was kept), the action applied, the tokens and the
seconds of the iteration's model calls. Row 0 is selection (the target chosen). The first iteration
where the two differ in verdict, truth or action (actions within the prompt lab's tolerances agree),
or where one run has an iteration the other has not, is marked ``>>``. Each session's current
branch is read; nothing is written.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

HELP = "compare two sessions iteration by iteration (verdict, truth, action, tokens, time)"


def add_arguments(parser) -> None:
    parser.add_argument("sessions", nargs=2, metavar="SESSION", help="two session folders (vlmpose run --out DIR)")


@dataclass
class Iteration:
    """What one run did in one iteration (0: selection)."""

    number: int
    verdict: str | None = None
    truth: Any = None  # a SceneTruth of the judged scene, or None
    action: Any = None  # the applied answer (typed), or the target name for selection
    tokens: int | None = None
    seconds: float = 0.0


def iterations_of(engine) -> dict[int, Iteration]:
    """Iteration number -> :class:`Iteration` on ``engine``'s current chain."""
    out: dict[int, Iteration] = {}
    for rec in engine.chain():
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
    first = next((rec for rec in engine.chain() if rec.target is not None), None)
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
    if (a.action is None) != (b.action is None) or (a.action is not None and not answers_agree("proposer", a.action,
                                                                                               b.action)):
        return "action"
    return None


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "/")


def compare_table(a: dict[int, Iteration], b: dict[int, Iteration]) -> tuple[list[str], tuple[int, str] | None]:
    """The markdown table rows and the first divergence (iteration, what differs), or None."""
    lines = ["| | it | A verdict | A truth | A action | A tokens | A s | B verdict | B truth | B action | B tokens | B s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    first = None
    for n in sorted(set(a) | set(b)):
        what = differs(a.get(n), b.get(n))
        mark = ""
        if what is not None and first is None:
            first, mark = (n, what), ">>"
        cells = []
        for it in (a.get(n), b.get(n)):
            if it is None:
                cells += ["–"] * 5
                continue
            cells += [it.verdict or "", truth_words(it.truth), action_words(it.action),
                      "" if it.tokens is None else str(it.tokens), f"{it.seconds:.1f}"]
        lines.append(f"| {mark} | {'sel' if n == 0 else n} | " + " | ".join(_cell(c) for c in cells) + " |")
    return lines, first


def run(args) -> int:
    from vlmpose_core.lab.sources import session_folders
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.errors import VlmposeError

    engines = []
    try:
        for folder in args.sessions:
            folders, bench = session_folders(folder)
            if bench is not None:
                raise VlmposeError(f"{folder} is a bench output; give one session folder (e.g. {folders[0]})")
            engines.append(Engine.open(folders[0]))
        lines = []
        for name, folder, engine in zip("AB", args.sessions, engines):
            result = engine.result()
            lines.append(f"{name} = `{folder}`: {engine.instruction!r}, model {result.model}, status {result.status}, "
                         f"failure {result.failure or 'none'}")
        table, first = compare_table(iterations_of(engines[0]), iterations_of(engines[1]))
        lines += ["", *table, ""]
        lines.append("no divergence: every iteration agrees in verdict, truth and action" if first is None else
                     f"first divergence (>>): {'selection' if first[0] == 0 else f'iteration {first[0]}'}, {first[1]}")
        print("\n".join(lines))
        return 0
    finally:
        for engine in engines:
            engine.close()

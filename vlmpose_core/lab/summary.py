"""``summary.json`` and ``report.md`` of a prompt comparison, from its ``compare.jsonl`` rows.

summary.json keys:

- ``steps``: rows compared; ``role``, ``model``, ``prompts``, ``versions`` from the settings;
- ``agreement``: fraction of rows whose two answers agree (equal verdicts, image numbers or
  labels; actions within the tolerances of :mod:`vlmpose_core.lab.compare`), over the rows where
  both answers exist (``agreement_of``: that count); None when there is none;
- ``flips``: ``{"yes_to_no", "no_to_yes"}`` verdict changes (evaluator only, else None);
- ``parse_failures``: ``{"recorded": rows without a recorded answer, "variant": rows where the
  variant gave no usable answer}``; ``reasks``: variant answers that did not parse and were re-asked;
- ``transport_failures``: ``{"recorded": rows whose recorded call got no answer at all (connection,
  timeout, 5xx after the retries), "variant": 0}``: counted apart from the parse failures and left out
  of ``accuracy`` and its paired difference (a variant call that gets no answer ends the run instead,
  its step unwritten, so a rerun asks it again);
- ``accuracy``: ``{"n", "recorded", "variant", "difference", "ci95"}`` on the rows with a known
  truth (fractions right; the difference is variant - recorded, paired, with its 95% interval
  from :func:`vlmpose_core.bench.stats.paired_difference`); None when no truth is known, and
  ``truth`` then says why;
- ``tokens`` ``{"prompt", "completion"}``, ``cost`` (USD), ``seconds`` (median per call) of the
  variant's calls, and ``recorded_tokens``, ``recorded_cost`` of the recorded ones (None where
  the model reported none).
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any, Sequence


def _sum(values) -> Any:
    values = [v for v in values if v is not None]
    return sum(values) if values else None


def typed_answer(row: dict, side: str) -> Any:
    """The typed answer (:mod:`vlmpose_core.engine.answers`) of a row's ``recorded`` or ``variant`` side, or None."""
    from vlmpose_core.engine.answers import from_wire, recorded_kind

    wire = row[side]
    return None if wire is None else from_wire(recorded_kind(row["kind"], wire), wire)


def summarize(rows: Sequence[dict], settings: dict) -> dict:
    """The summary of ``rows`` (see the module docstring)."""
    from vlmpose_core.bench.stats import paired_difference

    role = settings.get("role")
    both = [r for r in rows if r["agree"] is not None]
    flips = None
    if role == "evaluator":
        verdicts = [(typed_answer(r, "recorded").faithful, typed_answer(r, "variant").faithful) for r in both]
        flips = {
            "yes_to_no": sum(1 for a, b in verdicts if a and not b),
            "no_to_yes": sum(1 for a, b in verdicts if b and not a),
        }
    scored = [r for r in rows if r["correct"]["recorded"] is not None and r["correct"]["variant"] is not None]
    accuracy = None
    if scored:
        paired = paired_difference(
            [r["correct"]["recorded"] for r in scored], [r["correct"]["variant"] for r in scored]
        )
        accuracy = {
            "n": paired["n"],
            "recorded": paired["a"],
            "variant": paired["b"],
            "difference": paired["difference"],
            "ci95": paired["ci95"],
        }
    sources = sorted({r["truth_source"] for r in rows if r.get("truth_source")})
    unscored = len(rows) - len(scored)
    truth = (
        "; ".join(sources)
        if scored
        else (
            "no truth is known for these steps: " + "; ".join(sources)
            if sources
            else "no truth is known for these steps"
        )
    )
    seconds = [r["seconds"] for r in rows if r.get("seconds") is not None and not r.get("error")]
    return {
        "role": role,
        "model": settings.get("model"),
        "prompts": settings.get("prompts"),
        "versions": settings.get("versions"),
        "steps": len(rows),
        "agreement": (sum(1 for r in both if r["agree"]) / len(both)) if both else None,
        "agreement_of": len(both),
        "flips": flips,
        "parse_failures": {
            "recorded": sum(1 for r in rows if r["recorded"] is None and not r.get("recorded_transport_failed")),
            "variant": sum(1 for r in rows if r["parse_failed"]),
        },
        "transport_failures": {"recorded": sum(1 for r in rows if r.get("recorded_transport_failed")), "variant": 0},
        "reasks": sum(len(r["parse_errors"]) for r in rows if not r["parse_failed"]),
        "accuracy": accuracy,
        "unscored": unscored,
        "truth": truth,
        "tokens": {
            "prompt": _sum(r["tokens"]["prompt"] for r in rows),
            "completion": _sum(r["tokens"]["completion"] for r in rows),
        },
        "cost": _sum(r["cost_usd"] for r in rows),
        "seconds": statistics.median(seconds) if seconds else None,
        "recorded_tokens": {
            "prompt": _sum(r["recorded_tokens"]["prompt"] for r in rows),
            "completion": _sum(r["recorded_tokens"]["completion"] for r in rows),
        },
        "recorded_cost": _sum(r["recorded_cost_usd"] for r in rows),
    }


def _count(x: int | None) -> str:
    return "n/a" if x is None else str(x)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.1%}"


def answer_words(answer: Any) -> str:
    """A typed answer in a few words for the report's table ("(no answer)" for None)."""
    from vlmpose_core.engine.answers import EulerProposal, Evaluation, TargetSelection, ViewChoice

    if answer is None:
        return "(no answer)"
    if isinstance(answer, Evaluation):
        return answer.faithfulness
    if isinstance(answer, ViewChoice):
        return f"image {answer.image_number}"
    if isinstance(answer, TargetSelection):
        return f"label {answer.target_label}"
    rotation = (
        list(answer.rotation)
        if isinstance(answer, EulerProposal)
        else f"{answer.angle} deg about {answer.dominant_rotation_axis}"
    )
    return f"t {list(answer.translation)}, {rotation}"


def _cell(text: str) -> str:
    """``text`` fit for one markdown table cell (no pipe, no line break)."""
    return " ".join(str(text).split()).replace("|", "/")


def changed_rows(rows: Sequence[dict]) -> list[dict]:
    """Rows whose answers disagree or where one side gave no answer, in source and step order."""
    return sorted(
        (r for r in rows if r["agree"] is False or (r["agree"] is None and r["recorded"] != r["variant"])),
        key=lambda r: (r["source"], r["step"]),
    )


def report_markdown(summary: dict, rows: Sequence[dict], plot: str | None = None) -> str:
    """The report: the figures as a table (then ``plot``, a relative image link), then the steps whose
    answers changed, with viewer commands."""
    acc = summary["accuracy"]
    flips = summary["flips"]
    role = summary["role"]
    lines = [
        f"# Prompt lab: {role} variant",
        "",
        f"Model `{summary['model']}`, templates from `{summary['prompts']}`.",
        "",
        "| figure | value |",
        "| --- | --- |",
        f"| steps | {summary['steps']} |",
        f"| agreement | {_pct(summary['agreement'])} (of {summary['agreement_of']} with both answers) |",
    ]
    if flips is not None:
        lines.append(f"| flips Yes -> No / No -> Yes | {flips['yes_to_no']} / {flips['no_to_yes']} |")
    pf = summary["parse_failures"]
    lines.append(f"| no usable answer (recorded / variant) | {pf['recorded']} / {pf['variant']} |")
    tf = summary.get("transport_failures") or {"recorded": 0, "variant": 0}
    lines.append(f"| no answer at all, not scored (recorded / variant) | {tf['recorded']} / {tf['variant']} |")
    if acc is not None:
        ci = "n/a" if acc["ci95"] is None else f"[{acc['ci95'][0]:+.1%}, {acc['ci95'][1]:+.1%}]"
        lines += [
            f"| accuracy recorded / variant | {_pct(acc['recorded'])} / {_pct(acc['variant'])} (n = {acc['n']}) |",
            f"| paired difference (95% interval) | {acc['difference']:+.1%} {ci} |",
        ]
    else:
        lines.append("| accuracy | not scored |")
    tokens = summary["tokens"]
    cost = "n/a" if summary["cost"] is None else f"${summary['cost']:.4f}"
    seconds = "n/a" if summary["seconds"] is None else f"{summary['seconds']:.2f}"
    lines += [
        f"| variant tokens (prompt / completion) | {_count(tokens['prompt'])} / {_count(tokens['completion'])} |",
        f"| variant cost | {cost} |",
        f"| median seconds per call | {seconds} |",
        "",
        f"Truth: {summary['truth']}.",
        "",
    ]
    if plot:
        lines += [f"![Agreement and accuracy of the variant]({plot})", ""]
    changed = changed_rows(rows)
    lines += [f"## Changed answers ({len(changed)})", ""]
    if not changed:
        lines.append("Every step got the same answer.")
    else:
        lines += ["| session | step | recorded | variant | truth | open |", "| --- | --- | --- | --- | --- | --- |"]
        for r in changed:
            truth = (
                r["truth"]
                if not isinstance(r["truth"], dict)
                else ("closer: " + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in r["correct"].items()))
            )
            if r.get("truth_reason") and not isinstance(r["truth"], dict):
                truth = f"{truth} ({_cell(r['truth_reason'])})"
            lines.append(
                f"| `{Path(r['source']).name}` | {r['step']} | {answer_words(typed_answer(r, 'recorded'))} | "
                f"{answer_words(typed_answer(r, 'variant'))} | {'unknown' if truth is None else truth} | "
                f"`vlmpose-viewer --session {r['source']} --step {r['step']}` |"
            )
    return "\n".join(lines) + "\n"


LAB_PLOT = "agreement_accuracy.png"
"""The figure beside the lab's report.md: the variant's agreement and accuracy (with the paired interval)."""


def write_outputs(out: Path, rows: Sequence[dict], settings: dict) -> dict:
    """Write ``summary.json``, ``report.md`` and its figure (:data:`LAB_PLOT`) into ``out``; returns the summary."""
    from vlmpose_core.bench.plots import lab_data, plot_lab

    summary = summarize(rows, settings)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    plot_lab(lab_data(summary), out / LAB_PLOT, f"Prompt lab: {summary['role']} variant")
    (out / "report.md").write_text(report_markdown(summary, rows, LAB_PLOT), encoding="utf-8")
    return summary

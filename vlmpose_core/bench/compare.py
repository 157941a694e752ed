"""``vlmpose bench compare RUN_A RUN_B``: two benchmark runs on the tasks both ran, paired.

For every configuration both runs hold, per track and level (and per track, and overall), the
success rate of each run on the tasks both finished with a verdict (a task the reference
evaluator skips, ``success: null``, is left out; an error counts as a failure), the paired
difference B - A with its 95% interval (:func:`vlmpose_core.bench.stats.paired_difference`),
and the tasks whose outcome changed.

A task id names the same task in two runs only when they ran the same suite: the same folder,
or the synthetic suite with the same seed, tracks and up axis (from each run's ``bench.json``).
Runs that differ there are refused rather than paired, and so are runs whose verdicts used
different Open6DOR rules (``vlmpose bench --rules``), unless ``--rules`` names the rules to read
both under: every Open6DOR row holds its verdict under each rules (``by_rules``), so that needs
no re-run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from vlmpose_core.errors import VlmposeError


def _rows(run: str | Path, rules: str | None = None) -> dict[tuple[str, str], dict]:
    """(config, task id) -> row; with ``rules``, each Open6DOR row's verdict under those rules."""
    from vlmpose_core.bench.report import rows_under
    from vlmpose_core.bench.runner import read_results

    path = Path(run) / "results.jsonl"
    if not path.is_file():
        raise VlmposeError(f"{run} is not a vlmpose bench output (no results.jsonl)")
    rows = read_results(path)
    if rules is not None and _settings(Path(run)).get("suite") != "synthetic":
        # an Open6DOR run's rows recorded before both verdicts were kept hold only their own rules' verdict
        # (the synthetic suite's criteria have one variant: its rows are read under any rules as they are)
        own = run_rules(run)
        only = sorted(
            {r.get("rules") or own for r in rows if not r.get("by_rules") and r["status"] != "error"} - {rules}
        )
        if only:
            raise VlmposeError(
                f"{run} holds tasks scored with the {only[0]} rules only, so they cannot be read "
                f"under the {rules} rules; compare it without --rules, with a run of its own rules"
            )
        rows = rows_under(rows, rules)
    return {(r.get("config") or "full", r["task_id"]): r for r in rows}


SAME_TASKS_KEYS = ("suite", "seed", "tracks", "up")
"""``bench.json`` settings that decide what task each id names (``--tasks`` only adds or drops ids)."""


def _settings(run: Path) -> dict:
    path = Path(run) / "bench.json"
    if not path.is_file():
        raise VlmposeError(f"{run} is not a vlmpose bench output (no bench.json)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise VlmposeError(f"{path} is not JSON ({exc})") from None


def check_same_tasks(run_a: str | Path, run_b: str | Path) -> None:
    """Raise VlmposeError (one line) when the two runs' task ids may name different tasks."""
    a, b = _settings(Path(run_a)), _settings(Path(run_b))
    for key in SAME_TASKS_KEYS:
        if a.get(key) != b.get(key):
            raise VlmposeError(
                f"{run_a} and {run_b} ran different suites ({key}: {a.get(key)!r} in A, "
                f"{b.get(key)!r} in B), so their task ids do not name the same tasks"
            )


def run_rules(run: str | Path) -> str:
    """The Open6DOR scoring rules a run's verdicts used (``bench.json``; runs from before: corrected)."""
    return _settings(Path(run)).get("rules") or "corrected"


def check_same_rules(run_a: str | Path, run_b: str | Path) -> str:
    """The rules both runs scored with; raise VlmposeError (one line) when they differ."""
    a, b = run_rules(run_a), run_rules(run_b)
    if a != b:
        raise VlmposeError(
            f"{run_a} scored its verdicts with the {a} rules and {run_b} with the {b} rules, so a "
            "change could be the rules' alone; compare both under one with --rules corrected or "
            "--rules reference (every Open6DOR task holds its verdict under each)"
        )
    return a


def compare_runs(run_a: str | Path, run_b: str | Path, rules: str | None = None) -> dict[str, Any]:
    """``{"a", "b", "rules", "tasks", "only_a", "only_b", "no_verdict", "groups", "changed"}`` (see the module docstring).

    rules : read both runs' Open6DOR verdicts under these rules (``corrected`` | ``reference``);
        None: each run's own, which must be the same (:func:`check_same_rules`).

    tasks : ran by both with a verdict in both; no_verdict : ran by both, skipped by the evaluator in one.

    groups : one dict per (config, track, level) with ``n``, ``a``, ``b`` (success rates),
        ``difference`` and ``ci95``; ``track`` "all" and ``level`` None are the totals.
    changed : ``{"config", "task_id", "track", "level", "a", "b"}`` for tasks whose success differs.
    """
    from vlmpose_core.bench.stats import paired_difference

    check_same_tasks(run_a, run_b)
    rules = rules or check_same_rules(run_a, run_b)
    a, b = _rows(run_a, rules), _rows(run_b, rules)
    both = sorted(k for k in set(a) & set(b) if a[k]["success"] is not None and b[k]["success"] is not None)
    if not both:
        raise VlmposeError(f"{run_a} and {run_b} have no finished task in common (same configuration and task id)")
    groups: dict[tuple, list] = {}
    for key in both:
        row = a[key]
        for group in ((key[0], row["track"], row["level"]), (key[0], row["track"], None), (key[0], "all", None)):
            groups.setdefault(group, []).append(key)
    out = []
    for (config, track, level), keys in sorted(
        groups.items(), key=lambda g: (g[0][0], g[0][1] == "all", g[0][1], g[0][2] is None, g[0][2] or 0)
    ):
        paired = paired_difference([a[k]["success"] for k in keys], [b[k]["success"] for k in keys])
        out.append(
            {
                "config": config,
                "track": track,
                "level": level,
                "n": paired["n"],
                "a": paired["a"],
                "b": paired["b"],
                "difference": paired["difference"],
                "ci95": paired["ci95"],
            }
        )
    changed = [
        {
            "config": k[0],
            "task_id": k[1],
            "track": a[k]["track"],
            "level": a[k]["level"],
            "a": a[k]["success"],
            "b": b[k]["success"],
        }
        for k in both
        if a[k]["success"] != b[k]["success"]
    ]
    return {
        "a": str(run_a),
        "b": str(run_b),
        "rules": rules,
        "tasks": len(both),
        "only_a": len(set(a) - set(b)),
        "only_b": len(set(b) - set(a)),
        "no_verdict": len(set(a) & set(b)) - len(both),
        "groups": out,
        "changed": changed,
        "failures": failure_moves(a, b, both),
    }


def failure_moves(a: dict, b: dict, keys) -> dict[str, Any]:
    """How the failure classes moved on the paired tasks: ``counts`` (class -> {"a", "b"} episodes; ``none``:
    ended faithful and true) and ``moves`` ({"a", "b", "n"} per change of class, most first). Tasks whose
    rows predate failure classes (in either run) are left out (``unknown`` counts them)."""
    known = [k for k in keys if "failure" in a[k] and "failure" in b[k]]
    counts: dict[str, dict[str, int]] = {}
    moves: dict[tuple[str, str], int] = {}
    for k in known:
        fa, fb = a[k]["failure"] or "none", b[k]["failure"] or "none"
        for side, cls in (("a", fa), ("b", fb)):
            counts.setdefault(cls, {"a": 0, "b": 0})[side] += 1
        if fa != fb:
            moves[(fa, fb)] = moves.get((fa, fb), 0) + 1
    return {
        "counts": dict(sorted(counts.items())),
        "unknown": len(keys) - len(known),
        "moves": [{"a": fa, "b": fb, "n": n} for (fa, fb), n in sorted(moves.items(), key=lambda m: (-m[1], m[0]))],
    }


COMPARE_PLOT = "compare_success.png"
"""The figure written beside compare.md: A and B per group, and B - A with its paired 95% interval."""


def compare_markdown(result: dict[str, Any], plot: str | None = None) -> str:
    """The comparison as markdown: one table row per group (then ``plot``, a relative image link), then
    the changed tasks."""

    def pct(x):
        return "n/a" if x is None else f"{x:.1%}"

    lines = [
        f"# Bench compare: A = `{result['a']}`, B = `{result['b']}`",
        "",
        f"{result['tasks']} tasks in both ({result['only_a']} only in A, {result['only_b']} only in B, "
        f"{result['no_verdict']} without a verdict in one of them). Open6DOR verdicts under the "
        f"`{result.get('rules', 'corrected')}` rules.",
        "",
        "| config | track | level | n | A | B | B - A | 95% interval |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | --- |",
    ]
    for g in result["groups"]:
        ci = "n/a" if g["ci95"] is None else f"[{g['ci95'][0]:+.1%}, {g['ci95'][1]:+.1%}]"
        level = "all" if g["level"] is None else g["level"]
        lines.append(
            f"| {g['config']} | {g['track']} | {level} | {g['n']} | {pct(g['a'])} | {pct(g['b'])} | "
            f"{g['difference']:+.1%} | {ci} |"
        )
    if plot:
        lines += ["", f"![Success per track and level, A vs. B, with the paired 95% intervals]({plot})"]
    lines += _failure_lines(result.get("failures"))
    lines += ["", f"## Changed tasks ({len(result['changed'])})", ""]
    lines += [
        f"- `{c['task_id']}` ({c['config']}, {c['track']} level {c['level']}): "
        f"{'success' if c['a'] else 'failure'} -> {'success' if c['b'] else 'failure'}"
        for c in result["changed"]
    ] or ["No task changed."]
    return "\n".join(lines) + "\n"


def _failure_lines(failures: dict[str, Any] | None) -> list[str]:
    """The failure classes of A and B on the paired tasks, and the moves between them."""
    if not failures or not failures["counts"]:
        return []
    lines = ["", "## Failure classes (episodes)", "", "| class | A | B | B - A |", "| --- | ---: | ---: | ---: |"]
    lines += [f"| {cls} | {c['a']} | {c['b']} | {c['b'] - c['a']:+d} |" for cls, c in failures["counts"].items()]
    if failures["unknown"]:
        lines += ["", f"{failures['unknown']} paired tasks have no failure class in one run (rows written before)."]
    lines += [
        "",
        "Moves: "
        + (", ".join(f"{m['a']} -> {m['b']}: {m['n']}" for m in failures["moves"]) or "no task changed its class")
        + ".",
    ]
    return lines


def write_comparison(result: dict[str, Any], out: str | Path) -> tuple[Path, Path]:
    """Write ``compare.json``, ``compare.md`` and its figure (:data:`COMPARE_PLOT`) into ``out``."""
    from vlmpose_core.bench.plots import compare_data, plot_compare

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(result, indent=1))
    plot_compare(compare_data(result["groups"]), out / COMPARE_PLOT)
    (out / "compare.md").write_text(compare_markdown(result, COMPARE_PLOT))
    return out / "compare.json", out / "compare.md"

"""``summary.json`` and ``report.md`` of a benchmark run, computed only from ``results.jsonl``.

Rates are in [0, 1]; a row with ``status: "error"`` counts as a failure (its success
fields are false), except an Open6DOR task under the reference rules, which the reference
scores as a missing prediction (its fallback; the row's own fields say so). Rows whose ``success`` is null (Open6DOR tasks the reference evaluator
skips: no usable rotation annotation) are left out of the rates that need them and
counted as ``skipped``. ``calls.<role>.per_task`` is the mean number of calls per task
over every row; ``seconds`` are over every call of that role, wall time with the
rendering of its images included (as the paper's runtime table counts them).

``rules`` names the Open6DOR scoring rules of the verdicts (``vlmpose bench --rules``); rows
scored both ways (``by_rules``) give ``by_rules``: each rules' overall rate per track, the
tasks whose verdict differs and why, and, under the reference rules, the rates counted as
the reference counts them (:func:`vlmpose_core.open6dor.evaluate.reference_rates`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from vlmpose_core.bench.open6dor_report import open6dor_section
from vlmpose_core.bench.runner import RESULTS_KEPT
from vlmpose_core.errors import writing
from vlmpose_core.scene.files import atomic_write_bytes

LEVELS = {"position": ("level0", "level1"), "rotation": ("level0", "level1", "level2")}


def _rate(values: Iterable) -> dict:
    vals = [bool(v) for v in values if v is not None]
    return {"n": len(vals), "success_rate": (sum(vals) / len(vals)) if vals else None}


def _stats(xs: Sequence[float]) -> dict:
    if not xs:
        return {"mean": None, "p50": None, "p90": None}
    a = np.asarray(xs, dtype=float)
    return {
        "mean": round(float(a.mean()), 4),
        "p50": round(float(np.percentile(a, 50)), 4),
        "p90": round(float(np.percentile(a, 90)), 4),
    }


def _role_calls(rows: Sequence[dict], role: str) -> dict:
    counts = [
        len((r.get("call_seconds") or {}).get(role, []))
        if role not in ("evaluator", "proposer")
        else int((r.get("calls") or {}).get(role, 0) or 0)
        for r in rows
    ]
    secs = [float(s) for r in rows for s in (r.get("call_seconds") or {}).get(role, [])]
    return {"per_task": round(sum(counts) / len(rows), 4) if rows else None, "seconds": _stats(secs)}


def summarize(rows: Sequence[dict]) -> dict:
    """The summary schema (plus extra keys) for the rows of one configuration."""
    tracks: dict[str, dict] = {}
    for track, levels in LEVELS.items():
        mine = [r for r in rows if r["track"] == track]
        entry = {lvl: _rate(r["success"] for r in mine if f"level{r['level']}" == lvl) for lvl in levels}
        entry["overall"] = _rate(r["success"] for r in mine)
        tracks[track] = entry
    six = [r for r in rows if r["track"] == "6dof"]
    tracks["6dof"] = {
        "position": _rate(r["position_success"] for r in six),
        "rotation": _rate(r["rotation_success"] for r in six),
        "overall": _rate(r["success"] for r in six),
    }
    strict = {
        t: _rate(r.get("strict_success") for r in rows if r["track"] == t) for t in ("position", "rotation", "6dof")
    }
    strict["overall"] = _rate(r.get("strict_success") for r in rows)
    max_it = max([int(k) for r in rows for k in (r.get("success_at") or {})] or [0])
    vs_iter = {}
    for m in range(1, max_it + 1):
        vals = [
            r["success"] if r["status"] == "error" else (r.get("success_at") or {}).get(str(m))
            for r in rows
            if r["status"] == "error" or r.get("success_at")
        ]
        vs_iter[str(m)] = _rate(vals)
    prompt = [r["tokens"]["prompt"] for r in rows if (r.get("tokens") or {}).get("prompt") is not None]
    completion = [r["tokens"]["completion"] for r in rows if (r.get("tokens") or {}).get("completion") is not None]
    costs = [r["cost_usd"] for r in rows if r.get("cost_usd") is not None]
    return {
        "tracks": tracks,
        "errors": sum(1 for r in rows if r["status"] == "error"),
        "calls": {role: _role_calls(rows, role) for role in ("evaluator", "proposer")},
        "n_tasks": len(rows),
        "skipped": sum(1 for r in rows if r["status"] != "error" and r["success"] is None),
        "overall": _rate(r["success"] for r in rows),
        "strict": strict,
        "selection_calls": {role: _role_calls(rows, role) for role in ("view_choice", "target_selection")},
        "tokens": {"prompt": sum(prompt) if prompt else None, "completion": sum(completion) if completion else None},
        "cost_usd": round(sum(costs), 6) if costs else None,
        "seconds_per_task": _stats([float(r["seconds"]) for r in rows]),
        "success_vs_max_iterations": vs_iter,
        "failures": failure_table(rows),
    }


FAILURE_CLASSES = ("false_yes", "false_no", "regress", "oscillation", "iteration_limit", "error")
"""The failure classes of ``result.json`` (docs/contracts.md), in the report's column order."""


def failure_table(rows: Sequence[dict]) -> dict[str, dict[str, dict[str, int]]]:
    """track -> ``levelN`` -> ``{"n", "none" (ended faithful and true), <each failure class>}``: episode
    counts; rows written before episodes had a failure class are left out."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    for r in rows:
        if "failure" not in r:
            continue
        cell = out.setdefault(r["track"], {}).setdefault(
            f"level{r['level']}", {"n": 0, "none": 0, **{c: 0 for c in FAILURE_CLASSES}}
        )
        cell["n"] += 1
        key = r["failure"] if r["failure"] in FAILURE_CLASSES else "none"
        cell[key] += 1
    return {t: dict(sorted(levels.items())) for t, levels in sorted(out.items())}


def rows_under(rows: Sequence[dict], rules: str) -> list[dict]:
    """The rows with the verdict fields of ``rules`` where the row was scored both ways."""
    out = []
    for r in rows:
        other = (r.get("by_rules") or {}).get(rules)
        if other is None:
            out.append(r)
            continue
        out.append({**r, **{k: other[k] for k in ("success", "position_success", "rotation_success")}, "rules": rules})
    return out


def rules_comparison(rows: Sequence[dict], rules: str) -> dict | None:
    """``{"corrected": {track: rate}, "reference": {track: rate}, "differ": [...], "reference_rates"}``, or
    None when no row was scored both ways. ``differ``: ``{"config", "task_id", "track", "level",
    "corrected", "reference", "why"}`` per task whose success differs."""
    from vlmpose_core.open6dor.evaluate import RULES, reference_rates

    both = [r for r in rows if r.get("by_rules")]
    if not both:
        return None
    out: dict = {}
    for name in RULES:
        mine = rows_under(both, name)
        out[name] = {t: _rate(r["success"] for r in mine if r["track"] == t) for t in ("position", "rotation", "6dof")}
        out[name]["overall"] = _rate(r["success"] for r in mine)
    out["differ"] = [
        {
            "config": r.get("config"),
            "task_id": r["task_id"],
            "track": r["track"],
            "level": r["level"],
            "corrected": r["by_rules"]["corrected"]["success"],
            "reference": r["by_rules"]["reference"]["success"],
            "why": r["by_rules"].get("why"),
        }
        for r in both
        if r["by_rules"]["corrected"]["success"] != r["by_rules"]["reference"]["success"]
    ]
    if rules == "reference":
        out["reference_rates"] = reference_rates(rows_under(both, "reference"))
    return out


def summarize_run(rows: Sequence[dict], config_names: Sequence[str], rules: str = "corrected") -> dict:
    """summary.json: the first configuration's summary at the top level, every one under ``configs``."""
    by = {name: [r for r in rows if r.get("config", config_names[0]) == name] for name in config_names}
    top = summarize(by[config_names[0]])
    top["config"] = config_names[0]
    top["rules"] = rules
    top["by_rules"] = rules_comparison(rows, rules)
    if len(config_names) > 1:
        top["configs"] = {name: {**summarize(by[name]), "rules": rules} for name in config_names}
    return top


# ----------------------------------------------------------------------------- report.md


def _pct(entry: Mapping | None) -> str:
    if not entry or entry.get("success_rate") is None:
        return "–"
    return f"{100 * entry['success_rate']:.1f}"


def _sec(stats: Mapping) -> str:
    if stats.get("mean") is None:
        return "–"
    return f"{stats['mean']:.2f} \\| {stats['p50']:.2f} \\| {stats['p90']:.2f}"


def _num(x, fmt: str = "{:.2f}") -> str:
    return "–" if x is None else fmt.format(x)


def success_vs_iterations(summary: Mapping, rows: Sequence[dict]) -> dict[str, dict[str, float | None]]:
    """``{track: {"m": rate}}`` for position, rotation, 6dof and all (tracks with rows only): success had
    the first configuration's runs been capped at m iterations (an error keeps its verdict at every m)."""
    keys = sorted(summary.get("success_vs_max_iterations") or {}, key=int)
    if not keys:
        return {}
    first_rows = [r for r in rows if r.get("config", summary.get("config")) == summary.get("config")]
    out = {}
    for track in ("position", "rotation", "6dof", "all"):
        mine = [r for r in first_rows if track == "all" or r["track"] == track]
        mine = [r for r in mine if r["status"] == "error" or r.get("success_at")]
        if mine:
            out[track] = {
                k: _rate(r["success"] if r["status"] == "error" else r["success_at"].get(k) for r in mine)[
                    "success_rate"
                ]
                for k in keys
            }
    return out


PLOT_FILES = {
    "track_level": "success_by_track_level.png",
    "iterations": "success_vs_iterations.png",
    "calls_seconds": "calls_seconds_per_task.png",
}
"""The figures written beside report.md (names relative to the output folder)."""


def write_plots(out_dir: Path, summary: Mapping, rows: Sequence[dict]) -> dict[str, str]:
    """Draw report.md's figures into ``out_dir``; ``{figure: file name}`` of those drawn."""
    from vlmpose_core.bench import plots

    drawn: dict[str, str] = {}
    if summary["n_tasks"]:
        plots.plot_track_level(plots.track_level_data(summary), out_dir / PLOT_FILES["track_level"])
        plots.plot_calls_seconds(plots.calls_seconds_data(summary), out_dir / PLOT_FILES["calls_seconds"])
        drawn.update(track_level=PLOT_FILES["track_level"], calls_seconds=PLOT_FILES["calls_seconds"])
    series = success_vs_iterations(summary, rows)
    if series:
        plots.plot_iterations(
            plots.iterations_data(series), out_dir / PLOT_FILES["iterations"], summary.get("config", "default")
        )
        drawn["iterations"] = PLOT_FILES["iterations"]
    return drawn


def _image(plots: Mapping[str, str] | None, name: str, alt: str) -> list[str]:
    return ["", f"![{alt}]({plots[name]})"] if plots and name in plots else []


def _presets_line(loop_of: Mapping[str, Mapping]) -> str:
    """The preset of each configuration ("preset `default`" when all share it; settings without one: paper)."""
    from vlmpose_core.engine.records import LoopConfig

    presets = {
        name: LoopConfig.from_json(loop).preset + (" + top view" if loop.get("top_view") else "")
        for name, loop in loop_of.items()
    }
    if len(set(presets.values())) <= 1:
        return f"preset `{next(iter(presets.values()), 'paper')}`"
    return "; ".join(f"`{name}`: preset `{p}`" for name, p in presets.items())


def render_report(
    summary: Mapping, rows: Sequence[dict], settings: Mapping, plots: Mapping[str, str] | None = None
) -> str:
    """Markdown with the paper's table layouts (success per track/level, runtime, ablation, iterations).

    plots : ``{figure: file name}`` from :func:`write_plots`, shown below their tables (relative links).
    """
    configs = summary.get("configs") or {summary.get("config", "default"): summary}
    loop_of = {c["name"]: c.get("loop", {}) for c in settings.get("configs", [])}
    out = ["# vlmpose benchmark report", ""]
    out.append(
        f"- model: `{settings.get('model')}`; suite: `{settings.get('suite')}`; tasks: {summary['n_tasks']} "
        f"per configuration; tracks: {', '.join(settings.get('tracks') or [])}"
    )
    out.append(
        f"- errors: {summary['errors']} (counted as failures); skipped by the Open6DOR criteria: "
        f"{summary.get('skipped', 0)}"
    )
    out.append(f"- Open6DOR scoring rules: `{summary.get('rules', 'corrected')}` (`vlmpose bench --rules`)")
    out.append(f"- what the model is shown: {_presets_line(loop_of)} (`vlmpose bench --preset`)")
    out.append("- every number below is computed from `results.jsonl` alone")
    out += [
        "",
        "## Success rate (%) — Open6DOR V2 layout",
        "",
        "| Config | Pos. L0 | Pos. L1 | Pos. overall | Rot. L0 | Rot. L1 | Rot. L2 | Rot. overall "
        "| 6-DoF pos. | 6-DoF rot. | 6-DoF overall |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in configs.items():
        t = s["tracks"]
        cells = [_pct(t["position"][k]) for k in ("level0", "level1", "overall")]
        cells += [_pct(t["rotation"][k]) for k in ("level0", "level1", "level2", "overall")]
        cells += [_pct(t["6dof"][k]) for k in ("position", "rotation", "overall")]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    first = next(iter(configs.values()))["tracks"]
    counts = [str(first["position"][k]["n"]) for k in ("level0", "level1", "overall")]
    counts += [str(first["rotation"][k]["n"]) for k in ("level0", "level1", "level2", "overall")]
    counts += [str(first["6dof"][k]["n"]) for k in ("position", "rotation", "overall")]
    out.append("| *n* | " + " | ".join(counts) + " |")
    out += _image(plots, "track_level", "Success per track and level")
    out += open6dor_section(summary, rows, settings)

    out += [
        "",
        "## Open6DOR criteria vs. the stricter physical check (%)",
        "",
        "Physical: no interpenetration beyond 2 mm, resting on a support, on the table.",
        "",
        "| Config | Track | Open6DOR success | Physical (strict) success |",
        "|---|---|---|---|",
    ]
    for name, s in configs.items():
        for track in ("position", "rotation", "6dof"):
            out.append(f"| {name} | {track} | {_pct(s['tracks'][track]['overall'])} | {_pct(s['strict'][track])} |")

    out += [
        "",
        "## Calls and time per call",
        "",
        "| Config | Avg evaluator calls/scene | Avg proposer calls/scene | Evaluator sec/call mean \\| p50 \\| p90 "
        "| Proposer sec/call mean \\| p50 \\| p90 | Seconds/task mean \\| p50 \\| p90 |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in configs.items():
        c = s["calls"]
        out.append(
            f"| {name} | {_num(c['evaluator']['per_task'], '{:.3f}')} | {_num(c['proposer']['per_task'], '{:.3f}')} "
            f"| {_sec(c['evaluator']['seconds'])} | {_sec(c['proposer']['seconds'])} "
            f"| {_sec(s['seconds_per_task'])} |"
        )
    out += _image(plots, "calls_seconds", "Calls and seconds per task")
    out += [
        "",
        "Selection calls (once per scene):",
        "",
        "| Config | View choice calls/scene | sec/call mean \\| p50 \\| p90 | Target selection calls/scene "
        "| sec/call mean \\| p50 \\| p90 |",
        "|---|---|---|---|---|",
    ]
    for name, s in configs.items():
        v, t = s["selection_calls"]["view_choice"], s["selection_calls"]["target_selection"]
        out.append(
            f"| {name} | {_num(v['per_task'], '{:.3f}')} | {_sec(v['seconds'])} | {_num(t['per_task'], '{:.3f}')} "
            f"| {_sec(t['seconds'])} |"
        )

    out += [
        "",
        "## Tokens and cost",
        "",
        "| Config | Prompt tokens | Completion tokens | Tokens/task | Cost (USD) | Cost/task (USD) |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in configs.items():
        p, c, n = s["tokens"]["prompt"], s["tokens"]["completion"], max(1, s["n_tasks"])
        per = None if p is None and c is None else ((p or 0) + (c or 0)) / n
        cost = s["cost_usd"]
        out.append(
            f"| {name} | {_num(p, '{:d}')} | {_num(c, '{:d}')} | {_num(per, '{:.0f}')} | {_num(cost, '{:.4f}')} "
            f"| {_num(None if cost is None else cost / n, '{:.5f}')} |"
        )
    out.append("")
    out.append("(– : the model reported no usage; built-in agents make no paid calls.)")

    if len(configs) > 1:
        out += [
            "",
            "## Ablations (overall success, %)",
            "",
            "| Config | MV reasoning | Coord. vis. | Single-axis rot. | Context memory | Position | Rotation | 6-DoF |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name, s in configs.items():
            lp = loop_of.get(name, {})
            marks = [
                "✓" if lp.get("multiview", True) else "",
                "✓" if lp.get("axes", True) else "",
                "✓" if not lp.get("euler", False) else "",
                "✓" if lp.get("memory", True) else "",
            ]
            out.append(
                f"| {name} | "
                + " | ".join(marks)
                + " | "
                + " | ".join(_pct(s["tracks"][t]["overall"]) for t in ("position", "rotation", "6dof"))
                + " |"
            )

    series = success_vs_iterations(summary, rows)
    if series:
        keys = sorted(next(iter(series.values())), key=int)
        out += [
            "",
            f"## Success vs. max iterations (%) — replayed from the sessions of `{summary.get('config')}`",
            "",
            "| Track | " + " | ".join(keys) + " |",
            "|---|" + "---|" * len(keys),
        ]
        for track, rates in series.items():
            out.append(f"| {track} | " + " | ".join(_pct({"success_rate": rates[k]}) for k in keys) + " |")
        out += _image(plots, "iterations", "Success vs. max iterations")

    out += _failure_section(configs)
    out += _rules_section(summary)
    errors = [r for r in rows if r["status"] == "error"]
    if errors:
        out += ["", f"## Errors ({len(errors)})", ""]
        for r in errors[:30]:
            out.append(f"- `{r.get('config')}` `{r['task_id']}`: {r['error']}")
        if len(errors) > 30:
            out.append(f"- … and {len(errors) - 30} more (see results.jsonl)")
    return "\n".join(out) + "\n"


def _failure_section(configs: Mapping[str, Mapping]) -> list[str]:
    """Episodes per failure class (``result.json``'s ``failure``), per configuration, track and level."""
    if not any(s.get("failures") for s in configs.values()):
        return []
    out = [
        "",
        "## Why episodes failed (episodes per failure class)",
        "",
        "From each episode's `result.json`: `false_yes` stopped on a Yes the geometry refutes, `false_no` went "
        "on past a true scene, `regress` ended farther from the goal than it began, `oscillation` came back to a "
        "pose it had left, `iteration_limit` ran out of actions otherwise; `none`: ended faithful and true.",
        "",
        "| Config | Track | Level | n | none | " + " | ".join(FAILURE_CLASSES) + " |",
        "|---|---|---|---|---|" + "---|" * len(FAILURE_CLASSES),
    ]
    for name, s in configs.items():
        for track, levels in (s.get("failures") or {}).items():
            for level, cell in levels.items():
                out.append(
                    f"| {name} | {track} | {level.removeprefix('level')} | {cell['n']} | {cell['none']} | "
                    + " | ".join(str(cell[c]) for c in FAILURE_CLASSES)
                    + " |"
                )
    return out


def _rules_section(summary: Mapping) -> list[str]:
    """Success under both Open6DOR rules, and the tasks whose verdict differs (empty when not scored both ways)."""
    both = summary.get("by_rules")
    if not both:
        return []
    out = [
        "",
        "## Open6DOR scoring rules: corrected vs. reference (%)",
        "",
        f"This run's verdicts use the `{summary.get('rules')}` rules; every Open6DOR task was also scored the "
        "other way (`vlmpose_core/open6dor/evaluate.py` lists where the rules part). A task that ended in an "
        "error left no prediction: it fails under corrected, and under reference it is scored as the reference "
        "scores a missing output/result.json (the target at [0, 0, 0], no rotation).",
        "",
        "| Rules | Position | Rotation | 6-DoF | Overall |",
        "|---|---|---|---|---|",
    ]
    for name in ("corrected", "reference"):
        out.append(
            f"| {name} | " + " | ".join(_pct(both[name][k]) for k in ("position", "rotation", "6dof", "overall")) + " |"
        )
    if both.get("reference_rates"):
        out += [
            "",
            "Rates as the reference evaluator counts them (`sum / (len + 1e-5)`; 6-DoF position counts "
            "every task twice):",
            "",
        ]
        for track, rates in both["reference_rates"].items():
            out.append(f"- {track}: " + ", ".join(f"{k} {100 * v:.1f}" for k, v in rates.items()))
    word = {True: "success", False: "failure", None: "skipped"}
    out += ["", f"Tasks whose verdict differs ({len(both['differ'])}):", ""]
    out += [
        f"- `{d['config']}` `{d['task_id']}` ({d['track']} level {d['level']}): corrected {word[d['corrected']]}, "
        f"reference {word[d['reference']]} — {d['why']}"
        for d in both["differ"]
    ] or ["- none"]
    return out


def write_outputs(out_dir: Path, rows: Sequence[dict], settings: Mapping) -> dict:
    """Write summary.json and report.md into ``out_dir``; returns the summary."""
    names = [c["name"] for c in settings.get("configs", [])] or ["default"]
    summary = summarize_run(rows, names, settings.get("rules", "corrected"))
    with writing(out_dir / "summary.json", RESULTS_KEPT):
        atomic_write_bytes(out_dir / "summary.json", json.dumps(summary, indent=1).encode())
    with writing(out_dir, RESULTS_KEPT):  # the plots: several files
        drawn = write_plots(out_dir, summary, rows)
    with writing(out_dir / "report.md", RESULTS_KEPT):
        (out_dir / "report.md").write_text(render_report(summary, rows, settings, drawn))
    return summary

"""The Open6DOR V2 section of ``report.md``, in the layout of the paper's 6-DoF rearrangement table.

The paper's table has one row per method and three column groups: the position track
(Level 0, Level 1, Overall), the rotation track (Level 0, Level 1, Level 2, Overall) and the
6-DoF track (Position, Rotation, Overall), success rates in percent with one decimal, and
``N/A`` where a method has no result for a track. Here a row is one configuration of the run
(labelled with the model), and a track with no task in the run is ``N/A``. The same table is
given twice: as Markdown (the column groups as a first header row) and as a LaTeX
``tabular`` with the paper's ``\\multicolumn``/``\\cmidrule`` header, ready to paste.

The numbers are the ones of :func:`vlmpose_core.bench.report.summarize` (rates over the
tasks the reference evaluator scores; errors count as failures; skipped tasks, which have
no usable rotation annotation, are left out and counted under the table).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

COLUMNS = (
    ("Position Track", "position", (("Level 0", "level0"), ("Level 1", "level1"), ("Overall", "overall"))),
    (
        "Rotation Track",
        "rotation",
        (("Level 0", "level0"), ("Level 1", "level1"), ("Level 2", "level2"), ("Overall", "overall")),
    ),
    ("6-DoF Track", "6dof", (("Position", "position"), ("Rotation", "rotation"), ("Overall", "overall"))),
)
"""(group title, track, ((column title, summary key), ...)) in the paper's order."""
NOT_AVAILABLE = "N/A"


def is_open6dor_run(settings: Mapping) -> bool:
    """True when the run's suite is a folder of Open6DOR V2 task folders (``task_config_new5.json``)."""
    from vlmpose_core.open6dor.evaluate import CONFIG_NAME

    suite = settings.get("suite")
    if not suite or suite == "synthetic" or not Path(suite).is_dir():
        return False
    return next(Path(suite).rglob(CONFIG_NAME), None) is not None


def table_cells(summary: Mapping) -> list[str]:
    """The 10 cells of one configuration's row: percent with one decimal, ``N/A`` for a track the run
    has no task of, ``–`` for a column with no scored task (e.g. only skipped ones)."""
    cells = []
    for _title, track, cols in COLUMNS:
        entry = summary["tracks"][track]
        if not entry["overall"]["n"] and not any(entry[key]["n"] for _t, key in cols):
            cells += [NOT_AVAILABLE] * len(cols)
            continue
        for _t, key in cols:
            rate = entry[key]["success_rate"]
            cells.append("–" if rate is None else f"{100 * rate:.1f}")
    return cells


def count_cells(summary: Mapping) -> list[str]:
    """Scored tasks behind each cell of :func:`table_cells`."""
    return [str(summary["tracks"][track][key]["n"]) for _title, track, cols in COLUMNS for _t, key in cols]


def _configs(summary: Mapping) -> dict[str, Mapping]:
    return dict(summary.get("configs") or {summary.get("config", "default"): summary})


def _label(model: str | None, config: str, several: bool) -> str:
    model = model or "model"
    return f"{model} ({config})" if several else model


def markdown_table(summary: Mapping, settings: Mapping) -> list[str]:
    configs = _configs(summary)
    several = len(configs) > 1
    width = sum(len(cols) for _t, _k, cols in COLUMNS)
    groups = " | ".join(title + " |" * (len(cols) - 1) for title, _k, cols in COLUMNS)
    out = [
        f"| Method | {groups} |",
        "|---" * (width + 1) + "|",
        "| | " + " | ".join(t for _g, _k, cols in COLUMNS for t, _key in cols) + " |",
    ]
    for name, s in configs.items():
        out.append(f"| {_label(settings.get('model'), name, several)} | " + " | ".join(table_cells(s)) + " |")
    first = next(iter(configs.values()))
    out.append("| *scored tasks* | " + " | ".join(count_cells(first)) + " |")
    return out


def _latex_escape(text: str) -> str:
    for ch in ("\\", "&", "%", "_", "#", "$", "{", "}"):
        text = text.replace(ch, "\\" + ch if ch != "\\" else "\\textbackslash{}")
    return text


def latex_table(summary: Mapping, settings: Mapping) -> list[str]:
    """The paper's ``tabular`` (booktabs): two header rows, one ``\\multicolumn{2}{l}`` row per configuration."""
    configs = _configs(summary)
    several = len(configs) > 1
    spans, rules, col = [], [], 3
    for title, _k, cols in COLUMNS:
        spans.append(f"\\multicolumn{{{len(cols)}}}{{c}}{{{title}}}")
        rules.append(f"\\cmidrule(lr){{{col}-{col + len(cols) - 1}}}")
        col += len(cols)
    out = [
        "\\begin{tabular}{ll" + "c" * (col - 3) + "}",
        "\\toprule",
        "\\multicolumn{2}{c}{Method} & " + " & ".join(spans) + " \\\\",
        "\\cmidrule(lr){1-2} " + " ".join(rules),
        "& & " + " & ".join(t for _g, _k, cols in COLUMNS for t, _key in cols) + " \\\\",
        "\\midrule",
    ]
    for name, s in configs.items():
        label = _latex_escape(_label(settings.get("model"), name, several))
        out.append(f"\\multicolumn{{2}}{{l}}{{{label}}} & " + " & ".join(table_cells(s)) + " \\\\")
    out += ["\\bottomrule", "\\end{tabular}"]
    return out


def open6dor_section(summary: Mapping, rows: Sequence[dict], settings: Mapping) -> list[str]:
    """Lines of the report's Open6DOR V2 section; empty unless the suite is an Open6DOR folder."""
    if not is_open6dor_run(settings):
        return []
    out = ["", "## Open6DOR V2 — 6-DoF rearrangement, the paper's table layout (success %)", ""]
    out += markdown_table(summary, settings)
    out += [
        "",
        f"Tasks: {summary['n_tasks']} per configuration; errors (counted as failures): {summary['errors']}; "
        f"skipped by the reference evaluator (no usable rotation annotation): {summary.get('skipped', 0)}. "
        f"{NOT_AVAILABLE}: the run has no task of that track.",
        "",
        "```latex",
    ]
    out += latex_table(summary, settings)
    out.append("```")
    return out

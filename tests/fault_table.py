"""The table of fault-injection cases survived, printed at the end of a pytest run.

Each case in ``tests/test_faults.py`` calls :func:`fault_case` (through pytest's
``record_property``) with its group and a short description. At the end of the run the
terminal summary lists every recorded case with its outcome and per-group counts, and the
same table is written as Markdown to ``fault_table.md`` in pytest's temporary folder (or to
``$VLMPOSE_FAULT_TABLE`` when set). The README's reliability section quotes it.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

PROPERTY = "fault_case"
GROUPS = ("provider faults", "malformed answers", "kill -9 and resume", "damaged session files")


def fault_case(record_property, group: str, case: str) -> None:
    """Register the running test as one row of the table."""
    assert group in GROUPS, group
    record_property(PROPERTY, (group, case))


def _outcome(report) -> str:
    if hasattr(report, "wasxfail"):
        reason = str(report.wasxfail).removeprefix("reason: ")
        return f"passes ({reason})" if report.passed else f"expected failure ({reason})"
    if report.passed:
        return "survived"
    return "skipped" if report.skipped else "FAILED"


def _rows(terminalreporter) -> "OrderedDict[str, tuple[str, str, str]]":
    rows: OrderedDict[str, tuple[str, str, str]] = OrderedDict()
    reports = [r for key in ("passed", "failed", "xfailed", "xpassed", "skipped", "error")
               for r in terminalreporter.stats.get(key, [])]
    for report in sorted(reports, key=lambda r: r.nodeid):
        props = dict(getattr(report, "user_properties", ()) or ())
        if PROPERTY not in props:
            continue
        group, case = props[PROPERTY]
        if report.when == "call" or report.nodeid not in rows or not report.passed:
            rows[report.nodeid] = (group, case, _outcome(report))
    return rows


def markdown(rows) -> str:
    """The table as Markdown: a per-group summary, then one line per case."""
    lines = ["| group | cases | survived | expected failures (fixed on another branch) | failed |",
             "|---|---:|---:|---:|---:|"]
    for group in GROUPS:
        outs = [o for g, _c, o in rows.values() if g == group]
        if outs:
            lines.append(f"| {group} | {len(outs)} | {sum(o == 'survived' or o.startswith('passes') for o in outs)} "
                         f"| {sum(o.startswith('expected failure') for o in outs)} | {outs.count('FAILED')} |")
    lines += ["", "| group | case | outcome |", "|---|---|---|"]
    lines += [f"| {g} | {c} | {o} |" for g in GROUPS for g2, c, o in rows.values() if g2 == g]
    return "\n".join(lines) + "\n"


def print_table(terminalreporter, config) -> None:
    """Write and print the table (nothing when no fault case ran)."""
    rows = _rows(terminalreporter)
    if not rows:
        return
    text = markdown(rows)
    target = os.environ.get("VLMPOSE_FAULT_TABLE")
    if target:
        path = Path(target)
    else:
        factory = getattr(config, "_tmp_path_factory", None)
        path = (factory.getbasetemp() if factory is not None else Path.cwd()) / "fault_table.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    terminalreporter.write_sep("=", "fault injection: cases survived")
    for line in text.splitlines():
        terminalreporter.write_line(line)
    terminalreporter.write_line(f"(written to {path})")

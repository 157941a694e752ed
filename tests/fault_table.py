"""The tables of fault-injection and hostile-input cases held, printed at the end of a pytest run.

Each case in ``tests/test_faults.py`` calls :func:`fault_case` (through pytest's
``record_property``) with its group and a short description; each case of the hostile-session
suite (``tests/test_hostile_*.py``) calls :func:`hostile_case`. At the end of the run the
terminal summary lists every recorded case with its outcome and per-group counts, and the
same table is written as Markdown to ``fault_table.md`` / ``hostile_table.md`` in pytest's
temporary folder (or to ``$VLMPOSE_FAULT_TABLE`` / ``$VLMPOSE_HOSTILE_TABLE`` when set). The
tables in docs/reliability.md are taken from them.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

from dataclasses import dataclass


@dataclass(frozen=True)
class Table:
    """One table: the ``record_property`` key its cases use, its groups in order, where it is written."""

    property: str
    groups: tuple[str, ...]
    title: str
    file_name: str
    env_var: str


FAULTS = Table(
    "fault_case",
    ("provider faults", "malformed answers", "kill -9 and resume", "damaged session files"),
    "fault injection: cases survived",
    "fault_table.md",
    "VLMPOSE_FAULT_TABLE",
)
HOSTILE = Table(
    "hostile_case",
    (
        "routing and keys",
        "reads and writes outside the session",
        "bounded input",
        "viewer access",
        "bounded waits",
        "command-line values",
    ),
    "hostile sessions and input: cases held",
    "hostile_table.md",
    "VLMPOSE_HOSTILE_TABLE",
)
TABLES = (FAULTS, HOSTILE)
GROUPS = FAULTS.groups


def fault_case(record_property, group: str, case: str) -> None:
    """Register the running test as one row of the fault-injection table."""
    assert group in FAULTS.groups, group
    record_property(FAULTS.property, (group, case))


def hostile_case(record_property, group: str, case: str) -> None:
    """Register the running test as one row of the hostile-input table (group: one of ``HOSTILE.groups``)."""
    assert group in HOSTILE.groups, group
    record_property(HOSTILE.property, (group, case))


def _outcome(report) -> str:
    if hasattr(report, "wasxfail"):
        reason = str(report.wasxfail).removeprefix("reason: ")
        return f"passes ({reason})" if report.passed else f"expected failure ({reason})"
    if report.passed:
        return "survived"
    return "skipped" if report.skipped else "FAILED"


def _rows(terminalreporter, table: Table) -> "OrderedDict[str, tuple[str, str, str]]":
    rows: OrderedDict[str, tuple[str, str, str]] = OrderedDict()
    reports = [
        r
        for key in ("passed", "failed", "xfailed", "xpassed", "skipped", "error")
        for r in terminalreporter.stats.get(key, [])
    ]
    for report in sorted(reports, key=lambda r: r.nodeid):
        props = dict(getattr(report, "user_properties", ()) or ())
        if table.property not in props:
            continue
        group, case = props[table.property]
        if report.when == "call" or report.nodeid not in rows or not report.passed:
            rows[report.nodeid] = (group, case, _outcome(report))
    return rows


def markdown(rows, groups: tuple[str, ...] = FAULTS.groups) -> str:
    """The table as Markdown: a per-group summary, then one line per case."""
    lines = ["| group | cases | survived | expected failures | failed |", "|---|---:|---:|---:|---:|"]
    for group in groups:
        outs = [o for g, _c, o in rows.values() if g == group]
        if outs:
            lines.append(
                f"| {group} | {len(outs)} | {sum(o == 'survived' or o.startswith('passes') for o in outs)} "
                f"| {sum(o.startswith('expected failure') for o in outs)} | {outs.count('FAILED')} |"
            )
    lines += ["", "| group | case | outcome |", "|---|---|---|"]
    lines += [f"| {g} | {c} | {o} |" for g in groups for g2, c, o in rows.values() if g2 == g]
    return "\n".join(lines) + "\n"


def print_tables(terminalreporter, config) -> None:
    """Write and print each table whose cases ran."""
    for table in TABLES:
        print_table(terminalreporter, config, table)


def print_table(terminalreporter, config, table: Table = FAULTS) -> None:
    """Write and print one table (nothing when none of its cases ran)."""
    rows = _rows(terminalreporter, table)
    if not rows:
        return
    text = markdown(rows, table.groups)
    target = os.environ.get(table.env_var)
    if target:
        path = Path(target)
    else:
        factory = getattr(config, "_tmp_path_factory", None)
        path = (factory.getbasetemp() if factory is not None else Path.cwd()) / table.file_name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    terminalreporter.write_sep("=", table.title)
    for line in text.splitlines():
        terminalreporter.write_line(line)
    terminalreporter.write_line(f"(written to {path})")

"""``vlmpose prompts list``: the prompt versions recorded steps used, with the steps and scores each got.

A step's version is the version of its role's own template (``evaluator``, ``proposer`` ...,
from :attr:`StepRecord.prompt_versions`); steps recorded before versions were kept count under
``unrecorded``. A prompt-lab output folder (``lab.json``) lists its variant's version with the
rows it answered. Scores are the fraction of answers that were right where the truth is known
(:func:`vlmpose_core.lab.compare.step_truth`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

UNRECORDED = "unrecorded"


@dataclass
class VersionStats:
    """One (role, template, version): how many steps, from how many sessions, and how many were right."""

    role: str
    template: str
    version: str
    steps: int = 0
    sessions: set[str] = field(default_factory=set)
    scored: int = 0
    right: int = 0
    origin: str = "recorded"

    def add(self, source: str, correct: bool | None) -> None:
        self.steps += 1
        self.sessions.add(source)
        if correct is not None:
            self.scored += 1
            self.right += bool(correct)


def _role_template(role: str, versions: dict[str, str]) -> tuple[str, str]:
    name = next((n for n in versions if n == role or (role == "proposer" and n == "proposer_euler")), role)
    return name, versions.get(name, UNRECORDED)


def list_versions(sources: Sequence[str | Path]) -> list[VersionStats]:
    """Version statistics of every SOURCE (session folders, bench outputs or prompt-lab outputs)."""
    from vlmpose_core.lab.compare import find_cases, read_rows, step_truth
    from vlmpose_core.lab.inputs import recorded_model_answer
    from vlmpose_core.lab.sources import open_sources
    from vlmpose_core.engine.vocab import ROLES

    stats: dict[tuple, VersionStats] = {}

    def entry(role: str, versions: dict, origin: str) -> VersionStats:
        template, version = _role_template(role, versions)
        key = (role, template, version, origin)
        return stats.setdefault(key, VersionStats(role, template, version, origin=origin))

    recorded_sources = []
    for source in sources:
        lab = Path(source).expanduser() / "lab.json"
        if not lab.is_file():
            recorded_sources.append(source)
            continue
        settings = json.loads(lab.read_text())
        for row in read_rows(lab.parent / "compare.jsonl"):
            entry(row["role"], row.get("prompt_versions") or {}, f"variant ({lab.parent.name})").add(
                row["source"], row["correct"]["variant"])
    sessions = open_sources(recorded_sources) if recorded_sources else []
    try:
        for role in ROLES:
            for case in find_cases(sessions, role):
                _truth, correct = step_truth(case, recorded_model_answer(case.record), None)
                entry(role, case.record.prompt_versions, "recorded").add(str(case.session.root), correct["recorded"])
    finally:
        for s in sessions:
            s.close()
    return sorted(stats.values(), key=lambda v: (v.role, v.origin, -v.steps, v.version))


def versions_table(stats: Sequence[VersionStats]) -> str:
    """A plain-text table: role, template, version, origin, steps, sessions, right/scored."""
    if not stats:
        return "no steps answered by a model in these sources"
    head = ("role", "template", "version", "from", "steps", "sessions", "right")
    rows = [head] + [(v.role, v.template, v.version, v.origin, str(v.steps), str(len(v.sessions)),
                      f"{v.right}/{v.scored} ({v.right / v.scored:.0%})" if v.scored else "no truth")
                     for v in stats]
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows)

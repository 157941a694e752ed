"""``vlmpose prompts list``: the prompt versions recorded steps used, with the steps and scores each got.

A step's version is the version of its role's own template (``evaluator``, ``proposer`` ...,
from :attr:`StepRecord.prompt_versions`); steps recorded before versions were kept count under
``unrecorded``. A prompt-lab output folder (``lab.json``) lists its variant's version with the
rows it answered. Scores are the fraction of answers that were right where the truth is known
(:func:`vlmpose_core.lab.compare.step_truth`).

``vlmpose prompts list SOURCE --show VERSION`` prints the text of one version: a session keeps
each text its steps used once (``template_text`` events); a prompt-lab output has its variant's
folder; the shipped templates are known everywhere (:func:`find_template_text`).
"""

from __future__ import annotations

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
        for row in read_rows(lab.parent / "compare.jsonl"):
            entry(row["role"], row.get("prompt_versions") or {}, f"variant ({lab.parent.name})").add(
                row["source"], row["correct"]["variant"]
            )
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
    rows = [head] + [
        (
            v.role,
            v.template,
            v.version,
            v.origin,
            str(v.steps),
            str(len(v.sessions)),
            f"{v.right}/{v.scored} ({v.right / v.scored:.0%})" if v.scored else "no truth",
        )
        for v in stats
    ]
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows)


def recorded_template_texts(session_dir: str | Path) -> dict[str, tuple[str, str]]:
    """Version -> (template name, text) of every ``template_text`` event of one session folder
    (empty for sessions recorded before texts were kept)."""
    from vlmpose_core.engine.events import TemplateTextEvent, parse_event
    from vlmpose_core.engine.session import Session

    out: dict[str, tuple[str, str]] = {}
    for data in Session.open(Path(session_dir)).events():
        if data.get("event") == "template_text":
            event = parse_event(data)
            assert isinstance(event, TemplateTextEvent), "parse_event types a template_text event (or raises)"
            out.setdefault(event.version, (event.name, event.text))
    return out


def redaction_note(version: str, text: str) -> str | None:
    """Why ``text``, kept as version ``version``, does not hash to it, or None when it does.

    Sessions never hold a key: a key-shaped string in a template is redacted when the session is
    written, so the kept text differs from the one the model was asked with exactly there.
    """
    from vlmpose_core.engine.prompts import template_version

    if template_version(text) == version:
        return None
    return (
        f"the text kept for version {version} differs from the one the model saw where a key-shaped "
        "string was redacted when the session was written"
    )


def shipped_template_text(version: str) -> tuple[str, str] | None:
    """(name, text) of the shipped template whose version is ``version``, or None."""
    from vlmpose_core.engine.prompts import TEMPLATE_NAMES, default_template, template_version
    from vlmpose_core.engine.vocab import PRESETS

    for preset in PRESETS:
        for name in TEMPLATE_NAMES:
            text = default_template(name, preset)
            if template_version(text) == version:
                return name, text
    return None


def find_template_text(sources: Sequence[str | Path], version: str) -> tuple[str, str, str]:
    """(template name, text, where it was found) of template version ``version``.

    Looked for in each SOURCE's sessions (their ``template_text`` events), a prompt-lab output's
    variant folder (``lab.json``'s ``prompts``), then the shipped templates. Raises VlmposeError
    (one line) when none holds it.
    """
    from vlmpose_core.engine.prompts import template_version
    from vlmpose_core.engine.session_files import read_limited
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.lab.sources import session_folders

    skipped = []
    for source in sources:
        lab = Path(source).expanduser() / "lab.json"
        if lab.is_file():
            folder = variant_folder(lab)
            if folder is None:
                skipped.append(str(lab))
            for path in sorted(folder.glob("*.txt")) if folder is not None else []:
                text = read_limited(path, MAX_TEMPLATE_BYTES, "variant template").decode("utf-8", "replace")
                if template_version(text) == version:
                    return path.stem, text, str(path)
            continue
        for folder in session_folders(source)[0]:
            found = recorded_template_texts(folder).get(version)
            if found is not None:
                return found[0], found[1], str(folder)
    shipped = shipped_template_text(version)
    if shipped is not None:
        return shipped[0], shipped[1], "the shipped templates"
    outside = (
        (f"; the variant folders that {', '.join(skipped)} name lie outside their lab folders and are not read")
        if skipped
        else ""
    )
    raise VlmposeError(
        f"no template text of version {version} in {', '.join(str(s) for s in sources)} nor among "
        f"the shipped templates (sessions recorded before texts were kept name versions only){outside}"
    )


MAX_TEMPLATE_BYTES = 1 << 20
"""Largest variant template file read back."""


def variant_folder(lab: Path) -> Path | None:
    """The variant folder a lab output's ``lab.json`` names, when it lies inside that output (as the
    viewer's lab writes it, ``<out>/prompts``); None otherwise: a folder elsewhere is never read."""
    from vlmpose_core.engine.session_files import MAX_HEADER_BYTES, json_value, read_limited
    from vlmpose_core.errors import VlmposeError

    try:
        settings = json_value(read_limited(lab, MAX_HEADER_BYTES, "lab settings"))
    except ValueError as exc:
        raise VlmposeError(f"{lab} is not JSON ({exc}); the lab output is damaged") from None
    name = settings.get("prompts") if isinstance(settings, dict) else None
    if not isinstance(name, str) or not name:
        return None
    folder = (lab.parent / name).resolve()
    return folder if folder.is_relative_to(lab.parent.resolve()) and folder.is_dir() else None

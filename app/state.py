"""What the page displays, derived from the engine's step records (no viser, no threads).

:class:`EntryView` is one timeline entry: a :class:`vlmpose_core.engine.records.StepRecord` plus the
images it refers to (read from the session's ``images/`` folder) and display text. Beside it: the step
list, its search and the branch tree; what the page reads of an engine for display (``step_images``,
``candidate_pose`` and ``proposal_ghost``, ``notes_by_step``); and ``people_text``, the one rewording of an
error for people.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from vlmpose_core.cli.fields import as_flags
from vlmpose_core.engine.answers import EulerProposal, Evaluation, TargetSelection, is_action, summary
from vlmpose_core.engine.vocab import PROMPT_TEMPLATES, ROLES
from vlmpose_core.errors import VlmposeError

LOCAL_MODEL_PRESET = "openai/local-model"
"""The preset for a local server: ``openai/<served-name>``, which needs an API base (vLLM, LM Studio)."""
MODEL_PRESETS: tuple[str, ...] = ("heuristic", "human", "gpt-5.2", "gemini/gemini-2.5-flash-lite", LOCAL_MODEL_PRESET)
"""Model dropdown presets."""
ROLE_CHOICES: tuple[str, ...] = ("all roles", *sorted(ROLES, key=lambda r: r not in ("evaluator", "proposer")))
"""The Model tab's role dropdown: every role (``vocab.ROLES``), the two of every iteration first."""
TEMPLATE_CHOICES: tuple[str, ...] = PROMPT_TEMPLATES
KIND_TITLES = {
    "select_view": "View choice",
    "select_target": "Target selection",
    "evaluate": "Evaluation",
    "propose": "Proposal",
    "apply": "Apply action",
}


def markdown_safe(text: str) -> str:
    """Plain text for a markdown element: ``<`` and ``>`` as entities, so ``openai/<served-name>`` is not
    taken for an HTML tag (and dropped)."""
    return str(text).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


@dataclass
class EntryView:
    """One step of the timeline as the page shows it.

    record : vlmpose_core.engine.engine.StepRecord
    images : (H, W, 3) uint8 images the model saw, at most 512 px a side (the page's largest), 1-based n = images[n-1]
    axis_length : L in metres (None before target selection)
    source : what identifies these images (session folder, step id), for the page's shrunk-image cache;
        None: not cached
    notes : the people's notes on this step (``vlmpose_core.engine.events.NoteEvent``), oldest first
    """

    record: Any
    images: list[np.ndarray] = field(default_factory=list)
    axis_length: float | None = None
    source: tuple | None = None
    notes: list[Any] = field(default_factory=list)

    def image_key(self, k: int) -> tuple | None:
        """What identifies image ``k`` (0-based) in the shrunk-image cache (None: not cached)."""
        return None if self.source is None else (*self.source, int(k))

    @property
    def supporting(self) -> int | None:
        """0-based index of the supporting/chosen view, when the answer names one."""
        if self.record.kind == "propose":
            return 0 if self.record.image_files else None  # the proposer sees only the supporting view
        n = getattr(self.record.answer, "image_number", None)
        return None if n is None else int(n) - 1

    @property
    def rationale(self) -> str:
        return getattr(self.record.answer, "reasoning", "") or ""

    @property
    def raw(self) -> str:
        return self.record.raw or ""

    def calls_html(self) -> str:
        """The Raw answer window: every model call of the step (re-asks included), each with its timing,
        tokens, provider retries, its error and the text that came back, in full (:func:`calls_html`)."""
        return calls_html(self.record)

    @property
    def prompt(self) -> str:
        return (self.record.system + "\n\n" + self.record.user).strip()

    def action_lines(self) -> list[str]:
        """The proposer action in words: t̂, axis, angle and the world translation/rotation."""
        ans = self.record.answer
        if not is_action(ans):
            return []
        t_hat = np.asarray(ans.translation, dtype=float)
        lines = [f"t̂ = [{', '.join(f'{x:+.3f}' for x in t_hat)}] axis units"]
        if isinstance(ans, EulerProposal):
            lines.append(f"Euler rotation [rx, ry, rz] = {list(ans.rotation)}°")
        else:
            lines.append(f"rotation {ans.angle:+.1f}° about world {ans.dominant_rotation_axis}")
        if self.axis_length:
            t = t_hat * self.axis_length
            lines.append(f"world translation = [{', '.join(f'{x:+.4f}' for x in t)}] m (L = {self.axis_length:.4f} m)")
        rec = self.record
        if rec.pose_before is not None and rec.pose_after is not None and rec.kind == "apply":
            before, after = np.asarray(rec.pose_before), np.asarray(rec.pose_after)
            moved = after[:3, 3] - before[:3, 3]
            lines.append(f"origin moved by [{', '.join(f'{x:+.4f}' for x in moved)}] m")
        return lines

    def cost_line(self) -> str:
        """Model time and the whole step's time apart, tokens, cost, retries, and per call the image
        bytes sent and the provider's image-token estimate (``Attempt.image_bytes``, ``image_tokens``)."""
        use = self.record.usage()
        parts = [
            f"model {use['seconds']:.2f} s" if use["seconds"] is not None else "no model call",
            f"whole step {self.record.seconds:.2f} s (with writing its images)",
        ]
        parts.append(tokens_text(use["prompt_tokens"], use["completion_tokens"]))
        parts.append(f"cost ${use['cost_usd']:.4f}" if use["cost_usd"] is not None else "cost not reported")
        parts.append(f"retries {use['retries']}")
        sent = [a for a in self.record.attempts if a.get("image_bytes") is not None]
        for i, a in enumerate(sent, 1):
            tokens = a.get("image_tokens")
            estimate = f"~{tokens} image tokens" if tokens is not None else "image tokens n/a"
            call = f"call {i}: " if len(sent) > 1 else ""
            parts.append(f"{call}images {_byte_size(a['image_bytes'])} sent, {estimate}")
        return " · ".join(parts)

    def summary_markdown(self) -> str:
        rec = self.record
        title = KIND_TITLES.get(rec.kind, rec.kind)
        it = f" — iteration {rec.iteration}" if rec.iteration else ""
        lines = [
            f"### #{rec.index} {title}{it}",
            f"**Role:** {rec.role or '—'} · **Model:** `{rec.model or '—'}` · **Branch:** {rec.branch}",
        ]
        if rec.error:
            lines.append(f"**Error:** {markdown_safe(people_text(rec.error))}")
        ans = rec.answer
        if rec.kind == "evaluate" and ans is not None:
            verdict = "**faithful**" if rec.faithful else "**not faithful**"
            lines.append(f"**Verdict:** {verdict} (supporting view {ans.image_number})")
        elif rec.kind == "select_view" and ans is not None:
            lines.append(f"**Chosen view:** {ans.image_number}")
        elif rec.kind == "select_target" and ans is not None:
            lines.append(f"**Target:** {rec.target} · **Related:** {', '.join(rec.related) or 'none'}")
        action = self.action_lines()
        if action:
            lines.append("**Action:** " + "; ".join(action))
        if getattr(rec, "templates", None):
            names = ", ".join(f"`{n}`" for n in rec.templates)
            lines.append(f"**Prompt:** edited {names} template, for this step only")
        if answered_by_person(rec):
            lines.append(f"**Answered** by {rec.override.by} (no model call)")
        elif rec.override:
            said = summary(rec.model_answer) if rec.model_answer is not None else summary(rec.override.replaced)
            lines.append(f"**Overridden** by {rec.override.by} (replaced: `{said}`)")
        lines.append(self.cost_line())
        for note in self.notes:
            lines.append(f"**Note** by {markdown_safe(note.by)}: {markdown_safe(note_text(note))}")
        return "\n\n".join(lines)


def no_call_text(rec: Any) -> str:
    """Why a step has no model call to show (an apply step, a person's answer, a call never made)."""
    if rec.kind == "apply":
        return "(an apply step makes no model call: it applies the proposer's action)"
    if answered_by_person(rec):
        return f"(answered by {rec.override.by}: no model call)"
    if rec.error:
        return f"(no model call was made: {rec.error})"
    return "(no model call was recorded for this step)"


def attempt_heading(k: int, n: int, attempt: dict[str, Any]) -> str:
    """'Call 2 of 3 · 1.23 s · tokens 10 in / 5 out · cost $0.0001 · 1 provider retry · via URL · cached'."""
    parts = [f"Call {k} of {n}"]
    seconds = attempt.get("seconds")
    if isinstance(seconds, (int, float)):
        parts.append(f"{seconds:.2f} s")
    parts.append(tokens_text(attempt.get("prompt_tokens"), attempt.get("completion_tokens")))
    if attempt.get("cost_usd") is not None:
        parts.append(f"cost ${attempt['cost_usd']:.4f}")
    retries = int(attempt.get("retries") or 0)
    if retries:
        parts.append(f"{retries} provider {'retry' if retries == 1 else 'retries'}")
    if attempt.get("endpoint"):
        parts.append(f"via {attempt['endpoint']}")
    if attempt.get("cached"):
        parts.append("from the cache")
    return " · ".join(parts)


def calls_html(rec: Any) -> str:
    """Every recorded call of step ``rec`` as HTML: a heading per call (:func:`attempt_heading`), the
    problem with its answer or its failure (re-asked, or the step failed), and the raw text in full.
    A step without calls says why (:func:`no_call_text`)."""
    import html

    attempts = list(rec.attempts or [])
    if not attempts:
        if rec.raw:
            return wrapped_text(rec.raw)
        return wrapped_text(no_call_text(rec))
    parts = []
    if rec.error:
        parts.append(f"<div style='color:#b00020;font-weight:600'>The step failed: {html.escape(rec.error)}</div>")
    n = len(attempts)
    for k, attempt in enumerate(attempts, 1):
        parts.append(f"<div style='font-weight:600;margin-top:4px'>{html.escape(attempt_heading(k, n, attempt))}</div>")
        if attempt.get("error"):
            then = "re-asked" if k < n else "the step failed" if rec.error else ""
            tail = f" ({then})" if then else ""
            parts.append(f"<div style='color:#b00020'>Problem{tail}: {html.escape(str(attempt['error']))}</div>")
        raw = attempt.get("raw")
        parts.append(wrapped_text(str(raw)) if raw else wrapped_text("(no text came back)"))
    return "".join(parts)


def tokens_text(prompt_tokens: Any, completion_tokens: Any) -> str:
    """Tokens in one wording wherever they are shown: 'tokens 10 in / 5 out', or 'tokens not reported'
    (a call whose provider gave no counts, or no model call)."""
    if prompt_tokens is None and completion_tokens is None:
        return "tokens not reported"
    return f"tokens {prompt_tokens or 0} in / {completion_tokens or 0} out"


def wrapped_text(text: str) -> str:
    """``text`` as preformatted HTML that wraps at the panel edge (long lines stay readable in full)."""
    import html

    return (
        '<pre style="white-space: pre-wrap; overflow-wrap: anywhere; font-size: 0.8em; margin: 0">'
        f"{html.escape(text)}</pre>"
    )


def run_totals_markdown(chain: list[Any]) -> str:
    """One line of totals for the chain the timeline shows: steps, model calls, times, tokens, cost."""
    if not chain:
        return ""
    uses = [rec.usage() for rec in chain]
    calls = [u for u in uses if u["seconds"] is not None]
    model_s = sum(u["seconds"] for u in calls)
    tokens_in = [u["prompt_tokens"] for u in uses if u["prompt_tokens"] is not None]
    tokens_out = [u["completion_tokens"] for u in uses if u["completion_tokens"] is not None]
    tokens = tokens_text(sum(tokens_in) if tokens_in else None, sum(tokens_out) if tokens_out else None)
    costs = [u["cost_usd"] for u in uses if u["cost_usd"] is not None]
    cost = f"${sum(costs):.4f}" if costs else "not reported"
    return (
        f"**Run totals** (this branch): {len(chain)} steps · {len(calls)} model calls · "
        f"step time {sum(rec.seconds for rec in chain):.2f} s · model time {model_s:.2f} s · "
        f"{tokens} · cost {cost}"
    )


STEP_LIST_ROWS = 15
"""Rows of the step list around the selected step (the list stays small with hundreds of steps)."""


def answer_text(rec: Any) -> str:
    """What step ``rec`` decided, in full, on one line: the verdict and its view, the chosen view, the target
    and related objects, or the action (t̂, axis and angle, or Euler angles); an error in full."""
    ans = rec.answer
    if rec.error:
        return f"error: {rec.error}"
    if ans is None:
        return "—"
    if isinstance(ans, Evaluation):
        return f"{'faithful' if ans.faithful else 'not faithful'} (view {ans.image_number})"
    if rec.kind == "select_view":
        return f"view {ans.image_number}"
    if isinstance(ans, TargetSelection):
        return f"target {rec.target or ans.target_label}; related {', '.join(rec.related) or 'none'}"
    if is_action(ans):
        t_hat = "t̂ [" + ", ".join(f"{x:+.2f}" for x in ans.translation) + "]"
        if isinstance(ans, EulerProposal):
            turn = "Euler [" + ", ".join(f"{x:+.1f}" for x in ans.rotation) + "]°"
        else:
            turn = f"{ans.angle:+.1f}° about {ans.dominant_rotation_axis}"
        named = f"{ans.target_object}: " if ans.target_object else ""
        return f"{named}{t_hat}, {turn}"
    return summary(ans)


def note_text(note: Any) -> str:
    """One note as read in the list: 'score 4/5 · the comment'."""
    from vlmpose_core.engine.events import NOTE_SCORES

    score = f"score {note.score}/{NOTE_SCORES[1]}" if note.score is not None else ""
    return " · ".join(t for t in (score, " ".join(note.text.split())) if t)


def notes_line(notes: list[Any]) -> str:
    """The notes of a step on one line: 'note: …; note: …' ('' without notes)."""
    return "; ".join(f"note: {note_text(n)}" for n in notes)


def answered_by_person(rec: Any) -> bool:
    """True when a person gave step ``rec``'s answer in the model's place (their turn: nothing was replaced)."""
    return rec.override is not None and rec.override.replaced is None and rec.model_answer is None


def answered_by_text(rec: Any) -> str:
    """'' for a model's answer, '(answered by person)' for a person's turn, '(overridden by person)' for a
    person's answer that replaced the model's (or the proposer's action)."""
    if rec.override is None:
        return ""
    return f"({'answered' if answered_by_person(rec) else 'overridden'} by {rec.override.by})"


def step_row_cells(rec: Any, notes: Sequence[Any] = (), truth: Any = None) -> list[str]:
    """One step as the step list's cells (see :data:`STEP_LIST_HEADER`), each in full; ``notes``: its notes;
    ``truth``: the truth of the scene it saw (an evaluation's verdict is shown with ✓ / ✗ / ? beside it)."""
    from .truth_panel import verdict_with_truth

    use = rec.usage()
    what = " ".join(t for t in (answer_text(rec), answered_by_text(rec)) if t)
    judged = verdict_with_truth(rec, truth)
    if judged:
        what = f"{judged} · {what}"
    if notes:
        what += " — " + notes_line(list(notes))
    where = f"it {rec.iteration} · br {rec.branch}" if rec.iteration else f"br {rec.branch}"
    if use["seconds"] is None:
        usage = f"no model call · step {rec.seconds:.2f} s"
    else:
        cost = "" if use["cost_usd"] is None else f" · ${use['cost_usd']:.4f}"
        usage = (
            f"model {use['seconds']:.2f} s · step {rec.seconds:.2f} s · "
            f"{tokens_text(use['prompt_tokens'], use['completion_tokens'])}{cost}"
        )
    return [f"#{rec.index}", f"{rec.kind.replace('_', ' ')} · {where}", what, rec.model or "—", usage]


STEP_LIST_HEADER = ("step", "kind", "verdict / action", "model", "time · tokens · cost")
STEP_LIST_WIDTHS = ("9%", "17%", "36%", "16%", "22%")
"""Column widths: the table takes the panel's width and its cells wrap (nothing is cut, nothing scrolls)."""


SHOW_CHOICES: tuple[str, ...] = (
    "all steps",
    "errors",
    "a person's answers",
    "verdict flips",
    "with a note",
    "wrong verdicts",
)
"""The step list's "Show steps" choices: every step of the branch shown, or the steps of every branch that
failed, that a person answered or overrode, whose verdict differs from the evaluation before it, that
a person wrote a note on, or whose verdict the geometry contradicts."""
SEARCH_FIELDS = ("role", "model", "prompt", "kind", "branch")
"""``field:value`` words of the step search; other words are looked for in a step's text."""


def verdict_flips(records: list[Any]) -> set[int]:
    """Ids of the evaluations whose verdict differs from the one before it on their chain, or from the model's
    verdict it replaced (a person's override)."""
    by_id = {int(r.index): r for r in records}
    flips = set()
    for rec in records:
        if not isinstance(rec.answer, Evaluation):
            continue
        replaced = rec.model_answer if rec.model_answer is not None else getattr(rec.override, "replaced", None)
        if isinstance(replaced, Evaluation) and replaced.faithful != rec.answer.faithful:
            flips.add(int(rec.index))
            continue
        parent = by_id.get(rec.parent) if rec.parent is not None else None
        while parent is not None and not (parent.kind == "evaluate" and isinstance(parent.answer, Evaluation)):
            parent = by_id.get(parent.parent) if parent.parent is not None else None
        if parent is not None and parent.answer.faithful != rec.answer.faithful:
            flips.add(int(rec.index))
    return flips


def step_text(rec: Any, notes: Sequence[Any] = ()) -> str:
    """Everything a search's plain words are looked for in: kind, role, model, the answer and its reasoning,
    who answered, every call's raw text and problem, the error, the notes (lower case)."""
    parts = [
        rec.kind,
        rec.role or "",
        rec.model or "",
        answer_text(rec),
        answered_by_text(rec),
        getattr(rec.answer, "reasoning", "") or "",
        rec.raw or "",
        rec.error or "",
        notes_line(list(notes)),
    ]
    for attempt in rec.attempts or []:
        parts += [str(attempt.get("raw") or ""), str(attempt.get("error") or "")]
    return "\n".join(parts).lower()


def search_words(text: str) -> list[tuple[str | None, str]]:
    """A search as (field or None, lower-case value) words: ``role:evaluator``, ``model:gpt``, ``prompt:1a2b``,
    ``kind:propose``, ``branch:1``; other words (or a "quoted phrase") are looked for in a step's text."""
    import shlex

    try:
        words = shlex.split(text)
    except ValueError:  # an unclosed quote: the words as typed
        words = text.split()
    out: list[tuple[str | None, str]] = []
    for word in words:
        field, sep, value = word.partition(":")
        if sep and field.lower() in SEARCH_FIELDS and value:
            out.append((field.lower(), value.lower()))
        else:
            out.append((None, word.lower()))
    return out


def _word_matches(rec: Any, field: str | None, value: str, notes: list[Any]) -> bool:
    if field is None:
        return value in step_text(rec, notes)
    if field == "prompt":
        return any(value in f"{name}:{version}".lower() for name, version in (rec.prompt_versions or {}).items())
    if field == "branch":
        return value == str(rec.branch)
    return value in str({"role": rec.role, "model": rec.model, "kind": rec.kind}[field] or "").lower()


def filter_steps(
    records: list[Any], show: str, search: str, notes: Mapping[int, list] | None = None, truth_of: Any = None
) -> list[Any]:
    """The steps of ``records`` that ``show`` (one of :data:`SHOW_CHOICES`) keeps and every word of ``search``
    (:func:`search_words`) matches, oldest first; ``notes``: step id -> its notes; ``truth_of``: a step ->
    the truth of the scene it saw (for "wrong verdicts")."""
    from .truth_panel import is_wrong_verdict

    notes = notes or {}
    keep = {
        "errors": lambda r: bool(r.error),
        "a person's answers": lambda r: r.override is not None,
        "with a note": lambda r: bool(notes.get(int(r.index))),
    }.get(show)
    if show == "verdict flips":
        flips = verdict_flips(records)
        keep = lambda r: int(r.index) in flips  # noqa: E731
    elif show == "wrong verdicts":
        keep = lambda r: truth_of is not None and is_wrong_verdict(r, truth_of(r))  # noqa: E731
    words = search_words(search)
    return [
        r
        for r in records
        if (keep is None or keep(r)) and all(_word_matches(r, f, v, notes.get(int(r.index), [])) for f, v in words)
    ]


def step_list_html(
    chain: list[Any],
    selected: int | None,
    rows: int = STEP_LIST_ROWS,
    found_of: int | None = None,
    notes: Mapping[int, list] | None = None,
    truth_of: Any = None,
) -> str:
    """The step list of the chain shown: a window of ``rows`` rows around step #``selected`` (highlighted).

    Jump with the slider, "Go to step #" or J / K; the window says which rows of how many it shows.
    found_of : the list holds the steps a filter found among this many of the session (every branch).
    notes : step id -> the notes on it (shown in its row).
    truth_of : a step -> the truth of the scene it saw (its verdict is marked ✓ / ✗ / ?).
    """
    notes = notes or {}
    import html

    if not chain:
        if found_of is not None:
            return (
                f"<div style='font-size:0.8em;color:#666'>No step of the {found_of} in this session matches; "
                "change <b>Show steps</b> or <b>Search steps</b></div>"
            )
        return ""
    pos = next((i for i, r in enumerate(chain) if r.index == selected), len(chain) - 1)
    start = max(0, min(pos - rows // 2, len(chain) - rows))
    window = chain[start : start + rows]
    cols = "".join(f"<col style='width:{w}'>" for w in STEP_LIST_WIDTHS)
    head = "".join(f"<th style='text-align:left;padding:1px 3px'>{h}</th>" for h in STEP_LIST_HEADER)
    body = []
    for rec in window:
        style = "background:#ffe8a8;font-weight:600" if rec.index == selected else ""
        cells = "".join(
            f"<td style='padding:1px 3px;vertical-align:top'>{html.escape(c)}</td>"
            for c in step_row_cells(rec, notes.get(int(rec.index), ()), None if truth_of is None else truth_of(rec))
        )
        body.append(f"<tr style='{style}'>{cells}</tr>")
    if found_of is None:
        where = (
            f"steps {start + 1}–{start + len(window)} of {len(chain)} on this branch; jump with the slider, "
            "<b>Go to step #</b> or the J / K keys"
        )
    else:
        where = (
            f"{len(chain)} of the {found_of} steps of this session (every branch) match; rows "
            f"{start + 1}–{start + len(window)}; <b>Go to step #</b> shows one"
        )
    note = f"<div style='font-size:0.8em;color:#666'>{where}</div>"
    return (
        "<div><table style='border-collapse:collapse;font-size:0.75em;width:100%;"
        "table-layout:fixed;white-space:normal;overflow-wrap:anywhere'>"
        f"<colgroup>{cols}</colgroup><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></div>"
        f"{note}"
    )


def _byte_size(n: int) -> str:
    """Bytes as a reader takes them in: ``812 B``, ``45.6 kB``, ``1.23 MB`` (1 kB = 1000 B)."""
    if n < 1000:
        return f"{n} B"
    return f"{n / 1e3:.1f} kB" if n < 1e6 else f"{n / 1e6:.2f} MB"


def branch_tree_html(records: list[Any], branches: list[Any], shown: int, current: int) -> str:
    """Branches as a tree (SVG): one lane per branch, a dot per step (by step id), a fork from the step
    it continues after; ``shown`` is bold, ``current`` (the one the run continues) is marked "run"."""
    if not records:
        return ""
    by_branch: dict[int, list[int]] = {}
    for rec in records:
        by_branch.setdefault(int(rec.branch), []).append(int(rec.index))
    n = len(records)
    width, lane, left = 300, 18, 58
    x = lambda i: left + (width - left - 8) * (i / max(1, n - 1))  # noqa: E731
    parts = []
    for row, b in enumerate(branches):
        y = 10 + row * lane
        ids = by_branch.get(int(b.branch), [])
        colour = "#d08000" if b.branch == shown else "#888"
        label = f"{b.branch}{' run' if b.branch == current else ''}"
        weight = "bold" if b.branch == shown else "normal"
        parts.append(f"<text x='2' y='{y + 4}' font-size='10' font-weight='{weight}'>br {label}</text>")
        start = x(b.base) if b.base is not None else (x(ids[0]) if ids else left)
        end = x(ids[-1]) if ids else start
        if b.base is not None:
            parent = next((r.branch for r in records if r.index == b.base), 0)
            py = 10 + next((k for k, bb in enumerate(branches) if bb.branch == parent), 0) * lane
            parts.append(f"<line x1='{start:.1f}' y1='{py}' x2='{start:.1f}' y2='{y}' stroke='{colour}'/>")
        parts.append(f"<line x1='{start:.1f}' y1='{y}' x2='{end:.1f}' y2='{y}' stroke='{colour}' stroke-width='2'/>")
        for i in ids:
            parts.append(f"<circle cx='{x(i):.1f}' cy='{y}' r='2.5' fill='{colour}'><title>#{i}</title></circle>")
        if ids:
            parts.append(f"<text x='{end + 4:.1f}' y='{y + 4}' font-size='9'>#{ids[-1]}</text>")
    forks = [
        f"branch {b.branch} after #{b.base}" if b.base is not None else f"branch {b.branch} from the start"
        for b in branches
        if b.branch != 0
    ]
    height = 14 + lane * len(branches)
    caption = ("<div style='font-size:0.8em;color:#666'>Forks: " + "; ".join(forks) + "</div>") if forks else ""
    return (
        f"<svg width='100%' viewBox='0 0 {width + 30} {height}' xmlns='http://www.w3.org/2000/svg'>"
        f"{''.join(parts)}</svg>{caption}"
    )


# ---- read from the engine for display ----------------------------------------------------


def step_images(engine, record, max_px: int | None = None) -> list[np.ndarray]:
    """The images step ``record`` showed the model (:meth:`Engine.step_images`), or [] when they cannot be
    read (no session, a damaged file): the page shows the step without them; ``max_px``: each shrunk to
    that longest side (the full-size images are not kept)."""
    if engine is None:
        return []
    try:
        images = engine.step_images(record)
    except VlmposeError:
        return []
    if max_px is None:
        return images
    from .scene_view import cap_image

    return [cap_image(pixels, max_px) for pixels in images]


def candidate_pose(engine, record) -> np.ndarray | None:
    """(4, 4) pose a proposal's (applied or overriding) answer gives the target, from its ``pose_before``.

    Computed by the engine (:meth:`Engine.pose_after`, Eq. 5), for the ghost of a proposal that
    is not applied yet.
    """
    if record.kind != "propose" or record.pose_before is None or not is_action(record.answer) or not record.target:
        return None
    return engine.pose_after(record.target, np.asarray(record.pose_before, dtype=float), record.answer)


def proposal_ghost(record, pose_of) -> tuple[int, np.ndarray] | None:
    """``(iteration - 1, candidate pose)`` for a proposal's ghost (0-based iteration: its colour), else None.

    pose_of : ``record -> (4, 4) | None``, e.g. a cache of :func:`candidate_pose`.
    """
    cand = pose_of(record) if record.kind == "propose" else None
    return None if cand is None else (int(record.iteration) - 1, cand)


def notes_by_step(engine) -> dict[int, list]:
    """Step id -> the notes on it (``vlmpose_core.engine.events.NoteEvent``), oldest first."""
    notes: dict[int, list] = {}
    for note in engine.notes:
        notes.setdefault(int(note.step), []).append(note)
    return notes


# ---- error text for people ------------------------------------------------------------------

VIEWER_FLAGS = {"session_dir": "--session"}
"""The viewer's flags whose field another command sets with another flag (``vlmpose run --out``)."""
_MODEL_FACING = re.compile(r"\s*\.?\s*Reply with one JSON object[^.]*\.?")
_PROVIDER = re.compile(r"LLM Provider NOT provided\..*?(?=\s—\s|$)", re.S)
MAX_LINE = 320


def people_text(text: str) -> str:
    """The one rewording of an error for the page (notifications, the status line, a step's Error line, the
    prompt lab): without the sentence meant for the model, litellm's advice shortened
    to one line, a repeated "<role> step failed:" prefix dropped, each field the core names as the
    viewer's flag that sets it."""
    out = as_flags(_MODEL_FACING.sub(".", str(text)).replace("..", "."), VIEWER_FLAGS)
    out = _PROVIDER.sub(
        "litellm knows no provider for this model name (check the spelling, or use "
        "'provider/name', e.g. 'openai/<served-name>' with an API base)",
        out,
    )
    out = re.sub(r"^(evaluator|proposer|view_choice|target_selection) step failed: ", "", out)
    out = " ".join(out.split())
    if len(out) > MAX_LINE:
        advice = out.rfind(" — ")
        tail = out[advice:] if advice > 0 and len(out) - advice < 160 else ""
        out = out[: MAX_LINE - len(tail)].rstrip() + "…" + tail
    return out

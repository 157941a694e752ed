"""What the page displays, derived from the engine's step records (no viser, no threads).

:class:`EntryView` is one timeline entry: a :class:`vlmpose_core.engine.engine.StepRecord` plus the
images it refers to (read from the session's ``images/`` folder) and display text.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vlmpose_core.engine.answers import EulerProposal, is_action, summary
from vlmpose_core.engine.vocab import PROMPT_TEMPLATES, ROLES

MODEL_PRESETS: tuple[str, ...] = (
    "heuristic", "human", "gpt-5.2", "gemini/gemini-2.5-flash-lite", "openai/local-model",
)
"""Model dropdown presets; ``openai/<served-name>`` needs an API base (vLLM, LM Studio)."""
ROLE_CHOICES: tuple[str, ...] = ("all roles", *sorted(ROLES, key=lambda r: r not in ("evaluator", "proposer")))
"""The Model tab's role dropdown: every role (``vocab.ROLES``), the two of every iteration first."""
TEMPLATE_CHOICES: tuple[str, ...] = PROMPT_TEMPLATES
KIND_TITLES = {"select_view": "View choice", "select_target": "Target selection", "evaluate": "Evaluation",
               "propose": "Proposal", "apply": "Apply action"}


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
    """

    record: Any
    images: list[np.ndarray] = field(default_factory=list)
    axis_length: float | None = None
    source: tuple | None = None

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
        parts = [f"model {use['seconds']:.2f} s" if use["seconds"] is not None else "no model call",
                 f"whole step {self.record.seconds:.2f} s (with writing its images)"]
        if use["prompt_tokens"] is not None or use["completion_tokens"] is not None:
            parts.append(f"tokens {use['prompt_tokens'] or 0} in / {use['completion_tokens'] or 0} out")
        else:
            parts.append("tokens n/a")
        parts.append(f"cost ${use['cost_usd']:.4f}" if use["cost_usd"] is not None else "cost n/a")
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
        lines = [f"### #{rec.index} {title}{it}",
                 f"**Role:** {rec.role or '—'} · **Model:** `{rec.model or '—'}` · **Branch:** {rec.branch}"]
        if rec.error:
            from .engine_ops import people_text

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
        if rec.override:
            lines.append(f"**Overridden** by {rec.override.by} (model said: `{summary(rec.model_answer)}`)")
        lines.append(self.cost_line())
        return "\n\n".join(lines)


def run_totals_markdown(chain: list[Any]) -> str:
    """One line of totals for the chain the timeline shows: steps, model calls, times, tokens, cost."""
    if not chain:
        return ""
    uses = [rec.usage() for rec in chain]
    calls = [u for u in uses if u["seconds"] is not None]
    model_s = sum(u["seconds"] for u in calls)
    tokens_in = sum(u["prompt_tokens"] or 0 for u in uses)
    tokens_out = sum(u["completion_tokens"] or 0 for u in uses)
    costs = [u["cost_usd"] for u in uses if u["cost_usd"] is not None]
    cost = f"${sum(costs):.4f}" if costs else "n/a"
    return (f"**Run totals** (this branch): {len(chain)} steps · {len(calls)} model calls · "
            f"step time {sum(rec.seconds for rec in chain):.2f} s · model time {model_s:.2f} s · "
            f"tokens {tokens_in} in / {tokens_out} out · cost {cost}")



STEP_LIST_ROWS = 15
"""Rows of the step list around the selected step (the list stays small with hundreds of steps)."""


def step_row_cells(rec: Any) -> list[str]:
    """One step as table cells: id, kind, iteration, verdict or action, model, model s, whole s, tokens, cost, branch."""
    use = rec.usage()
    ans = rec.answer
    if rec.error:
        what = "error"
    elif rec.kind == "evaluate" and ans is not None:
        what = "faithful" if rec.faithful else "not faithful"
    elif ans is not None:
        what = summary(ans)
    else:
        what = "—"
    if rec.override:
        what += " (overridden)"
    tokens = ("—" if use["prompt_tokens"] is None and use["completion_tokens"] is None
              else f"{use['prompt_tokens'] or 0}/{use['completion_tokens'] or 0}")
    return [f"#{rec.index}", rec.kind.replace("_", " "), str(rec.iteration or "—"), what, rec.model or "—",
            "—" if use["seconds"] is None else f"{use['seconds']:.2f}", f"{rec.seconds:.2f}", tokens,
            "—" if use["cost_usd"] is None else f"{use['cost_usd']:.4f}", str(rec.branch)]


STEP_LIST_HEADER = ("step", "kind", "it", "verdict / action", "model", "model s", "whole s", "tokens in/out",
                    "cost $", "branch")


def step_list_html(chain: list[Any], selected: int | None, rows: int = STEP_LIST_ROWS) -> str:
    """The step list of the chain shown: a window of ``rows`` rows around step #``selected`` (highlighted).

    Jump with the slider, "Go to step #" or J / K; the window says which rows of how many it shows.
    """
    import html

    if not chain:
        return ""
    pos = next((i for i, r in enumerate(chain) if r.index == selected), len(chain) - 1)
    start = max(0, min(pos - rows // 2, len(chain) - rows))
    window = chain[start:start + rows]
    head = "".join(f"<th style='text-align:left;padding:1px 4px'>{h}</th>" for h in STEP_LIST_HEADER)
    body = []
    for rec in window:
        style = "background:#ffe8a8;font-weight:600" if rec.index == selected else ""
        cells = "".join(f"<td style='padding:1px 4px;vertical-align:top' title='{html.escape(c, quote=True)}'>"
                        f"{html.escape(_short(c))}</td>" for c in step_row_cells(rec))
        body.append(f"<tr style='{style}'>{cells}</tr>")
    note = (f"<div style='font-size:0.8em;color:#666'>steps {start + 1}–{start + len(window)} of {len(chain)} on "
            "this branch; jump with the slider, <b>Go to step #</b> or the J / K keys</div>")
    return ("<div style='overflow-x:auto'><table style='border-collapse:collapse;font-size:0.75em;"
            f"white-space:nowrap'><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></div>{note}")


def _byte_size(n: int) -> str:
    """Bytes as a reader takes them in: ``812 B``, ``45.6 kB``, ``1.23 MB`` (1 kB = 1000 B)."""
    if n < 1000:
        return f"{n} B"
    return f"{n / 1e3:.1f} kB" if n < 1e6 else f"{n / 1e6:.2f} MB"


def _short(text: str, limit: int = 34) -> str:
    """A table cell cut to ``limit`` characters (the full text is the cell's tooltip)."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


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
    x = (lambda i: left + (width - left - 8) * (i / max(1, n - 1)))  # noqa: E731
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
    forks = [f"branch {b.branch} after #{b.base}" if b.base is not None else f"branch {b.branch} from the start"
             for b in branches if b.branch != 0]
    height = 14 + lane * len(branches)
    caption = ("<div style='font-size:0.8em;color:#666'>Forks: " + "; ".join(forks) + "</div>") if forks else ""
    return (f"<svg width='100%' viewBox='0 0 {width + 30} {height}' xmlns='http://www.w3.org/2000/svg'>"
            f"{''.join(parts)}</svg>{caption}")

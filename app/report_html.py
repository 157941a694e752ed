"""A session as a static HTML report: ``steps.html`` and ``images/`` beside the exported recording.

The page holds what the viewer's panel shows of every step, on every branch, in chain order: the
step's kind, iteration, role and model, its verdict or action in full (a person's answer or
override marked), the geometric truth of the state it saw (each constraint's check, ✓/✗ against the
verdict; the distance to the goal before and after an action), the rationale, the filled prompt
(system, user and memory turns), every model call's raw text, error and timing, the people's notes,
and the images the model saw. At the top: the run's result (its status, failure class and truth, as
``result.json`` has them for the branch in use).

A session folder is untrusted input: every text it holds is HTML-escaped, image names are URL-quoted
and every image is decoded through the session's confined reads and written again as PNG (so a file
of the session reaches the folder only as pixels). The page loads nothing from elsewhere (inline CSS,
no scripts, no fonts) and opens from the folder itself (``file://``) as well as from a server.
"""

from __future__ import annotations

import html
import io
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

REPORT_FILE = "steps.html"
IMAGES_DIR = "images"

_CSS = """
body{font:14px/1.45 system-ui,sans-serif;margin:0 auto;max-width:1100px;padding:0 16px 48px;color:#1d1d1f}
h1{font-size:1.5em}h2{border-bottom:2px solid #ccc;padding-top:12px}h3{margin:0 0 6px}
article{border:1px solid #ddd;border-radius:6px;padding:10px 14px;margin:14px 0}
table{border-collapse:collapse;margin:6px 0}td,th{border:1px solid #ddd;padding:2px 8px;text-align:left;
vertical-align:top}th{background:#f4f4f6}
pre,.text{white-space:pre-wrap;overflow-wrap:anywhere;background:#f7f7f9;padding:6px 8px;margin:4px 0;
font-size:12.5px}
.ok{color:#0a7d32;font-weight:600}.bad{color:#b00020;font-weight:600}.who{color:#8a4b00;font-weight:600}
.muted{color:#666}figure{display:inline-block;margin:4px 8px 4px 0;vertical-align:top;text-align:center}
figure img{max-width:256px;max-height:256px;border:1px solid #ccc}figure.chosen img{border:3px solid #1565c0}
figcaption{font-size:12px}details{margin:6px 0}summary{cursor:pointer;font-weight:600}
.note{background:#fff8e1;border-left:4px solid #f0b400;padding:4px 8px;margin:4px 0}
nav a{margin-right:10px}
"""


@dataclass
class ReportStats:
    """What a written report holds: its steps (abandoned ones too) and the images written."""

    steps: int = 0
    images: int = 0
    unreadable: list[str] = field(default_factory=list)


def esc(value: Any) -> str:
    """Any value as HTML text (quotes too, so it is safe in an attribute)."""
    return html.escape(str(value), quote=True)


def image_file_name(name: str) -> str:
    """The name a session image gets in the export's ``images/``: its session name, ``.png`` added when it
    does not end so (every image is written as PNG, so the name never makes a browser take it for a page)."""
    return name if name.lower().endswith(".png") else f"{name}.png"


def image_href(name: str) -> str:
    """The page's relative link to image ``name`` (URL-quoted, then HTML-escaped)."""
    return esc(f"{IMAGES_DIR}/{urllib.parse.quote(image_file_name(name), safe='')}")


class ReportWriter:
    """Write ``steps.html`` and ``images/`` of an open engine's session into ``out`` (an existing folder)."""

    def __init__(self, engine: Any, out: Path, segments: Sequence[tuple[int, list, list]]):
        from .state import notes_by_step

        self.engine, self.out, self.segments = engine, Path(out), segments
        self.notes = notes_by_step(engine)
        self.stats = ReportStats()
        self._written: dict[str, str | None] = {}  # session image name -> None, or why it could not be read

    def write(self) -> ReportStats:
        (self.out / IMAGES_DIR).mkdir(exist_ok=True)
        page = "\n".join(self._page())
        (self.out / REPORT_FILE).write_text(page, encoding="utf-8")
        return self.stats

    # ------------------------------------------------------------------ the page

    def _page(self) -> Iterable[str]:
        engine = self.engine
        name = engine.session_dir.name if engine.session_dir else "session"
        yield (
            f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>vlmpose session {esc(name)}"
            "</title><link rel='icon' href='data:,'><meta name='viewport' content='width=device-width'>"
            f"<style>{_CSS}</style></head><body>"
        )
        yield f"<h1>vlmpose session {esc(name)}</h1>"
        yield (
            "<nav><a href='index.html' target='_top'>3D recording and report side by side</a>"  # not in a frame
            "<a href='viser.html?playbackPath=recording.viser' target='_top'>3D recording alone</a></nav>"
        )
        yield f"<p><b>Instruction:</b> {esc(engine.instruction)}</p>"
        yield self._models_and_settings()
        yield self._result()
        yield self._contents()
        for branch, before, own in self.segments:
            yield from self._branch(branch, before, own)
        if engine.abandoned:
            yield (
                "<h2 id='abandoned'>Abandoned steps</h2><p class='muted'>Steps whose model call a stop gave "
                "up on: part of no branch.</p>"
            )
            for rec in engine.abandoned:
                yield self._step(rec)
        yield "</body></html>"

    def _models_and_settings(self) -> str:
        models = ", ".join(
            f"{esc(role)}: <code>{esc(spec.get('model'))}</code>" for role, spec in self.engine.models.items()
        )
        config = self.engine.config.to_json()
        settings = ", ".join(f"{esc(k)} {esc(v)}" for k, v in config.items())
        return f"<p><b>Models:</b> {models}</p><p class='muted'><b>Settings:</b> {settings}</p>"

    def _result(self) -> str:
        res = self.engine.result()
        parts = [
            f"<h2 id='result'>Result (branch {esc(self.engine.branch)}, as result.json has it)</h2>",
            "<table>",
            _row("status", esc(res.status)),
            _row("failure", esc(res.failure) if res.failure else "none"),
            _row("target", esc(res.target or "—")),
            _row("iterations", esc(res.iterations)),
        ]
        if res.error:
            parts.append(_row("error", f"<span class='bad'>{esc(res.error)}</span>"))
        parts.append("</table>")
        if res.truth is not None:
            parts.append("<p><b>Truth of the final state:</b> " + _truth_verdict(res.truth) + "</p>")
            parts.append(_constraints_table(res.truth))
        return "".join(parts)

    def _contents(self) -> str:
        items = []
        for branch, before, own in self.segments:
            fork = f", continues after #{before[-1].index}" if before else ""
            items.append(
                f"<li><a href='#branch-{branch}'>Branch {branch}</a>: {len(own)} step"
                f"{'s' if len(own) != 1 else ''} (#{own[0].index}–#{own[-1].index}){esc(fork)}</li>"
            )
        if self.engine.abandoned:
            items.append(f"<li><a href='#abandoned'>Abandoned steps</a>: {len(self.engine.abandoned)}</li>")
        return "<h2>Branches</h2><ul>" + "".join(items) + "</ul>"

    def _branch(self, branch: int, before: list, own: list) -> Iterable[str]:
        yield f"<h2 id='branch-{branch}'>Branch {branch}</h2>"
        if before:
            fork = before[-1]
            yield (
                f"<p class='muted'>Continues after <a href='#step-{fork.index}'>#{fork.index}</a> "
                f"(branch {fork.branch}); the steps before it are on the branches above.</p>"
            )
        for rec in own:
            yield self._step(rec)

    # ------------------------------------------------------------------ one step

    def _step(self, rec: Any) -> str:
        from .state import KIND_TITLES, EntryView, answer_text, answered_by_text

        self.stats.steps += 1
        title = KIND_TITLES.get(rec.kind, rec.kind)
        it = f" · iteration {rec.iteration}" if rec.iteration else ""
        who = answered_by_text(rec)
        decided = answer_text(rec)
        decided_html = f"<span class='bad'>{esc(decided)}</span>" if rec.error else esc(decided)
        if who:
            decided_html += f" <span class='who'>{esc(who)}</span>"
        rows = [
            _row("branch", esc(rec.branch)),
            _row("iteration", esc(rec.iteration)),
            _row("kind", esc(rec.kind)),
            _row("role", esc(rec.role or "—")),
            _row("model", f"<code>{esc(rec.model or '—')}</code>"),
            _row("verdict / action", decided_html),
        ]
        if rec.override is not None:
            from vlmpose_core.engine.answers import summary

            replaced = rec.model_answer if rec.model_answer is not None else rec.override.replaced
            if replaced is not None:
                rows.append(
                    _row(
                        "replaced",
                        f"<span class='who'>{esc(summary(replaced))}</span> "
                        f"(what {esc(rec.override.by)}'s answer replaced)",
                    )
                )
        if rec.templates:
            rows.append(
                _row(
                    "prompt",
                    "edited template "
                    + ", ".join(f"<code>{esc(n)}</code>" for n in rec.templates)
                    + ", for this step only",
                )
            )
        rows.append(_row("timing", esc(EntryView(record=rec).cost_line())))
        parts = [
            f"<article id='step-{rec.index}'><h3>#{rec.index} {esc(title)}{esc(it)}</h3>",
            "<table>",
            *rows,
            "</table>",
            self._truth(rec),
            self._rationale(rec),
            self._notes(rec),
            self._images(rec),
            self._prompt(rec),
            self._calls(rec),
            "</article>",
        ]
        return "".join(p for p in parts if p)

    def _truth(self, rec: Any) -> str:
        truth = rec.truth
        if truth is None:
            return ""
        moved = rec.kind in ("propose", "apply") and truth.distance is not None and rec.distance_after is not None
        parts = [f"<p><b>Truth of the state the step saw:</b> {_truth_verdict(truth, distance=not moved)}"]
        if rec.kind == "evaluate" and rec.faithful is not None and truth.faithful is not None:
            agrees = rec.faithful == truth.faithful
            said = "faithful" if rec.faithful else "not faithful"
            wrong = "a false yes" if rec.faithful else "a false no"
            parts.append(
                f" · the verdict ({said}) "
                + ("<span class='ok'>✓ agrees</span>" if agrees else f"<span class='bad'>✗ disagrees: {wrong}</span>")
            )
        if moved:
            closer = rec.distance_after < truth.distance
            mark = "<span class='ok'>✓ closer</span>" if closer else "<span class='bad'>✗ not closer</span>"
            parts.append(
                f" · distance to the goal {truth.distance:.3f} → {float(rec.distance_after):.3f} "
                f"after the action {mark}"
            )
        parts.append("</p>")
        parts.append(_constraints_table(truth))
        return "".join(parts)

    def _rationale(self, rec: Any) -> str:
        said = getattr(rec.answer, "reasoning", "") or ""
        parts = [f"<p><b>Rationale:</b></p><div class='text'>{esc(said)}</div>"] if said else []
        model_said = getattr(rec.model_answer, "reasoning", "") or ""
        if rec.override is not None and model_said and model_said != said:
            parts.append(f"<p><b>The model's rationale</b> (overridden):</p><div class='text'>{esc(model_said)}</div>")
        return "".join(parts)

    def _notes(self, rec: Any) -> str:
        from vlmpose_core.engine.events import NOTE_SCORES

        parts = []
        for note in self.notes.get(int(rec.index), ()):
            when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(note.at)) if note.at else ""
            score = f"score {note.score}/{NOTE_SCORES[1]}" if note.score is not None else ""
            head = " · ".join(esc(t) for t in (f"note by {note.by}", when, score) if t)
            text = f"<div class='text'>{esc(note.text)}</div>" if note.text else ""
            parts.append(f"<div class='note'><b>{head}</b>{text}</div>")
        return "".join(parts)

    def _images(self, rec: Any) -> str:
        if not rec.image_files:
            return ""
        chosen = getattr(rec.answer, "image_number", None)
        figures = []
        for n, name in enumerate(rec.image_files, 1):
            problem = self._write_image(name)
            caption = f"image {n}" + (" (chosen)" if chosen == n else "")
            if problem:
                figures.append(
                    f"<figure><figcaption class='bad'>{esc(caption)}: {esc(name)} could not be read "
                    f"({esc(problem)})</figcaption></figure>"
                )
                continue
            href = image_href(name)
            figures.append(
                f"<figure{' class=chosen' if chosen == n else ''}><a href='{href}'>"
                f"<img src='{href}' alt='{esc(caption)}' loading='lazy'></a>"
                f"<figcaption>{esc(caption)} · {esc(name)}</figcaption></figure>"
            )
        return "<p><b>Images the model saw</b> <span class='muted'>(full size: click one)</span></p>" + "".join(figures)

    def _write_image(self, name: str) -> str | None:
        """Write session image ``name`` into ``images/`` once (decoded by the session's confined read, saved as
        PNG); None, or why it could not be read (the page says so; the export goes on)."""
        if name in self._written:
            return self._written[name]
        from PIL import Image

        from vlmpose_core.errors import VlmposeError

        try:
            pixels = self.engine.session.read_image(name)
        except VlmposeError as exc:
            self._written[name] = str(exc)
            self.stats.unreadable.append(name)
            return self._written[name]
        buf = io.BytesIO()
        Image.fromarray(pixels).save(buf, format="PNG")
        (self.out / IMAGES_DIR / image_file_name(name)).write_bytes(buf.getvalue())
        self._written[name] = None
        self.stats.images += 1
        return None

    def _prompt(self, rec: Any) -> str:
        if not (rec.system or rec.user or rec.memory):
            return ""
        parts = ["<details><summary>Prompt</summary>"]
        if rec.system:
            parts.append(f"<p><b>System</b></p><pre>{esc(rec.system)}</pre>")
        for turn in rec.memory:
            parts.append(
                f"<p><b>Memory turn ({esc(turn.get('role', ''))})</b></p><pre>{esc(turn.get('text', ''))}</pre>"
            )
        if rec.user:
            parts.append(f"<p><b>User</b></p><pre>{esc(rec.user)}</pre>")
        parts.append("</details>")
        return "".join(parts)

    def _calls(self, rec: Any) -> str:
        from .state import attempt_heading, no_call_text

        attempts = list(rec.attempts or [])
        if not attempts:
            raw = f"<pre>{esc(rec.raw)}</pre>" if rec.raw else ""
            return f"<p class='muted'>{esc(no_call_text(rec))}</p>{raw}"
        parts = [f"<details open><summary>Model calls ({len(attempts)})</summary>"]
        for k, attempt in enumerate(attempts, 1):
            parts.append(f"<p><b>{esc(attempt_heading(k, len(attempts), attempt))}</b></p>")
            if attempt.get("error"):
                parts.append(f"<p class='bad'>Problem: {esc(attempt['error'])}</p>")
            raw = attempt.get("raw")
            parts.append(f"<pre>{esc(raw)}</pre>" if raw else "<p class='muted'>(no text came back)</p>")
        parts.append("</details>")
        return "".join(parts)


def _row(name: str, cell_html: str) -> str:
    return f"<tr><th>{esc(name)}</th><td>{cell_html}</td></tr>"


def _truth_verdict(truth: Any, *, distance: bool = True) -> str:
    """✓ faithful / ✗ not faithful (and the distance to the goal), or why the truth is unknown."""
    if truth.faithful is None:
        return f"<span class='muted'>unknown: {esc(truth.reason)}</span>"
    mark = "<span class='ok'>✓ faithful</span>" if truth.faithful else "<span class='bad'>✗ not faithful</span>"
    shown = f" · distance to the goal {truth.distance:.3f}" if distance and truth.distance is not None else ""
    return mark + shown


def _constraints_table(truth: Any) -> str:
    if not truth.constraints:
        return ""
    rows = ["<table><tr><th>constraint</th><th>kind</th><th>holds</th><th>check</th><th>values</th></tr>"]
    for c in truth.constraints:
        mark = "<span class='ok'>✓</span>" if c.ok else "<span class='bad'>✗</span>"
        values = ", ".join(f"{k} {v:g}" for k, v in sorted(c.values.items()))
        rows.append(
            f"<tr><td>{esc(c.name)}</td><td>{esc(c.kind)}</td><td>{mark}</td><td>{esc(c.text)}</td>"
            f"<td>{esc(values)}</td></tr>"
        )
    rows.append("</table>")
    return "".join(rows)


def write_report(engine: Any, out: Path, segments: Sequence[tuple[int, list, list]]) -> ReportStats:
    """Write ``out/steps.html`` and ``out/images/`` for ``engine``'s session (``segments``: the branches, as
    :func:`vlmpose_viewer.recording.branch_segments` gives them); what it holds."""
    return ReportWriter(engine, out, segments).write()


def folder_bytes(folder: Path) -> int:
    """The size of every file under ``folder``."""
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file())


def size_text(n: int) -> str:
    """``7.4 MB`` (``312 KB`` under a megabyte, ``800 bytes`` under a kilobyte)."""
    if n >= 1e6:
        return f"{n / 1e6:.1f} MB"
    return f"{n / 1e3:.0f} KB" if n >= 1e3 else f"{n} bytes"

"""The "Request" tab of the details window: what each attempt of the selected step sent, and how long it took.

Per attempt (``StepRecord.attempts[i]``, written by ``LiteLLMAgent``): the messages in order with the
images by reference (place, media type, pixel size, base64 bytes), every parameter and the schema (never
a key), the thinking text the provider returned (folded), and a timing waterfall (render, encode, each HTTP try:
queue wait, time to the response headers, to the first token, streaming, back-off; parse). Two buttons put
the attempt's request into a text box, ready to copy: as JSON (the chat-completions body) and as a
``curl`` command (the key as ``$OPENAI_API_KEY``, the images as placeholders naming their files).

A recorded session is untrusted: every field is checked for its shape before use, shown escaped, and a
session without these fields (older ones) shows "not recorded".
"""

from __future__ import annotations

import html
import json
import shlex
from typing import Any

NOT_RECORDED = "_The request was not recorded for this step (a step that called no model, or an older session)._"
CALL_PARAMS = ("timeout", "api_base", "api_bases", "router")
"""Recorded parameters that say how litellm was called, not what the body holds."""
BAR_PX = 260


def attempts_of(record: Any) -> list[dict[str, Any]]:
    """The step's attempts that recorded a request (dicts only)."""
    return [
        a
        for a in (getattr(record, "attempts", None) or [])
        if isinstance(a, dict) and isinstance(a.get("request"), dict)
    ]


def _fields(value: Any) -> dict[str, Any]:
    """``value`` when it is a dict (a recorded field of an untrusted session), else an empty one."""
    return value if isinstance(value, dict) else {}


def body(record: Any, attempt: dict[str, Any]) -> dict[str, Any]:
    """The chat-completions body ``attempt`` sent, images as ``<image N: file, bytes>`` placeholders."""
    request = attempt["request"]
    params = _fields(request.get("params"))
    model = str(params.get("model") or getattr(record, "model", "") or "")
    out: dict[str, Any] = {"model": model.split("/", 1)[1] if "/" in model else model}
    out["messages"] = [_message(record, m) for m in request.get("messages") or [] if isinstance(m, dict)]
    out.update({k: v for k, v in params.items() if k not in CALL_PARAMS and k != "model"})
    return out


def _message(record: Any, message: dict[str, Any]) -> dict[str, Any]:
    content = message.get("content")
    if not isinstance(content, list):
        return {"role": str(message.get("role")), "content": content if isinstance(content, str) else str(content)}
    parts = []
    for part in content:
        if isinstance(part, dict) and isinstance(part.get("image"), dict):
            parts.append({"type": "image_url", "image_url": {"url": _placeholder(record, part["image"])}})
        elif isinstance(part, dict):
            parts.append(part)
    return {"role": str(message.get("role")), "content": parts}


def _placeholder(record: Any, image: dict[str, Any]) -> str:
    place = image.get("attached")
    files = list(getattr(record, "image_files", None) or [])
    name = files[place - 1] if isinstance(place, int) and 0 < place <= len(files) else "?"
    size = image.get("size")
    shape = f"{size[0]}x{size[1]} px, " if isinstance(size, list) and len(size) == 2 else ""
    return (
        f"<image {place}: images/{name} as sent: {shape}{image.get('media_type') or '?'}, "
        f"{image.get('bytes') or '?'} bytes of base64>"
    )


def as_json(record: Any, attempt: dict[str, Any]) -> str:
    return json.dumps(body(record, attempt), indent=2, ensure_ascii=False)


def as_curl(record: Any, attempt: dict[str, Any]) -> str:
    """A ``curl`` command posting the attempt's body to its API base (the key as ``$OPENAI_API_KEY``)."""
    base = _fields(attempt["request"].get("params")).get("api_base")
    url = (base if isinstance(base, str) else "https://api.openai.com/v1").rstrip("/") + "/chat/completions"
    return (
        f"# images are placeholders: put each one's data URL (data:image/...;base64,...) in its place\n"
        f"curl -sS {shlex.quote(url)} \\\n  -H 'Content-Type: application/json' \\\n"
        f"  -H \"Authorization: Bearer $OPENAI_API_KEY\" \\\n  --data-binary @- <<'JSON'\n"
        f"{as_json(record, attempt)}\nJSON"
    )


MOST_SECONDS = 86_400.0
"""A recorded phase longer than this (or not a number of seconds) is drawn as 0."""


def _seconds(value: Any) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and 0 <= value <= MOST_SECONDS
    return float(value) if ok else 0.0


def phases(attempt: dict[str, Any]) -> list[tuple[str, float]]:
    """(phase, seconds) of one attempt in order: render (the first attempt of a step), encode, per try queue / headers / first token / streaming /
    answer / back-off, then parse."""
    timing = _fields(attempt.get("timing"))
    out = [("render views", _seconds(timing["render_s"]))] if "render_s" in timing else []
    out.append(("encode images", _seconds(timing.get("encode_s"))))
    tries = [t for t in timing.get("tries") or [] if isinstance(t, dict)]
    for n, t in enumerate(tries, start=1):
        tag = f"try {n}" if len(tries) > 1 else "call"
        out.append((f"{tag}: queue wait", _seconds(t.get("queue_s"))))
        if "headers_s" in t:
            headers, first, last = (_seconds(t.get(k)) for k in ("headers_s", "first_token_s", "last_token_s"))
            out.append((f"{tag}: connect, send, headers", headers))
            if first:
                out.append((f"{tag}: to the first token", max(0.0, first - headers)))
                out.append((f"{tag}: streaming", max(0.0, last - first)))
        else:
            out.append((f"{tag}: whole answer", _seconds(t.get("answer_s"))))
        if t.get("error"):
            out.append((f"{tag} failed: {str(t['error'])[:120]}; back-off", _seconds(t.get("backoff_s"))))
    out.append(("parse", _seconds(timing.get("parse_s"))))
    return out


def waterfall_html(attempts: list[dict[str, Any]]) -> str:
    """Each attempt's phases as bars on one time axis (re-asks follow each other)."""
    rows: list[tuple[str, float, float]] = []
    clock = 0.0
    for k, attempt in enumerate(attempts):
        label = "ask" if k == 0 else f"re-ask {k}"
        for name, seconds in phases(attempt):
            rows.append((f"{label} · {name}", clock, seconds))
            clock += seconds
    total = max(clock, 1e-9)
    lines = []
    for name, start, seconds in rows:
        left, width = BAR_PX * start / total, max(1.0, BAR_PX * seconds / total)
        lines.append(
            f"<div style='font-size:0.8em;white-space:nowrap'><span style='display:inline-block;"
            f"width:{BAR_PX + 4}px;position:relative;height:0.8em'><span style='position:absolute;"
            f"left:{left:.0f}px;width:{width:.0f}px;height:0.8em;background:#4a7bd0'></span></span> "
            f"{seconds:.3f} s {html.escape(name)}</div>"
        )
    return "<p><b>Timing</b></p>" + "".join(lines)


def summary_html(record: Any) -> str:
    """Per attempt: its messages (roles, sizes, image references), parameters, thinking text (folded)."""
    attempts = attempts_of(record)
    if not attempts:
        return ""
    out = []
    for k, attempt in enumerate(attempts, start=1):
        sent = body(record, attempt)
        lines = []
        for m in sent["messages"]:
            content = m["content"]
            texts = (
                [p.get("text", "") for p in content if isinstance(p, dict) and p.get("type") == "text"]
                if isinstance(content, list)
                else [content]
            )
            images = (
                [p["image_url"]["url"] for p in content if isinstance(p, dict) and p.get("type") == "image_url"]
                if isinstance(content, list)
                else []
            )
            chars = sum(len(str(t)) for t in texts)
            lines.append(
                f"<li>{html.escape(m['role'])}: {chars} characters of text"
                + "".join(f"<br>{html.escape(i)}" for i in images)
                + "</li>"
            )
        params = {k2: v for k2, v in sent.items() if k2 != "messages"}
        error = attempt.get("error")
        out.append(
            f"<p><b>Attempt {k}</b>{' — ' + html.escape(str(error)[:300]) if error else ''}</p><ol>"
            + "".join(lines)
            + "</ol><pre style='white-space:pre-wrap;font-size:0.8em'>"
            + html.escape(json.dumps(params, indent=1)[:20000])
            + "</pre>"
        )
        thinking = attempt.get("reasoning")
        if isinstance(thinking, str) and thinking:
            out.append(
                f"<details><summary>Thinking ({len(thinking)} characters)</summary><pre style='white-space:"
                f"pre-wrap;font-size:0.8em'>{html.escape(thinking[:20000])}</pre></details>"
            )
    return "".join(out) + waterfall_html(attempts)


class RequestView:
    """The tab's elements: the per-attempt summary, the attempt to copy, two buttons and the text box."""

    def __init__(self, gui: Any, controller: Any) -> None:
        self.c = controller
        self.note = gui.add_markdown(NOT_RECORDED)
        self.summary = gui.add_html("")
        self.attempt = gui.add_number("Attempt to copy", 1, min=1, step=1)
        self.as_json = gui.add_button(
            "Request as JSON",
            hint="The chat-completions body this attempt sent, in the box below to copy (images by reference)",
        )
        self.as_curl = gui.add_button(
            "Request as curl",
            hint="A curl command sending it again (the key as $OPENAI_API_KEY), in the box below to copy",
        )
        self.text = gui.add_text("Request text", "", multiline=True, hint="select all and copy")
        self.as_json.on_click(lambda _e: self._fill(as_json))
        self.as_curl.on_click(lambda _e: self._fill(as_curl))
        self._record: Any = None

    def show(self, record: Any) -> None:
        """The selected step's requests (None: no step selected)."""
        if record is self._record:
            return
        self._record = record
        attempts = attempts_of(record) if record is not None else []
        self.note.content = "" if attempts else NOT_RECORDED
        try:
            self.summary.content = summary_html(record) if attempts else ""
        except (TypeError, ValueError, KeyError, AttributeError, IndexError):  # a record from elsewhere
            attempts = []
            self.note.content, self.summary.content = "_The recorded request of this step does not fit: not shown._", ""
        for handle in (self.attempt, self.as_json, self.as_curl):
            handle.disabled = not attempts
        self.text.value = ""

    def _fill(self, render: Any) -> None:
        attempts = attempts_of(self._record) if self._record is not None else []
        if not attempts:
            self.text.value = ""
            return
        k = min(max(int(self.attempt.value or 1), 1), len(attempts))
        try:
            self.text.value = render(self._record, attempts[k - 1])
        except (TypeError, ValueError, KeyError, AttributeError, IndexError):  # a record from elsewhere
            self.text.value = "(the recorded request of this attempt does not fit)"

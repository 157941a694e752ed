"""The model call in flight as its answer streams in: a few words for the status line and the "Live answer"
tab of the details window (the answer so far; the model's thinking text folded apart from it).

The worker hands each partial answer (a ``vlmpose_core.engine.agent.CallProgress``) to
``ViewerApp._on_partial``, which only wakes the status thread; that thread redraws the status line and
this tab at most :data:`MOST_UPDATES_PER_S` times a second, so a fast stream never floods the page.
Everything shown is escaped: the text comes from a model.
"""

from __future__ import annotations

import html
import re
from typing import Any

MOST_UPDATES_PER_S = 10
STATUS_WORDS = 14
"""Words of the answer's Reasoning (or of its tail) the status line shows."""
MOST_SHOWN_CHARS = 20_000
"""The live tab shows at most the last this many characters of the answer and of the thinking text."""
IDLE = "_No model call is running. While one runs, its answer appears here as it is written._"

_REASONING = re.compile(r'"reasoning"\s*:\s*"((?:[^"\\]|\\.)*)', re.IGNORECASE)


def reasoning_so_far(text: str) -> str:
    """The value of the answer's "Reasoning" field as far as it has been written ('' before it starts)."""
    match = _REASONING.search(text or "")
    if not match:
        return ""
    raw = match.group(1)
    return re.sub(r"\\(.)", lambda m: {"n": " ", "t": " "}.get(m.group(1), m.group(1)), raw)


def status_words(progress: Any) -> str:
    """A few words of a partial answer for the status line: the first words of its Reasoning, else the last
    words written (of the thinking text while only that streams); '' when nothing came yet."""
    if progress is None:
        return ""
    text, thinking = str(getattr(progress, "text", "") or ""), str(getattr(progress, "reasoning", "") or "")
    reasoning = reasoning_so_far(text).split()
    if reasoning:
        more = "…" if len(reasoning) > STATUS_WORDS or not _closed_reasoning(text) else ""
        return f"“{' '.join(reasoning[:STATUS_WORDS])}{more}”"
    if text.strip():
        return f"writing: …{' '.join(text.split()[-STATUS_WORDS:])}"
    if thinking.strip():
        return f"thinking: …{' '.join(thinking.split()[-STATUS_WORDS:])}"
    return ""


def _closed_reasoning(text: str) -> bool:
    match = _REASONING.search(text)
    return match is not None and text[match.end() : match.end() + 1] == '"'


def status_markdown(progress: Any) -> str:
    """What the status line adds while an answer streams: '' or ' — <chars> so far: <words>' (escaped)."""
    words = status_words(progress)
    if not words:
        return ""
    from .state import markdown_safe

    return f" — {len(progress.text)} characters so far: {markdown_safe(words)}"


def live_html(progress: Any) -> str:
    """The answer so far (preformatted) and the thinking text folded under it, escaped."""
    if progress is None:
        return ""
    text, thinking = str(progress.text or ""), str(progress.reasoning or "")
    ask = f" (re-ask {progress.ask})" if getattr(progress, "ask", 0) else ""
    parts = [
        f"<p><b>Answer so far</b>{ask}: {len(text)} characters, {progress.seconds:.1f} s</p>",
        f"<pre style='white-space:pre-wrap'>{html.escape(_tail(text))}</pre>",
    ]
    if thinking:
        parts.append(
            f"<details><summary>Thinking ({len(thinking)} characters)</summary>"
            f"<pre style='white-space:pre-wrap'>{html.escape(_tail(thinking))}</pre></details>"
        )
    return "".join(parts)


def _tail(text: str) -> str:
    return text if len(text) <= MOST_SHOWN_CHARS else "…" + text[-MOST_SHOWN_CHARS:]


class LiveAnswer:
    """The "Live answer" tab: the running call's answer so far, or a note that none runs."""

    def __init__(self, gui: Any) -> None:
        self.idle = gui.add_markdown(IDLE)
        self.html = gui.add_html("")
        self._shown: tuple[int, int, int] | None = None

    def show(self, busy: dict[str, Any] | None) -> None:
        """Draw the partial answer of ``busy`` (the worker's activity), sending nothing when it did not change."""
        progress = (busy or {}).get("partial")
        key = None if progress is None else (id(progress), len(progress.text), len(progress.reasoning))
        if key == self._shown:
            return
        self._shown = key
        self.idle.visible = progress is None
        self.html.content = live_html(progress)

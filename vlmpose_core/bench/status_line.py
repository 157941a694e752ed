"""The progress line that `vlmpose bench` and `vlmpose prompts compare` draw on stderr (light
imports: the lab's start-up loads it before litellm is in)."""

from __future__ import annotations

import sys
import time


class StatusLine:
    """A progress line on ``stream`` (stderr): redrawn in place on a terminal, else written as lines.

    Subclasses count their items (``done`` of ``total``, ``started`` of them finished before this
    run) and say what the line shows (:meth:`line`) and when it is drawn (:meth:`draw`).
    """

    def __init__(self, total: int | None, already: int, stream=None) -> None:
        self.total, self.done, self.started = total, already, already
        self.t0 = time.monotonic()
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = 0.0

    def line(self) -> str:
        raise NotImplementedError

    def _due(self, every_s: float) -> bool:
        """True (and the clock reset) when ``every_s`` seconds have passed since the last line."""
        now = time.monotonic()
        if now - self._last < every_s:
            return False
        self._last = now
        return True

    def _write(self, *, as_line: bool) -> None:
        """The line redrawn in place on a terminal; elsewhere written as a new line when ``as_line``."""
        if self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
        elif as_line:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def note_stream(self):
        """The stream to write a line of its own to, the progress line cleared first on a terminal."""
        if self.tty:
            self.stream.write("\r\x1b[K")
        return self.stream

    def finish(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()

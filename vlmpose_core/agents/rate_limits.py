"""Request and token rates per model, shared by every caller that goes through one limiter.

``vlmpose bench --rpm N --tpm N`` installs one limiter per process (:func:`install`):
an in-process :class:`LocalLimits` for the local executor, or a client of one Ray actor that
every worker process asks (the benchmark's Ray pool), so the limits hold for the whole
pool however many processes it has. :class:`vlmpose_core.agents.vlm.LiteLLMAgent` asks
:func:`installed` before each HTTP attempt, reports the tokens a call used, and reports a
429's ``Retry-After``, which pauses the model for every caller, not just the one that got it (in a
pool of endpoints only once every endpoint has answered 429: one overloaded node pauses nobody
while another has room).

The schedule (:class:`Budget`) spaces calls evenly rather than letting a minute's worth
through at once: with ``rpm`` each call starts at least ``60 / rpm`` s after the previous
one; with ``tpm`` a call's tokens push the next start back by ``tokens * 60 / tpm`` s. A call
reserves an estimate of its prompt's tokens when it takes its turn (:func:`estimate_tokens`),
so a burst of calls at the start is spaced before any has answered, and settles with the
tokens the provider reported once it ends (more pushes the schedule back, fewer gives time back).
Every HTTP attempt takes a turn: a retry, and a failover to another endpoint of a pool
(:mod:`vlmpose_core.agents.endpoints`), which is our retry, not the Router's.

Turns are absolute times (:class:`Stamp`), not waits: a caller whose answer from the book comes
late (a Ray actor's reply on a loaded machine) still starts at its turn, instead of sleeping a wait
that was already partly spent. On one machine every process shares the monotonic clock, so a stamp
is used as it is; a caller on another machine (another boot of the clock) places it on its own clock
from the round trip (the book's time taken as the midpoint of the request and the reply), so clock
skew between nodes never enters, only half the round trip's asymmetry does.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol


TEXT_CHARS_PER_TOKEN = 4
"""Characters of English prompt text per token, the usual rule of thumb for BPE tokenizers; the
estimate is only a reservation, settled with the provider's count after the call."""


def estimate_tokens(text_chars: int, image_tokens: int) -> int:
    """Prompt tokens a call is expected to cost: its text at :data:`TEXT_CHARS_PER_TOKEN`, plus its images'."""
    return int(text_chars) // TEXT_CHARS_PER_TOKEN + int(image_tokens)


class Limiter(Protocol):
    def before_call(self, model: str, tokens: int = 0) -> None:
        """Block until ``model`` may be called; ``tokens`` (the prompt's estimate) are reserved with the turn."""

    def after_call(self, model: str, tokens: int | None, reserved: int = 0) -> None:
        """A call to ``model`` that reserved ``reserved`` tokens used ``tokens`` (prompt + completion;
        None: unknown, the reservation stands)."""

    def pause(self, model: str, seconds: float) -> None:
        """The provider asked to wait ``seconds`` (HTTP 429 Retry-After): no caller starts a call before then."""


@dataclass
class Budget:
    """One model's schedule (times in seconds on one monotonic clock).

    rpm, tpm : requests and tokens per minute (None: no limit of that kind).
    """

    rpm: float | None = None
    tpm: float | None = None
    next_start: float = 0.0  # the earliest start of the next call
    paused_until: float = 0.0

    def reserve(self, now: float, tokens: int = 0) -> float:
        """Claim the next start for a call expected to cost ``tokens``; returns the seconds to wait before it."""
        start = max(now, self.next_start, self.paused_until)
        self.next_start = start + (60.0 / self.rpm if self.rpm else 0.0) + self._seconds(tokens)
        return start - now

    def settle(self, now: float, used: int | None, reserved: int = 0) -> None:
        """A call that reserved ``reserved`` tokens used ``used``: the schedule moves by the difference."""
        if used is None or not self.tpm:
            return
        extra = self._seconds(used - reserved)
        self.next_start = max(self.next_start, now) + extra if extra > 0 else self.next_start + extra

    def _seconds(self, tokens: int) -> float:
        return tokens * 60.0 / self.tpm if self.tpm else 0.0

    def pause(self, now: float, seconds: float) -> None:
        self.paused_until = max(self.paused_until, now + max(0.0, float(seconds)))


def _clock_id() -> str:
    """Which monotonic clock this process reads: the machine's boot (Linux), else this process alone."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        import os
        import socket

        return f"{socket.gethostname()}:{os.getpid()}"


CLOCK_ID = _clock_id()


@dataclass(frozen=True)
class Stamp:
    """A time given by a :class:`LimitBook`: ``at`` on the book's monotonic clock, which read ``now``
    when the stamp was made; ``clock`` says which clock that is (:data:`CLOCK_ID` of the book's machine)."""

    at: float
    now: float
    clock: str = CLOCK_ID

    def local(self, sent: float, received: float) -> float:
        """``at`` on this process's monotonic clock, for a stamp asked for at ``sent`` and received at ``received``."""
        if self.clock == CLOCK_ID:
            return self.at
        return (sent + received) / 2.0 + (self.at - self.now)


class LimitBook:
    """Budgets by model name; models without limits are not slowed (except by a 429 pause).

    clock : the monotonic clock the schedule is kept on (injected by tests).
    """

    def __init__(
        self, rpm: float | None = None, tpm: float | None = None, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.rpm, self.tpm = rpm, tpm
        self._budgets: dict[str, Budget] = {}
        self._lock = threading.Lock()
        self._clock = clock

    def _budget(self, model: str) -> Budget:
        if model not in self._budgets:
            self._budgets[model] = Budget(self.rpm, self.tpm)
        return self._budgets[model]

    def turn(self, model: str, tokens: int = 0) -> Stamp:
        """The start of the next call to ``model``, which reserves ``tokens``."""
        with self._lock:
            now = self._clock()
            return Stamp(now + self._budget(model).reserve(now, tokens), now)

    def settle(self, model: str, used: int | None, reserved: int = 0) -> None:
        with self._lock:
            self._budget(model).settle(self._clock(), used, reserved)

    def pause(self, model: str, seconds: float) -> None:
        with self._lock:
            self._budget(model).pause(self._clock(), seconds)

    def pause_end(self, model: str) -> Stamp:
        """When the 429 pause of ``model`` ends (a time already past: none; a turn given before the pause
        waits for it too)."""
        with self._lock:
            return Stamp(self._budget(model).paused_until, self._clock())


class LocalLimits:
    """A :class:`Limiter` for the threads of one process."""

    def __init__(self, rpm: float | None = None, tpm: float | None = None) -> None:
        self.book = LimitBook(rpm, tpm)

    def before_call(self, model: str, tokens: int = 0) -> None:
        wait_for_turn(lambda: self.book.turn(model, tokens), lambda: self.book.pause_end(model))

    def after_call(self, model: str, tokens: int | None, reserved: int = 0) -> None:
        self.book.settle(model, tokens, reserved)

    def pause(self, model: str, seconds: float) -> None:
        self.book.pause(model, seconds)


def wait_for_turn(
    turn: Callable[[], Stamp],
    pause_end: Callable[[], Stamp],
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> None:
    """Wait for the turn ``turn()`` gives; a turn that a 429 pause overtook is given up for a new one after it
    (its time and tokens stay spent: after a 429 the schedule errs on the slow side).

    ``turn`` and ``pause_end`` ask the book (maybe a remote actor); ``clock``/``sleep`` are this
    process's (injected by tests).
    """

    def ask(question: Callable[[], Stamp]) -> float:
        sent = clock()
        stamp = question()
        return stamp.local(sent, clock())

    start = ask(turn)
    while (left := start - clock()) > 0:  # one reading of the clock per wait: never a negative sleep
        sleep(left)
        if (left := ask(pause_end) - clock()) <= 0:
            return
        sleep(left)
        start = ask(turn)


_INSTALLED: Limiter | None = None


def install(limiter: Limiter | None) -> None:
    """Make ``limiter`` the one every model call of this process goes through (None: no limits)."""
    global _INSTALLED
    _INSTALLED = limiter


def installed() -> Limiter | None:
    return _INSTALLED

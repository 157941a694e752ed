"""Request and token rates per model, shared by every caller that goes through one limiter.

``vlmpose bench --rpm N --tpm N`` installs one limiter per process (:func:`install`):
an in-process :class:`LocalLimits` for the local executor, or a client of one Ray actor that
every worker process asks (``vlmpose_core.bench.ray_pool``), so the limits hold for the whole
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
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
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


class LimitBook:
    """Budgets by model name; models without limits are not slowed (except by a 429 pause)."""

    def __init__(self, rpm: float | None = None, tpm: float | None = None) -> None:
        self.rpm, self.tpm = rpm, tpm
        self._budgets: dict[str, Budget] = {}
        self._lock = threading.Lock()

    def _budget(self, model: str) -> Budget:
        if model not in self._budgets:
            self._budgets[model] = Budget(self.rpm, self.tpm)
        return self._budgets[model]

    def reserve(self, model: str, tokens: int = 0) -> float:
        with self._lock:
            return self._budget(model).reserve(time.monotonic(), tokens)

    def settle(self, model: str, used: int | None, reserved: int = 0) -> None:
        with self._lock:
            self._budget(model).settle(time.monotonic(), used, reserved)

    def pause(self, model: str, seconds: float) -> None:
        with self._lock:
            self._budget(model).pause(time.monotonic(), seconds)

    def paused_for(self, model: str) -> float:
        """Seconds left of a 429 pause (a call reserved before the pause waits for it too)."""
        with self._lock:
            return max(0.0, self._budget(model).paused_until - time.monotonic())


class LocalLimits:
    """A :class:`Limiter` for the threads of one process."""

    def __init__(self, rpm: float | None = None, tpm: float | None = None) -> None:
        self.book = LimitBook(rpm, tpm)

    def before_call(self, model: str, tokens: int = 0) -> None:
        wait_for_turn(lambda: self.book.reserve(model, tokens), lambda: self.book.paused_for(model))

    def after_call(self, model: str, tokens: int | None, reserved: int = 0) -> None:
        self.book.settle(model, tokens, reserved)

    def pause(self, model: str, seconds: float) -> None:
        self.book.pause(model, seconds)


def wait_for_turn(reserve: Callable[[], float], paused_for: Callable[[], float]) -> None:
    """Wait for a turn from ``reserve()``; a turn that a 429 pause overtook is given up for a new one after it
    (its time and tokens stay spent: after a 429 the schedule errs on the slow side)."""
    wait = reserve()
    while wait > 0:
        time.sleep(wait)
        pause = paused_for()
        if pause <= 0:
            return
        time.sleep(pause)
        wait = reserve()


_INSTALLED: Limiter | None = None


def install(limiter: Limiter | None) -> None:
    """Make ``limiter`` the one every model call of this process goes through (None: no limits)."""
    global _INSTALLED
    _INSTALLED = limiter


def installed() -> Limiter | None:
    return _INSTALLED

"""Request and token rates per model, shared by every caller that goes through one limiter.

``vlmpose bench --rpm N --tpm N`` installs one limiter per process (:func:`install`):
an in-process :class:`LocalLimits` for the local executor, or a client of one Ray actor that
every worker process asks (``vlmpose_core.bench.ray_pool``), so the limits hold for the whole
pool however many processes it has. :class:`vlmpose_core.agents.vlm.LiteLLMAgent` asks
:func:`installed` before each HTTP attempt, reports the tokens a call used, and reports a
429's ``Retry-After``, which pauses the model for every caller, not just the one that got it.

The schedule (:class:`Budget`) spaces calls evenly rather than letting a minute's worth
through at once: with ``rpm`` each call starts at least ``60 / rpm`` s after the previous
one; with ``tpm`` the tokens a call used push the next start back by ``tokens * 60 / tpm`` s.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol


class Limiter(Protocol):
    def before_call(self, model: str) -> None:
        """Block until ``model`` may be called."""

    def after_call(self, model: str, tokens: int | None) -> None:
        """A call to ``model`` used ``tokens`` tokens (prompt + completion; None: unknown)."""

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

    def reserve(self, now: float) -> float:
        """Claim the next start; returns the seconds to wait before it."""
        start = max(now, self.next_start, self.paused_until)
        self.next_start = start + (60.0 / self.rpm if self.rpm else 0.0)
        return start - now

    def spend(self, now: float, tokens: int | None) -> None:
        if self.tpm and tokens:
            self.next_start = max(self.next_start, now) + tokens * 60.0 / self.tpm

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

    def reserve(self, model: str) -> float:
        with self._lock:
            return self._budget(model).reserve(time.monotonic())

    def spend(self, model: str, tokens: int | None) -> None:
        with self._lock:
            self._budget(model).spend(time.monotonic(), tokens)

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

    def before_call(self, model: str) -> None:
        wait_for_turn(lambda: self.book.reserve(model), lambda: self.book.paused_for(model))

    def after_call(self, model: str, tokens: int | None) -> None:
        self.book.spend(model, tokens)

    def pause(self, model: str, seconds: float) -> None:
        self.book.pause(model, seconds)


def wait_for_turn(reserve: Callable[[], float], paused_for: Callable[[], float]) -> None:
    """Wait for a turn from ``reserve()``; a turn that a 429 pause overtook is given up for a new one after it."""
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

"""Waiting on a condition, bounded: tests poll what a user would see instead of sleeping a guessed time."""

from __future__ import annotations

import time
from typing import Callable, TypeVar

T = TypeVar("T")


def wait_until(probe: Callable[[], T], timeout: float = 20.0, interval: float = 0.05, what: str = "the condition") -> T:
    """Call ``probe`` until it returns something truthy and return that; fail after ``timeout`` seconds
    with ``what`` and the last value seen."""
    deadline = time.monotonic() + timeout
    while True:
        value = probe()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not happen within {timeout:g} s (last seen: {value!r})")
        time.sleep(interval)

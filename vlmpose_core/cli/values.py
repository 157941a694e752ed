"""How the command line checks each value it is given: argparse ``type`` callables built from the one
schema of each option, and the parser whose error line never repeats a key.

A value that does not fit is refused by argparse as one line (``vlmpose run: error: argument
--timeout: ...``, exit code 2) before anything runs. The bounds live with what they bound: the
agent's call settings in :mod:`vlmpose_core.agents.call_options`, the loop settings in
:class:`vlmpose_core.engine.config.LoopConfig` (imported only when such an option is given, so
``--help`` stays fast); this module only converts the text and turns their VlmposeError into
argparse's error.
"""

from __future__ import annotations

import argparse
import math
from typing import Any, Callable, NoReturn

from vlmpose_core.cli.fields import as_flags
from vlmpose_core.errors import VlmposeError


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose error line is redacted (a key pasted into any option is never echoed)."""

    def error(self, message: str) -> NoReturn:
        from vlmpose_core.secrets import redact

        super().error(redact(message))


def checked(
    convert: Callable[[str], Any], check: Callable[[Any], Any] | None = None, *, what: str = "a value"
) -> Callable[[str], Any]:
    """An argparse type: ``convert(text)`` then ``check(value)`` (which raises VlmposeError when out of bounds)."""

    def parse(text: str) -> Any:
        try:
            value = convert(text)
        except (TypeError, ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if check is None:
            return value
        try:
            out = check(value)
        except VlmposeError as exc:
            raise argparse.ArgumentTypeError(as_flags(str(exc))) from None
        return value if out is None else out

    parse.__name__ = what
    return parse


def finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


def not_blank(text: str) -> str:
    if not text.strip():
        raise VlmposeError("must not be empty")
    return text


def positive_number(kind: type = float) -> Callable[[str], Any]:
    from vlmpose_core.agents.call_options import positive

    return checked(
        kind if kind is int else finite_float,
        lambda v: positive(v, "the value", kind),
        what="a positive whole number" if kind is int else "a positive number",
    )


def whole_number(low: int = 0, high: int | None = None) -> Callable[[str], int]:
    """An int of at least ``low`` (and at most ``high``)."""

    def check(value: int) -> int:
        if value < low or (high is not None and value > high):
            raise VlmposeError(
                f"must be {low} or more, got {value}" if high is None else f"must be from {low} to {high}, got {value}"
            )
        return value

    return checked(int, check, what="a whole number")


def loop_setting(field: str, convert: Callable[[str], Any] = int) -> Callable[[str], Any]:
    """A value of :class:`LoopConfig`'s ``field``, checked by LoopConfig itself (its bounds are the CLI's);
    a float must be finite."""

    def check(value: Any) -> Any:
        from vlmpose_core.engine.config import LoopConfig

        LoopConfig.from_json({field: value})
        return value

    return checked(
        finite_float if convert is float else convert, check, what="a whole number" if convert is int else "a number"
    )


def model_name(text: str) -> str:
    """A model name: not empty (one that looks like an API key is refused by the command, without echo)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(
            "the model name is empty; give a litellm model name such as 'gpt-5.2', or heuristic"
        )
    return text


def path_value(text: str) -> str:
    """A file or folder path: not empty (an empty one would mean the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("the path is empty; give a file or folder")
    return text


def url(text: str) -> str:
    """An http(s) URL with a host, e.g. ``http://127.0.0.1:8000/v1`` (the message is redacted by :class:`Parser`)."""
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(text.strip())
        parts.port  # noqa: B018 - a port that is not a number raises here
    except ValueError:
        parts = None
    if (
        parts is None
        or parts.scheme not in ("http", "https")
        or not parts.hostname
        or any(c.isspace() for c in text.strip())
    ):
        raise argparse.ArgumentTypeError("not an http(s) URL with a host; give one such as http://127.0.0.1:8000/v1")
    return text.strip()

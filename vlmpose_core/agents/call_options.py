"""The values a model agent's call settings may take: the one schema for :class:`LiteLLMAgent`
(which checks its keyword options with these functions) and for the command line (whose
``--timeout``, ``--image-format`` ... options take their argparse ``type``/``choices`` from here).

Standard library only: the command line builds its parser from this module without loading
numpy or litellm.
"""

from __future__ import annotations

import math
from typing import Any, Literal, TypeVar, get_args

from vlmpose_core.errors import VlmposeError

ImageFormat = Literal["png", "jpeg"]
ImagePolicy = Literal["auto", "original"]
StructuredOutput = Literal["auto", "on", "off"]
IMAGE_FORMATS: tuple[str, ...] = get_args(ImageFormat)
IMAGE_POLICIES: tuple[ImagePolicy, ...] = get_args(ImagePolicy)
STRUCTURED_OUTPUTS: tuple[StructuredOutput, ...] = get_args(StructuredOutput)
JPEG_QUALITY_RANGE = (1, 100)
MOST_TIMEOUT_S = 3600.0
"""Longest whole model call allowed (the paper's slowest calls take about 100 s)."""
MOST_RETRIES = 10
"""Most retries of one call: with a session's own settings bounded too, a folder from elsewhere
cannot make one step spend thousands of paid attempts."""
MOST_REASKS = 5
"""Most re-asks of an answer that did not parse."""
MOST_WAIT_S = 600.0
"""Longest retry back-off or ``Retry-After`` cap (seconds)."""


def positive(value: Any, name: str, kind: type = float, most: float | None = None) -> Any:
    """``value`` as ``kind`` if it is a positive (finite) number, at most ``most``, else a VlmposeError naming
    ``name``."""
    try:
        out = kind(value)
    except (TypeError, ValueError, OverflowError):
        raise VlmposeError(f"{name} must be a positive number, got {value!r}") from None
    if not out > 0 or (kind is float and not math.isfinite(out)):
        raise VlmposeError(f"{name} must be a positive number, got {value!r}")
    if most is not None and out > most:
        raise VlmposeError(f"{name} must be a positive number up to {most:g}, got {value!r}")
    return out


def non_negative(value: Any, name: str, most: float | None = None) -> float:
    """``value`` as a float if it is finite, 0 or more and at most ``most`` (a wait in seconds), else a
    VlmposeError."""
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError):
        out = math.nan
    if not (math.isfinite(out) and out >= 0):
        raise VlmposeError(f"{name} must be a number of seconds, 0 or more, got {value!r}")
    if most is not None and out > most:
        raise VlmposeError(f"{name} must be a number of seconds from 0 to {most:g}, got {value!r}")
    return out


def count(value: Any, name: str, most: int | None = None) -> int:
    """``value`` if it is a whole number >= 0 (and at most ``most``), else a VlmposeError naming ``name``."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 0 or (most is not None and value > most):
        bound = ">= 0" if most is None else f"from 0 to {most}"
        raise VlmposeError(f"{name} must be a whole number {bound}, got {value!r}")
    return value


def jpeg_quality(value: Any, name: str = "JPEG quality") -> int:
    low, high = JPEG_QUALITY_RANGE
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise VlmposeError(f"{name} must be a whole number from {low} to {high}, got {value!r}")
    return value


def flag(value: Any, name: str) -> bool:
    """``value`` if it is True or False, else a VlmposeError naming ``name``."""
    if not isinstance(value, bool):
        raise VlmposeError(f"{name} must be true or false, got {value!r}")
    return value


Choice = TypeVar("Choice", bound=str)


def one_of(value: Any, choices: tuple[Choice, ...], name: str) -> Choice:
    if value not in choices:
        raise VlmposeError(f"{name} must be {' or '.join(repr(c) for c in choices)}, got {value!r}")
    return value

"""The values a model agent's call settings may take: the one schema for :class:`LiteLLMAgent`
(which checks its keyword options with these functions) and for the command line (whose
``--timeout``, ``--image-format`` ... options take their argparse ``type``/``choices`` from here).

Standard library only: the command line builds its parser from this module without loading
numpy or litellm.
"""

from __future__ import annotations

import math
from typing import Any, Literal, get_args

from vlmpose_core.errors import VlmposeError

ImageFormat = Literal["png", "jpeg"]
ImagePolicy = Literal["auto", "original"]
StructuredOutput = Literal["auto", "on", "off"]
IMAGE_FORMATS: tuple[str, ...] = get_args(ImageFormat)
IMAGE_POLICIES: tuple[str, ...] = get_args(ImagePolicy)
STRUCTURED_OUTPUTS: tuple[str, ...] = get_args(StructuredOutput)
JPEG_QUALITY_RANGE = (1, 100)


def positive(value: Any, name: str, kind: type = float) -> Any:
    """``value`` as ``kind`` if it is a positive (finite) number, else a VlmposeError naming ``name``."""
    try:
        out = kind(value)
    except (TypeError, ValueError, OverflowError):
        raise VlmposeError(f"{name} must be a positive number, got {value!r}") from None
    if not out > 0 or (kind is float and not math.isfinite(out)):
        raise VlmposeError(f"{name} must be a positive number, got {value!r}")
    return out


def non_negative(value: Any, name: str) -> float:
    """``value`` as a float if it is finite and 0 or more (a wait in seconds), else a VlmposeError."""
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError):
        out = math.nan
    if not (math.isfinite(out) and out >= 0):
        raise VlmposeError(f"{name} must be a number of seconds, 0 or more, got {value!r}")
    return out


def count(value: Any, name: str) -> int:
    """``value`` if it is a whole number >= 0, else a VlmposeError naming ``name``."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise VlmposeError(f"{name} must be a whole number >= 0, got {value!r}")
    return value


def jpeg_quality(value: Any, name: str = "JPEG quality") -> int:
    low, high = JPEG_QUALITY_RANGE
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise VlmposeError(f"{name} must be a whole number from {low} to {high}, got {value!r}")
    return value


def one_of(value: Any, choices: tuple[str, ...], name: str) -> str:
    if value not in choices:
        raise VlmposeError(f"{name} must be {' or '.join(repr(c) for c in choices)}, got {value!r}")
    return value

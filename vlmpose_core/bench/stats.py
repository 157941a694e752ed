"""Paired comparisons of two runs on the same cases (the prompt lab, ``bench compare``).

Each case has an outcome under A and under B (True/False, e.g. "answered right", "task
succeeded"). The paired difference is rate(B) - rate(A); only the discordant cases move it:
``lost`` (A right, B wrong) and ``gained`` (A wrong, B right) of the n cases.

Its 95% interval is Agresti and Min's adjusted Wald interval for matched proportions (A. Agresti
and Y. Min, "Simple improved confidence intervals for comparing matched proportions",
Statistics in Medicine 24, 2005): half a case is added to each of the four cells of the 2x2
table of (A, B) outcomes, so n grows by 2 and each discordant count by 1/2, and the usual Wald
interval of a paired difference is taken on the adjusted table::

    centre = (gained - lost) / (n + 2)
    var    = ((gained + lost + 1) - (gained - lost)**2 / (n + 2)) / (n + 2)**2
    ci95   = centre +- 1.96 * sqrt(var), clipped to [-1, 1]

Unlike the plain Wald interval it never shrinks to a point: when every pair agrees, or every
pair moved the same way, the added half cases keep some spread. With fewer than two cases there
is no interval.
"""

from __future__ import annotations

import math
from typing import Sequence

Z95 = 1.959963984540054
"""The two-sided 95% quantile of the standard normal."""


def paired_difference(a: Sequence[bool], b: Sequence[bool]) -> dict:
    """``{"n", "a", "b", "difference", "ci95"}``: rates of A and B, mean of b - a and its 95% interval.

    ``a`` and ``b`` are the outcomes of the same n cases in the same order; rates are fractions
    in [0, 1]; ``difference`` is the observed rate(B) - rate(A); ``ci95`` is ``[lo, hi]`` (see
    :func:`matched_interval`) or None (n < 2). Empty input gives None rates.
    """
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need equal lengths, got {len(a)} and {len(b)}")
    n = len(a)
    if n == 0:
        return {"n": 0, "a": None, "b": None, "difference": None, "ci95": None}
    gained = sum(1 for x, y in zip(a, b) if not x and y)
    lost = sum(1 for x, y in zip(a, b) if x and not y)
    return {
        "n": n,
        "a": sum(map(bool, a)) / n,
        "b": sum(map(bool, b)) / n,
        "difference": (gained - lost) / n,
        "ci95": matched_interval(gained, lost, n) if n >= 2 else None,
    }


def matched_interval(gained: int, lost: int, n: int) -> list[float]:
    """Agresti-Min 95% interval ``[lo, hi]`` of rate(B) - rate(A) from the discordant counts of n pairs."""
    m = n + 2
    centre = (gained - lost) / m
    var = ((gained + lost + 1) - (gained - lost) ** 2 / m) / m**2
    half = Z95 * math.sqrt(var)
    return [max(-1.0, centre - half), min(1.0, centre + half)]

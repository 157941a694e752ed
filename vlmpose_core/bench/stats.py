"""Paired comparisons of two runs on the same cases (the prompt lab, ``bench compare``).

Each case has an outcome under A and under B (True/False, e.g. "answered right", "task
succeeded"). The paired difference d_i = b_i - a_i (in {-1, 0, 1}) removes what the cases share;
its 95% interval is the normal one, mean(d) +- 1.96 * sd(d) / sqrt(n) with the sample standard
deviation (n - 1), clipped to [-1, 1]. With fewer than two cases there is no interval.
"""

from __future__ import annotations

import math
from typing import Sequence

Z95 = 1.959963984540054
"""The two-sided 95% quantile of the standard normal."""


def paired_difference(a: Sequence[bool], b: Sequence[bool]) -> dict:
    """``{"n", "a", "b", "difference", "ci95"}``: rates of A and B, mean of b - a and its 95% interval.

    ``a`` and ``b`` are the outcomes of the same n cases in the same order; rates are fractions
    in [0, 1]; ``ci95`` is ``[lo, hi]`` or None (n < 2). Empty input gives None rates.
    """
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need equal lengths, got {len(a)} and {len(b)}")
    n = len(a)
    if n == 0:
        return {"n": 0, "a": None, "b": None, "difference": None, "ci95": None}
    d = [int(bool(y)) - int(bool(x)) for x, y in zip(a, b)]
    mean = sum(d) / n
    ci = None
    if n >= 2:
        sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1))
        half = Z95 * sd / math.sqrt(n)
        ci = [max(-1.0, mean - half), min(1.0, mean + half)]
    return {"n": n, "a": sum(map(bool, a)) / n, "b": sum(map(bool, b)) / n, "difference": mean, "ci95": ci}

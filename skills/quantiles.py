"""numpy's percentile and median of a small integer array, the same float to the bit, without their dispatch.

The camera leaves judge each candidate blob by a percentile and a few medians of its pixels (tens
of uint8 values): ``np.percentile`` costs ~100 us a call and ``np.median`` ~25 us in their
argument handling, a partition ~3 us. These take numpy's own steps for integer input (the
'linear' method's index ``(n - 1) q``, its floor and weight, its two-sided interpolation; the
median's mean of the middle one or two in float64), each an IEEE double operation done in the
same order, so the result is numpy's to the last bit (tests/test_quantiles.py compares them on
every size up to a few hundred). Anything else (empty, float, not 1-d) goes to numpy itself.
"""

from __future__ import annotations

import math

import numpy as np


def percentile(values: np.ndarray, q: int | float) -> float:
    """``float(np.percentile(values, q))`` for a 1-d integer array."""
    n = values.size
    if n == 0 or values.ndim != 1 or values.dtype.kind not in "ui":
        return float(np.percentile(values, q))
    virtual = (n - 1) * (q / 100)  # numpy: q divided by 100 in float64, times n - 1
    if virtual >= n - 1:  # numpy takes the last (the largest) value
        return float(values.max())
    lo = math.floor(virtual)
    part = np.partition(values, (lo, lo + 1))
    a, b = int(part[lo]), int(part[lo + 1])
    t = virtual - lo
    diff = b - a  # >= 0: numpy's uint8 difference does not wrap
    return b - diff * (1 - t) if t >= 0.5 else a + diff * t


def median(values: np.ndarray) -> float:
    """``float(np.median(values))`` for a 1-d integer array."""
    n = values.size
    if n == 0 or values.ndim != 1 or values.dtype.kind not in "ui":
        return float(np.median(values))
    h = n // 2
    if n % 2:
        return float(np.partition(values, h)[h])
    part = np.partition(values, (h - 1, h))
    return (float(part[h - 1]) + float(part[h])) / 2

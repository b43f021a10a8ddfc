"""Order statistics of the run summary (median, percentiles), without numpy.

``numpy.median`` and ``numpy.percentile`` import ``numpy.ma`` (~30 ms) on their first call,
at the end of every run; these give the same values to the last bit (tested against
numpy).
"""

from __future__ import annotations

import math

__all__ = ["median", "percentile"]


def percentile(ordered: list[float], q: float) -> float:
    """The ``q``-th percentile (0..100) of the ascending, non-empty ``ordered``, as
    ``numpy.percentile``'s default (linear) method computes it, to the last bit."""
    pos = (len(ordered) - 1) * (q / 100.0)
    lo = math.floor(pos)
    hi = min(lo + 1, len(ordered) - 1)
    t = pos - lo
    a, b = ordered[lo], ordered[hi]
    diff = b - a
    # numpy's _lerp: from the nearer end, so that t = 1 gives b exactly
    return b - diff * (1.0 - t) if t >= 0.5 else a + diff * t


def median(ordered: list[float]) -> float:
    """The median of the ascending, non-empty ``ordered``, as ``numpy.median`` computes it
    (the mean of the middle two for an even count)."""
    n = len(ordered)
    mid = n // 2
    return ordered[mid] if n % 2 else (ordered[mid - 1] + ordered[mid]) / 2.0

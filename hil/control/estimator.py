"""State estimate from measured outputs: velocities by backward difference.

The time between two samples is the card's (:func:`sample_periods`): the card latches
its encoders when a Sync reaches it and stamps the set with its own clock, so a Sync
the host sent late (a host stall), or a cycle whose feedback was missed, shows in the
card's time and not in the host's cycle count.
"""

from __future__ import annotations

from typing import Final, Literal

import numpy as np

from hil.control.controllers.base import FloatArray

HistoryInit = Literal["first-sample", "zero"]

#: Two card times this close (s) to a whole number of periods apart are that whole
#: number: the card clock counts µs, and its float seconds carry rounding noise.
ON_GRID_TOLERANCE_S: Final = 1e-6
#: The shortest interval (periods) a backward difference divides by. A Sync sent late
#: and the next one on time put two latches close together; dividing the encoder's
#: quantisation step by that sliver would turn it into a velocity spike.
MIN_SAMPLE_PERIODS: Final = 0.5


def sample_periods(
    card_time_s: float, prev_card_time_s: float | None, period_s: float, cycles: int = 1
) -> float:
    """Periods between two feedback samples, by the card's clock.

    Args:
        card_time_s: the card time of this sample (``Feedback.card_time_s``), s.
        prev_card_time_s: the card time of the previous valid sample, s, or None.
        period_s: the control period, s.
        cycles: host cycles since the previous valid sample (1 + missed ones), used
            when the card's clock gives no interval (first sample, or a clock that did
            not advance, as after a reboot: the safety check trips on that anyway).

    Returns:
        An ``int`` when the interval is a whole number of periods (within
        :data:`ON_GRID_TOLERANCE_S`), else the interval in periods, at least
        :data:`MIN_SAMPLE_PERIODS`. The same inputs (the logged ``card_time_s`` of
        ``/feedback``) give the same result, so an offline replay can reproduce it.
    """
    if prev_card_time_s is None:
        return cycles
    dt_s = card_time_s - prev_card_time_s
    if not dt_s > 0.0:
        return cycles
    periods = dt_s / period_s
    whole = round(periods)
    if whole >= 1 and abs(periods - whole) * period_s <= ON_GRID_TOLERANCE_S:
        return whole
    return max(periods, MIN_SAMPLE_PERIODS)


class BackwardDifference:
    """``x_hat = [y0, (y0 - y0_prev)/dt, y1, (y1 - y1_prev)/dt, ...]``, ``dt = periods * T``.

    Args:
        period_s: sampling period T in seconds.
        n_outputs: number of measured outputs s.
        history_init: what ``y(-1)`` is. ``"first-sample"`` (default) takes
            ``y(-1) = y(0)`` so the first velocity is 0, the bumpless choice for a
            rig. ``"zero"`` takes ``y(-1) = 0``, matching the paper's initial
            conditions ``e_j(-1) = 0`` (section V-A step 3).

    Raises:
        ValueError: ``period_s`` not positive.
    """

    def __init__(
        self, period_s: float, n_outputs: int, history_init: HistoryInit = "first-sample"
    ) -> None:
        if period_s <= 0:
            raise ValueError("period_s must be positive")
        self.period_s = period_s
        self.n_outputs = n_outputs
        self.history_init: HistoryInit = history_init
        self._prev: FloatArray | None = None

    def reset(self) -> None:
        """Forget the history."""
        self._prev = None

    def update(self, y: FloatArray, periods: float = 1) -> FloatArray:
        """Return the state estimate for this sample and remember ``y``.

        Args:
            y: the measured outputs (SI).
            periods: periods since the previous sample (:func:`sample_periods`: more
                than 1 after missed samples or a host stall, a fraction when two
                latches came closer): the difference is divided by the time that
                really passed. Not positive counts as 1.
        """
        y = np.asarray(y, dtype=np.float64)
        if self._prev is None:
            prev = y if self.history_init == "first-sample" else np.zeros_like(y)
        else:
            prev = self._prev
        vel = (y - prev) / (self.period_s * (periods if periods > 0 else 1))
        self._prev = y.copy()
        x_hat = np.empty(2 * y.shape[0], dtype=np.float64)
        x_hat[0::2] = y
        x_hat[1::2] = vel
        return x_hat

"""State estimate from measured outputs: velocities by backward difference."""

from __future__ import annotations

from typing import Literal

import numpy as np

from hil.control.controllers.base import FloatArray

HistoryInit = Literal["first-sample", "zero"]


class BackwardDifference:
    """``x_hat = [y0, (y0 - y0_prev)/T, y1, (y1 - y1_prev)/T, ...]``.

    Args:
        period_s: sampling period T in seconds.
        n_outputs: number of measured outputs s.
        history_init: what ``y(-1)`` is. ``"first-sample"`` (default) takes
            ``y(-1) = y(0)`` so the first velocity is 0, the bumpless choice for a
            rig. ``"zero"`` takes ``y(-1) = 0``, matching the paper's initial
            conditions ``e_j(-1) = 0`` (section V-A step 3).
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

    def update(self, y: FloatArray, periods: int = 1) -> FloatArray:
        """Return the state estimate for this sample and remember ``y``.

        Args:
            y: the measured outputs (SI).
            periods: periods since the previous sample (> 1 after samples were
                missed): the difference is divided by the time that really passed.
        """
        y = np.asarray(y, dtype=np.float64)
        if self._prev is None:
            prev = y if self.history_init == "first-sample" else np.zeros_like(y)
        else:
            prev = self._prev
        vel = (y - prev) / (self.period_s * max(1, periods))
        self._prev = y.copy()
        x_hat = np.empty(2 * y.shape[0], dtype=np.float64)
        x_hat[0::2] = y
        x_hat[1::2] = vel
        return x_hat

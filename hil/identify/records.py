"""One experiment's samples: what ``hil identify`` measured, as the fit reads it.

A :class:`Record` holds, per control period ``k``, the encoder positions in SI (the cart
from its ``zero_count``, each link from upright, *unwrapped*: a hanging pendulum reads
about pi and does not jump at ±pi), the setpoint the card held during the period after
the sample and whether the drive was on then. A missed feedback set is a row of NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Record"]


@dataclass(frozen=True)
class Record:
    """One experiment (see the module docstring).

    Attributes:
        name: ``swing`` or ``excitation``.
        period_s: the control period, s.
        k0: the control period of the first sample.
        y: ``(N, 1 + n_links)`` positions: x (m), theta_j (rad from upright, unwrapped).
        u: ``(N,)`` the acceleration setpoint held after each sample, m/s^2.
        drive: ``(N,)`` the drive was on in the period after each sample.
    """

    name: str
    period_s: float
    k0: int
    y: np.ndarray
    u: np.ndarray
    drive: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.y)
        if self.y.ndim != 2 or len(self.u) != n or len(self.drive) != n:
            raise ValueError("a record's y, u and drive need one row per sample")

    @property
    def n(self) -> int:
        """Samples."""
        return len(self.y)

    @property
    def n_links(self) -> int:
        """Pendulum links."""
        return int(self.y.shape[1] - 1)

    @property
    def t_s(self) -> np.ndarray:
        """Time of each sample from the record's start, s."""
        return np.arange(self.n) * self.period_s

    @property
    def duration_s(self) -> float:
        """From the first to the last sample, s."""
        return (self.n - 1) * self.period_s

    def window(self, start: int, stop: int | None = None) -> Record:
        """The samples ``start:stop``."""
        return Record(
            self.name,
            self.period_s,
            self.k0 + start,
            self.y[start:stop].copy(),
            self.u[start:stop].copy(),
            self.drive[start:stop].copy(),
        )

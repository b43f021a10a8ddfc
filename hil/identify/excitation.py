"""The cart excitation of ``hil identify``: a chirp about the cart's start, bounded.

The cart follows a reference ``x_r(t) = x_c + X(t) sin(phi(t))``: a linear chirp from
``f0_hz`` to ``f1_hz``, faded in and out over ``fade_s``, whose amplitude ``X(t)`` is the
smaller of ``travel_m`` and ``accel_mps2 / omega(t)^2`` (the acceleration stays at about
``accel_mps2`` at every frequency, the travel within ``travel_m`` at the low ones). The
command is the reference's acceleration plus a soft PD on the cart's position
(``kp = wn^2``, ``kd = 2 zeta wn``, ``wn = 2 pi 0.3 Hz``) so that the friction's drift
does not walk the cart away; it is clamped to ``u_limit_mps2``. The checks that stop it
(the travel, the soft limit, ``u_max``) are the procedure's
(:mod:`hil.identify.experiment`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Chirp"]

#: The position loop's natural frequency, rad/s, and damping.
WN_RADPS = 2.0 * math.pi * 0.3
ZETA = 0.9


@dataclass(frozen=True)
class Chirp:
    """The excitation (module docstring); SI units.

    Raises:
        ValueError: a value not finite or out of range.
    """

    duration_s: float = 16.0
    f0_hz: float = 1.5
    f1_hz: float = 10.0
    accel_mps2: float = 3.0
    travel_m: float = 0.03
    fade_s: float = 1.0
    u_limit_mps2: float = 10.0

    def __post_init__(self) -> None:
        for name in ("duration_s", "f0_hz", "f1_hz", "accel_mps2", "travel_m", "u_limit_mps2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"the excitation's {name} must be > 0, got {v!r}")
        if not self.f0_hz < self.f1_hz:
            raise ValueError(f"the chirp needs f0 < f1, got {self.f0_hz} / {self.f1_hz} Hz")
        if not 0 <= 2 * self.fade_s < self.duration_s:
            raise ValueError("the fades must fit in the excitation")

    def reference(self, period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, v, a)`` of the reference about the centre at each period (m, m/s, m/s^2)."""
        n = round(self.duration_s / period_s) + 1
        t = np.arange(n) * period_s
        rate = (self.f1_hz - self.f0_hz) / self.duration_s
        f = self.f0_hz + rate * t
        phase = 2 * math.pi * (self.f0_hz * t + 0.5 * rate * t * t)
        amp = np.minimum(self.travel_m, self.accel_mps2 / (2 * math.pi * f) ** 2)
        if self.fade_s > 0:
            ramp = np.clip(np.minimum(t, t[-1] - t) / self.fade_s, 0.0, 1.0)
            amp = amp * 0.5 * (1 - np.cos(math.pi * ramp))
        x = amp * np.sin(phase)
        v = np.gradient(x, period_s)
        a = np.gradient(v, period_s)
        return x, v, a

    def command(self, x_ref: float, v_ref: float, a_ref: float, x_m: float, v_mps: float) -> float:
        """The acceleration setpoint (m/s^2) for the cart at ``x_m``, ``v_mps``
        (relative to the centre), clamped to ``u_limit_mps2``."""
        u = a_ref + WN_RADPS**2 * (x_ref - x_m) + 2 * ZETA * WN_RADPS * (v_ref - v_mps)
        lim = self.u_limit_mps2
        return lim if u > lim else (-lim if u < -lim else u)

"""A force pulse on the simulated plant: :class:`PulseDisturbance` (a rig's
``[[disturbance.pulse]]``, ``hil run --pulse``).

Its own module, re-exported by :mod:`sim_backend.card_types` (and the package): a run
without pulses, the usual one, does not make the class (a frozen dataclass costs ~4 M
instructions to make). The cards read a pulse through
:func:`sim_backend.card_types.pulse_windows`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

__all__ = ["PulseDisturbance"]


@dataclass(frozen=True, slots=True)
class PulseDisturbance:
    """A rectangular force pulse applied to the plant (never seen by the host).

    Attributes:
        t_start_s: start, s of simulation time (not card time: a reboot does not move it).
        width_s: duration, s; rounded to whole RK4 sub-steps.
        force_N: horizontal force, N (positive towards +x).
        target: ``"cart"`` (on the cart body) or ``"pole"`` (at the top link's tip).

    Raises:
        ValueError: non-finite values, negative start, non-positive width, bad target.
    """

    t_start_s: float
    width_s: float
    force_N: float
    target: Literal["cart", "pole"] = "cart"

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.t_start_s, self.width_s, self.force_N)):
            raise ValueError(f"PulseDisturbance values must be finite: {self!r}")
        if self.t_start_s < 0.0:
            raise ValueError(f"PulseDisturbance.t_start_s must be >= 0, got {self.t_start_s}")
        if self.width_s <= 0.0:
            raise ValueError(f"PulseDisturbance.width_s must be > 0, got {self.width_s}")
        if self.target not in ("cart", "pole"):
            raise ValueError(
                f"PulseDisturbance.target must be 'cart' or 'pole', got {self.target!r}"
            )

"""Ground truth of the simulated rig: :class:`Truth`, one snapshot of the plant and servo.

The firmware latches one at every Sync (for the ``/sim/truth`` log topic and for tests);
the control never sees it. Built by :meth:`sim_backend.physics.CartPendulum.truth`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["Truth"]


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth of the simulated rig at ``t_s`` (for logging and tests, never for control).

    Attributes:
        t_s: simulation time, s.
        x_m, xdot_mps: cart position and velocity.
        theta_rad, thetadot_radps: absolute link angles from upright (unwrapped)
            and their rates, lower link first.
        cart_force_N: drive force at ``t_s`` (after saturation; 0 when disabled).
        a_ref_mps2: the servo's effective acceleration reference.
        v_ref_mps: the servo's velocity reference.
        drive_enabled: the drive state during the last step.
        at_stop: -1 / +1 when the cart is at the -/+ end stop, else 0.
        limit_min, limit_max: the limit switches (|x| >= limit_switch_m).
    """

    t_s: float
    x_m: float
    xdot_mps: float
    theta_rad: tuple[float, ...]
    thetadot_radps: tuple[float, ...]
    cart_force_N: float
    a_ref_mps2: float
    drive_enabled: bool
    at_stop: int
    limit_min: bool
    limit_max: bool
    v_ref_mps: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (tuples become lists), keys in field order.

        Spelt out rather than ``dataclasses.asdict`` (which recurses through every field
        and costs ~10x more): it runs once per logged cycle.
        ``tests/sim_backend/test_truth.py`` holds it equal to ``asdict``, key for key.
        """
        return {
            "t_s": self.t_s,
            "x_m": self.x_m,
            "xdot_mps": self.xdot_mps,
            "theta_rad": list(self.theta_rad),
            "thetadot_radps": list(self.thetadot_radps),
            "cart_force_N": self.cart_force_N,
            "a_ref_mps2": self.a_ref_mps2,
            "drive_enabled": self.drive_enabled,
            "at_stop": self.at_stop,
            "limit_min": self.limit_min,
            "limit_max": self.limit_max,
            "v_ref_mps": self.v_ref_mps,
        }

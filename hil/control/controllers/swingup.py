"""Energy-based swing-up of the single pendulum (Åström and Furuta, Automatica 36, 2000).

The pendulum's energy about its pivot, zero upright at rest, is
``E = 1/2 J thetadot^2 + m g l (cos theta - 1)`` with ``J = I + m l^2`` (``l`` the pivot
to the centre of mass): hanging at rest ``E = -2 m g l``. With the cart's acceleration
``u`` as input (this project's convention, ``J thetaddot = m g l sin theta + m l cos theta
u``), ``dE/dt = m l u thetadot cos theta``, so

    u_E = sat_a( k_E (E_0 - E) sign(thetadot cos theta) )

pumps energy in while ``E < E_0`` and out above it. ``E_0`` is a little above zero
(``energy_margin`` of ``m g l``): at exactly zero the pole creeps towards upright for ever
and friction leaves it short of the capture window. A cart term keeps the cart near the
centre, ``u = u_E - k_x x - k_v xdot``, and the sum is clamped to ``u_max_mps2``, 0.6 of
``[safety] u_max_mps2``, so that the loop's saturation trip never fires.

The gains (defaults for the presets, from the lockstep sim: the single preset balances
6.2 s after the start hanging, the cart within ±0.16 m): ``k_E = 100 (m/s^2)/J``,
``accel_max = 3 m/s^2``, ``k_x = 10 1/s^2``, ``k_v = 5 1/s``, ``energy_margin = 0.02``.

A pure object like every controller. It needs velocities that stay right while the angle
wraps at ±pi (the pendulum swings through hanging): :class:`hil.control.start.StartSequence`
gives it those.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from hil.control.controllers.base import ControlOutput, Measurement
from hil.control.model import DesignParams
from hil.errors import ConfigError
from hil.rig.config import RigConfig

__all__ = ["SwingUp", "SwingUpConfig"]


@dataclass(frozen=True)
class SwingUpConfig:
    """The swing-up's pendulum and gains (module docstring).

    Attributes:
        mass_kg, com_m, inertia_kgm2: the pendulum (``[model]``, else ``[plant]``).
        gravity_mps2: g.
        energy_gain: k_E, (m/s^2)/J.
        accel_max_mps2: the clamp of the energy term u_E, m/s^2.
        u_max_mps2: the clamp of u, m/s^2.
        cart_gain_x: k_x, 1/s^2.
        cart_gain_v: k_v, 1/s.
        energy_margin: E_0 as a fraction of m g l.

    Raises:
        ConfigError: a value not finite or not positive (the margin may be 0).
    """

    mass_kg: float
    com_m: float
    inertia_kgm2: float
    gravity_mps2: float = 9.81
    energy_gain: float = 100.0
    accel_max_mps2: float = 3.0
    u_max_mps2: float = 6.0
    cart_gain_x: float = 10.0
    cart_gain_v: float = 5.0
    energy_margin: float = 0.02

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not math.isfinite(value) or value < 0 or (value == 0 and name != "energy_margin"):
                raise ConfigError(f"swing-up: {name} must be a positive number, got {value!r}")

    @classmethod
    def for_rig(cls, rig: RigConfig) -> SwingUpConfig:
        """The single rig's pendulum from its design table; the clamps 0.3 and 0.6 of
        ``[safety] u_max_mps2`` at most.

        Raises:
            ConfigError: not a single rig, or a bad design table.
        """
        if rig.kind != "single":
            raise ConfigError("--start swing-up needs a single rig (a double is caught by hand)")
        try:
            params = DesignParams.from_table(rig.design_table())
        except ValueError as err:
            raise ConfigError(f"{rig.source}: {err}") from err
        link = params.links[0]
        return cls(
            mass_kg=link.mass_kg,
            com_m=link.com_m,
            inertia_kgm2=link.inertia_kgm2,
            gravity_mps2=params.gravity_mps2,
            accel_max_mps2=min(3.0, 0.3 * rig.safety.u_max_mps2),
            u_max_mps2=0.6 * rig.safety.u_max_mps2,
        )

    @property
    def mgl_j(self) -> float:
        """m g l, J."""
        return self.mass_kg * self.gravity_mps2 * self.com_m

    @property
    def pivot_inertia_kgm2(self) -> float:
        """J = I + m l^2."""
        return self.inertia_kgm2 + self.mass_kg * self.com_m**2


class SwingUp:
    """The swing-up law (module docstring): ``step`` takes a measurement whose ``x_hat``
    has wrap-safe angle rates and gives ``u`` in m/s^2."""

    name = "swing-up"

    def __init__(self, config: SwingUpConfig) -> None:
        self.config = config
        self._j = config.pivot_inertia_kgm2
        self._mgl = config.mgl_j
        self._e0 = config.energy_margin * config.mgl_j

    def reset(self) -> None:
        """Nothing to forget: the law has no memory."""

    def energy_j(self, theta_rad: float, thetadot_radps: float) -> float:
        """The pendulum's energy, J, zero upright at rest."""
        return 0.5 * self._j * thetadot_radps**2 + self._mgl * (math.cos(theta_rad) - 1.0)

    def step(self, meas: Measurement) -> ControlOutput:
        """The command for one period."""
        c = self.config
        x, xdot, theta, thetadot = (float(v) for v in meas.x_hat[:4])
        energy = self.energy_j(theta, thetadot)
        direction = 1.0 if thetadot * math.cos(theta) >= 0.0 else -1.0
        u_e = c.energy_gain * (self._e0 - energy) * direction
        u_e = max(-c.accel_max_mps2, min(c.accel_max_mps2, u_e))
        u = u_e - c.cart_gain_x * x - c.cart_gain_v * xdot
        u = max(-c.u_max_mps2, min(c.u_max_mps2, u))
        return ControlOutput(u, {"phase": "swing-up", "energy_j": energy, "u_energy": u_e})

    def describe(self) -> dict[str, Any]:
        """The configuration (MCAP metadata)."""
        return {"type": "swing-up", **asdict(self.config)}

"""The simulated rig's plant before it moves: its parameters, checks and constants, and
its state (:class:`PlantState`).

:class:`sim_backend.physics.CartPendulum` is a PlantState that integrates itself
(:mod:`sim_backend.integration`); the compiled sim (:mod:`sim_backend.c_sim`) takes the
same checks, constants and initial state from a PlantState and integrates in C, and
``hil.rig.validate``'s stiffness check linearises its :meth:`PlantState.force_derivative`:
neither imports the Python integrator (~3.5 M instructions of imports, issue #24), and
there is one copy of the model (:mod:`sim_backend.rig_model`) and of the checks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Self

from sim_backend.params import AXIS_COUNT, EncoderParams, PlantParams, RailParams, ServoParams
from sim_backend.rig_model import COULOMB_SMOOTHING_MPS, RigModel

if TYPE_CHECKING:
    from sim_backend.params import SimParams

__all__ = ["PlantState"]


class PlantState:
    """A cart with one or two pendulum links on the card's servo and the rail, at rest
    at x = 0 until :meth:`set_state` places it (the arguments of
    :class:`sim_backend.physics.CartPendulum`).

    Raises:
        ValueError: bad rk4_hz, not 1 or 2 links, more encoders than axes, or friction
            and servo gains so stiff that the fixed RK4 sub-step would be unstable.
    """

    def __init__(
        self,
        plant: PlantParams,
        servo: ServoParams,
        rail: RailParams,
        encoders: Sequence[EncoderParams] = (),
        rk4_hz: float = 1000.0,
    ) -> None:
        if not (math.isfinite(rk4_hz) and rk4_hz >= 1000.0):
            raise ValueError(f"rk4_hz must be >= 1000, got {rk4_hz!r}")
        if plant.n_links not in (1, 2):
            raise ValueError(f"1 or 2 links supported, got {plant.n_links}")
        if len(encoders) > AXIS_COUNT:
            raise ValueError(f"at most {AXIS_COUNT} encoder axes, got {len(encoders)}")
        self.plant = plant
        self.servo = servo
        self.rail = rail
        self.encoders = tuple(encoders)
        self.rk4_hz = float(rk4_hz)
        self._h = 1.0 / self.rk4_hz
        self.n_links = plant.n_links

        # Fixed-step RK4 is stable for real eigenvalues up to ~2.78/h; the
        # stiffest cart mode is (Coulomb slope + viscous + servo gain) / cart mass.
        stiff = (
            plant.cart_coulomb_N / COULOMB_SMOOTHING_MPS
            + plant.cart_viscous_Ns_per_m
            + servo.velocity_gain_Ns_per_m
        ) / plant.cart_mass_kg
        if stiff * self._h > 2.0:
            raise ValueError(
                f"cart dynamics too stiff for rk4_hz={self.rk4_hz:g} "
                f"(|lambda| h = {stiff * self._h:.2f} > 2): raise rk4_hz or lower "
                "cart_coulomb_N / velocity_gain_Ns_per_m"
            )

        self.model = RigModel(plant)
        """The equations of motion this plant integrates."""
        self._mtot = plant.total_mass_kg
        tau = servo.tau_s
        self._tau = tau
        self._e_half = math.exp(-0.5 * self._h / tau)
        self._e_full = math.exp(-self._h / tau)

        self._n_sub = 0  # sub-steps taken; t = n_sub * h avoids drift
        self._x = 0.0
        self._xd = 0.0
        self._th = [0.0] * self.n_links
        self._thd = [0.0] * self.n_links
        self._a_lag = 0.0  # state of the acceleration lag filter
        self._a_eff = 0.0  # effective acceleration reference at the end of the last step
        self._v_ref = 0.0
        self._drive = False
        self._contact = 0

    @classmethod
    def from_params(cls, params: SimParams) -> Self:
        """Build from the full :class:`SimParams` of a rig."""
        return cls(params.plant, params.servo, params.rail, params.encoders, params.rk4_hz)

    def force_derivative(
        self,
        state: Sequence[float],
        force_N: float,
        ext_cart_force_N: float = 0.0,
        ext_pole_force_N: float = 0.0,
    ) -> tuple[float, ...]:
        """Time derivative of ``state`` with a given drive force, no servo, no rail: see
        :meth:`sim_backend.rig_model.RigModel.force_derivative` (N, paper ordering).

        Raises:
            ValueError: wrong state length.
        """
        return self.model.force_derivative(state, force_N, ext_cart_force_N, ext_pole_force_N)

    def accel_driven_derivative(
        self, state: Sequence[float], u_mps2: float, ext_pole_force_N: float = 0.0
    ) -> tuple[float, ...]:
        """Time derivative of ``state`` for an ideal acceleration-driven cart (``xdd = u``,
        m/s^2): see :meth:`sim_backend.rig_model.RigModel.accel_driven_derivative`.

        Raises:
            ValueError: wrong state length.
        """
        return self.model.accel_driven_derivative(state, u_mps2, ext_pole_force_N)

    def set_state(
        self,
        x: float,
        xdot: float,
        thetas: Sequence[float],
        thetadots: Sequence[float],
    ) -> None:
        """Place the rig (m, m/s, rad, rad/s; absolute angles, lower link first).

        The servo references are reset to the new state (v_ref = xdot, no
        acceleration). Time is not changed.

        Raises:
            ValueError: wrong number of angles, non-finite values, or x beyond a stop.
        """
        n = self.n_links
        if len(thetas) != n or len(thetadots) != n:
            raise ValueError(f"need {n} angle(s) and {n} rate(s)")
        values = [float(x), float(xdot), *map(float, thetas), *map(float, thetadots)]
        if not all(math.isfinite(v) for v in values):
            raise ValueError("state must be finite")
        if abs(values[0]) > self.rail.stop_m:
            raise ValueError(f"x={values[0]} m is beyond the end stops (+-{self.rail.stop_m} m)")
        self._x, self._xd = values[0], values[1]
        self._th = values[2 : 2 + n]
        self._thd = values[2 + n :]
        self._v_ref = self._xd
        self._a_lag = 0.0
        self._a_eff = 0.0
        stop = self.rail.stop_m
        self._contact = 1 if self._x >= stop else (-1 if self._x <= -stop else 0)

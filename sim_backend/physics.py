"""Nonlinear cart-pendulum physics of the simulated rig, with the card's cart servo.

The state of the simulated rig and its integration: :class:`CartPendulum` holds the cart
and link state, advances it with classical RK4 under the card's cart servo and the rail,
and latches the encoders. The equations of motion themselves (generalised coordinates,
signs, friction, tilt, external forces) are :mod:`sim_backend.rig_model`; the ground
truth snapshot is :class:`sim_backend.truth.Truth`.

Cart servo (the card's axis, as on Googol rigs)
-----------------------------------------------
Acceleration mode: the acceleration reference follows the (clamped) setpoint
through a first-order lag of ``bandwidth_hz``; the velocity reference integrates
it, clamped to ``+-vel_max`` (the acceleration reference is 0 while the velocity
is at its limit and pushing outwards). Velocity mode: the velocity reference
follows the setpoint rate-limited by ``accel_max``. In both modes the drive
force is ``F = M_tot a_ref + K_v (v_ref - xdot)`` saturated to ``+-force_max``.
Drive disabled: ``F = 0`` and the references track the cart (bumpless enable).
The references are advanced in closed form per sub-step (exact for the lag and
the rate limiter) and sampled at the RK4 stage times.

Rail: hard stops at ``+-stop_m``. Reaching a stop is a perfectly plastic impact
of the cart: ``x`` is clamped and ``M dq = J^T lambda`` with ``J = [1, 0, ...]``
gives ``xdot+ = 0`` and the physically consistent jump of the link rates. While
pressed against the stop the cart is held (``xdd = 0``).

Integration: classical RK4 at a fixed sub-step of ``1 / rk4_hz``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from firmware_protocol.messages import CommandMode
from sim_backend.integration import COAST, RigIntegrator
from sim_backend.params import (
    EncoderParams,
    PlantParams,
    RailParams,
    ServoParams,
)
from sim_backend.plant_state import PlantState
from sim_backend.rig_model import COULOMB_SMOOTHING_MPS, AccFn, pack_state

if TYPE_CHECKING:
    import numpy as np

    from sim_backend.truth import Truth

__all__ = [
    "COULOMB_SMOOTHING_MPS",
    "CartPendulum",
    "DoublePendulum",
    "SinglePendulum",
    "Truth",
    "wrap_int32",
]


# The modes as module globals: a member lookup on the enum class costs ~0.1 µs, and
# step_substeps runs once per control period.
_ACCELERATION = CommandMode.ACCELERATION
_VELOCITY = CommandMode.VELOCITY


def __getattr__(name: str) -> Any:
    """``Truth`` (re-exported here), imported when first asked for (PEP 562)."""
    if name == "Truth":
        from sim_backend.truth import Truth

        return Truth
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def wrap_int32(value: int) -> int:
    """Wrap an integer to a signed 32-bit value (two's complement), like a hardware counter."""
    return ((value + 0x8000_0000) & 0xFFFF_FFFF) - 0x8000_0000


class CartPendulum(PlantState, RigIntegrator):
    """A cart with one or two pendulum links, driven by the card's servo.

    Args:
        plant: the true plant parameters (1 or 2 links).
        servo: the cart-axis servo.
        rail: the track (end stops, limit switches).
        encoders: encoder axes 0.. (cart, theta1, theta2); may be empty when
            :meth:`encoder_counts` is not used.
        rk4_hz: RK4 sub-step rate (>= 1000).

    Raises:
        ValueError: bad rk4_hz, or friction/servo gains so stiff that the fixed
            RK4 sub-step would be unstable.
    """

    def __init__(
        self,
        plant: PlantParams,
        servo: ServoParams,
        rail: RailParams,
        encoders: Sequence[EncoderParams] = (),
        rk4_hz: float = 1000.0,
    ) -> None:
        super().__init__(plant, servo, rail, encoders, rk4_hz)
        # Link torques (a hand): read by the dynamics' torque variant, built on first use.
        self._tq = [0.0, 0.0]
        self._acc_tq: AccFn | None = None
        # sim_backend.truth's class, imported at the first truth() (the import is not
        # done in truth() itself: ~1 µs a call, once a Sync)
        self._truth_type: type[Truth] | None = None

    # --- servo ------------------------------------------------------------------

    def _drive_force(self, a_ref: float, v_ref: float, xd: float) -> float:
        sv = self.servo
        f = self._mtot * a_ref + sv.velocity_gain_Ns_per_m * (v_ref - xd)
        fmax = sv.force_max_N
        return fmax if f > fmax else (-fmax if f < -fmax else f)

    # --- integration (the loops: sim_backend.integration) -----------------------

    def _integrate(
        self,
        n_sub: int,
        setpoint: float,
        velocity_mode: bool,
        fext: float,
        fp: float,
        limit_m: float = math.inf,
        acc: AccFn | None = None,
    ) -> int:
        """``n_sub`` RK4 sub-steps under the servo (:mod:`sim_backend.integration`).

        Stops early after the first sub-step that ends with ``|x| >= limit_m`` (a limit
        switch pressed); returns the number of sub-steps taken. ``acc``: the dynamics
        (None: the model's own, written out).
        """
        drive = self._drive
        if drive:
            refs = self._servo_refs(n_sub, setpoint, velocity_mode, fext)
        else:
            refs = [COAST] * n_sub
        if acc is not None:
            done = self._integrate_with(acc, refs, drive, fext, fp, limit_m)
        elif self.n_links == 1:
            done = self._integrate_1(refs, drive, fext, fp, limit_m)
        else:
            done = self._integrate_2(refs, drive, fext, fp, limit_m)
        if done:
            if drive:
                last = refs[done - 1]
                self._v_ref, self._a_lag, self._a_eff = last[5], last[6], last[7]
            else:
                # The references track the cart (bumpless enable).
                self._v_ref, self._a_lag, self._a_eff = self._xd, 0.0, 0.0
        self._n_sub += done
        return done

    def _rail(self) -> None:
        stop = self.rail.stop_m
        x = self._x
        if x >= stop or x <= -stop:
            side = 1 if x > 0.0 else -1
            self._x = side * stop
            if self._xd * side > 0.0:
                self._impact()
            self._xd = 0.0
            self._contact = side
        else:
            self._contact = 0

    def _impact(self) -> None:
        """Plastic impact at a stop: M dq = e_x lambda with xdot+ = 0,
        hence d(thetadot) = D^-1 b xdot (b = -h_j cos theta_j)."""
        xd = self._xd
        dthd = self.model.impact_rate_jump(self._x, xd, self._th, self._thd)
        self._thd = [w + d for w, d in zip(self._thd, dthd, strict=True)]
        self._xd = 0.0

    def step(
        self,
        dt_s: float,
        setpoint: float,
        mode: CommandMode | int = CommandMode.ACCELERATION,
        drive_enabled: bool = True,
        ext_cart_force_N: float = 0.0,
        ext_pole_force_N: float = 0.0,
        link_torques_Nm: Sequence[float] | None = None,
    ) -> None:
        """Integrate ``dt_s`` holding the inputs constant.

        Args:
            dt_s: duration, a whole number of RK4 sub-steps (5 ms = 5 at 1 kHz).
            setpoint: servo setpoint, m/s^2 (acceleration mode) or m/s (velocity mode).
            mode: :class:`CommandMode` (or its int value).
            drive_enabled: False leaves the motor free (F = 0, the cart coasts).
            ext_cart_force_N: horizontal disturbance force on the cart.
            ext_pole_force_N: horizontal disturbance force at the top link's tip.
            link_torques_Nm: external torques on the links, N m, one per link, reacting
                on the ground (an operator's hand, :mod:`sim_backend.operator`); None:
                none.

        Raises:
            ValueError: dt_s negative or not a whole number of sub-steps, bad mode,
                non-finite inputs, not one torque per link.
        """
        # The card firmware calls this once per 1 ms sub-step, so the checks are kept cheap.
        if dt_s == self._h:
            n = 1
        else:
            n_f = dt_s * self.rk4_hz
            n = round(n_f)
            if n < 0 or abs(n_f - n) > 1e-6:
                raise ValueError(
                    f"dt_s={dt_s!r} is not a whole number of 1/{self.rk4_hz:g} s sub-steps"
                )
        if mode != _ACCELERATION and mode != _VELOCITY:
            raise ValueError(f"mode must be a CommandMode, got {mode!r}")
        setpoint = float(setpoint)
        fext = float(ext_cart_force_N)
        fp = float(ext_pole_force_N)
        if not (math.isfinite(setpoint) and math.isfinite(fext) and math.isfinite(fp)):
            raise ValueError("setpoint and external forces must be finite")
        self._drive = bool(drive_enabled)
        acc = None if link_torques_Nm is None else self._torque_acc(link_torques_Nm)
        self._integrate(n, setpoint, mode == _VELOCITY, fext, fp, acc=acc)

    def _torque_acc(self, torques: Sequence[float]) -> AccFn:
        """The dynamics with the link torques ``torques`` (N m) until the next call."""
        if len(torques) != self.n_links:
            raise ValueError(f"need {self.n_links} link torque(s), got {len(torques)}")
        values = [float(t) for t in torques]
        if not all(math.isfinite(t) for t in values):
            raise ValueError(f"link torques must be finite, got {torques!r}")
        tq = self._tq
        tq[: len(values)] = values
        if self._acc_tq is None:
            self._acc_tq = self.model.make_acc(tq)
        return self._acc_tq

    def step_substeps(
        self,
        n_sub: int,
        setpoint: float,
        mode: CommandMode | int = CommandMode.ACCELERATION,
        drive_enabled: bool = True,
        ext_cart_force_N: float = 0.0,
        ext_pole_force_N: float = 0.0,
        *,
        stop_at_limit: bool = False,
        link_torques_Nm: Sequence[float] | None = None,
    ) -> int:
        """Integrate ``n_sub`` RK4 sub-steps (``n_sub / rk4_hz`` s) holding the inputs constant.

        The same integration as :meth:`step` (and the same result, to the bit, as
        ``n_sub`` calls of ``step(1 / rk4_hz, ...)``), in one call: the card firmware
        advances a whole control period at once, and per-call overhead was most of the
        cost of a 1 ms sub-step.

        Args:
            n_sub: number of sub-steps, >= 0.
            setpoint, mode, drive_enabled, ext_cart_force_N, ext_pole_force_N: as for
                :meth:`step`.
            stop_at_limit: stop after the first sub-step that ends with a limit switch
                pressed (``limit_switches()`` true), as a card that checks its switches
                every sub-step would see it.
            link_torques_Nm: as for :meth:`step` (None: none, and none of their cost).

        Returns:
            The number of sub-steps taken: ``n_sub``, or fewer if ``stop_at_limit`` stopped
            it early.

        Raises:
            ValueError: ``n_sub`` negative or not an int, bad mode, non-finite inputs,
                not one torque per link.
        """
        if isinstance(n_sub, bool) or not isinstance(n_sub, int) or n_sub < 0:
            raise ValueError(f"n_sub must be an int >= 0, got {n_sub!r}")
        if mode != _ACCELERATION and mode != _VELOCITY:
            raise ValueError(f"mode must be a CommandMode, got {mode!r}")
        setpoint = float(setpoint)
        fext = float(ext_cart_force_N)
        fp = float(ext_pole_force_N)
        if not (math.isfinite(setpoint) and math.isfinite(fext) and math.isfinite(fp)):
            raise ValueError("setpoint and external forces must be finite")
        self._drive = bool(drive_enabled)
        if n_sub == 0:
            return 0
        limit_m = self.rail.limit_switch_m if stop_at_limit else math.inf
        acc = None if link_torques_Nm is None else self._torque_acc(link_torques_Nm)
        return self._integrate(n_sub, setpoint, mode == _VELOCITY, fext, fp, limit_m, acc)

    # --- state access ----------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulation time, s."""
        return self._n_sub * self._h

    def state(self) -> tuple[float, ...]:
        """The mechanical state in the paper ordering ``[x, xdot, theta1, theta1dot, ...]``."""
        return pack_state(self._x, self._xd, list(self._th), list(self._thd))

    def at_stop(self) -> int:
        """-1 / +1 when the cart rests at the -/+ end stop, else 0."""
        return self._contact

    def limit_switches(self) -> tuple[bool, bool]:
        """``(limit_min, limit_max)``: ``x <= -limit_switch_m`` / ``x >= limit_switch_m``."""
        lim = self.rail.limit_switch_m
        return self._x <= -lim, self._x >= lim

    def truth(self) -> Truth:
        """The ground truth now."""
        x = self._x
        lim = self.rail.limit_switch_m
        drive = self._drive
        make = self._truth_type
        if make is None:
            from sim_backend.truth import Truth

            make = self._truth_type = Truth
        # Positional, in the field order: keywords cost ~0.5 µs more, once per Sync.
        return make(
            self._n_sub * self._h,
            x,
            self._xd,
            tuple(self._th),
            tuple(self._thd),
            self._drive_force(self._a_eff, self._v_ref, self._xd) if drive else 0.0,
            self._a_eff,
            drive,
            self._contact,
            x <= -lim,
            x >= lim,
            self._v_ref,
        )

    def energy_j(self) -> float:
        """Total mechanical energy now, J (:meth:`sim_backend.rig_model.RigModel.energy_j`)."""
        return self.model.energy_j(self._x, self._xd, self._th, self._thd)

    # --- encoders ----------------------------------------------------------------

    def encoder_counts(
        self, rng: np.random.Generator | Any | None = None
    ) -> tuple[int, int, int, int]:
        """Raw counts of the 4 card axes, as latched now.

        Axis 0 = x * counts_per_m, axis 1 = theta1 * counts_per_rad, axis 2 =
        theta2 (double rig) else 0, axis 3 = 0. Quantised with floor from the
        unwrapped positions, plus each axis' ``offset_counts`` and Gaussian noise
        of ``noise_counts`` (drawn from ``rng``, before quantisation), wrapped to
        signed 32 bits.

        Raises:
            ValueError: noise configured but no ``rng`` given.
        """
        positions = [self._x, *self._th]
        counts = [0, 0, 0, 0]
        for axis, enc in enumerate(self.encoders):
            if axis >= len(positions):
                break
            value = positions[axis] * enc.counts_per_unit
            if enc.noise_counts > 0.0:
                if rng is None:
                    raise ValueError("encoder noise is configured: pass a numpy Generator")
                value += enc.noise_counts * float(rng.standard_normal())
            counts[axis] = wrap_int32(math.floor(value) + enc.offset_counts)
        return counts[0], counts[1], counts[2], counts[3]


class SinglePendulum(CartPendulum):
    """A :class:`CartPendulum` that insists on exactly one link."""

    def __init__(
        self,
        plant: PlantParams,
        servo: ServoParams,
        rail: RailParams,
        encoders: Sequence[EncoderParams] = (),
        rk4_hz: float = 1000.0,
    ) -> None:
        if plant.n_links != 1:
            raise ValueError(f"SinglePendulum needs 1 link, got {plant.n_links}")
        super().__init__(plant, servo, rail, encoders, rk4_hz)


class DoublePendulum(CartPendulum):
    """A :class:`CartPendulum` that insists on exactly two links."""

    def __init__(
        self,
        plant: PlantParams,
        servo: ServoParams,
        rail: RailParams,
        encoders: Sequence[EncoderParams] = (),
        rk4_hz: float = 1000.0,
    ) -> None:
        if plant.n_links != 2:
            raise ValueError(f"DoublePendulum needs 2 links, got {plant.n_links}")
        super().__init__(plant, servo, rail, encoders, rk4_hz)

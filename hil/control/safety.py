"""Host-side safety: every trip raises with a reason, the loop disables the drive.

Trips (kind → exception → exit code):

* ``card_fault``: a fault or limit flag from the card → :class:`CardFault` (6)
* ``non_finite``: NaN or inf in feedback or command → :class:`SafetyStop` (7)
* ``soft_limit``: the cart beyond ``[rail].soft_limit_m`` → SafetyStop (7), controlled stop
* ``fallen``: an angle beyond ``[safety].theta_max_rad`` → SafetyStop (7), controlled stop
* ``saturation``: the command clamped at ``u_max_mps2`` for longer than
  ``saturation_trip_s`` → SafetyStop (7)
* ``feedback_timeout``: no valid feedback for ``feedback_timeout_periods``
  cycles in a row → :class:`CardTimeout` (4); fewer missed cycles are
  tolerated: the last command is held and the miss counted
* ``card_rebooted``: the card's boot counter changed → CardFault (6)
* ``drive_lost``: the card reports the drive disabled without a fault → CardFault (6)
* ``drive_unexpected``: the card reports a drive enabled that the host has not enabled
  (every cycle, in every phase: while ``--start catch`` waits, in ``hil zero``) → CardFault (6)
* ``card_clock``: the card's clock stepped back, stood still or jumped further than the
  host's own clock moved between the two Syncs (:meth:`SafetyMonitor.card_periods`)
  → :class:`hil.errors.ProtocolError` (5)
* ``encoder_glitch``: an output jumped further between two samples than the rig can
  move in the card's time between them (``max_step_m`` / ``max_step_rad`` a period)
  → SafetyStop (7)

Which checks apply: the rail (``soft_limit``), the command (``limit``), the card's status,
non-finite values and encoder glitches always; the angle limit (``fallen``) only while the
pendulum is being balanced. :meth:`SafetyMonitor.set_checks` turns the angle limit off for
the phases of a run where the pendulum is not balanced yet (waiting to catch it, swinging
it up: :mod:`hil.control.start`) and for the procedures with the pendulum hanging
(``hil zero``, ``hil jog``); the soft limit is off only while ``hil home`` looks for the
limit switches, before the cart's zero is known (the card's limit switches guard the rail
then).

Raised by :mod:`hil.control.loop` itself, not here:

* ``no_card``: no card answered the handshake → :class:`hil.errors.NoCard` (4)
* ``disable_failed``: the disable at the end was lost or refused (an EStop follows)
  → :class:`hil.errors.DisableFailed` (8), whatever stopped the run before
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from drivers.types import AxisStatus, Feedback
from hil.control.controllers.base import builds_like_init
from hil.control.estimator import MIN_SAMPLE_PERIODS, ON_GRID_TOLERANCE_S, sample_periods
from hil.errors import CardFault, ProtocolError, SafetyStop
from hil.rig.config import RigConfig

log = logging.getLogger(__name__)

#: How much faster than the host's the card's clock may run, relative (a crystal is good
#: to 1e-4; this leaves room for a host clock that is itself slewed).
CARD_CLOCK_TOLERANCE = 0.01
_CLOCK_SLACK: Final = 1 + CARD_CLOCK_TOLERANCE
_HALF_WRAP_S = 2**31 * 1e-6  # half the card clock's u32 µs range (PROTOCOL.md §7)

#: Trips after which the cart is braked (velocity setpoint 0) before disabling,
#: because letting a moving cart coast into the end stop is worse.
CONTROLLED_STOP_KINDS = frozenset({"soft_limit", "fallen"})

_new_object = object.__new__
# Looked up once: check_outputs runs every cycle.
_isfinite: Final = math.isfinite
_remainder: Final = math.remainder
_TAU: Final = math.tau


@dataclass(frozen=True)
class LimitedCommand:
    """A command after the safety limits.

    Attributes:
        u: the command sent, m/s^2.
        u_raw: what the controller asked for, m/s^2.
        saturated: whether ``u`` was clamped.
    """

    u: float
    u_raw: float
    saturated: bool


class SafetyMonitor:
    """Checks each cycle's feedback and command against the rig's limits.

    Args:
        rig: the rig configuration (``[rail]`` and ``[safety]``).
    """

    def __init__(self, rig: RigConfig) -> None:
        self._soft_limit_m = rig.rail.soft_limit_m
        self._theta_max_rad = rig.safety.theta_max_rad
        self._u_max = rig.safety.u_max_mps2
        self._sat_trip_cycles = max(1, round(rig.safety.saturation_trip_s / rig.period_s))
        self._n_outputs = rig.n_outputs
        self._names = rig.output_names
        self._sat_run = 0
        self.saturated_cycles = 0
        steps = [rig.safety.max_step_m] + [rig.safety.max_step_rad] * (rig.n_outputs - 1)
        self._max_step = tuple(steps)
        # Per output, what the checks below read every cycle, worked out once: whether
        # its step wraps at ±pi (every output not named as the cart is an angle), and
        # the outputs the glitch and angle limits look at (zip() of the names, values
        # and limits: the shortest of them).
        names = self._names
        self._wraps = tuple(name != names[0] for name in names)
        self._n_glitch = min(len(names), len(self._max_step))
        self._n_names = len(names)
        self._n_angle = min(len(names), self._n_outputs)
        # The rigs' shapes (a cart and one or two angles, each output checked by every
        # check): check_outputs' checks written out for them, once a cycle.
        n = self._n_names
        every = n == self._n_glitch == self._n_angle and self._wraps == (False,) + (True,) * (n - 1)
        self._written_out = n if every and n in (2, 3) else 0
        self._prev_y: tuple[float, ...] | None = None
        self._period_s = rig.period_s
        #: (card time s, host time s of its Sync, boot counter) of the last valid sample
        self._prev_sample: tuple[float, float, int] | None = None
        #: the card reported a drive enabled that the host had not enabled (the
        #: ``drive_unexpected`` trip): the end of the run disables it all the same
        self.drive_unexpected = False
        self._boot_counter: int | None = None
        self._expect_enabled = False
        self._angle_limit = True
        self._soft_limit = True
        self._expected_limit: str | None = None
        # The last fb.status that passed the status checks under the current arm() and
        # expect_limit() (both clear it): the checks are a function of the AxisStatus
        # values alone, and the card hands the same immutable AxisStatus objects every
        # cycle its status is unchanged, so an equal status has the same verdict and the
        # tuple comparison (identity first) is the check's fast way. A status of another
        # type (a list, a stand-in object) is never remembered, so always checked.
        self._status_ok: tuple[AxisStatus, ...] | None = None

    def expect_limit(self, side: str | None) -> None:
        """``hil home`` drives to the ``"min"`` or ``"max"`` limit switch on purpose: that
        switch and the fault the card latches for it (its drive then off) are not a trip
        (None: every limit switch is one again). Any other fault still is."""
        if side not in (None, "min", "max"):
            raise ValueError(f"side must be 'min', 'max' or None, got {side!r}")
        self._expected_limit = side
        self._status_ok = None

    def set_checks(
        self, *, angle_limit: bool | None = None, soft_limit: bool | None = None
    ) -> None:
        """Turn the angle limit (``fallen``) or the soft limit (``soft_limit``) on or off
        (None: unchanged); every other check always applies (module docstring)."""
        if angle_limit is not None:
            self._angle_limit = angle_limit
        if soft_limit is not None:
            self._soft_limit = soft_limit

    @property
    def angle_limit(self) -> bool:
        """Whether the angle limit (``fallen``) applies."""
        return self._angle_limit

    @property
    def soft_limit(self) -> bool:
        """Whether the rail's soft limit (``soft_limit``) applies."""
        return self._soft_limit

    @property
    def u_max_mps2(self) -> float:
        """The command clamp in force, m/s^2."""
        return self._u_max

    def set_u_max(self, u_max_mps2: float) -> None:
        """The command clamp from the next :meth:`limit` on, m/s^2 (live tuning lowers it;
        :mod:`hil.control.tuning` checks the value against the rig schema and the file's).

        Raises:
            ValueError: not a finite number > 0.
        """
        if not (math.isfinite(u_max_mps2) and u_max_mps2 > 0):
            raise ValueError(f"u_max_mps2 must be finite and > 0, got {u_max_mps2!r}")
        self._u_max = float(u_max_mps2)

    def reset(self) -> None:
        """Forget the saturation and glitch history."""
        self._sat_run = 0
        self.saturated_cycles = 0
        self._prev_y = None
        self._prev_sample = None
        self.drive_unexpected = False
        self._status_ok = None

    def card_periods(self, fb: Feedback, host_s: float, cycles: int = 1) -> float:
        """Periods since the previous valid sample by the card's clock
        (:func:`hil.control.estimator.sample_periods`), once the card's interval is checked
        to be possible: the card latches a Sync after the host sent it and before the host
        received its feedback, so between two samples its clock never goes back and moves
        on at most as far as the host's did from sending the earlier Sync to receiving this
        feedback (``fb.rx_time_s``), or ``cycles`` periods (a lockstep card's), plus one
        period for the resolution of its clock (the simulated card's moves in RK4
        sub-steps, 1 ms by default; a clock that stood still counts the host's cycles).

        Args:
            fb: this cycle's feedback set.
            host_s: the host's clock (the card's ``clock``) just before it sent this
                cycle's Sync, s.
            cycles: Syncs the host sent since the previous valid sample (1 + missed ones).

        Raises:
            ProtocolError: kind ``card_clock``: the card's clock stepped back (a step back of
                1 µs unwraps to +4295 s), or moved on further than the bound: never a scale
                factor of the glitch limits and the velocity estimate.
        """
        card_s = fb.card_time_s
        boot = fb.boot_counter
        prev = self._prev_sample
        self._prev_sample = (card_s, host_s, boot)
        period = self._period_s
        if prev is None:
            return sample_periods(card_s, None, period, cycles)
        prev_card_s, prev_host_s, prev_boot = prev
        armed = self._boot_counter
        if boot != prev_boot or (armed is not None and boot != armed):
            return cycles  # a rebooted card's clock restarts: check_feedback trips on it
        dt_s = card_s - prev_card_s
        if dt_s > _HALF_WRAP_S:  # the u32 µs unwrapping reads a step back as a ~4295 s jump
            dt_s -= 2 * _HALF_WRAP_S
        host_dt_s = fb.rx_time_s - prev_host_s
        # max(host_dt_s, cycles * period) without the call (once a cycle)
        cycles_s = cycles * period
        longest_s = cycles_s if cycles_s > host_dt_s else host_dt_s
        bound_s = longest_s * _CLOCK_SLACK + period
        if not 0.0 <= dt_s <= bound_s:
            what = "stepped back" if dt_s < 0 else "jumped"
            raise ProtocolError(
                f"card_clock: the card's clock {what}: {dt_s * 1e3:+.3f} ms between two "
                f"feedback sets, {cycles} Sync(s) apart, while the host's moved "
                f"{host_dt_s * 1e3:.3f} ms from the first Sync to the second feedback (at "
                f"most {bound_s * 1e3:.3f} ms is possible)"
            )
        # sample_periods(card_s, prev_card_s, period, cycles) written out (once a cycle):
        # dt_s is its difference here (a wrap's correction has raised above), and >= 0.
        if dt_s == 0.0:
            return cycles
        periods = dt_s / period
        whole = round(periods)
        if whole >= 1 and abs(periods - whole) * period <= ON_GRID_TOLERANCE_S:
            return whole
        return MIN_SAMPLE_PERIODS if MIN_SAMPLE_PERIODS > periods else periods  # max()'s

    def arm(self, boot_counter: int, drive_enabled: bool = True) -> None:
        """The card has ``boot_counter``: from now on a reboot is a fault; with
        ``drive_enabled`` the drive is on, and a drive the card disabled by itself is a
        fault too (False: the drive is off on purpose, e.g. while waiting to catch)."""
        self._boot_counter = boot_counter
        self._expect_enabled = drive_enabled
        self._status_ok = None

    def check_feedback(self, fb: Feedback, periods: float = 1) -> None:
        """Check one feedback sample, ``periods`` periods after the previous one by the
        card's clock (:func:`hil.control.estimator.sample_periods`; more than 1 after
        missed feedback or a host stall: the glitch limits scale with it).

        Raises:
            CardFault: the card reports a fault, e-stop, watchdog or limit switch.
            SafetyStop: non-finite values, cart beyond the soft limit, pendulum fallen.
        """
        if self._boot_counter is not None and fb.boot_counter != self._boot_counter:
            raise CardFault(
                f"card rebooted (boot counter {self._boot_counter} -> {fb.boot_counter}); "
                "its drive is disabled"
            )
        status = fb.status
        if status != self._status_ok:
            self._check_status(status)
            # Remembered only when immutable all through (a tuple of AxisStatus).
            if type(status) is tuple and all(type(st) is AxisStatus for st in status):
                self._status_ok = status
        self.check_outputs(fb.y, periods)

    def _check_status(self, status: tuple[AxisStatus, ...]) -> None:
        """The status checks of :meth:`check_feedback`.

        Raises:
            CardFault: a fault or flag (other than the limit switch :meth:`expect_limit`
                expects), or the drive disabled while it should be on.
        """
        limit_hit = False
        for axis, st in enumerate(status):
            if st.any_fault:
                flags = st.flag_names
                if axis == 0 and self._expected_limit is not None:
                    name = f"limit_{self._expected_limit}"
                    if set(flags) <= {name} and st.fault.name.lower() in ("none", name):
                        limit_hit = True
                        continue
                raise CardFault(
                    f"card axis {axis} reports fault {st.fault.name}"
                    + (f" ({', '.join(flags)})" if flags else "")
                )
        if self._expect_enabled and not status[0].enabled and not limit_hit:
            raise CardFault("the card reports the drive disabled (no fault latched)")
        # The host enables axis 0 only, and only when it means to: a card that says
        # otherwise drives (or may drive) what the host does not command.
        for axis, st in enumerate(status):
            if st.enabled and (axis != 0 or not self._expect_enabled):
                self.drive_unexpected = True
                raise CardFault(
                    f"drive_unexpected: the card reports the drive of axis {axis} enabled, "
                    "but the host has not enabled it" + ("" if axis else " (or has disabled it)")
                )

    def check_outputs(self, y: Sequence[float], periods: float = 1) -> None:
        """Check measured outputs ``[x_m, theta_rad, ...]``, ``periods`` periods after the
        previous ones.

        Raises:
            SafetyStop: kind ``non_finite``, ``soft_limit`` or ``fallen``.
        """
        # The checks in order, each over the outputs it covers (see __init__); the
        # messages are built only on the way to a trip.
        n = self._written_out
        if n and y.__class__ is tuple and len(y) == n:
            prev = self._prev_y
            if prev is None or len(prev) >= n:
                if n == 2:
                    self._check_cart_and_angle(y, prev, periods)
                else:
                    self._check_cart_and_angles(y, prev, periods)
                return
        if not all(map(_isfinite, y[: self._n_names])):
            self._non_finite(y)
        prev = self._prev_y
        if prev is not None:
            max_step = self._max_step
            wraps = self._wraps
            n = self._n_glitch
            if len(y) < n or len(prev) < n:
                n = min(n, len(y), len(prev))
            for j in range(n):
                step = y[j] - prev[j]
                if wraps[j]:
                    step = _remainder(step, _TAU)  # angles wrap at ±pi
                if abs(step) > max_step[j] * periods:
                    self._glitch(j, step, periods)
        self._prev_y = y if y.__class__ is tuple else tuple(y)
        x = y[0]
        if self._soft_limit and abs(x) > self._soft_limit_m:
            raise SafetyStop(
                "soft_limit",
                f"cart at x = {x:+.4f} m beyond the soft limit ±{self._soft_limit_m} m",
            )
        if not self._angle_limit:
            return
        n_angle = self._n_angle
        theta_max = self._theta_max_rad
        # Finite by now (checked above), so max() of their sizes is well defined; one
        # and two angles (the rigs) compared without the slice, map and max.
        if n_angle == 2:
            if abs(y[1]) > theta_max:
                self._fallen(y[1:2])
            return
        if n_angle == 3:
            if abs(y[1]) > theta_max or abs(y[2]) > theta_max:
                self._fallen(y[1:3])
            return
        angles = y[1:n_angle]
        if len(angles) and max(map(abs, angles)) > theta_max:
            self._fallen(angles)

    def _check_cart_and_angle(
        self, y: tuple[float, ...], prev: Sequence[float] | None, periods: float
    ) -> None:
        """:meth:`check_outputs` of the single rig's ``(x, theta)`` (the previous outputs
        at least two), the same checks in the same order without the loops."""
        x, theta = y
        if not (_isfinite(x) and _isfinite(theta)):
            self._non_finite(y)
        if prev is not None:
            max_step = self._max_step
            step = x - prev[0]
            if abs(step) > max_step[0] * periods:
                self._glitch(0, step, periods)
            step = _remainder(theta - prev[1], _TAU)  # the angle wraps at ±pi
            if abs(step) > max_step[1] * periods:
                self._glitch(1, step, periods)
        self._prev_y = y
        if self._soft_limit and abs(x) > self._soft_limit_m:
            raise SafetyStop(
                "soft_limit",
                f"cart at x = {x:+.4f} m beyond the soft limit ±{self._soft_limit_m} m",
            )
        if self._angle_limit and abs(theta) > self._theta_max_rad:
            self._fallen(y[1:2])

    def _check_cart_and_angles(
        self, y: tuple[float, ...], prev: Sequence[float] | None, periods: float
    ) -> None:
        """:meth:`check_outputs` of the double rig's ``(x, theta1, theta2)`` (the previous
        outputs at least three), as :meth:`_check_cart_and_angle`."""
        x, theta1, theta2 = y
        if not (_isfinite(x) and _isfinite(theta1) and _isfinite(theta2)):
            self._non_finite(y)
        if prev is not None:
            max_step = self._max_step
            step = x - prev[0]
            if abs(step) > max_step[0] * periods:
                self._glitch(0, step, periods)
            step = _remainder(theta1 - prev[1], _TAU)
            if abs(step) > max_step[1] * periods:
                self._glitch(1, step, periods)
            step = _remainder(theta2 - prev[2], _TAU)
            if abs(step) > max_step[2] * periods:
                self._glitch(2, step, periods)
        self._prev_y = y
        if self._soft_limit and abs(x) > self._soft_limit_m:
            raise SafetyStop(
                "soft_limit",
                f"cart at x = {x:+.4f} m beyond the soft limit ±{self._soft_limit_m} m",
            )
        theta_max = self._theta_max_rad
        if self._angle_limit and (abs(theta1) > theta_max or abs(theta2) > theta_max):
            self._fallen(y[1:3])

    def _non_finite(self, y: Sequence[float]) -> None:
        """Raise the ``non_finite`` trip for the first non-finite output of ``y``."""
        for name, v in zip(self._names, y, strict=False):
            if not math.isfinite(v):
                raise SafetyStop("non_finite", f"{name} is {v}")

    def _fallen(self, angles: Sequence[float]) -> None:
        """Raise the ``fallen`` trip for the first of ``angles`` (outputs 1, 2, ...)
        beyond the limit."""
        theta_max = self._theta_max_rad
        for name, th in zip(self._names[1:], angles, strict=False):
            if abs(th) > theta_max:
                raise SafetyStop("fallen", f"{name} = {th:+.4f} rad beyond ±{theta_max} rad")

    def _glitch(self, j: int, step: float, periods: float) -> None:
        """Raise the ``encoder_glitch`` trip for output ``j``."""
        lim = self._max_step[j]
        span = "one period" if periods == 1 else f"{periods:.4g} periods"
        raise SafetyStop(
            "encoder_glitch",
            f"{self._names[j]} jumped {step:+.4f} in {span} (limit ±{lim}"
            + (")" if periods == 1 else " a period)"),
        )

    def limit(self, u_raw: float) -> LimitedCommand:
        """Clamp a command to ±``u_max_mps2``.

        Raises:
            SafetyStop: kind ``non_finite`` (NaN/inf command) or ``saturation``
                (clamped for longer than ``saturation_trip_s``).
        """
        u, sat = self.clamp(u_raw)
        if not _FAST_LIMITED:
            return LimitedCommand(u, u_raw, sat)
        lim = _new_object(LimitedCommand)  # (see builds_like_init)
        d = lim.__dict__
        d["u"] = u
        d["u_raw"] = u_raw
        d["saturated"] = sat
        return lim

    def clamp(self, u_raw: float) -> tuple[float, bool]:
        """:meth:`limit`'s command and whether it was clamped, ``(u, saturated)``, without
        the :class:`LimitedCommand` (the loop's, once a cycle); the same checks.

        Raises:
            SafetyStop: as :meth:`limit`.
        """
        if not _isfinite(u_raw):
            raise SafetyStop("non_finite", f"controller output u = {u_raw}")
        u_max = self._u_max
        if u_raw > u_max:
            u, sat = u_max, True
        elif u_raw < -u_max:
            u, sat = -u_max, True
        else:
            u, sat = u_raw, False
        if sat:
            self._sat_run += 1
            self.saturated_cycles += 1
            if self._sat_run > self._sat_trip_cycles:
                raise SafetyStop(
                    "saturation",
                    f"command saturated at ±{self._u_max} m/s² for {self._sat_run} cycles",
                )
        else:
            self._sat_run = 0
        return u, sat


_FAST_LIMITED: Final = builds_like_init(LimitedCommand, ("u", "u_raw", "saturated"))

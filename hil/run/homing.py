"""``hil home`` and ``hil jog``: the cart's travel found by its limit switches, and moves.

Homing, at a low bounded speed (velocity commands, ramped at a bounded acceleration):

1. drive to the min limit switch at ``speed_mps``; the card stops the cart there
   (PROTOCOL.md §6.8: it latches LIMIT_MIN and disables the drive);
2. the switch's position is where the cart crossed it: the line fitted to the count of
   the last samples before it (a count n is a position in [n, n + 1): its middle, n + 1/2),
   at the time of the card's FaultEvent less half a switch-check interval;
3. off the switch: a card of protocol 1.1 or later has the homing mode (PROTOCOL.md §6.9),
   which ``hil home`` turns on before it first enables the drive: the host enables the drive
   on the switch and drives the cart off it at ``speed_mps`` (the card allows only that
   direction, at most 0.1 m/s), the card releases the fault when the switch opens, the cart
   goes on for :data:`OFF_SWITCH_M` and stops. Nobody need be at the rig. A 1.0 card
   refuses to clear the fault while the switch is pressed (§6.5), so a person pushes the
   cart off it by hand (:data:`PUSH_OFF_TIMEOUT_S` at most; one line says so at the start,
   another at each switch); then ClearFault, enable. (A simulated 1.0 card has a scripted
   person only if its side was given one: ``hil sim --operator push-off``, or the vcan
   backend's ``operator`` option);
4. the same towards the max switch (fast up to ``slow_zone_m`` before where ``[rail]``
   puts it, then at ``speed_mps``);
5. back to the centre, half-way between the two, and stop there.

The travel between the switches, in counts and metres, is checked against ``[rail]``
(``2 * limit_switch_m``, within ``travel_tolerance_m``), and the centre gives the cart's
``zero_count``. Jog: move by a distance at a bounded speed, from and to a position inside
the soft limit. Both obey the loop's safety checks (:class:`hil.control.safety.
SafetyMonitor`): the rail's soft limit is off only while homing looks for the switches
(the cart's zero is not known yet, the switches guard the rail), the angle limit is off
(the pendulum hangs), every other check applies; every way out ends with the drive
disabled and the reason an event (:class:`hil.run.procedure.CardSession`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.types import Feedback
from firmware_protocol import CommandMode, FaultCode
from hil.errors import ConfigError, HilError
from hil.rig.config import RigConfig
from hil.run.procedure import CardSession

__all__ = ["HomeResult", "JogResult", "home", "jog"]

log = logging.getLogger(__name__)

#: Highest speed either procedure accepts, m/s.
SPEED_MAX_MPS = 0.2
#: Lowest speed either procedure accepts, m/s: bounds a seek's time (the whole rail at
#: this speed takes 2 * stop_m / 0.005 = 160 s on the presets).
SPEED_MIN_MPS = 0.005
#: Stall detection while seeking a switch: over this window of the cart's motion ...
STALL_WINDOW_S = 0.5
#: ... the cart moved less than this share of the commanded distance ...
STALL_SHARE = 0.25
#: ... while at least this distance was commanded, m (not while the ramp starts).
STALL_MIN_M = 0.002
#: The velocity setpoint's ramp, m/s^2 (also kept below ``[safety] u_max_mps2``).
RAMP_MPS2 = 0.5
#: Position loop of the moves, 1/s: v = gain * (target - x), clamped to the speed.
POSITION_GAIN = 10.0
#: A move has arrived within this distance, m ...
ARRIVED_M = 0.001
#: ... at rest (below this speed, m/s) for this many cycles.
ARRIVED_CYCLES = 20
#: How long the operator has to push the cart off a switch, s (a protocol-1.0 card).
PUSH_OFF_TIMEOUT_S = 120.0
#: The card protocol from which on it has the homing mode (PROTOCOL.md §6.9).
HOMING_PROTOCOL = (1, 1)
#: With the homing mode the cart drives this far past where its switch opened, m.
OFF_SWITCH_M = 0.02
#: Samples of the approach the switch crossing is fitted to (40 ms: short, because the
#: hanging pendulum swings and makes the cart's speed wobble).
FIT_SAMPLES = 8
#: Time the card checks its switches at most this late, s (the sim: one 1 ms sub-step).
SWITCH_CHECK_S = 0.001


class HomingFailed(HilError):
    """Homing found no switch, or the travel disagrees with ``[rail]`` (exit code 1)."""


@dataclass(frozen=True)
class HomeResult:
    """What ``hil home`` found (counts are the cart encoder's, floats: sub-count fits).

    Attributes:
        counts_per_m: the cart encoder's counts per metre.
        min_count, max_count: where the cart crossed the min and max limit switch.
        travel_expected_m: ``2 * [rail] limit_switch_m``.
        tolerance_m: how far the travel may differ from it.
        zero_count_before: the rig file's cart ``zero_count``.
        final_x_m: where the cart stopped, m from the new centre.
        events: the session's events.
    """

    counts_per_m: float
    min_count: float
    max_count: float
    travel_expected_m: float
    tolerance_m: float
    zero_count_before: int
    final_x_m: float
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def travel_counts(self) -> float:
        """Between the switches, counts."""
        return self.max_count - self.min_count

    @property
    def travel_m(self) -> float:
        """Between the switches, m."""
        return self.travel_counts / abs(self.counts_per_m)

    @property
    def travel_error_m(self) -> float:
        """Measured less expected travel, m."""
        return self.travel_m - self.travel_expected_m

    @property
    def ok(self) -> bool:
        """The travel agrees with ``[rail]``."""
        return abs(self.travel_error_m) <= self.tolerance_m

    @property
    def zero_count(self) -> int:
        """The cart's new ``zero_count``: the centre between the switches."""
        return math.floor(0.5 * (self.min_count + self.max_count) + 0.5)

    def toml_lines(self) -> str:
        """The rig-file line to change."""
        return (
            "# [[encoders]] #0 (cart): the centre between the limit switches reads 0\n"
            f"zero_count = {self.zero_count}"
        )


@dataclass(frozen=True)
class JogResult:
    """What ``hil jog`` did: from ``start_x_m`` to ``final_x_m`` (m), asked ``distance_m``."""

    start_x_m: float
    final_x_m: float
    distance_m: float
    events: list[dict[str, Any]] = field(default_factory=list)


class _Mover:
    """The velocity setpoint of a session, ramped, and the moves built on it."""

    def __init__(self, session: CardSession, prompt: Callable[[str], None]) -> None:
        self.s = session
        self.rig = session.rig
        self.prompt = prompt
        self.v_cmd = 0.0
        self.ramp = min(RAMP_MPS2, session.rig.safety.u_max_mps2) * session.period_s
        self.cpm = session.rig.encoders[0].counts_per_unit
        self.fb: Feedback | None = None
        self.history: list[tuple[float, float]] = []  # (card time s, count + 1/2)
        #: the centre homing found (a count): from then on the safety checks read the
        #: cart's position from it, not from the rig file's zero_count
        self.centre_count: float | None = None
        #: turn the soft limit on once the cart is inside it (it may rest between the
        #: soft limit and a switch after being pushed off)
        self.soft_limit_pending = False
        #: the seek's last cycles: (count + 1/2, commanded distance of the cycle, m)
        self.motion: list[tuple[float, float]] = []

    def step(self, v_target: float) -> Feedback | None:
        """One cycle towards the velocity ``v_target`` (m/s), ramped; checked."""
        dv = max(-self.ramp, min(self.ramp, v_target - self.v_cmd))
        self.v_cmd += dv
        fb = self.s.cycle(self.v_cmd if self.s.enabled else 0.0, CommandMode.VELOCITY)
        if fb is not None:
            checked = fb
            if self.centre_count is not None:
                x_m = (fb.counts[0] + 0.5 - self.centre_count) / self.cpm
                checked = dataclasses.replace(fb, y=(x_m, *fb.y[1:]))
                if self.soft_limit_pending and abs(x_m) < self.rig.rail.soft_limit_m:
                    self.soft_limit_pending = False
                    self.s.safety.set_checks(soft_limit=True)
                    self.s.event("home", "the cart is inside the soft limit: it applies again")
            self.s.safety.check_feedback(checked, self.s.periods_since_last(fb))
            self.fb = fb
            self.history.append((fb.card_time_s, fb.counts[0] + 0.5))
            del self.history[:-FIT_SAMPLES]
        return fb

    def x_count(self) -> float:
        assert self.fb is not None
        return self.fb.counts[0] + 0.5

    def speed_mps(self) -> float:
        """The cart's speed over the last few samples, m/s."""
        h = self.history[-5:]
        if len(h) < 2 or h[-1][0] <= h[0][0]:
            return 0.0
        return (h[-1][1] - h[0][1]) / (h[-1][0] - h[0][0]) / self.cpm

    def seek_switch(
        self,
        side: str,
        speed: float,
        fast: float,
        slow_from: float | None,
        *,
        beyond_m: float,
        beyond_what: str,
    ) -> float:
        """Drive to the ``side`` switch (fast until the count ``slow_from``) and return the
        count where the cart crossed it (module docstring).

        Three trips end a seek that finds no switch, before the cart reaches a hard stop
        or pushes against it for long: the cart does not move as commanded (a stall:
        less than :data:`STALL_SHARE` of the commanded distance over
        :data:`STALL_WINDOW_S`), it went ``beyond_m`` metres from where the seek began
        (``beyond_what`` says where that is) without a switch, or the seek took longer
        than the whole rail at ``speed`` would.

        Raises:
            HomingFailed: one of these, or a switch hit before a steady approach.
        """
        s = self.s
        sign = 1.0 if side == "max" else -1.0
        limit = FaultCode.LIMIT_MAX if side == "max" else FaultCode.LIMIT_MIN
        s.safety.expect_limit(side)
        s.event("home", f"seeking the {side} limit switch at {speed:g} m/s")
        self.history.clear()
        self.motion.clear()
        start = self.x_count() if self.fb is not None else None
        window = max(2, round(STALL_WINDOW_S / s.period_s))
        n_max = math.ceil((2.0 * self.rig.rail.stop_m / speed + 5.0) / s.period_s)
        for _ in range(n_max):
            v = speed
            if slow_from is not None and sign * (slow_from - self.x_count()) > 0:
                v = fast
            pre_trip = list(self.history)
            fb = self.step(sign * v)
            if fb is None:
                continue
            st = fb.status[0]
            if (
                st.fault is limit
                or (side == "max" and st.limit_max)
                or (side == "min" and st.limit_min)
            ):
                self.v_cmd = 0.0
                s.drive_stopped_by_card()
                return self._crossing(pre_trip, fb, limit, side)
            if start is None:
                start = self.x_count()
            travelled_m = sign * (self.x_count() - start) / self.cpm
            if travelled_m > beyond_m:
                raise HomingFailed(
                    f"no {side} limit switch: the cart is {travelled_m:.3f} m from where the "
                    f"seek began, past {beyond_what}: is the switch wired?"
                )
            self._check_stall(side, sign, window)
        raise HomingFailed(
            f"no {side} limit switch within {n_max * s.period_s:.0f} s: is it wired, "
            "and the cart free to move?"
        )

    def _check_stall(self, side: str, sign: float, window: int) -> None:
        """Trip when the cart has not moved as commanded over the last ``window`` cycles."""
        self.motion.append((self.x_count(), sign * self.v_cmd * self.s.period_s))
        del self.motion[:-window]
        if len(self.motion) < window:
            return
        commanded_m = sum(d for _c, d in self.motion[1:])
        moved_m = sign * (self.motion[-1][0] - self.motion[0][0]) / self.cpm
        if commanded_m >= STALL_MIN_M and moved_m < STALL_SHARE * commanded_m:
            raise HomingFailed(
                f"stall while seeking the {side} switch: the cart moved {moved_m * 1e3:+.1f} "
                f"mm in {STALL_WINDOW_S:g} s against {commanded_m * 1e3:.1f} mm commanded: "
                "is it blocked, or against a hard stop with a switch that never trips?"
            )

    def _crossing(
        self, pre: list[tuple[float, float]], fb: Feedback, limit: FaultCode, side: str
    ) -> float:
        if len(pre) < 3:
            raise HomingFailed(f"the {side} switch was hit before a steady approach")
        t = np.array([p[0] for p in pre])
        c = np.array([p[1] for p in pre])
        slope, icpt = np.polyfit(t - t[-1], c, 1)
        events = [e for e in self.s.backend.card.take_fault_events() if e.fault is limit]  # type: ignore[union-attr]
        if events:
            prev_us = round(pre[-1][0] * 1e6) & 0xFFFF_FFFF
            d_us = ((events[0].card_time_us - prev_us + 2**31) & 0xFFFF_FFFF) - 2**31
            t_cross = d_us * 1e-6 - 0.5 * SWITCH_CHECK_S
        else:  # the FaultEvent was lost: between the last sample before and this one
            t_cross = 0.5 * (fb.card_time_s - pre[-1][0])
        count = float(icpt + slope * t_cross)
        self.s.event(
            "home",
            f"{side} limit switch at count {count:.1f} (approach {slope / self.cpm:+.4f} m/s)",
        )
        return count

    def wait_pushed_off(self, side: str) -> None:
        """Drive off: wait until the operator has pushed the cart off the switch and it
        rests; then clear the fault and enable the drive again."""
        s = self.s
        self.prompt(f"push the cart off the {side} limit switch towards the centre, by hand")
        s.event("home", f"waiting for the cart to be pushed off the {side} limit switch")
        still = 0
        for _ in range(math.ceil(PUSH_OFF_TIMEOUT_S / s.period_s)):
            fb = self.step(0.0)
            if fb is None:
                continue
            pressed = fb.status[0].limit_min or fb.status[0].limit_max
            still = 0 if pressed or abs(self.speed_mps()) > 0.002 else still + 1
            if still >= ARRIVED_CYCLES:
                s.safety.expect_limit(None)
                s.enable()
                self.v_cmd = 0.0
                return
        raise HomingFailed(f"the cart was not pushed off the {side} switch in time")

    def drive_off(self, side: str, speed: float) -> None:
        """Protocol 1.1: drive the cart off the ``side`` switch in the card's homing mode
        (module docstring), :data:`OFF_SWITCH_M` beyond where it opened, and stop there.

        Raises:
            HomingFailed: the card did not latch the switch, or release it, in time.
        """
        s = self.s
        sign = 1.0 if side == "min" else -1.0  # away from the switch
        limit = FaultCode.LIMIT_MAX if side == "max" else FaultCode.LIMIT_MIN
        s.event("home", f"driving the cart off the {side} limit switch (the card's homing mode)")
        if self.fb is None or self.fb.status[0].fault is not limit:
            # On the switch with no fault latched (at the start): the card latches it at
            # its first check of the switches after the enable.
            s.enable()
            for _ in range(ARRIVED_CYCLES):
                fb = self.step(0.0)
                if fb is not None and fb.status[0].fault is limit:
                    break
            else:
                raise HomingFailed(f"the card did not latch the pressed {side} switch")
            s.drive_stopped_by_card()
            # its FaultEvent is no crossing: the next seek fits its own (_crossing)
            s.backend.card.take_fault_events()  # type: ignore[union-attr]
        s.enable(clear=False)
        self.v_cmd = 0.0
        released: float | None = None
        rail = self.rig.rail
        way_m = rail.stop_m - rail.limit_switch_m + OFF_SWITCH_M
        n_max = math.ceil((way_m / speed + 10.0) / s.period_s)
        for _ in range(n_max):
            fb = self.step(sign * speed)
            if fb is None:
                continue
            st = fb.status[0]
            if released is None:
                if st.fault is FaultCode.NONE and not (st.limit_min or st.limit_max):
                    released = self.x_count()
                    s.safety.expect_limit(None)
                    s.event("home", f"off the {side} switch: the card released its fault")
            elif sign * (self.x_count() - released) / self.cpm >= OFF_SWITCH_M:
                self.stop()
                return
        raise HomingFailed(
            f"the cart did not get off the {side} switch within {n_max * s.period_s:.0f} s"
        )

    def stop(self) -> None:
        """Ramp the velocity down to 0 and wait until the cart rests.

        Raises:
            HomingFailed: it did not come to rest within 10 s.
        """
        still = 0
        for _ in range(math.ceil(10.0 / self.s.period_s)):
            if self.step(0.0) is None:
                continue
            at_rest = self.v_cmd == 0.0 and abs(self.speed_mps()) < 0.002
            still = still + 1 if at_rest else 0
            if still >= ARRIVED_CYCLES:
                return
        raise HomingFailed("the cart did not come to rest within 10 s")

    def leave(self, side: str, speed: float, automatic: bool) -> None:
        """Off the ``side`` switch: the card's homing mode, or a person's hands."""
        if automatic:
            self.drive_off(side, speed)
        else:
            self.wait_pushed_off(side)

    def move_to(self, target_count: float, speed: float) -> None:
        """Drive to the count ``target_count`` and stop there, at rest."""
        s = self.s
        arrived = 0
        n_max = math.ceil((2.0 * self.rig.rail.stop_m / max(speed, 1e-3) + 10.0) / s.period_s)
        for _ in range(n_max):
            err_m = (target_count - self.x_count()) / self.cpm if self.fb is not None else 0.0
            v = max(-speed, min(speed, POSITION_GAIN * err_m))
            if self.step(v) is None:
                continue
            near = abs(err_m) < ARRIVED_M and abs(self.speed_mps()) < 0.002
            arrived = arrived + 1 if near else 0
            if arrived >= ARRIVED_CYCLES:
                return
        raise HomingFailed(f"the cart did not arrive within {n_max * s.period_s:.0f} s")


def _check_speed(speed_mps: float, what: str) -> None:
    if not SPEED_MIN_MPS <= speed_mps <= SPEED_MAX_MPS:
        raise ConfigError(
            f"{what} must be in [{SPEED_MIN_MPS}, {SPEED_MAX_MPS}] m/s, got {speed_mps}"
        )


def home(
    uri: str,
    rig: RigConfig,
    *,
    speed_mps: float = 0.02,
    fast_mps: float = 0.1,
    slow_zone_m: float = 0.03,
    travel_tolerance_m: float = 0.005,
    lockstep: bool = False,
    seed: int = 0,
    sim_options: Mapping[str, Any] | None = None,
    log_path: Path | None = None,
    prompt: Callable[[str], None] = lambda _msg: None,
    confirm: Callable[[], None] | None = None,
) -> HomeResult:
    """Home the cart (module docstring). ``prompt`` tells the operator what to do;
    ``confirm`` is asked after the handshake, before the drive is enabled.

    Raises:
        ConfigError: a speed beyond :data:`SPEED_MAX_MPS`.
        HomingFailed: no switch found, not pushed off in time, did not arrive.
        SafetyStop, CardFault, CardTimeout, NoCard, ...: as for a run (drive disabled).
    """
    _check_speed(speed_mps, "--speed")
    _check_speed(fast_mps, "the fast speed")
    with CardSession(
        uri,
        rig,
        "home",
        lockstep=lockstep,
        seed=seed,
        sim_options=sim_options,
        log_path=log_path,
        confirm=confirm,
    ) as session:
        session.safety.set_checks(angle_limit=False, soft_limit=False)
        mover = _Mover(session, prompt)
        assert session.backend is not None
        card = session.backend.card
        automatic = session.card_protocol >= HOMING_PROTOCOL
        version = ".".join(map(str, session.card_protocol))
        if automatic:
            card.set_homing(0x1, True)
            session.event(
                "home", f"homing mode on (card protocol {version}): nobody need push the cart"
            )
        else:
            line = (
                f"the card speaks protocol {version}, without a homing mode: a person must "
                "push the cart off each limit switch, by hand"
            )
            prompt(line)
            session.event("home", line)
        # The first sample, unchecked: a cart left on a switch is where homing starts, not
        # a trip (the safety checks expect that switch from here on).
        fb = None
        while fb is None:  # bounded: feedback_timeout_periods misses raise CardTimeout
            fb = session.cycle(0.0, CommandMode.VELOCITY)
        mover.fb = fb
        if fb.status[0].limit_min or fb.status[0].limit_max:
            side = "min" if fb.status[0].limit_min else "max"
            session.safety.expect_limit(side)
            mover.leave(side, speed_mps, automatic)
        else:
            session.enable()
        rail = rig.rail
        c_min = mover.seek_switch(
            "min",
            speed_mps,
            speed_mps,
            None,
            # from anywhere on the rail the min switch is at most this far
            beyond_m=rail.stop_m + rail.limit_switch_m,
            beyond_what="the whole rail ([rail] stop_m + limit_switch_m)",
        )
        mover.leave("min", speed_mps, automatic)
        expect_max = c_min + 2.0 * rail.limit_switch_m * mover.cpm
        slow_from = expect_max - slow_zone_m * mover.cpm
        # past the max switch where [rail] puts it, half-way to the hard stop
        overrun_m = 0.5 * (rail.stop_m - rail.limit_switch_m)
        c_max = mover.seek_switch(
            "max",
            speed_mps,
            fast_mps,
            slow_from,
            beyond_m=(expect_max - mover.x_count()) / mover.cpm + overrun_m,
            beyond_what=(
                f"where [rail] puts the max switch ({2.0 * rail.limit_switch_m:g} m from "
                f"the min one) by {overrun_m:g} m"
            ),
        )
        mover.leave("max", speed_mps, automatic)
        centre = 0.5 * (c_min + c_max)
        mover.centre_count = centre
        session.safety.reset()  # x is read from the new centre: no step from the old zero
        mover.soft_limit_pending = True
        session.event("home", f"moving to the centre, count {centre:.1f}")
        mover.move_to(centre, fast_mps)
        if automatic:
            card.set_homing(0x1, False)
            session.event("home", "homing mode off")
        final_x = (mover.x_count() - centre) / mover.cpm
        result = HomeResult(
            counts_per_m=mover.cpm,
            min_count=c_min,
            max_count=c_max,
            travel_expected_m=2.0 * rig.rail.limit_switch_m,
            tolerance_m=travel_tolerance_m,
            zero_count_before=rig.encoders[0].zero_count,
            final_x_m=final_x,
        )
        verdict = "agrees with" if result.ok else "DISAGREES with"
        session.event(
            "home",
            f"travel {result.travel_counts:.1f} counts = {result.travel_m:.5f} m, {verdict} "
            f"[rail] 2 x limit_switch_m = {result.travel_expected_m:.5f} m "
            f"({result.travel_error_m * 1e3:+.2f} mm)",
        )
    return dataclasses.replace(result, events=list(session.events))


def jog(
    uri: str,
    rig: RigConfig,
    distance_m: float,
    *,
    speed_mps: float = 0.05,
    lockstep: bool = False,
    seed: int = 0,
    sim_options: Mapping[str, Any] | None = None,
    log_path: Path | None = None,
    confirm: Callable[[], None] | None = None,
) -> JogResult:
    """Move the cart by ``distance_m`` at ``speed_mps`` at most and stop there;
    ``confirm`` is asked after the handshake, before the drive is enabled.

    Raises:
        ConfigError: a speed beyond :data:`SPEED_MAX_MPS`, or a target beyond the soft limit.
        SafetyStop, CardFault, CardTimeout, NoCard, HomingFailed: drive disabled.
    """
    _check_speed(speed_mps, "--speed")
    if not math.isfinite(distance_m):
        raise ConfigError(f"DISTANCE must be finite, got {distance_m}")
    with CardSession(
        uri,
        rig,
        "jog",
        lockstep=lockstep,
        seed=seed,
        sim_options=sim_options,
        log_path=log_path,
        confirm=confirm,
    ) as session:
        session.safety.set_checks(angle_limit=False)
        mover = _Mover(session, lambda _m: None)
        while mover.step(0.0) is None:
            pass
        assert mover.fb is not None
        start = mover.fb.y[0]
        target = start + distance_m
        soft = rig.rail.soft_limit_m
        if abs(target) > soft:
            raise ConfigError(
                f"jog to x = {target:+.4f} m is beyond the soft limit ±{soft} m "
                f"(the cart is at {start:+.4f} m)"
            )
        session.enable()
        session.event("jog", f"jog {distance_m:+.4f} m at {speed_mps:g} m/s to {target:+.4f} m")
        zero = rig.encoders[0].zero_count
        mover.move_to(target * mover.cpm + zero, speed_mps)
        final = mover.fb.y[0]
        session.event("jog", f"arrived at x = {final:+.4f} m")
    return JogResult(start, final, distance_m, list(session.events))

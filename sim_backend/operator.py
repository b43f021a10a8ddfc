"""A scripted operator at the simulated rig: the hands of a person, to test the lab workflow.

Two things a person does at a pendulum rig, scripted so that ``hil run --start catch`` and
``hil home`` run end to end on the simulated rig (:class:`sim_backend.firmware.CardFirmware`
takes a :class:`ScriptedOperator`):

* :class:`PoleRaise`: the person takes the hanging pole at ``t_start_s``, raises it by
  hand along a smooth path to ``target_rad`` (near upright: a hand is not exact) in
  ``raise_s``, holds it there for ``hold_s`` and lets go; or earlier, ``release_s`` after
  the drive comes on (the person feels the cart take over and lets go). The hand is a stiff
  spring-damper to the path, ``tau_j = k (theta_ref - theta_j) + d (thetadot_ref -
  thetadot_j)`` on every link (the person holds the pole straight), an external torque
  that reacts on the ground, not on the cart (``RigModel.make_acc(torques)``).
* :class:`PoleSwing`: the person takes the hanging pendulum at ``t_start_s``, moves it
  ``amplitude_rad`` aside along a smooth path, holds it there and lets go: the free swing
  of ``hil identify`` (the same hand as :class:`PoleRaise`).
* :class:`SwitchPushOff`: when the card has stopped the cart on a limit switch (the drive
  is off and the switch pressed, PROTOCOL.md §6.5: the card refuses to clear the fault
  while it is), the person waits ``delay_s`` and pushes the cart towards the centre with
  ``force_N`` until it is ``clear_m`` inside the switch, then lets go.

Everything is in simulation time (s) and SI units. The descriptions are frozen and pure;
:class:`Hands` carries out one on a simulated card (either firmware: the Python model or
the C card), run of sub-steps by run of sub-steps, and keeps its state.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sim_backend.physics import CartPendulum

__all__ = [
    "OPERATOR_ACTIONS",
    "Hands",
    "Note",
    "PoleRaise",
    "PoleSwing",
    "ScriptedOperator",
    "SwitchPushOff",
    "note_text",
    "parse_operator",
    "parse_swing",
]


def _finite(name: str, value: float, *, positive: bool = False, nonneg: bool = False) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and value <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    if nonneg and value < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")


@dataclass(frozen=True, slots=True)
class PoleRaise:
    """Raise the pole by hand from where it hangs to near upright, hold it, let go.

    Attributes:
        t_start_s: when the hand takes the pole, s of simulation time.
        raise_s: how long the raise takes, s (a smooth cosine path).
        hold_s: how long the hand holds the pole at ``target_rad`` after the raise, s.
        target_rad: the angle the hand holds, rad from upright (every link).
        stiffness_Nm_per_rad: the grip's stiffness, per link.
        damping_Nms_per_rad: the grip's damping, per link.
        release_s: the person lets go this long after the card's drive is enabled, s
            (None: only after ``hold_s``).

    Raises:
        ValueError: a value not finite, a time negative, a duration or gain not positive,
            or ``|target_rad|`` beyond 0.5 rad.
    """

    t_start_s: float = 1.0
    raise_s: float = 3.0
    hold_s: float = 1.5
    target_rad: float = 0.02
    stiffness_Nm_per_rad: float = 5.0
    damping_Nms_per_rad: float = 0.5
    release_s: float | None = 0.1

    def __post_init__(self) -> None:
        _finite("PoleRaise.t_start_s", self.t_start_s, nonneg=True)
        _finite("PoleRaise.raise_s", self.raise_s, positive=True)
        _finite("PoleRaise.hold_s", self.hold_s, nonneg=True)
        _finite("PoleRaise.target_rad", self.target_rad)
        _finite("PoleRaise.stiffness_Nm_per_rad", self.stiffness_Nm_per_rad, positive=True)
        _finite("PoleRaise.damping_Nms_per_rad", self.damping_Nms_per_rad, nonneg=True)
        if self.release_s is not None:
            _finite("PoleRaise.release_s", self.release_s, nonneg=True)
        if abs(self.target_rad) > 0.5:
            raise ValueError(f"PoleRaise.target_rad must be within ±0.5 rad, got {self.target_rad}")

    @property
    def t_release_s(self) -> float:
        """When the hand lets go, s of simulation time."""
        return self.t_start_s + self.raise_s + self.hold_s

    def target_for(self, grip_rad: float) -> float:
        """The target as an unwrapped angle: the upright nearest the path from
        ``grip_rad`` (the angle where the hand took the link), rad."""
        return self.target_rad + math.tau * round((grip_rad - self.target_rad) / math.tau)

    def reference(self, t_s: float, grip_rad: float) -> tuple[float, float]:
        """``(theta_ref_rad, thetadot_ref_radps)`` of the hand's path at ``t_s`` for a link
        taken at ``grip_rad``."""
        target = self.target_for(grip_rad)
        tau = (t_s - self.t_start_s) / self.raise_s
        if tau <= 0.0:
            return grip_rad, 0.0
        if tau >= 1.0:
            return target, 0.0
        span = target - grip_rad
        ref = grip_rad + span * 0.5 * (1.0 - math.cos(math.pi * tau))
        rate = span * 0.5 * math.pi * math.sin(math.pi * tau) / self.raise_s
        return ref, rate

    def torques(
        self,
        t_s: float,
        grip_rad: Sequence[float],
        thetas: Sequence[float],
        thetadots: Sequence[float],
    ) -> list[float]:
        """The hand's torque on each link at ``t_s``, N m (the caller applies them only
        between ``t_start_s`` and :attr:`t_release_s`)."""
        k, d = self.stiffness_Nm_per_rad, self.damping_Nms_per_rad
        out = []
        for g, th, thd in zip(grip_rad, thetas, thetadots, strict=True):
            ref, rate = self.reference(t_s, g)
            out.append(k * (ref - th) + d * (rate - thd))
        return out


@dataclass(frozen=True, slots=True)
class PoleSwing:
    """Give the hanging pendulum a swing by hand: take it, move it aside, let go.

    Attributes:
        t_start_s: when the hand takes the pendulum, s of simulation time.
        amplitude_rad: how far the hand moves the lower link from where it took it, rad.
        upper_rad: how far it moves the upper link (double rig), rad (None: as the lower;
            a different value puts more of the swing into the second mode).
        move_s: how long the move takes, s (a smooth cosine path).
        hold_s: how long the hand holds the pendulum there before it lets go, s.
        stiffness_Nm_per_rad: the grip's stiffness, per link.
        damping_Nms_per_rad: the grip's damping, per link.

    Raises:
        ValueError: a value not finite, a time negative, a duration or gain not positive,
            or an amplitude beyond 0.5 rad.
    """

    t_start_s: float = 0.5
    amplitude_rad: float = 0.1
    upper_rad: float | None = None
    move_s: float = 0.5
    hold_s: float = 0.5
    stiffness_Nm_per_rad: float = 5.0
    damping_Nms_per_rad: float = 0.5

    def __post_init__(self) -> None:
        _finite("PoleSwing.t_start_s", self.t_start_s, nonneg=True)
        _finite("PoleSwing.move_s", self.move_s, positive=True)
        _finite("PoleSwing.hold_s", self.hold_s, nonneg=True)
        _finite("PoleSwing.stiffness_Nm_per_rad", self.stiffness_Nm_per_rad, positive=True)
        _finite("PoleSwing.damping_Nms_per_rad", self.damping_Nms_per_rad, nonneg=True)
        for name, amp in (("amplitude_rad", self.amplitude_rad), ("upper_rad", self.upper_rad)):
            if amp is None:
                continue
            _finite(f"PoleSwing.{name}", amp)
            if abs(amp) > 0.5:
                raise ValueError(f"PoleSwing.{name} must be within ±0.5 rad, got {amp}")

    @property
    def t_release_s(self) -> float:
        """When the hand lets go, s of simulation time."""
        return self.t_start_s + self.move_s + self.hold_s

    def torques(
        self,
        t_s: float,
        grip_rad: Sequence[float],
        thetas: Sequence[float],
        thetadots: Sequence[float],
    ) -> list[float]:
        """The hand's torque on each link at ``t_s``, N m, for links taken at ``grip_rad``."""
        tau = min(1.0, max(0.0, (t_s - self.t_start_s) / self.move_s))
        shape = 0.5 * (1.0 - math.cos(math.pi * tau))
        slope = 0.5 * math.pi * math.sin(math.pi * tau) / self.move_s if 0.0 < tau < 1.0 else 0.0
        upper = self.amplitude_rad if self.upper_rad is None else self.upper_rad
        amps = (self.amplitude_rad, upper)
        k, d = self.stiffness_Nm_per_rad, self.damping_Nms_per_rad
        out = []
        for j, (g, th, thd) in enumerate(zip(grip_rad, thetas, thetadots, strict=True)):
            out.append(k * (g + amps[j] * shape - th) + d * (amps[j] * slope - thd))
        return out


def parse_swing(spec: str) -> PoleSwing:
    """A :class:`PoleSwing` from ``T[:AMP[:UPPER]]`` (s, rad, rad): what ``swing=`` of
    ``--operator`` takes, e.g. ``0.5`` or ``1:0.1:-0.05``.

    Raises:
        ValueError: not numbers, or out of range.
    """
    parts = spec.split(":")
    if not 1 <= len(parts) <= 3:
        raise ValueError(f"swing takes T[:AMP[:UPPER]], got {spec!r}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"swing takes numbers T[:AMP[:UPPER]], got {spec!r}") from None
    kwargs: dict[str, float] = {"t_start_s": values[0]}
    if len(values) > 1:
        kwargs["amplitude_rad"] = values[1]
    if len(values) > 2:
        kwargs["upper_rad"] = values[2]
    return PoleSwing(**kwargs)


@dataclass(frozen=True, slots=True)
class SwitchPushOff:
    """Push the cart off a limit switch by hand once the card has stopped it there.

    Attributes:
        delay_s: how long the person waits with the cart at rest on the switch, s.
        force_N: the push, N (towards the centre).
        clear_m: how far inside the switch the person pushes the cart, m.
        rest_mps: the cart counts as at rest below this speed, m/s.

    Raises:
        ValueError: a value not finite, or not positive (``delay_s`` may be 0).
    """

    delay_s: float = 1.0
    force_N: float = 1.0
    clear_m: float = 0.02
    rest_mps: float = 0.005

    def __post_init__(self) -> None:
        _finite("SwitchPushOff.delay_s", self.delay_s, nonneg=True)
        _finite("SwitchPushOff.force_N", self.force_N, positive=True)
        _finite("SwitchPushOff.clear_m", self.clear_m, positive=True)
        _finite("SwitchPushOff.rest_mps", self.rest_mps, positive=True)


@dataclass(frozen=True, slots=True)
class ScriptedOperator:
    """What the scripted person at the simulated rig does (either may be None).

    Attributes:
        pole_raise: raise the pole by hand (``hil run --start catch`` on the sim).
        switch_push_off: push the cart off a limit switch (``hil home`` on the sim).
        pole_swing: give the hanging pendulum a swing (``hil identify`` on the sim).
    """

    pole_raise: PoleRaise | None = None
    switch_push_off: SwitchPushOff | None = None
    pole_swing: PoleSwing | None = None


def _raise_at(operator: ScriptedOperator, value: str | None) -> ScriptedOperator:
    if value is None:
        raise ValueError("raise-at needs a time: raise-at=T (s of simulation time)")
    pole = PoleRaise(t_start_s=float(value))
    return dataclasses.replace(operator, pole_raise=pole)


def _push_off(operator: ScriptedOperator, value: str | None) -> ScriptedOperator:
    push = SwitchPushOff() if value is None else SwitchPushOff(delay_s=float(value))
    return dataclasses.replace(operator, switch_push_off=push)


def _swing(operator: ScriptedOperator, value: str | None) -> ScriptedOperator:
    if value is None:
        raise ValueError("swing needs a time: swing=T[:AMP[:UPPER]]")
    return dataclasses.replace(operator, pole_swing=parse_swing(value))


#: The ``--operator`` actions of ``hil sim`` (and the vcan backend's ``operator`` option):
#: name -> how it changes the operator, given the text after ``=`` (None without one).
OPERATOR_ACTIONS: dict[str, Callable[[ScriptedOperator, str | None], ScriptedOperator]] = {
    # at T s the person takes the hanging pole and raises it into the capture window
    # (PoleRaise's defaults: in 3 s, to 0.02 rad; lets go 0.1 s after the drive takes over)
    "raise-at": _raise_at,
    # the person pushes the cart off a limit switch the card stopped it on (a protocol-1.0
    # card, without the homing mode), after DELAY s at rest there (default 1 s)
    "push-off": _push_off,
    # the person gives the hanging pendulum a small swing and lets go (hil identify's free
    # swing): swing=T[:AMP[:UPPER]] (parse_swing)
    "swing": _swing,
}


def parse_operator(specs: Sequence[str]) -> ScriptedOperator | None:
    """The scripted person of ``--operator`` specifications (``raise-at=T``, ``push-off``,
    ``push-off=DELAY``, ``swing=T[:AMP[:UPPER]]``; :data:`OPERATOR_ACTIONS`), None for none.

    Raises:
        ValueError: an unknown action, a missing or bad value (one line, naming it).
    """
    operator = ScriptedOperator()
    for spec in specs:
        name, sep, value = spec.partition("=")
        action = OPERATOR_ACTIONS.get(name.strip())
        if action is None:
            raise ValueError(
                f"--operator {spec!r}: unknown action; known: {', '.join(OPERATOR_ACTIONS)}"
            )
        try:
            operator = action(operator, value.strip() if sep else None)
        except ValueError as err:
            raise ValueError(f"--operator {spec!r}: {err}") from err
    if operator == ScriptedOperator():
        return None
    return operator


class Note(enum.IntEnum):
    """What the operator did, for its event (:func:`note_text`; ``HIL_SIM_NOTE_*`` in
    ``sim_backend/c/hil_sim.h``, where the compiled sim carries out the same hands)."""

    SWING_RELEASE = 1
    SWING_TAKE = 2
    RAISE_RELEASE_DRIVE = 3
    RAISE_RELEASE_HELD = 4
    RAISE_TAKE = 5
    CART_RELEASE = 6
    PUSH_MAX = 7
    PUSH_MIN = 8


def note_text(operator: ScriptedOperator, note: Note, x_m: float = 0.0) -> str:
    """The ``operator`` event's message of ``note`` (``x_m``: the cart then, m)."""
    raise_, swing = operator.pole_raise, operator.pole_swing
    if note is Note.SWING_RELEASE:
        return "the operator lets go of the pendulum: it swings"
    if note is Note.SWING_TAKE:
        assert swing is not None
        return (
            f"the operator takes the pendulum and moves it {swing.amplitude_rad:+.3f} rad "
            f"aside in {swing.move_s:g} s, holds it {swing.hold_s:g} s"
        )
    if note is Note.RAISE_RELEASE_DRIVE:
        return "the operator lets go of the pole (the drive took over)"
    if note is Note.RAISE_RELEASE_HELD:
        return "the operator lets go of the pole (held long enough)"
    if note is Note.RAISE_TAKE:
        assert raise_ is not None
        return (
            f"the operator takes the pole and raises it to {raise_.target_rad:+.3f} rad "
            f"in {raise_.raise_s:g} s, holds it {raise_.hold_s:g} s"
        )
    if note is Note.CART_RELEASE:
        return f"the operator lets go of the cart at x={x_m:+.4f} m"
    side = "max" if note is Note.PUSH_MAX else "min"
    return f"the operator pushes the cart off the {side} limit switch"


class Hands:
    """The scripted operator at work on one simulated card.

    Before each run of sub-steps the firmware asks :meth:`apply` what the hands do (the
    link torques, the force on the cart) and how long the run may be: one sub-step at a
    time while a hand acts, so that its grip follows the state.

    Args:
        operator: what the person does.
        rk4_hz: the sub-step rate.
        limit_switch_m: where the switches are (``[rail]``).
        note: ``note(kind, message)`` records an event of the card (``operator``).
    """

    def __init__(
        self,
        operator: ScriptedOperator,
        rk4_hz: float,
        limit_switch_m: float,
        note: Callable[[str, str], None],
    ) -> None:
        self._operator = operator
        self._raise = operator.pole_raise
        self._push = operator.switch_push_off
        self._h_s = 1.0 / rk4_hz
        self._rk4_hz = rk4_hz
        self._limit_m = limit_switch_m
        self._note = note
        if self._raise is not None:
            self._raise_ticks = (
                round(self._raise.t_start_s * rk4_hz),
                round(self._raise.t_release_s * rk4_hz),
            )
        self._grip: list[float] | None = None  # link angles where the hand took them
        self._released = False
        self._enabled_at: int | None = None  # when the hand first felt the drive on
        self._rest_tick: int | None = None  # at rest on a switch, drive off, since
        self._push_side = 0  # +1 / -1: pushing the cart off the max / min switch
        self._swing = operator.pole_swing
        self._swing_grip: list[float] | None = None
        if self._swing is not None:
            self._swing_ticks = (
                round(self._swing.t_start_s * rk4_hz),
                round(self._swing.t_release_s * rk4_hz),
            )

    def _tell(self, note: Note, x_m: float = 0.0) -> None:
        self._note("operator", note_text(self._operator, note, x_m))

    def apply(
        self, tick: int, n: int, phys: CartPendulum, enabled: bool
    ) -> tuple[list[float] | None, float, int]:
        """``(link torques or None, cart force N, sub-steps)`` for the run from ``tick``."""
        torques = None
        f_cart = 0.0
        if self._raise is not None:
            torques, n = self._on_pole(tick, n, phys, enabled)
        if self._push is not None:
            f_cart, n = self._on_cart(tick, n, phys, enabled)
        if self._swing is not None and torques is None:
            torques, n = self._on_swing(tick, n, phys)
        return torques, f_cart, n

    def _on_swing(self, tick: int, n: int, phys: CartPendulum) -> tuple[list[float] | None, int]:
        hand = self._swing
        assert hand is not None
        start, release = self._swing_ticks
        if tick < start:
            return None, min(n, start - tick)
        if tick >= release:
            if self._swing_grip is not None:
                self._swing_grip = None
                self._swing_ticks = (start, -1)  # done: never again
                self._tell(Note.SWING_RELEASE)
            return None, n
        state = phys.state()
        thetas, rates = state[2::2], state[3::2]
        if self._swing_grip is None:
            self._swing_grip = list(thetas)
            self._tell(Note.SWING_TAKE)
        return hand.torques(tick * self._h_s, self._swing_grip, thetas, rates), 1

    def _on_pole(
        self, tick: int, n: int, phys: CartPendulum, enabled: bool
    ) -> tuple[list[float] | None, int]:
        hand = self._raise
        assert hand is not None
        start, release = self._raise_ticks
        if tick < start:
            return None, min(n, start - tick)
        if enabled and hand.release_s is not None and self._grip is not None:
            # The person feels the drive take over and lets go.
            if self._enabled_at is None:
                self._enabled_at = tick
            release = min(release, self._enabled_at + round(hand.release_s * self._rk4_hz))
        if tick >= release or self._released:
            if self._grip is not None and not self._released:
                self._released = True
                drive = tick < self._raise_ticks[1]
                self._tell(Note.RAISE_RELEASE_DRIVE if drive else Note.RAISE_RELEASE_HELD)
            return None, n
        state = phys.state()
        thetas, rates = state[2::2], state[3::2]
        if self._grip is None:
            self._grip = list(thetas)
            self._tell(Note.RAISE_TAKE)
        return hand.torques(tick * self._h_s, self._grip, thetas, rates), 1

    def _on_cart(self, tick: int, n: int, phys: CartPendulum, enabled: bool) -> tuple[float, int]:
        push = self._push
        assert push is not None
        x, xd = phys.state()[:2]
        if self._push_side:
            if enabled or abs(x) <= self._limit_m - push.clear_m:
                self._push_side = 0
                self._tell(Note.CART_RELEASE, x)
                return 0.0, n
            return -self._push_side * push.force_N, 1
        lim_min, lim_max = phys.limit_switches()
        if enabled or not (lim_min or lim_max):
            self._rest_tick = None
            return 0.0, n
        if abs(xd) >= push.rest_mps:
            self._rest_tick = None
            return 0.0, 1  # coasting on the switch: look again after each sub-step
        if self._rest_tick is None:
            self._rest_tick = tick
        due = self._rest_tick + round(push.delay_s * self._rk4_hz)
        if tick < due:
            return 0.0, min(n, due - tick)
        self._push_side = 1 if lim_max else -1
        self._rest_tick = None
        self._tell(Note.PUSH_MAX if lim_max else Note.PUSH_MIN)
        return -self._push_side * push.force_N, 1

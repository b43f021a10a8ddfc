"""The phases of a run in the loop: the part of :class:`hil.control.loop.ControlLoop`
that starts a run as ``--start`` asks (:mod:`hil.control.start`) and stops it for the
person at the rig.

:class:`PhasesMixin` decides at the start whether the drive is enabled (not while
waiting to catch the pendulum), runs the start sequence each cycle until the handover
(the drive on, the controller reset, the angle limit on, a ``phase`` event), and ends a
run cleanly when the stop key asked for it (an ``operator_stop`` event; the loop's
shutdown then disables the drive at once). Kept apart from the 200 Hz cycle itself.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from hil.control.controllers.base import ControlOutput, Measurement
from hil.control.start import BALANCE, WAITING
from hil.errors import NotCaught

if TYPE_CHECKING:
    from drivers.base import Card
    from hil.control.controllers.base import Controller
    from hil.control.safety import SafetyMonitor
    from hil.control.start import StartSequence

__all__ = ["DRIVE_AXES", "LoopStatus", "PhasesMixin"]

DRIVE_AXES = 0x1  # only axis 0 (the cart) has a drive on pendulum rigs


@dataclass
class LoopStatus:
    """A snapshot for the live display (units: s, m, rad, m/s^2, µs)."""

    k: int
    t_s: float
    y: tuple[float, ...]
    u: float
    late_us: float
    missed: int
    #: the run's phase (``waiting``, ``swing-up``, ``balance``: hil.control.start)
    phase: str = BALANCE
    drive_on: bool = True
    #: cycles whose feedback was missed (the command held), apart from missed deadlines
    missed_feedback: int = 0
    #: the last /events message, ``kind: message``
    last_event: str = ""
    #: the loop-health warning (hil.control.loop_health), empty while the loop keeps up
    health_warning: str = ""


class PhasesMixin:
    """The phases of :class:`~hil.control.loop.ControlLoop` (which supplies these)."""

    card: Card
    controller: Controller
    safety: SafetyMonitor
    period_s: float
    lockstep: bool
    _enable_sent: bool
    _t0: float
    clock: Callable[[], float]
    summary: Any  # hil.control.loop.RunSummary

    def _event(self, k: int, t_s: float, kind: str, message: str) -> None:
        raise NotImplementedError

    def _trip(self, k: int, t_s: float, kind: str, message: str) -> None:
        raise NotImplementedError

    def _init_phases(self, start: StartSequence | None) -> None:
        #: the start sequence; None for ``now`` (no phases, nothing to do per cycle)
        self.start_sequence = start if start is not None and start.mode != "now" else None
        self._operator_stop: str | None = None
        self._boot_counter = 0
        self._drive_on = False
        self._last_event = ""

    def _reset_phases(self) -> None:
        self._drive_on = False
        if self.start_sequence is not None:
            self.start_sequence.reset()

    def _begin_phases(self, boot_counter: int) -> None:
        """After the handshake: the first phase's event and checks; the drive enabled
        unless the run waits to catch the pendulum."""
        self._boot_counter = boot_counter
        seq = self.start_sequence
        if seq is not None:
            self.safety.set_checks(angle_limit=False)  # not balancing yet
            self._event(0, 0.0, "phase", seq.first_phase_message())
            if not seq.drive_at_start:
                self.safety.arm(boot_counter, drive_enabled=False)
                return
        self._enable_drive(0, 0.0)

    def _enable_drive(self, k: int, t_s: float) -> None:
        # From here on the drive may be enabled (the Ack may be what gets lost).
        self._enable_sent = True
        self.card.enable(DRIVE_AXES)
        self._drive_on = True
        self.safety.arm(self._boot_counter)
        self._event(k, t_s, "enabled", "drive enabled on axis 0")

    def _control(self, meas: Measurement, periods: float) -> ControlOutput:
        """The cycle's command: the balancing controller's; before the handover the start
        sequence's, and at the handover the drive on, the controller reset and its first
        command."""
        seq = self.start_sequence
        if seq is None or not seq.active:
            return self.controller.step(meas)
        y = meas.y  # a list of floats for a controller that takes_floats, else an array
        dec = seq.step(meas.k, meas.t_s, y if y.__class__ is list else y.tolist(), periods)
        if dec.changed:
            self._event(meas.k, meas.t_s, "phase", seq.handover_message())
            if not self._drive_on:
                self._enable_drive(meas.k, meas.t_s)
            self.controller.reset()
            self.safety.set_checks(angle_limit=True)
        if dec.u is not None:
            return ControlOutput(dec.u, dec.internals)
        return self.controller.step(meas)

    def _check_caught(self) -> None:
        """At the end of the duration: a catch still waiting is a failure, not a run.

        Raises:
            NotCaught: the pendulum never came into the capture window.
        """
        seq = self.start_sequence
        if seq is not None and seq.active:
            waited_s = self.summary.cycles * self.period_s
            if seq.phase == WAITING:
                what = "the pendulum was not raised into the capture window"
            else:
                what = "the swing-up did not bring the pendulum into the capture window"
            raise NotCaught(f"{what} in {waited_s:g} s")

    def _stop_for_the_operator(self, k: int) -> None:
        """The stop key was pressed: the run ends here, cleanly (no error), and the
        shutdown disables the drive at once (no braking ramp)."""
        t_s = k * self.period_s if self.lockstep else self.clock() - self._t0
        self._trip(k, t_s, "operator_stop", f"stopped by the operator ({self._operator_stop})")

    def _status(
        self, k: int, t_s: float, y: tuple[float, ...], u: float, late_us: float
    ) -> LoopStatus:
        """The live display's snapshot of cycle ``k``."""
        seq = self.start_sequence
        return LoopStatus(
            k=k,
            t_s=t_s,
            y=y,
            u=u,
            late_us=late_us,
            missed=self.summary.missed_deadlines,
            phase=BALANCE if seq is None else seq.phase,
            drive_on=self._drive_on,
            missed_feedback=self.summary.missed_feedback,
            last_event=self._last_event,
            health_warning=self.health.warning if hasattr(self, "health") else "",
        )

"""Loop health: a real-time loop that falls behind stops the run (``realtime_lost``).

A late loop drives on old data: its commands go out late and its samples are far apart.
The controllers are given each sample's interval by the card's clock
(``Measurement.periods``: the PIDNNC integrates and differentiates over it), but one that
declares its equations need a fixed period T (``fixed_period = True``) would compute the
wrong command. docs/safety.md, "Loop health", has the policy, its measured defaults and
the tests that hold it.

The policy (``[safety]`` of the rig file, :class:`LoopHealth`), on the host's period
grid, real-time runs only (a lockstep run is never late):

* A **late slot** is a period slot whose cycle woke more than ``late_limit_us`` after its
  deadline, or a slot no cycle ran at all (the loop overran and skipped it,
  :attr:`hil.control.summary.RunSummary.missed_deadlines`).
* ``late_share_max`` of the slots of the last ``late_window_s`` late trips the run: the
  loop is starved (a CPU hog, a process stopped again and again).
* ``late_cycles_in_a_row`` cycles in a row, each late or followed by skipped slots,
  trip the run: the loop never catches up. One long stall (a GC, a deschedule) is one
  late cycle: the card's watchdog bounds that, and the share counts its slots.
* At :data:`WARN_FRACTION` of either limit the live display warns, and a
  ``realtime_warning`` event is logged (at most once a window).

And across a skipped slot (:func:`check_interval`): a controller that declares a fixed T
(:func:`assumes_fixed_period`) is not given a sample more than
``interval_slack_periods`` beyond the host's cycles since the previous one: the run
trips instead of running its equations on the wrong T.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Final

from hil.errors import SafetyStop

__all__ = [
    "BUS_ERROR_EVENT_CYCLES",
    "REALTIME_LOST",
    "REALTIME_WARNING",
    "WARN_FRACTION",
    "HealthMixin",
    "LoopHealth",
    "assumes_fixed_period",
    "check_interval",
    "rejoin_grid",
    "wait_until",
]

#: The /events kind (and SafetyStop kind, exit 7) of a loop that fell behind.
REALTIME_LOST: Final = "realtime_lost"
#: The /events kind of a loop nearing a limit (the run goes on).
REALTIME_WARNING: Final = "realtime_warning"
#: Share of a limit at which the display warns.
WARN_FRACTION: Final = 0.5


class LoopHealth:
    """The loop-health policy: a pure object fed one cycle at a time.

    Args:
        period_s: the control period, s.
        late_limit_us: a cycle that woke later than this after its deadline is late, µs.
        late_cycles_in_a_row: this many late cycles in a row trip (>= 1).
        late_share_max: this share of late slots in the window trips, (0, 1].
        late_window_s: the window, s (at least one period).

    Raises:
        ValueError: a setting out of range (the rig file's schema checks them first).
    """

    def __init__(
        self,
        period_s: float,
        *,
        late_limit_us: float,
        late_cycles_in_a_row: int,
        late_share_max: float,
        late_window_s: float,
    ) -> None:
        values = (period_s, late_limit_us, late_share_max, late_window_s)
        if not all(math.isfinite(v) for v in values) or period_s <= 0:
            raise ValueError(f"loop health: settings must be finite, period > 0: {values}")
        if late_limit_us <= 0 or late_cycles_in_a_row < 1 or not 0 < late_share_max <= 1:
            raise ValueError(
                "loop health: late_limit_us > 0, late_cycles_in_a_row >= 1 and "
                f"late_share_max in (0, 1] needed, got {late_limit_us}, "
                f"{late_cycles_in_a_row}, {late_share_max}"
            )
        self.period_s = period_s
        self.late_limit_us = late_limit_us
        self.late_cycles_in_a_row = int(late_cycles_in_a_row)
        self.late_share_max = late_share_max
        self.window_slots = max(1, round(late_window_s / period_s))
        #: late slots in the window that trip (at least one)
        self.late_slots_max = max(1, math.ceil(late_share_max * self.window_slots - 1e-9))
        self._warn_in_a_row = max(1, math.ceil(WARN_FRACTION * self.late_cycles_in_a_row))
        self._warn_slots = max(1, math.ceil(WARN_FRACTION * self.late_slots_max))
        self.reset()

    @classmethod
    def for_rig(cls, rig: Any) -> LoopHealth:
        """The policy of a :class:`hil.rig.config.RigConfig` (its ``[safety]``)."""
        s = rig.safety
        return cls(
            rig.period_s,
            late_limit_us=s.late_limit_us,
            late_cycles_in_a_row=s.late_cycles_in_a_row,
            late_share_max=s.late_share_max,
            late_window_s=s.late_window_s,
        )

    def reset(self) -> None:
        """Forget every slot (the start of a run)."""
        self._ring = bytearray(self.window_slots)
        self._pos = 0
        #: late slots among the last ``window_slots``
        self.late_in_window = 0
        #: late cycles in a row up to the last one
        self.in_a_row = 0
        #: late slots and skipped slots since reset
        self.late_slots = 0
        self.slots = 0
        #: the controller's step overran its budget in the cycle being counted
        self._overrun = False
        self._warned_at_slot: int | None = None
        self._newly_warned = False

    def _push(self, late: int, n: int) -> None:
        ring = self._ring
        size = len(ring)
        pos = self._pos
        count = self.late_in_window
        for _ in range(min(n, size)):
            count += late - ring[pos]
            ring[pos] = late
            pos += 1
            if pos == size:
                pos = 0
        self._pos = pos
        self.late_in_window = count
        self.slots += n
        if late:
            self.late_slots += n

    def note_overrun(self) -> None:
        """The controller's step in the cycle now running took longer than its budget
        (``GuardedController.on_overrun``): :meth:`cycle` counts that cycle late, whatever
        its wake-up, so steps that keep overrunning trip like a loop that falls behind."""
        self._overrun = True

    def cycle(self, late_us: float, skipped: int = 0) -> None:
        """Count one cycle: it woke ``late_us`` after its deadline, and ``skipped`` slots
        after it ran no cycle (it overran them).

        Raises:
            SafetyStop: ``realtime_lost``, a limit was reached (the message says which).
        """
        late = late_us > self.late_limit_us or self._overrun
        self._overrun = False
        self._push(1 if late else 0, 1)
        if skipped > 0:
            self._push(1, skipped)
        if late or skipped > 0:
            self.in_a_row += 1
        else:
            self.in_a_row = 0
        if self.in_a_row >= self.late_cycles_in_a_row:
            raise SafetyStop(
                REALTIME_LOST,
                f"the loop fell behind: {self.in_a_row} cycles in a row late (woke more than "
                f"{self.late_limit_us:.0f} µs after the deadline, or overran it); "
                f"[safety] late_cycles_in_a_row = {self.late_cycles_in_a_row}",
            )
        if self.late_in_window >= self.late_slots_max:
            raise SafetyStop(
                REALTIME_LOST,
                f"the loop fell behind: {self.late_in_window} of the last "
                f"{self.window_slots} period slots late or skipped "
                f"({100.0 * self.late_in_window / self.window_slots:.0f} %); "
                f"[safety] late_share_max = {self.late_share_max:g} over "
                f"late_window_s = {self.window_slots * self.period_s:g} s",
            )
        if self.in_a_row >= self._warn_in_a_row or self.late_in_window >= self._warn_slots:
            at = self._warned_at_slot
            if at is None or self.slots - at >= self.window_slots:
                self._warned_at_slot = self.slots
                self._newly_warned = True

    @property
    def warning(self) -> str:
        """What the live display shows: empty while the loop is healthy, else how near
        it is to a trip."""
        if self.in_a_row < self._warn_in_a_row and self.late_in_window < self._warn_slots:
            return ""
        return (
            f"loop falling behind: {self.late_in_window}/{self.late_slots_max} late slots "
            f"in {self.window_slots * self.period_s:g} s, {self.in_a_row}/"
            f"{self.late_cycles_in_a_row} late in a row (trips at either)"
        )

    def take_warning(self) -> str:
        """The warning to log as a ``realtime_warning`` event, once a window (empty:
        nothing new)."""
        if not self._newly_warned:
            return ""
        self._newly_warned = False
        return self.warning


def assumes_fixed_period(controller: Any) -> bool:
    """Whether ``controller``'s equations need one period T between two samples: it
    declares ``fixed_period = True`` (a class attribute, docs/controllers.md; a plug-in
    wrapped by :class:`hil.control.controllers.plugin.GuardedController` is looked at
    through ``inner``).

    hil's own controllers do not: the LQR's state comes from the estimate, whose
    velocities divide by the card's interval, and the PIDNNC's I and D nodes integrate
    and differentiate over ``Measurement.periods``.
    """
    for obj in (controller, getattr(controller, "inner", None)):
        if obj is not None and getattr(obj, "fixed_period", False) is True:
            return True
    return False


def check_interval(periods: float, cycles: int, slack_periods: float, period_s: float) -> None:
    """Trip when the card's interval between two samples (``periods``) is more than
    ``slack_periods`` beyond the ``cycles`` the host ran since the previous one (a
    skipped slot, or a Sync sent that late), for a fixed-T controller.

    Raises:
        SafetyStop: ``realtime_lost``.
    """
    if periods - cycles > slack_periods:
        raise SafetyStop(
            REALTIME_LOST,
            f"the card's interval between two samples was {periods * period_s * 1e3:.1f} ms "
            f"({periods:.2f} periods) over {cycles} host cycle(s): the controller declares "
            f"a fixed T = {period_s * 1e3:g} ms (fixed_period), so the run stops rather "
            f"than run it on another ([safety] interval_slack_periods = {slack_periods:g})",
        )


#: At most one ``bus_errors`` event per this many cycles (1 s at 200 Hz).
BUS_ERROR_EVENT_CYCLES = 200


def wait_until(
    deadline_s: float, clock: Callable[[], float], sleep: Callable[[float], None], spin_s: float
) -> float:
    """Sleep until ``spin_s`` before ``deadline_s`` (on ``clock``, s), then spin to it: a
    sleep alone wakes up to a scheduler tick late. Returns the lateness, s (>= 0)."""
    remaining = deadline_s - clock() - spin_s
    if remaining > 0:
        sleep(remaining)
    while clock() < deadline_s:
        pass
    return clock() - deadline_s


def rejoin_grid(slot: int, elapsed_s: float, period_s: float) -> tuple[int, int]:
    """After the cycle of ``slot`` ends ``elapsed_s`` after the grid's start: the slots it
    overran (missed deadlines, never caught up) and the next slot to wait for."""
    end_slot = int(elapsed_s / period_s)
    skipped = max(0, end_slot - slot)
    return skipped, max(slot, end_slot) + 1


class HealthMixin:
    """The loop-health part of :class:`hil.control.loop.ControlLoop` (which supplies
    these): the period grid, the policy, the fixed-T check and the run's end on the
    card's clock (``--duration`` is card time), and the bus-error reports."""

    rig: Any
    controller: Any
    period_s: float
    lockstep: bool
    _t0: float
    clock: Any
    summary: Any
    card: Any
    _bus_errors_logged: int
    _next_bus_event_k: int
    spin_s: float
    sleep: Any

    def _event(self, k: int, t_s: float, kind: str, message: str) -> None:
        raise NotImplementedError

    def _check_bus_errors(self, k: int, t_s: float) -> None:
        """Count the transport's error frames; an event when there are new ones (rate-limited)."""
        n = self.card.stats.bus_errors
        self.summary.bus_errors = n
        if n > self._bus_errors_logged and k >= self._next_bus_event_k:
            self._next_bus_event_k = k + BUS_ERROR_EVENT_CYCLES
            self._event(
                k,
                t_s,
                "bus_errors",
                f"{n - self._bus_errors_logged} error frame(s) on the bus since the last "
                f"report ({n} in all): bus errors, or the card is bus-off",
            )
            self._bus_errors_logged = n

    def _init_health(self) -> None:
        self.health = LoopHealth.for_rig(self.rig)
        #: the balancing controller declares a fixed T (a real-time run only)
        self._fixed_t = not self.lockstep and assumes_fixed_period(self.controller)
        # A plug-in's step that overruns its budget is a late cycle to the policy (issue
        # #23); real time only: a lockstep run is never late, and stays deterministic.
        if not self.lockstep and hasattr(self.controller, "on_overrun"):
            self.controller.on_overrun = self._step_overran
        self._slack_periods = self.rig.safety.interval_slack_periods
        self._card_first_s: float | None = None
        self._card_last_s: float | None = None
        self._duration_s = 0.0

    def _step_overran(self, k: int, step_s: float) -> None:
        """``GuardedController.on_overrun``: the policy counts this cycle late."""
        self.health.note_overrun()

    def _reset_health(self, duration_s: float) -> None:
        self.health.reset()
        self._card_first_s = self._card_last_s = None
        self._duration_s = duration_s

    def _check_interval(self, periods: float, cycles: int) -> None:
        """A fixed-T controller: trip on a sample the card latched too long after the last."""
        check_interval(periods, cycles, self._slack_periods, self.period_s)

    def _card_time_done(self, card_time_s: float) -> bool:
        """Whether the run's ``--duration`` has passed on the card's clock, the cycle of
        the sample at ``card_time_s`` included (half a period's tolerance)."""
        if self._card_first_s is None:
            self._card_first_s = card_time_s
        self._card_last_s = card_time_s
        covered_s = card_time_s - self._card_first_s + self.period_s
        return covered_s >= self._duration_s - 0.5 * self.period_s

    @property
    def card_duration_s(self) -> float | None:
        """Card time the run's cycles covered, s (None: lockstep, or no sample yet)."""
        if self._card_first_s is None or self._card_last_s is None:
            return None
        return self._card_last_s - self._card_first_s + self.period_s

    def _wait(self, slot: int) -> float:
        """Sleep, then spin, until the absolute deadline of ``slot``; return lateness s."""
        return wait_until(self._t0 + slot * self.period_s, self.clock, self.sleep, self.spin_s)

    def _rejoin_grid(self, k: int, t_s: float, slot: int, late_s: float) -> int:
        """Re-join the period grid after cycle ``k`` (real time): a cycle that overran its
        slot skips the slots it overlapped (counted as missed deadlines, never caught up);
        the cycle and the slots it skipped go to the policy. Returns the next slot.

        Raises:
            SafetyStop: ``realtime_lost`` (:meth:`LoopHealth.cycle`).
        """
        skipped, next_slot = rejoin_grid(slot, self.clock() - self._t0, self.period_s)
        self.summary.missed_deadlines += skipped
        health = self.health
        health.cycle(late_s * 1e6, skipped)
        warning = health.take_warning()
        if warning:
            self._event(k, t_s, REALTIME_WARNING, warning)
        return next_slot

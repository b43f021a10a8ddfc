"""The end of a run: the disable, and the EStop escalation when the disable fails.

:class:`ShutdownMixin` is the part of :class:`hil.control.loop.ControlLoop` that leaves
the drive off (docs/fault-policy.md, "The end of a run"): one disable whose Ack is
awaited one period; a lost or refused one escalates at once to EStops a period apart
until the card's watchdog must have fired. Kept apart from the 200 Hz cycle so that
the safety-critical end of every run reads on one page.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from typing import TYPE_CHECKING, Protocol

from firmware_protocol.messages import AXIS_MASK_ALL, AckResult, MessageId
from hil.errors import DisableFailed, HilError

if TYPE_CHECKING:
    from drivers.base import Card
    from firmware_protocol.messages import Ack
    from hil.control.safety import SafetyMonitor
    from hil.rig.config import RigConfig

__all__ = [
    "ESTOP_ATTEMPTS_MIN",
    "ESTOP_REASON_DISABLE_FAILED",
    "ShutdownMixin",
    "disable_acked_in",
    "estop_attempts",
]

log = logging.getLogger(__name__)

#: EStops sent after a failed disable, at least (one period apart; more when the card's
#: watchdog is longer, so that the retries outlast it).
ESTOP_ATTEMPTS_MIN = 3
#: The ``reason`` byte of the EStop that follows a failed disable (PROTOCOL.md: for the log).
ESTOP_REASON_DISABLE_FAILED = 1


def estop_attempts(watchdog_s: float, wait_s: float) -> int:
    """The EStops that follow a failed disable, each waiting ``wait_s`` (s) for its Ack:
    enough that they outlast the card's command watchdog (``watchdog_s``, s) by two
    waits, and at least :data:`ESTOP_ATTEMPTS_MIN` (the loop's and the sessions' rule)."""
    return max(ESTOP_ATTEMPTS_MIN, math.ceil(watchdog_s / wait_s - 1e-9) + 2)


def disable_acked_in(acks: Iterable[Ack]) -> bool:
    """Whether ``acks`` (the card's late ones) hold an OK Ack of a disable of all four
    axes: the drive is then off by the disable itself. (An enable's late Ack is for axis
    0 alone; a refused disable is never taken for one.)"""
    return any(
        ack.function == MessageId.AXIS_ENABLE
        and ack.result is AckResult.OK
        and ack.detail == AXIS_MASK_ALL
        for ack in acks
    )


class _Summary(Protocol):
    drive_at_end: str


class ShutdownMixin:
    """The shutdown of :class:`~hil.control.loop.ControlLoop` (which supplies these)."""

    card: Card
    rig: RigConfig
    safety: SafetyMonitor
    summary: _Summary
    period_s: float
    lockstep: bool
    _enable_sent: bool
    _next_k: int

    def _event(self, k: int, t_s: float, kind: str, message: str) -> None:
        raise NotImplementedError

    def flush_frames(self, k: int | None = None) -> None:
        raise NotImplementedError

    def _card_k(self) -> int:
        """The cycle of the last Sync sent: what the card's clock reads in lockstep."""
        return max(self._next_k - 1, 0)

    def _now(self) -> tuple[int, float]:
        """The cycle and time (s) an event of the shutdown is stamped with: the card's
        cycle, which a retry's Sync moves on (in real time ``_event`` reads the clock)."""
        k = self._card_k()
        return k, k * self.period_s

    def _shutdown(self) -> DisableFailed | None:
        """Disable the drive if an enable was sent (or the card reported a drive enabled
        that the host never enabled: ``drive_unexpected``): one disable (Ack within a
        period); if it is lost or refused, EStops a period apart until the card's watchdog
        must have fired. Logs the frames of it all, each at the cycle in which the card
        saw it (a retry's frames go out before its Sync); returns the error to raise if
        the disable failed."""
        try:
            if not self._enable_sent and not self.safety.drive_unexpected:
                self.summary.drive_at_end = "not_enabled"
                return None
            try:
                self.card.disable(0xF, timeout_s=self.period_s)
            except HilError as err:
                first = err
            else:
                self.summary.drive_at_end = "disabled"
                self._end_event("disabled", "drive disabled")
                return None
            self._event(*self._now(), "disable_failed", f"{first}: sending EStop")
            self.card.take_late_acks()  # only Acks from now on can be the disable's
            return self._estop(first)
        finally:
            self.flush_frames()

    def _end_event(self, kind: str, message: str) -> None:
        """The event that says how the drive was left, last: after the FaultEvents that
        came meanwhile (an EStop's, a fault latched during the shutdown)."""
        k, t_s = self._now()
        for ev in self.card.take_fault_events():
            self._event(k, t_s, "card_fault_event", f"axis {ev.axis}: {ev.fault.name}")
        self._event(k, t_s, kind, message)

    def _estop(self, first: HilError) -> DisableFailed | None:
        """The escalation of a failed disable: EStop, retried a period apart."""
        period = self.period_s
        watchdog_s = self.rig.safety.watchdog_ms / 1000.0
        attempts = estop_attempts(watchdog_s, period)
        last: HilError = first
        for attempt in range(1, attempts + 1):
            try:
                self.card.estop(ESTOP_REASON_DISABLE_FAILED, timeout_s=period)
            except HilError as err:
                last = err
                if self._disable_acked_late():
                    return None
                self._let_a_period_pass()
                continue
            if self._disable_acked_late():
                return None
            self.summary.drive_at_end = "estop"
            again = f" (try {attempt})" if attempt > 1 else ""
            self._end_event("estop", f"EStop acknowledged{again}: drive off, ESTOP latched")
            return DisableFailed(
                f"the drive's disable was not acknowledged ({first}); the EStop that "
                f"followed was{again}: drive off, ESTOP latched",
                estop_acked=True,
            )
        self.summary.drive_at_end = "unconfirmed"
        watchdog = f"only the card's watchdog ({self.rig.safety.watchdog_ms} ms) stops it"
        self._end_event(
            "estop_failed",
            f"EStop not acknowledged after {attempts} tries one period apart ({last}): "
            f"the drive may still be enabled; {watchdog}",
        )
        return DisableFailed(
            f"drive not confirmed disabled: the disable and {attempts} EStops went "
            f"unacknowledged; {watchdog}. Check the rig",
            estop_acked=False,
        )

    def _disable_acked_late(self) -> bool:
        """Whether the disable's Ack came after all, late (a host or link stall longer
        than a period): then the drive is off by the disable itself, the run ends as a
        normal one, and the lateness is logged."""
        if not disable_acked_in(self.card.take_late_acks()):
            return False
        self.summary.drive_at_end = "disabled"
        self._end_event("disabled", "drive disabled (its Ack came late, after the EStop)")
        return True

    def _let_a_period_pass(self) -> None:
        """Between two shutdown retries. In real time the Ack wait was the period; in
        lockstep the card's clock only moves on Sync, so one Sync lets its period pass
        (and its watchdog run, as a real card's would while the host retries); the
        frames of the period that ends go to the log first, as its cycle's."""
        if not self.lockstep:
            return
        self.flush_frames()
        try:
            self.card.sync(self._next_k)
        except HilError as err:
            log.debug("shutdown Sync not sent: %s", err)
        self._next_k += 1

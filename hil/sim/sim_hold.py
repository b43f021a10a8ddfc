"""``hil sim``'s hold: the plant held at its initial state until the drive is first enabled.

A standalone sim starts long before a host connects, and an unattended inverted pendulum
falls in well under a second. :class:`HeldFirmware` wraps either card's firmware (any
:class:`sim_backend.firmware_api.Firmware`: the Python or the C card) like a hand holding
the pole: after every advance of the clock and every frame it puts the plant back to
where it started, so a Sync before the enable latches the held state. Once the card has
enabled its drive, the pendulum is let go and never held again. Everything else is the
wrapped card's.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from firmware_protocol.messages import CardState, FaultCode
    from sim_backend.card_types import CardEvent, FirmwareStats, Frame
    from sim_backend.faults import FaultInjector
    from sim_backend.firmware_api import Firmware
    from sim_backend.params import SimParams
    from sim_backend.physics import CartPendulum
    from sim_backend.truth import Truth

__all__ = ["HeldFirmware"]

log = logging.getLogger(__name__)


class HeldFirmware:
    """``firmware`` with its plant held until the drive is first enabled (see the module
    docstring); a :class:`sim_backend.firmware_api.Firmware` itself.

    Args:
        firmware: the card, just built (its plant at the state to hold).
        until_s: let go at this simulation time at the latest, s (``hil sim --operator
            raise-at=T``: the scripted hand takes the pole then); None: at the enable only.
    """

    def __init__(self, firmware: Firmware, *, until_s: float | None = None) -> None:
        self._fw = firmware
        self._until_s = until_s
        t = firmware.truth()
        self._held = (t.x_m, t.xdot_mps, t.theta_rad, t.thetadot_radps)
        self._holding = True

    @property
    def holding(self) -> bool:
        """True until the drive was first enabled."""
        return self._holding

    def _hold(self) -> None:
        if self._fw.drive_enabled:
            self._holding = False
            log.info("t=%.3f s: drive enabled, the pendulum is let go", self._fw.time_s)
            return
        if self._until_s is not None and self._fw.time_s >= self._until_s:
            self._holding = False
            log.info("t=%.3f s: the operator's hand takes over the pole", self._fw.time_s)
            return
        self._fw.physics.set_state(*self._held)

    # --- what the hold changes ------------------------------------------------------

    def advance_to(self, now_s: float) -> list[Frame]:
        """The card's ``advance_to``, then the plant put back while held."""
        out = self._fw.advance_to(now_s)
        if self._holding:
            self._hold()
        return out

    def handle(self, arb_id: int, data: bytes | bytearray, now_s: float = 0.0) -> list[Frame]:
        """The card's ``handle``; while held, the clock is advanced (and the plant put
        back) first, so a Sync latches the held state, and the plant is put back after."""
        if not self._holding:
            return self._fw.handle(arb_id, data, now_s)
        out = [] if self._fw.lockstep else self.advance_to(now_s)
        out += self._fw.handle(arb_id, data, now_s)
        if self._holding:
            self._hold()
        return out

    # --- the card's own -------------------------------------------------------------

    @property
    def node_id(self) -> int:
        return self._fw.node_id

    @property
    def lockstep(self) -> bool:
        return self._fw.lockstep

    @property
    def time_s(self) -> float:
        return self._fw.time_s

    @property
    def params(self) -> SimParams:
        return self._fw.params

    def note_event(self, kind: str, message: str) -> None:
        self._fw.note_event(kind, message)

    def reboot(self) -> None:
        self._fw.reboot()

    def inject_fault(self, axis: int, fault: FaultCode, message: str) -> list[Frame]:
        return self._fw.inject_fault(axis, fault, message)

    def truth_for(self, seq: int) -> Truth | None:
        return self._fw.truth_for(seq)

    def truth(self) -> Truth:
        return self._fw.truth()

    @property
    def fault_injector(self) -> FaultInjector | None:
        return self._fw.fault_injector

    @property
    def physics(self) -> CartPendulum:
        return self._fw.physics

    @property
    def events(self) -> list[CardEvent]:
        return self._fw.events

    @property
    def event_count(self) -> int:
        return self._fw.event_count

    @property
    def stats(self) -> FirmwareStats:
        return self._fw.stats

    @property
    def card_time_us(self) -> int:
        return self._fw.card_time_us

    @property
    def boot_counter(self) -> int:
        return self._fw.boot_counter

    @property
    def state(self) -> CardState:
        return self._fw.state

    @property
    def drive_enabled(self) -> bool:
        return self._fw.drive_enabled

    @property
    def faults(self) -> tuple[FaultCode, ...]:
        return self._fw.faults

    @property
    def fault_mask(self) -> int:
        return self._fw.fault_mask

    @property
    def watchdog_timeout_ms(self) -> int:
        return self._fw.watchdog_timeout_ms

    @property
    def last_host_heartbeat(self) -> int | None:
        return self._fw.last_host_heartbeat

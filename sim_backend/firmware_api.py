"""What the nodes and the sim process need of a simulated card's firmware: :class:`Firmware`.

Two implementations satisfy it structurally: :class:`sim_backend.firmware.CardFirmware`
(the card modelled in Python) and :class:`sim_backend.c_firmware.CFirmware` (the portable
C card of ``firmware_protocol/c`` on the same physics). The nodes
(:mod:`sim_backend.node` and its subclasses) take any :class:`Firmware`, and the fault
injector any :class:`sim_backend.card_types.FaultTarget` (also
:class:`sim_backend.faults.FaultTarget`), which :class:`Firmware` extends.
This module implements nothing.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from sim_backend.card_types import FaultTarget

if TYPE_CHECKING:  # the types of the members only: a card without faults needs no injector
    from firmware_protocol.messages import CardState, FaultCode
    from sim_backend.card_types import CardEvent, FirmwareStats, Frame
    from sim_backend.faults import FaultInjector
    from sim_backend.params import SimParams
    from sim_backend.physics import CartPendulum
    from sim_backend.truth import Truth

__all__ = ["Firmware", "has_firmware_members"]


@runtime_checkable
class Firmware(FaultTarget, Protocol):
    """A simulated card: frames in, frames out, on a simulated plant.

    ``isinstance(x, Firmware)`` checks only that the members exist (the nodes use it to
    refuse swapped arguments); mypy checks their types.
    """

    @property
    def params(self) -> SimParams:
        """The true rig and card parameters."""
        ...

    def handle(self, arb_id: int, data: bytes | bytearray, now_s: float = 0.0) -> list[Frame]:
        """Process one received frame and return the frames the card transmits; never
        raises for any frame content.

        Args:
            arb_id: 11-bit CAN id.
            data: payload.
            now_s: real time only: seconds since the time origin, the plant is advanced
                to it first. Ignored in lockstep.

        Raises:
            ValueError: real time and ``now_s`` not finite.
        """
        ...

    def advance_to(self, now_s: float) -> list[Frame]:
        """Real time: advance the plant to ``now_s`` (s, whole sub-steps) and return the
        frames sent meanwhile; ``[]`` in lockstep.

        Raises:
            ValueError: ``now_s`` not finite.
        """
        ...

    def truth_for(self, seq: int) -> Truth | None:
        """Ground truth latched at the Sync ``seq`` (mod 65536), or None if not kept."""
        ...

    def truth(self) -> Truth:
        """Ground truth now."""
        ...

    @property
    def fault_injector(self) -> FaultInjector | None:
        """The injector of the lab faults the card was built with (None without)."""
        ...

    @property
    def physics(self) -> CartPendulum:
        """The simulated plant (for harnesses; mutating it bypasses the card)."""
        ...

    @property
    def events(self) -> list[CardEvent]:
        """A copy of the event log, oldest first."""
        ...

    @property
    def event_count(self) -> int:
        """How many events the card has noted since it was built (a log that keeps
        only the last ones still counts every one)."""
        ...

    @property
    def stats(self) -> FirmwareStats:
        """A snapshot of the frame counters."""
        ...

    @property
    def card_time_us(self) -> int:
        """The card clock, µs since the last boot, wrapped to u32."""
        ...

    @property
    def boot_counter(self) -> int:
        """Boot counter of the current boot, 0..255."""
        ...

    @property
    def state(self) -> CardState:
        """The card state."""
        ...

    @property
    def drive_enabled(self) -> bool:
        """True while the cart drive (axis 0) is enabled."""
        ...

    @property
    def faults(self) -> tuple[FaultCode, ...]:
        """The latched fault of each axis."""
        ...

    @property
    def fault_mask(self) -> int:
        """Bit i set if axis i has a latched fault."""
        ...

    @property
    def watchdog_timeout_ms(self) -> int:
        """Current command watchdog timeout, ms."""
        ...

    @property
    def last_host_heartbeat(self) -> int | None:
        """Counter of the last HostHeartbeat since boot, or None."""
        ...


@functools.cache
def _member_names() -> tuple[str, ...]:
    """The public members of :class:`Firmware` and its :class:`FaultTarget`."""
    return tuple(
        sorted({n for c in (Firmware, FaultTarget) for n in vars(c) if not n.startswith("_")})
    )


def has_firmware_members(obj: object) -> bool:
    """``isinstance(obj, Firmware)``'s answer without reading a property: each member is
    on ``obj``'s class (a method, a property) or on ``obj`` itself (an attribute set by its
    constructor). The protocol's own check reads every property to see it exists (a
    card's ``physics`` copies its plant, ``stats`` flushes it: ~0.2 ms a node)."""
    cls = type(obj)
    return all(hasattr(cls, name) or hasattr(obj, name) for name in _member_names())

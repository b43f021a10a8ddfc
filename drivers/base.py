"""The abstract :class:`Card` the control loop programs against.

Layering (so that a serial backend, issue #4, can reuse everything but the I/O):

* :class:`Card` (here) is the abstract interface, shaped like python-can's ``BusABC``.
* :class:`drivers.framed.FramedCard` implements it on *decoded messages* of
  :mod:`firmware_protocol`: handshake, Ack handling, feedback assembly, count
  and clock unwrapping, SI conversion, statistics and the frame tap.
* :class:`drivers.can_card.CanCard` and :class:`drivers.serial_card.SerialCard`
  implement FramedCard's transport primitives.

The data types (:class:`drivers.types.Feedback`, ...) live in :mod:`drivers.types`.
"""

from __future__ import annotations

import abc
import logging
from types import TracebackType
from typing import Self

from drivers.errors import CardError
from drivers.types import CardInfo, CardStats, Feedback
from firmware_protocol.messages import (
    AXIS_MASK_ALL,
    Ack,
    CardHeartbeat,
    CommandMode,
    FaultEvent,
)

__all__ = ["Card"]

log = logging.getLogger(__name__)


class Card(abc.ABC):
    """Abstract motion card, shaped like python-can's ``BusABC``.

    A context manager; :meth:`close` is idempotent, first disables every drive
    on a best-effort basis, logs problems and never raises. There is no
    ``__del__``: close the card explicitly or use ``with``.

    Subclasses must call ``super().__init__()``.
    """

    def __init__(self) -> None:
        self._closed = False

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has been called."""
        return self._closed

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Disable all drives (best effort), then release the transport.

        A card whose drives may be enabled (an enable was sent and no disable of them
        acknowledged since) is disabled with an Ack wait, and a failure is a warning;
        any other card gets one disable frame, not waited for, and nothing is logged
        at warning level. Idempotent; never raises (problems are logged).
        """
        if self._closed:
            return
        try:
            self._disable_on_close()
        except Exception as err:  # close() must not raise, whatever the transport does
            log.warning("could not disable the drive while closing the card: %s", err)
        finally:
            # even on KeyboardInterrupt the transport is released (and that propagates)
            self._closed = True
            try:
                self._close_transport()
            except Exception as err:
                log.warning("error while releasing the card transport: %s", err)

    @abc.abstractmethod
    def _disable_on_close(self) -> None:
        """Disable every axis; may raise (close() logs it as a warning)."""

    @abc.abstractmethod
    def _close_transport(self) -> None:
        """Release the bus/port; may raise (close() logs it)."""

    @abc.abstractmethod
    def handshake(self, timeout_s: float = 0.5) -> CardInfo:
        """Exchange Hello/HelloReply and check compatibility.

        Raises:
            ProtocolMismatch: different protocol major version, or fewer axes
                than configured.
            CardTimeout: no HelloReply within ``timeout_s``.
        """

    @abc.abstractmethod
    def set_watchdog(self, timeout_s: float) -> None:
        """Set the card's command watchdog timeout (s, 0.01..60).

        Raises:
            ValueError: timeout outside 0.01..60 s.
            CardTimeout: no Ack. CardError: refused.
        """

    @abc.abstractmethod
    def enable(self, axis_mask: int = 0x1) -> None:
        """Enable the drives of the axes in ``axis_mask`` (bit i = axis i).

        Raises:
            ValueError: mask outside 1..0xF.
            CardTimeout: no Ack. CardFault: a selected axis has a latched
                fault (nothing enabled). CardError: otherwise refused.
        """

    @abc.abstractmethod
    def disable(self, axis_mask: int = AXIS_MASK_ALL, *, timeout_s: float | None = None) -> None:
        """Disable the drives of the axes in ``axis_mask``, waiting up to ``timeout_s``
        (None: the card's Ack timeout) for the Ack.

        Raises:
            ValueError: mask outside 1..0xF.
            CardTimeout: no Ack. CardError: refused.
        """

    @abc.abstractmethod
    def estop(self, reason: int = 0, *, timeout_s: float | None = None) -> None:
        """Emergency stop: disable all axes and latch ESTOP (``reason`` u8 for the log),
        waiting up to ``timeout_s`` (None: the card's Ack timeout) for the Ack.

        Raises:
            CardTimeout: the card did not acknowledge. CardError: refused.
        """

    @abc.abstractmethod
    def clear_fault(self, axis_mask: int = AXIS_MASK_ALL) -> None:
        """Clear latched faults of the axes in ``axis_mask`` (does not enable).

        Raises:
            ValueError: mask outside 1..0xF.
            CardTimeout: no Ack. CardError: a cause is still present (REJECTED).
        """

    def set_homing(self, axis_mask: int, on: bool) -> None:
        """Turn the card's homing mode (PROTOCOL.md §6.9, protocol 1.1) on or off for the
        axes in ``axis_mask``: while on, the card lets an axis drive off the limit switch
        of its latched limit fault, only away from it and at a bounded speed, and clears
        that fault once the switch opens.

        Raises:
            ValueError: mask outside 1..0xF.
            CardTimeout: no Ack. CardError: refused (a 1.0 card, axes without a drive),
                or a card class without the mode (this default).
        """
        raise CardError(f"{type(self).__name__} has no homing mode")

    @abc.abstractmethod
    def sync(self, k: int) -> None:
        """Start control cycle ``k``: the card latches its encoders."""

    @abc.abstractmethod
    def read_feedback(self, k: int, timeout_s: float) -> Feedback:
        """Wait up to ``timeout_s`` for the complete feedback set of cycle ``k``.

        Raises:
            CardTimeout: the set was not complete in time.
        """

    @abc.abstractmethod
    def command(
        self,
        k: int,
        setpoint: float,
        axis: int = 0,
        mode: CommandMode = CommandMode.ACCELERATION,
    ) -> None:
        """Send the setpoint answering cycle ``k``: m/s^2 (ACCELERATION) or m/s (VELOCITY).

        Raises:
            ValueError: setpoint not finite or beyond the wire range (±2147).
            ProtocolError: axis outside 0..3.
        """

    @abc.abstractmethod
    def heartbeat(self) -> None:
        """Send a HostHeartbeat (the counter increments and wraps at 256)."""

    @property
    @abc.abstractmethod
    def stats(self) -> CardStats:
        """Snapshot of the frame counters."""

    @property
    @abc.abstractmethod
    def info(self) -> CardInfo | None:
        """Result of the last successful handshake, None before."""

    @property
    @abc.abstractmethod
    def fault_events(self) -> list[FaultEvent]:
        """FaultEvents received and not yet taken (a copy)."""

    @abc.abstractmethod
    def take_fault_events(self) -> list[FaultEvent]:
        """Return and forget the FaultEvents received so far."""

    def take_late_acks(self) -> list[Ack]:
        """Return and forget the Acks that came after their request had timed out
        (none for a card that does not track them)."""
        return []

    @property
    @abc.abstractmethod
    def last_card_heartbeat(self) -> CardHeartbeat | None:
        """The most recent CardHeartbeat, None if none was received."""

    @property
    def peer_time_s(self) -> float:
        """Time spent inside this card's calls running a co-simulated card in this
        thread, s, cumulative (0 for real hardware): what the host's own compute time
        should leave out."""
        return 0.0

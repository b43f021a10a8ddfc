"""The card's session state and the request/response machinery: :class:`FramedSession`.

:class:`FramedSession` holds what :class:`drivers.framed.FramedCard` knows of a card
(configuration, handshake result, boot counter, frame counters, fault events), decodes and
dispatches the frames nobody waits for, and implements the requests that wait for an answer:
handshake, set_watchdog, enable, disable, estop, clear_fault (``_await``, ``_request``), and
the disable on close. The cyclic path (sync, command, read_feedback) is
:class:`drivers.framed.FramedCard`'s, built on this class.

Timestamps (the tap's ``t_s``) come from the card's ``clock`` (default
:func:`time.monotonic`, seconds); deadlines always use :func:`time.monotonic`.
"""

from __future__ import annotations

import abc
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Final

from drivers.base import Card
from drivers.errors import (
    CardError,
    CardFault,
    CardTimeout,
    HilError,
    ProtocolError,
    ProtocolMismatch,
)
from drivers.types import (
    AxisConfig,
    AxisStatus,
    CardInfo,
    CardStats,
    FrameSetTap,
    FrameTap,
    si_function,
)
from drivers.wire import (
    ACK_HINTS,
    Unwrapper,
    check_mask,
)
from firmware_protocol import decode, encode
from firmware_protocol.messages import (
    AXIS_COUNT,
    AXIS_MASK_ALL,
    PROTOCOL_VERSION,
    WATCHDOG_TIMEOUT_MAX_MS,
    WATCHDOG_TIMEOUT_MIN_MS,
    Ack,
    AckResult,
    AxisEnable,
    AxisFeedback,
    CardHeartbeat,
    ClearFault,
    Direction,
    EStop,
    FaultEvent,
    FeedbackTime,
    Hello,
    HelloReply,
    Homing,
    HostHeartbeat,
    Message,
    MessageId,
    SetWatchdog,
)

__all__ = ["FramedSession"]

log = logging.getLogger(__name__)

# A flood of corrupted frames must not flood the log as well.
_MALFORMED_WARN_LIMIT: Final = 20
_FAULT_EVENTS_MAX: Final = 1024
# Frames still taken after a deadline has passed (bounds a babbling bus).
LATE_FRAMES_MAX: Final = 64
# Frames read_feedback takes from a transport's queue (_recv_ready) before it looks at
# the clock again: more than a set of five and a heartbeat, far fewer than a babble.
READY_FRAMES_MAX: Final = 16


class FramedSession(Card):
    """A card's session state, frame decoding and requests, on an abstract frame transport.

    Subclasses implement :meth:`_send_frame`, :meth:`_recv_frame` and
    :meth:`_close_transport`.

    Args:
        axes: SI conversion of card axes 0, 1, ... in order (1..4 of them).
        node_id: the card's node id, 1..15.
        tap: sees every frame sent and received.
        ack_timeout_s: how long requests wait for their Ack, s.
        clock: host clock for timestamps, s.

    Raises:
        ValueError: no axes or more than four, or node_id outside 1..15.
    """

    def __init__(
        self,
        axes: Sequence[AxisConfig],
        *,
        node_id: int = 1,
        tap: FrameTap | None = None,
        ack_timeout_s: float = 0.1,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__()
        if not 1 <= len(axes) <= AXIS_COUNT:
            raise ValueError(f"need 1..{AXIS_COUNT} AxisConfig, got {len(axes)}")
        if not isinstance(node_id, int) or not 1 <= node_id <= 15:
            raise ValueError(f"node_id must be in 1..15, not {node_id!r}")
        self._axes: tuple[AxisConfig, ...] = tuple(axes)
        # (zero_count, counts_per_unit, is an angle) per axis, for FramedCard._to_si;
        # () if an axis is not a plain AxisConfig (its own to_si is called then).
        self._si_axes: tuple[tuple[int, float, bool], ...] = (
            tuple((ax.zero_count, ax.counts_per_unit, ax.unit == "rad") for ax in self._axes)
            if all(type(ax) is AxisConfig for ax in self._axes)
            else ()
        )
        self._si_xy = si_function(self._si_axes)
        self._node_id = node_id
        self._tap = tap
        #: the tap's own way to see a set of frames in one call, if it has one
        #: (drivers.types.FrameSetTap): a cycle's feedback set is tapped with it
        self._tap_set: FrameSetTap | None = getattr(tap, "frames", None)
        self._ack_timeout_s = ack_timeout_s
        self._clock = clock
        self._info: CardInfo | None = None
        self._refused = False  # major version mismatch: send nothing but EStop
        # Axes an enable was sent for and no disable of them acknowledged since.
        self._maybe_enabled_mask = 0
        self._hb_counter = 0
        self._last_hb: CardHeartbeat | None = None
        self._fault_events: deque[FaultEvent] = deque(maxlen=_FAULT_EVENTS_MAX)
        self._late_acks: deque[Ack] = deque(maxlen=_FAULT_EVENTS_MAX)
        self._seen_boot: int | None = None
        # counters (plain ints on the hot path; see stats)
        self._n_rx = 0
        self._n_tx = 0
        self._n_malformed = 0
        self._n_stale = 0
        self._n_foreign = 0
        self._n_timeouts = 0
        self._n_bus_errors = 0  # counted by transports that see error frames (CAN)
        # feedback assembly buffers, reused every cycle
        self._fb_raw: list[int] = [0] * AXIS_COUNT
        self._fb_keys: list[int] = [0] * AXIS_COUNT  # each axis's status | fault << 8
        self._status_cache: dict[int, AxisStatus] = {}  # by status | fault << 8
        self._status_sets: dict[int, tuple[AxisStatus, ...]] = {}  # by the four keys
        self._axis_by_id: dict[int, int] = {
            (MessageId.AXIS_FEEDBACK_0 + axis) << 4 | node_id: axis for axis in range(AXIS_COUNT)
        }
        self._feedback_time_id = MessageId.FEEDBACK_TIME << 4 | node_id
        # a set's frames in the order a card sends them (PROTOCOL.md §3.4, §3.5)
        self._set_ids = (*self._axis_by_id, self._feedback_time_id)
        self._sync_id = MessageId.SYNC << 4 | node_id
        self._command_id = MessageId.COMMAND << 4 | node_id
        self._reset_unwrap()

    # -- transport primitives ------------------------------------------------

    @abc.abstractmethod
    def _send_frame(self, arb_id: int, data: bytes) -> float | None:
        """Put one frame on the wire; return the host clock (``self._clock``) at which it
        was sent if the transport read it anyway (the tap's ``t_s``), else None (the tap
        reads the clock itself).

        Raises:
            CardError: the transport failed.
        """

    @abc.abstractmethod
    def _recv_frame(self, timeout_s: float) -> tuple[int, bytes | bytearray, float] | None:
        """Wait up to ``timeout_s`` (>= 0) for one frame: ``(arb_id, data, t_s)``
        with ``t_s`` from ``self._clock``; None on timeout.

        Raises:
            CardError: the transport failed.
        """

    #: A transport whose frames are often queued before they are asked for (an
    #: in-process link) sets this to a method that takes one such frame without waiting
    #: (``(arb_id, data, t_s)``, None if none is queued), so that read_feedback does not
    #: read the clock for the frames of a set already there; None: every frame goes
    #: through :meth:`_recv_frame`.
    _recv_ready: Callable[[], tuple[int, bytes | bytearray, float] | None] | None = None
    #: A transport whose received frames wait in a deque of ``(arb_id, data)`` in this
    #: thread (an in-process link with a peer polled here) gives it here, and in
    #: ``_rx_queue_s`` the host clock by which every queued frame was there: read_feedback
    #: then takes a complete set at the head of it in one step (FramedCard._queued_set).
    _rx_queue: deque[tuple[int, bytes]] | None = None
    _rx_queue_s: float = 0.0

    # -- public properties -------------------------------------------------------

    @property
    def axes(self) -> tuple[AxisConfig, ...]:
        """The configured axes, in card-axis order."""
        return self._axes

    @property
    def node_id(self) -> int:
        """The card's node id."""
        return self._node_id

    @property
    def info(self) -> CardInfo | None:
        """Result of the last successful handshake, None before."""
        return self._info

    @property
    def stats(self) -> CardStats:
        """Snapshot of the frame counters."""
        return CardStats(
            frames_rx=self._n_rx,
            frames_tx=self._n_tx,
            malformed=self._n_malformed,
            stale=self._n_stale,
            foreign=self._n_foreign,
            timeouts=self._n_timeouts,
            bus_errors=self._n_bus_errors,
        )

    @property
    def fault_events(self) -> list[FaultEvent]:
        """FaultEvents received and not yet taken (a copy)."""
        return list(self._fault_events)

    def take_fault_events(self) -> list[FaultEvent]:
        """Return and forget the FaultEvents received so far."""
        if not self._fault_events:
            return []
        events = list(self._fault_events)
        self._fault_events.clear()
        return events

    def take_late_acks(self) -> list[Ack]:
        """Return and forget the Acks that came after their request had timed out."""
        acks = list(self._late_acks)
        self._late_acks.clear()
        return acks

    @property
    def last_card_heartbeat(self) -> CardHeartbeat | None:
        """The most recent CardHeartbeat, None if none was received."""
        return self._last_hb

    @property
    def may_be_enabled(self) -> bool:
        """True if an enable was sent and no disable of those axes (or EStop) was
        acknowledged since: what :meth:`close` has to make sure of."""
        return bool(self._maybe_enabled_mask)

    @property
    def rebooted(self) -> bool:
        """True if a boot counter other than the handshake's was seen since:
        the card lost its state (PROTOCOL.md §6.7) and needs a new handshake."""
        info = self._info
        return info is not None and self._seen_boot not in (None, info.boot_counter)

    # -- requests --------------------------------------------------------------

    def handshake(self, timeout_s: float = 0.5) -> CardInfo:
        """Exchange Hello/HelloReply and check compatibility; resets the
        count/clock unwrapping (a new session).

        Raises:
            ProtocolMismatch: different protocol major version (afterwards the
                card is refused: nothing but EStop is sent, not even the
                disable on close), or fewer axes than configured.
            CardTimeout: no HelloReply within ``timeout_s``.
        """
        self._transmit_msg(Hello(PROTOCOL_VERSION[0], PROTOCOL_VERSION[1]), force=True)
        msg = self._await(lambda m: isinstance(m, HelloReply), timeout_s, "HelloReply")
        assert isinstance(msg, HelloReply)
        host = f"{PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]}"
        card = f"{msg.proto_major}.{msg.proto_minor}"
        if msg.proto_major != PROTOCOL_VERSION[0]:
            self._refused = True
            raise ProtocolMismatch(
                f"card node {self._node_id} speaks protocol {card}, host speaks {host}: "
                "incompatible major version"
            )
        if msg.axis_count < len(self._axes):
            raise ProtocolMismatch(
                f"card node {self._node_id} has {msg.axis_count} axes, "
                f"the rig needs {len(self._axes)}"
            )
        self._refused = False
        info = CardInfo(
            proto_major=msg.proto_major,
            proto_minor=msg.proto_minor,
            fw_version=(msg.fw_major, msg.fw_minor, msg.fw_patch),
            axis_count=msg.axis_count,
            boot_counter=msg.boot_counter,
        )
        self._info = info
        self._seen_boot = msg.boot_counter
        self._reset_unwrap()
        log.info(
            "card node %d: protocol %s (host %s), firmware %d.%d.%d, %d axes, boot %d",
            self._node_id,
            card,
            host,
            *info.fw_version,
            info.axis_count,
            info.boot_counter,
        )
        return info

    def set_watchdog(self, timeout_s: float) -> None:
        """Set the card's command watchdog timeout (s, 0.01..60), waiting for the Ack.

        Raises:
            ValueError: timeout outside 0.01..60 s.
            CardTimeout: no Ack. CardError: refused.
        """
        timeout_ms = round(timeout_s * 1000.0) if math.isfinite(timeout_s) else -1
        if not WATCHDOG_TIMEOUT_MIN_MS <= timeout_ms <= WATCHDOG_TIMEOUT_MAX_MS:
            raise ValueError(
                f"watchdog timeout {timeout_s!r} s outside "
                f"{WATCHDOG_TIMEOUT_MIN_MS / 1000}..{WATCHDOG_TIMEOUT_MAX_MS / 1000} s"
            )
        self._request(SetWatchdog(timeout_ms), f"SetWatchdog({timeout_ms} ms)", detail=0)

    def enable(self, axis_mask: int = 0x1) -> None:
        """Enable the drives of the axes in ``axis_mask``, waiting for the Ack.

        Raises:
            ValueError: mask outside 1..0xF.
            CardTimeout: no Ack. CardFault: a selected axis has a latched
                fault (nothing enabled). CardError: otherwise refused.
        """
        mask = check_mask(axis_mask)
        # Before sending: a lost Ack leaves the drive possibly enabled.
        self._maybe_enabled_mask |= mask
        self._request(AxisEnable(mask, 1), f"enable(axis_mask=0x{mask:X})", detail=mask)

    def disable(self, axis_mask: int = AXIS_MASK_ALL, *, timeout_s: float | None = None) -> None:
        """Disable the drives of the axes in ``axis_mask``, waiting up to ``timeout_s``
        (None: ``ack_timeout_s``) for the Ack.

        Raises:
            ValueError: mask outside 1..0xF.
            CardTimeout: no Ack. CardError: refused.
        """
        mask = check_mask(axis_mask)
        self._request(
            AxisEnable(mask, 0), f"disable(axis_mask=0x{mask:X})", detail=mask, timeout_s=timeout_s
        )
        self._maybe_enabled_mask &= ~mask

    def estop(self, reason: int = 0, *, timeout_s: float | None = None) -> None:
        """Emergency stop, waiting up to ``timeout_s`` (None: ``ack_timeout_s``) for the
        card's Ack (the FaultEvents that precede it land in :attr:`fault_events`).
        Allowed even on a refused card.

        Raises:
            ProtocolError: reason outside 0..255.
            CardTimeout: the card did not acknowledge. CardError: refused.
        """
        self._request(
            EStop(reason),
            f"estop(reason={reason})",
            detail=AXIS_MASK_ALL,
            force=True,
            timeout_s=timeout_s,
        )
        self._maybe_enabled_mask = 0

    def clear_fault(self, axis_mask: int = AXIS_MASK_ALL) -> None:
        """Clear latched faults of the axes in ``axis_mask``, waiting for the Ack.

        Raises:
            ValueError: mask outside 1..0xF.
            CardTimeout: no Ack. CardError: a cause is still present (REJECTED;
                the message names the axes still faulted).
        """
        mask = check_mask(axis_mask)
        self._request(ClearFault(mask), f"clear_fault(axis_mask=0x{mask:X})", detail=mask)

    def set_homing(self, axis_mask: int, on: bool) -> None:
        """Homing mode on or off for the axes in ``axis_mask``, waiting for the Ack
        (PROTOCOL.md §6.9; :meth:`drivers.base.Card.set_homing`).

        Raises:
            ValueError: mask outside 1..0xF.
            CardTimeout: no Ack. CardError: refused (a 1.0 card, axes without a drive).
        """
        mask = check_mask(axis_mask)
        what = f"homing(axis_mask=0x{mask:X}, {'on' if on else 'off'})"
        self._request(Homing(mask, int(bool(on))), what, detail=mask)

    def heartbeat(self) -> None:
        """Send a HostHeartbeat (the counter increments and wraps at 256)."""
        self._transmit_msg(HostHeartbeat(self._hb_counter))
        self._hb_counter = (self._hb_counter + 1) & 0xFF

    def drain(self) -> int:
        """Process every frame already received (heartbeats, fault events)
        without waiting; returns how many frames were taken."""
        n = 0
        while (frame := self._recv_frame(0.0)) is not None:
            n += 1
            msg = self._accept(*frame)
            if msg is not None:
                self._dispatch(msg)
        return n

    # -- internals ------------------------------------------------------------------

    def _reset_unwrap(self) -> None:
        self._unwrap = Unwrapper()

    def _note_boot(self, boot_counter: int) -> None:
        if self._info is not None and boot_counter != self._info.boot_counter:
            log.warning(
                "card node %d rebooted (boot counter %d, handshake saw %d): "
                "it lost its state and needs a new handshake",
                self._node_id,
                boot_counter,
                self._info.boot_counter,
            )
        self._seen_boot = boot_counter

    def _transmit_msg(self, msg: Message, *, force: bool = False) -> None:
        """Encode and send (``force``: allowed on a refused card)."""
        if self._closed:
            raise CardError(f"card node {self._node_id} is closed")
        if self._refused and not force:
            raise ProtocolMismatch(
                f"card node {self._node_id} was refused at handshake (protocol mismatch); "
                "only EStop may be sent"
            )
        arb_id, data = encode(msg, self._node_id)
        t_s = self._send_frame(arb_id, data)
        self._n_tx += 1
        if self._tap is not None:
            self._tap("tx", self._clock() if t_s is None else t_s, arb_id, data)

    def _accept(self, arb_id: int, data: bytes | bytearray, t_s: float) -> Message | None:
        """Count and tap a received frame; decode it if it is ours and well formed."""
        self._n_rx += 1
        if self._tap is not None:
            self._tap("rx", t_s, arb_id, bytes(data))
        return self._decode_own(arb_id, data)

    def _decode_own(self, arb_id: int, data: bytes | bytearray) -> Message | None:
        """Decode a received frame if it is a card frame of our node and well formed."""
        if arb_id & 0xF != self._node_id:
            self._n_foreign += 1
            return None
        try:
            msg = decode(arb_id, data)[1]
        except ProtocolError as err:
            self._n_malformed += 1
            n = self._n_malformed
            level = logging.WARNING if n <= _MALFORMED_WARN_LIMIT else logging.DEBUG
            log.log(
                level,
                "dropped malformed frame 0x%03X [%s] from node %d: %s%s",
                arb_id,
                bytes(data).hex(" "),
                self._node_id,
                err,
                " (further ones logged at debug)" if n == _MALFORMED_WARN_LIMIT else "",
            )
            return None
        if msg.DIRECTION is Direction.H2C:
            # another host talking to our card (or an echo): not for us
            self._n_foreign += 1
            return None
        return msg

    def _dispatch(self, msg: Message) -> None:
        """Handle a decoded card frame that nobody is waiting for."""
        if isinstance(msg, CardHeartbeat):
            self._last_hb = msg
            if msg.boot_counter != self._seen_boot:
                self._note_boot(msg.boot_counter)
        elif isinstance(msg, FaultEvent):
            log.warning(
                "card node %d: fault %s latched on axis %d", self._node_id, msg.fault.name, msg.axis
            )
            self._fault_events.append(msg)
        elif isinstance(msg, AxisFeedback | FeedbackTime):
            self._n_stale += 1
        elif isinstance(msg, Ack):
            # An Ack nobody waits for is a late one: its request had timed out. Kept, so
            # a disable whose Ack was merely slow is still known to have taken effect.
            log.debug("card node %d: late %r", self._node_id, msg)
            self._late_acks.append(msg)
        else:
            log.debug("card node %d: ignored unsolicited %r", self._node_id, msg)

    def _await(self, match: Callable[[Message], bool], timeout_s: float, what: str) -> Message:
        """Wait for the first message satisfying ``match``, dispatching the rest.

        Raises:
            CardTimeout: none within ``timeout_s``.
        """
        monotonic = time.monotonic
        deadline = monotonic() + timeout_s
        late = 0
        while True:
            remaining = deadline - monotonic()
            if remaining <= 0.0:
                late += 1  # drain what is queued before giving up (see read_feedback)
                if late > LATE_FRAMES_MAX:
                    break
                remaining = 0.0
            frame = self._recv_frame(remaining)
            if frame is None:
                if late:
                    break
                continue
            msg = self._accept(*frame)
            if msg is not None:
                if match(msg):
                    return msg
                self._dispatch(msg)
        self._n_timeouts += 1
        raise CardTimeout(
            f"no {what} from card node {self._node_id} within {timeout_s * 1e3:.0f} ms"
        )

    def _request(
        self,
        msg: Message,
        what: str,
        *,
        detail: int,
        force: bool = False,
        timeout_s: float | None = None,
    ) -> Ack:
        """Send a request and wait up to ``timeout_s`` (None: ``ack_timeout_s``) for its Ack,
        whose ``detail`` must be ``detail`` when it is OK (PROTOCOL.md §6.3-6.6: the mask
        applied; 0 for SetWatchdog).

        Raises:
            CardTimeout: no Ack. CardFault: FAULT_ACTIVE. CardError: other refusals.
            ProtocolError: an OK Ack for another mask than the one asked for (an enable
                Acked for no axis has not been done as asked).
        """
        function = msg.MESSAGE_ID
        self._transmit_msg(msg, force=force)
        ack = self._await(
            lambda m: isinstance(m, Ack) and m.function == function,
            self._ack_timeout_s if timeout_s is None else timeout_s,
            f"Ack for {what}",
        )
        assert isinstance(ack, Ack)
        if ack.result is AckResult.OK:
            if ack.detail != detail:
                raise ProtocolError(
                    f"card node {self._node_id} acknowledged {what} for axes 0x{ack.detail:X}, "
                    f"not 0x{detail:X} (PROTOCOL.md §6.3): the request was not done as asked"
                )
            return ack
        text = (
            f"card node {self._node_id} refused {what}: {ack.result.name} "
            f"(axes 0x{ack.detail:X}): {ACK_HINTS.get(ack.result, 'unknown result')}"
        )
        if ack.result is AckResult.FAULT_ACTIVE:
            raise CardFault(text)
        raise CardError(text)

    def _disable_on_close(self) -> None:
        if self._refused:
            log.info("card node %d was refused; not sending a disable on close", self._node_id)
            return
        if self._maybe_enabled_mask:
            self.disable(AXIS_MASK_ALL)
            return
        # Never enabled from here (or its disable was acknowledged): one disable for
        # good measure, not waited for, and quiet: there may be no card at all.
        try:
            self._transmit_msg(AxisEnable(AXIS_MASK_ALL, 0))
        except HilError as err:
            log.debug("card node %d: disable on close not sent: %s", self._node_id, err)

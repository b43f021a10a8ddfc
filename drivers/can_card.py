"""The card over a python-can bus (SocketCAN, slcan, PCAN, python-can virtual, ...)."""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable, Sequence
from typing import Any, Final

import can

from drivers.errors import CardError
from drivers.framed import FramedCard
from drivers.types import AxisConfig, FrameTap, Pollable

__all__ = ["CanCard"]

log = logging.getLogger(__name__)

# How long one wait lasts between two polls of a co-simulated peer, s.
_PEER_WAIT_S: Final = 0.001

# The attributes of a can.Message (its __slots__ less __weakref__) that _frame and
# _Frame.__deepcopy__ set directly; another python-can version with other slots gets the
# ordinary constructor and copy instead.
_MESSAGE_FIELDS: Final = frozenset(
    {
        "arbitration_id",
        "bitrate_switch",
        "channel",
        "data",
        "dlc",
        "error_state_indicator",
        "is_error_frame",
        "is_extended_id",
        "is_fd",
        "is_remote_frame",
        "is_rx",
        "timestamp",
    }
)
_DIRECT_SLOTS: Final = set(can.Message.__slots__) - {"__weakref__"} == _MESSAGE_FIELDS


class _Frame(can.Message):
    """A sent frame: a :class:`can.Message` whose deep copy is cheap.

    python-can's virtual bus deep-copies every message it sends (once per receiver), and
    ``Message.__deepcopy__`` deep-copies the bytearray payload through copyreg: about 8 µs
    a frame, the largest single cost of a lockstep cycle. The payload is the only mutable
    field a receiver could share, so a new Message with a fresh bytearray is a complete
    deep copy (the channel is deep-copied only if it is not a str/int/None). The copy is a
    plain :class:`can.Message`, as the receiver would get without this class.
    (sim_backend.can_node has its own copy of this class: the packages do not import each
    other.)
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        if not _DIRECT_SLOTS:
            return can.Message.__deepcopy__(self, memo)
        new = can.Message.__new__(can.Message)
        new.timestamp = self.timestamp
        new.arbitration_id = self.arbitration_id
        new.is_extended_id = self.is_extended_id
        new.is_remote_frame = self.is_remote_frame
        new.is_error_frame = self.is_error_frame
        channel = self.channel
        new.channel = (
            channel
            if channel is None or isinstance(channel, str | int)
            else copy.deepcopy(channel, memo)
        )
        new.dlc = self.dlc
        new.data = bytearray(self.data)
        new.is_fd = self.is_fd
        new.is_rx = self.is_rx
        new.bitrate_switch = self.bitrate_switch
        new.error_state_indicator = self.error_state_indicator
        return new


def _frame(arb_id: int, data: bytes) -> can.Message:
    """An 11-bit data frame, as ``can.Message(arbitration_id=arb_id, data=data,
    is_extended_id=False)`` builds it, without the keyword-argument constructor."""
    if not _DIRECT_SLOTS:
        return _Frame(arbitration_id=arb_id, data=data, is_extended_id=False, check=False)
    msg = _Frame.__new__(_Frame)
    msg.timestamp = 0.0
    msg.arbitration_id = arb_id
    msg.is_extended_id = False
    msg.is_remote_frame = False
    msg.is_error_frame = False
    msg.channel = None
    msg.dlc = len(data)
    msg.data = bytearray(data)
    msg.is_fd = False
    msg.is_rx = True
    msg.bitrate_switch = False
    msg.error_state_indicator = False
    return msg


class CanCard(FramedCard):
    """A motion card on a python-can bus.

    Args:
        bus: an open python-can bus.
        axes: SI conversion of card axes 0, 1, ... in order (1..4 of them).
        node_id: the card's node id, 1..15.
        peer: a co-simulated card in this thread (lockstep, or real time with the
            card's clock following the wall clock). Every frame sent is handed to
            the peer at once (``peer.poll()``); a frame already queued is taken at
            once. The card calls ``peer.poll()`` before each wait and
            never blocks on the bus for more than 1 ms between polls.
        tap: sees every frame sent and received (``t_s`` from ``clock``).
            Extended-id, remote and error frames are not tapped: they are
            counted as foreign and dropped (error frames also in
            ``stats.bus_errors``).
        owns_bus: shut the bus down on :meth:`close`.
        ack_timeout_s: how long requests wait for their Ack, s.
        send_timeout_s: how long a send may block on a full transmit queue, s.
        clock: host clock for timestamps, s.

    Raises:
        ValueError: no axes or more than four, or node_id outside 1..15.
    """

    def __init__(
        self,
        bus: can.BusABC,
        axes: Sequence[AxisConfig],
        *,
        node_id: int = 1,
        peer: Pollable | None = None,
        tap: FrameTap | None = None,
        owns_bus: bool = True,
        ack_timeout_s: float = 0.1,
        send_timeout_s: float = 0.05,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(axes, node_id=node_id, tap=tap, ack_timeout_s=ack_timeout_s, clock=clock)
        self._bus = bus
        self._peer = peer
        # True once a frame went out since the peer last ran: the peer has to run before
        # anything it answers can be queued, so receiving first would only find the
        # queue empty (an empty receive costs as much as a full one on python-can).
        self._peer_owes = False
        self._peer_s = 0.0
        self._owns_bus = owns_bus
        self._send_timeout_s = send_timeout_s

    @property
    def bus(self) -> can.BusABC:
        """The underlying python-can bus."""
        return self._bus

    @property
    def peer_time_s(self) -> float:
        """Time spent running the co-simulated peer when frames were sent, s (cumulative)."""
        return self._peer_s

    def __repr__(self) -> str:
        return f"CanCard(bus={self._bus.channel_info!r}, node_id={self._node_id})"

    def _send_frame(self, arb_id: int, data: bytes) -> None:
        msg: can.Message
        if _DIRECT_SLOTS:  # _frame() written out: two frames a cycle
            msg = _Frame.__new__(_Frame)
            msg.timestamp = 0.0
            msg.arbitration_id = arb_id
            msg.is_extended_id = False
            msg.is_remote_frame = False
            msg.is_error_frame = False
            msg.channel = None
            msg.dlc = len(data)
            msg.data = bytearray(data)
            msg.is_fd = False
            msg.is_rx = True
            msg.bitrate_switch = False
            msg.error_state_indicator = False
        else:
            msg = _frame(arb_id, data)
        try:
            self._bus.send(msg, self._send_timeout_s)
        except (can.CanError, OSError) as err:
            raise CardError(
                f"CAN send of 0x{arb_id:03X} on {self._bus.channel_info} failed: {err}"
            ) from err
        peer = self._peer
        if peer is not None:
            # A co-simulated card acts on a frame when it receives it, as a real card
            # does: a Command takes effect now, not at the next receive (which in real
            # time would be a period later).
            self._peer_owes = False
            t0 = self._clock()
            peer.poll()
            self._peer_s += self._clock() - t0

    def _recv_frame(self, timeout_s: float) -> tuple[int, bytes | bytearray, float] | None:
        # _recv_message written out: this runs for every frame of every cycle.
        bus = self._bus
        try:
            if self._peer is None:
                msg = bus.recv(timeout_s)
            elif self._peer_owes:
                msg = self._recv_with_peer(timeout_s)
            else:
                msg = bus.recv(0.0)
                if msg is None:
                    msg = self._recv_with_peer(timeout_s)
        except (can.CanError, OSError) as err:
            raise CardError(f"CAN receive on {bus.channel_info} failed: {err}") from err
        if msg is None:
            return None
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            return self._skip_non_protocol(msg, timeout_s)
        return msg.arbitration_id, msg.data, self._clock()

    def _recv_message(self, timeout_s: float) -> can.Message | None:
        bus = self._bus
        try:
            if self._peer is None:
                return bus.recv(timeout_s)
            # Lockstep: a frame already queued is taken at once (unless the peer
            # owes an answer to what was sent); only when the queue is empty does
            # the peer get the chance to produce one. FIFO either way.
            if self._peer_owes:
                return self._recv_with_peer(timeout_s)
            msg = bus.recv(0.0)
            return msg if msg is not None else self._recv_with_peer(timeout_s)
        except (can.CanError, OSError) as err:
            raise CardError(f"CAN receive on {bus.channel_info} failed: {err}") from err

    def _recv_with_peer(self, timeout_s: float) -> can.Message | None:
        """Poll the peer, then wait at most 1 ms at a time, until ``timeout_s``."""
        bus = self._bus
        peer = self._peer
        assert peer is not None
        deadline = time.monotonic() + timeout_s
        while True:
            self._peer_owes = False
            peer.poll()
            msg = bus.recv(0.0)
            if msg is not None:
                return msg
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            msg = bus.recv(min(remaining, _PEER_WAIT_S))
            if msg is not None:
                return msg

    def _skip_non_protocol(
        self, msg: can.Message | None, timeout_s: float
    ) -> tuple[int, bytes | bytearray, float] | None:
        """Count extended/remote/error/FD frames as foreign and receive on."""
        deadline = time.monotonic() + timeout_s
        while msg is not None:
            if not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd):
                return msg.arbitration_id, msg.data, self._clock()
            self._n_rx += 1
            self._n_foreign += 1
            if msg.is_error_frame:
                self._n_bus_errors += 1
            log.debug("dropped non-protocol frame %s", msg)
            msg = self._recv_message(max(deadline - time.monotonic(), 0.0))
        return None

    def _close_transport(self) -> None:
        if self._owns_bus:
            self._bus.shutdown()

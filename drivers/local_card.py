"""The card over an in-process :class:`drivers.local_bus.LocalBus`: :class:`LocalCard`.

The same protocol logic as :class:`drivers.can_card.CanCard` (:class:`FramedCard`'s),
with the same co-simulated-peer rules, on a link whose frames are ``(arb_id, data)``
tuples: no :class:`can.Message` is built or read for a frame, and python-can is not
imported (what ``hil run --backend vcan`` uses without a kernel ``vcan0``; issue #24).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Final

from drivers.errors import CardError
from drivers.framed import FramedCard
from drivers.local_bus import ERROR_FRAME_ID, LocalBus
from drivers.types import AxisConfig, FrameTap, Pollable

__all__ = ["LocalCard"]

log = logging.getLogger(__name__)

# How long one wait lasts between two polls of a co-simulated peer, s (CanCard's).
_PEER_WAIT_S: Final = 0.001


class LocalCard(FramedCard):
    """A motion card on one end of an in-process :class:`LocalBus`.

    Args:
        bus: the host's end of a :func:`drivers.local_bus.local_bus_pair`.
        axes: SI conversion of card axes 0, 1, ... in order (1..4 of them).
        node_id: the card's node id, 1..15.
        peer: a co-simulated card in this thread (lockstep, or real time with the
            card's clock following the wall clock), as for :class:`CanCard`: every frame
            sent is handed to the peer at once (``peer.poll()``; but for the ids of
            its ``deferred_ids``, :class:`drivers.types.Pollable`), a frame already
            queued is taken at once, and the card calls ``peer.poll()`` before each wait
            and never waits more than 1 ms between polls.
        tap: sees every frame sent and received (``t_s`` from ``clock``); error frames
            are not tapped: they are counted as foreign and in ``stats.bus_errors``.
        owns_bus: shut the bus down on :meth:`close`.
        ack_timeout_s: how long requests wait for their Ack, s.
        clock: host clock for timestamps, s.

    Raises:
        ValueError: no axes or more than four, or node_id outside 1..15.
    """

    def __init__(
        self,
        bus: LocalBus,
        axes: Sequence[AxisConfig],
        *,
        node_id: int = 1,
        peer: Pollable | None = None,
        tap: FrameTap | None = None,
        owns_bus: bool = True,
        ack_timeout_s: float = 0.1,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(axes, node_id=node_id, tap=tap, ack_timeout_s=ack_timeout_s, clock=clock)
        self._bus = bus
        # The host end's inbox, read here directly: the frame already queued (every
        # feedback frame of a lockstep cycle) is taken without a call into the bus.
        self._inbox = bus._inbox
        self._peer = peer
        # The frames the peer takes with the next one (Pollable's deferred_ids): sent
        # without a poll (a lockstep cycle's Command: one call into the peer a cycle).
        self._deferred: frozenset[int] = getattr(peer, "deferred_ids", None) or frozenset()
        self.peer_time_s = 0.0
        self._owns_bus = owns_bus
        # When the peer's last poll ended (host clock, s): see _ready.
        self._rx_queue_s = clock()
        # With a peer in this thread, read_feedback takes the frames already queued
        # (a lockstep set is there as soon as the Sync went out) without reading the
        # clock for each; without one, frames come from another thread at any time and
        # each is stamped when it is taken.
        self._recv_ready = self._ready if peer is not None else None
        self._rx_queue = self._inbox if peer is not None else None

    @property
    def bus(self) -> LocalBus:
        """The host's end of the link."""
        return self._bus

    peer_time_s: float = 0.0
    """Time spent running the co-simulated peer when frames were sent, s (cumulative): an
    attribute, not Card's property (the loop reads it twice a cycle)."""

    def __repr__(self) -> str:
        return f"LocalCard(bus={self._bus.channel_info!r}, node_id={self._node_id})"

    def _send_frame(self, arb_id: int, data: bytes) -> float | None:
        bus = self._bus
        if bus._is_shutdown:
            raise CardError(f"send of 0x{arb_id:03X} on {bus.channel_info} failed: shut down")
        # LocalBus.send() written out (two frames a cycle)
        other = bus._peer
        if other is not None and not other._is_shutdown:
            other._inbox.append((arb_id, data))
        peer = self._peer
        if peer is None:
            return None
        clock = self._clock
        if arb_id in self._deferred:
            return clock()  # the peer takes it with the next frame (its deferred_ids)
        # A co-simulated card acts on a frame when it receives it, as a real card does:
        # a Command takes effect now, not at the next receive. The two clock readings
        # that time it are also the frame's send time (the tap's) and the time by which
        # everything it answered is on this end (_recv_ready's).
        t0 = clock()
        peer.poll()
        t1 = self._rx_queue_s = clock()
        self.peer_time_s += t1 - t0
        return t0

    def _recv_frame(self, timeout_s: float) -> tuple[int, bytes | bytearray, float] | None:
        inbox = self._inbox
        if inbox:
            arb_id, data = inbox.popleft()
        else:
            frame = self._wait(timeout_s)
            if frame is None:
                return None
            arb_id, data = frame
        if arb_id == ERROR_FRAME_ID:
            return self._skip_error_frames(timeout_s)
        return arb_id, data, self._clock()

    def _ready(self) -> tuple[int, bytes | bytearray, float] | None:
        """A frame already queued, without waiting (FramedSession._recv_ready), stamped
        with the end of the last peer poll: every queued frame was on this end by then
        (a peer in this thread queues frames only while it is polled)."""
        inbox = self._inbox
        if not inbox:
            return None
        arb_id, data = inbox.popleft()
        if arb_id == ERROR_FRAME_ID:
            return self._skip_error_frames(0.0)
        return arb_id, data, self._rx_queue_s

    def _wait(self, timeout_s: float) -> tuple[int, bytes] | None:
        """The next frame on an empty inbox: with a peer, poll it, then wait at most 1 ms
        at a time until ``timeout_s`` (CanCard's rules); without one, wait on the bus."""
        bus = self._bus
        peer = self._peer
        try:
            if peer is None:
                return bus.recv(timeout_s)
            frame = bus.recv(0.0)  # raises on an end shut down
            if frame is not None:
                return frame
            monotonic = time.monotonic
            deadline = monotonic() + timeout_s
            while True:
                peer.poll()
                self._rx_queue_s = self._clock()  # what it queued and _ready may take
                frame = bus.recv(0.0)
                if frame is not None:
                    return frame
                remaining = deadline - monotonic()
                if remaining <= 0.0:
                    return None
                frame = bus.recv(min(remaining, _PEER_WAIT_S))
                if frame is not None:
                    return frame
        except ConnectionError as err:
            raise CardError(f"receive on {bus.channel_info} failed: {err}") from err

    def _skip_error_frames(self, timeout_s: float) -> tuple[int, bytes, float] | None:
        """Count error frames as foreign (and as bus errors) and receive on."""
        deadline = time.monotonic() + timeout_s
        arb_id = ERROR_FRAME_ID
        data = b""
        while arb_id == ERROR_FRAME_ID:
            self._n_rx += 1
            self._n_foreign += 1
            self._n_bus_errors += 1
            log.debug("dropped an error frame on %s", self._bus.channel_info)
            frame = self._wait(max(deadline - time.monotonic(), 0.0))
            if frame is None:
                return None
            arb_id, data = frame
        return arb_id, data, self._clock()

    def _close_transport(self) -> None:
        if self._owns_bus:
            self._bus.shutdown()

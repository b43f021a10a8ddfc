"""A small scripted motion card for driver tests, built on firmware_protocol only.

It is *not* the simulator: it answers exactly as scripted, so that each test
can provoke one behaviour (a wrong version, a refused Ack, a missing or stale
frame, a corrupted payload). It is a :class:`drivers.types.Pollable`: the host
polls it in the test's own thread, so there are no threads.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypeVar

import can

from drivers.local_bus import ERROR_FRAME_ID, LocalBus
from firmware_protocol import decode, encode
from firmware_protocol import messages as m

T = TypeVar("T")


class LinkAsCanBus(can.BusABC):
    """The card's end of a :class:`drivers.local_bus.LocalBus` as a python-can bus, so
    the same FakeCard (and a test's own raw frames) drive a LocalCard: each Message sent
    becomes the link's ``(arb_id, data)`` (an error frame its ``ERROR_FRAME_ID``), each
    frame received a Message."""

    def __init__(self, end: LocalBus, **kwargs: Any) -> None:
        self.end = end
        self.channel_info = end.channel_info
        super().__init__(channel=end.channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_error_frame:
            self.end.send(ERROR_FRAME_ID, b"")
        else:
            assert not (msg.is_extended_id or msg.is_remote_frame or msg.is_fd)
            self.end.send(msg.arbitration_id, bytes(msg.data))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        frame = self.end.recv(timeout)
        if frame is None:
            return None, False
        arb_id, data = frame
        return can.Message(arbitration_id=arb_id, data=data, is_extended_id=False), False

    def shutdown(self) -> None:
        super().shutdown()
        self.end.shutdown()


@dataclass
class FakeCard:
    """Scripted card on its own python-can bus.

    Mutate the public attributes between cycles to script the next answers.
    """

    bus: can.BusABC
    node_id: int = 1
    hello: m.HelloReply = field(
        default_factory=lambda: m.HelloReply(1, 0, 2, 3, 4, m.AXIS_COUNT, 7)
    )
    respond_hello: bool = True
    respond_sync: bool = True
    respond_acks: bool = True
    #: function code -> (result, detail); anything absent is acked OK with the detail
    #: PROTOCOL.md §6.3-6.6 gives (the mask applied, 0x0F for EStop, 0 for SetWatchdog)
    ack_results: dict[int, tuple[m.AckResult, int]] = field(default_factory=dict)
    counts: list[int] = field(default_factory=lambda: [0] * m.AXIS_COUNT)
    status: list[m.StatusFlags] = field(default_factory=lambda: [m.StatusFlags(0)] * m.AXIS_COUNT)
    faults: list[m.FaultCode] = field(default_factory=lambda: [m.FaultCode.NONE] * m.AXIS_COUNT)
    card_time_us: int = 1_000
    time_step_us: int = 5_000
    boot_counter: int = 7
    state: m.CardState = m.CardState.READY
    #: axes whose AxisFeedback frame is not sent
    skip_axes: set[int] = field(default_factory=set)
    #: send FeedbackTime before the last axis frame (out of order)
    time_frame_early: bool = False
    #: raw frames sent once, just before the next feedback set
    inject_before_feedback: list[tuple[int, bytes]] = field(default_factory=list)
    received: list[m.Message] = field(default_factory=list)
    polls: int = 0

    def poll(self) -> None:
        """Answer every host frame waiting on the bus (never blocks)."""
        self.polls += 1
        while (msg := self.bus.recv(0.0)) is not None:
            node, request = decode(msg.arbitration_id, bytes(msg.data))
            if node != self.node_id:
                continue
            self.received.append(request)
            self._handle(request)

    def send(self, msg: m.Message, node_id: int | None = None) -> None:
        """Encode and send one message (as this card, or as ``node_id``)."""
        arb_id, data = encode(msg, self.node_id if node_id is None else node_id)
        self.send_raw(arb_id, data)

    def send_raw(self, arb_id: int, data: bytes) -> None:
        """Send one raw standard frame."""
        self.bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))

    def send_feedback(self, seq: int) -> None:
        """Send the feedback set of ``seq`` and advance the card clock."""
        for arb_id, data in self.inject_before_feedback:
            self.send_raw(arb_id, data)
        self.inject_before_feedback.clear()
        time_frame = m.FeedbackTime(seq, self.card_time_us, self.boot_counter, self.state)
        axes = [a for a in range(m.AXIS_COUNT) if a not in self.skip_axes]
        for i, axis in enumerate(axes):
            if self.time_frame_early and i == len(axes) - 1:
                self.send(time_frame)
            self.send(
                m.AxisFeedback(axis, self.counts[axis], seq, self.status[axis], self.faults[axis])
            )
        if not self.time_frame_early:
            self.send(time_frame)
        self.card_time_us = (self.card_time_us + self.time_step_us) & 0xFFFF_FFFF

    def received_of(self, cls: type[T]) -> list[T]:
        """The host frames of one type received so far."""
        return [r for r in self.received if isinstance(r, cls)]

    def close(self) -> None:
        """Shut the card's bus down."""
        self.bus.shutdown()

    def _handle(self, request: m.Message) -> None:
        if isinstance(request, m.Hello):
            if self.respond_hello:
                self.send(self.hello)
        elif isinstance(request, m.Sync):
            if self.respond_sync:
                self.send_feedback(request.seq)
        elif isinstance(request, m.AxisEnable | m.ClearFault | m.SetWatchdog | m.EStop):
            if self.respond_acks:
                function = int(request.MESSAGE_ID)
                result, detail = self.ack_results.get(
                    function, (m.AckResult.OK, ack_detail(request))
                )
                self.send(m.Ack(function, result, detail))


def ack_detail(request: m.Message) -> int:
    """The ``detail`` of an OK Ack for ``request`` (PROTOCOL.md §6.3-6.6)."""
    if isinstance(request, m.AxisEnable | m.ClearFault):
        return request.axis_mask
    return m.AXIS_MASK_ALL if isinstance(request, m.EStop) else 0

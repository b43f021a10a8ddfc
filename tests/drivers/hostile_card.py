"""A card that speaks the protocol and lies: a test double for the host's checks of what a
card reports (issue 19, docs/safety.md "Signals and a card that lies").

:class:`HostileCard` is :class:`tests.drivers.fake_card.FakeCard` whose drive follows the
host's AxisEnable (ENABLED in axis 0's status, like a real card's), scripted to lie in one
way: report its drive enabled whatever the host asked, Ack an enable OK for another mask,
or let its clock step back or jump at one Sync. Built on firmware_protocol only, polled in
the host's thread (lockstep) or by :class:`PollThread` (a card behind a URI).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from firmware_protocol import messages as m
from tests.drivers.fake_card import FakeCard

_U32 = 0xFFFF_FFFF


@dataclass
class HostileCard(FakeCard):
    """FakeCard with a drive that follows AxisEnable, and one lie (None/False: honest)."""

    #: report axis 0's drive enabled whatever the host asked
    lie_enabled: bool = False
    #: at this Sync's seq the card's clock moves by ``clock_step_us`` instead of one period
    clock_lie_at_seq: int | None = None
    clock_step_us: int = -1
    drive_enabled: bool = False

    def _handle(self, request: m.Message) -> None:
        if isinstance(request, m.AxisEnable) and request.axis_mask & 0x1:
            result = self.ack_results.get(int(request.MESSAGE_ID), (m.AckResult.OK, 0))[0]
            if result is m.AckResult.OK:
                self.drive_enabled = bool(request.enable)
        elif isinstance(request, m.EStop):
            self.drive_enabled = False
        elif isinstance(request, m.Sync):
            on = self.drive_enabled or self.lie_enabled
            self.status = [m.StatusFlags.ENABLED if on else m.StatusFlags(0)] + [
                m.StatusFlags(0)
            ] * (m.AXIS_COUNT - 1)
            if request.seq == self.clock_lie_at_seq:
                # card_time_us is already one period on from the last sample sent
                self.card_time_us = (
                    self.card_time_us - self.time_step_us + self.clock_step_us
                ) & _U32
        super()._handle(request)


class PollThread:
    """Polls a card in a thread of its own (a card behind a backend URI such as
    ``virtual:CHANNEL``, for code that opens its own card); a context manager."""

    def __init__(self, card: FakeCard) -> None:
        self.card = card
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.card.poll()
            time.sleep(0.0002)

    def __enter__(self) -> PollThread:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

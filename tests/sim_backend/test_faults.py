"""Tests of sim_backend.faults.FaultInjector through its interface to the card
(FaultTarget): the injector works on anything that has a clock, an event log, reboot and
fault latching, not only on sim_backend.firmware.CardFirmware.

How the host reacts to every fault, end to end, is tests/hil/run/test_faults.py.
"""

from __future__ import annotations

from firmware_protocol import codec
from firmware_protocol import messages as m
from sim_backend.faults import EVENT_KIND, FaultInjector, RxVerdict

NODE = 3


class FakeCard:
    """The least a card offers the injector (a FaultTarget), its clock set by the test."""

    def __init__(self) -> None:
        self.node_id = NODE
        self.lockstep = True
        self.time_s = 0.0
        self.events: list[tuple[float, str, str]] = []
        self.reboots = 0
        self.latched: list[tuple[int, m.FaultCode]] = []

    def note_event(self, kind: str, message: str) -> None:
        self.events.append((self.time_s, kind, message))

    def reboot(self) -> None:
        self.reboots += 1

    def inject_fault(self, axis: int, fault: m.FaultCode, message: str) -> list[tuple[int, bytes]]:
        self.latched.append((axis, fault))
        return [codec.encode(m.FaultEvent(axis, fault, 0), NODE)]


def axis_frame(axis: int, count: int) -> tuple[int, bytes]:
    return codec.encode(m.AxisFeedback(axis, count, 7, m.StatusFlags(0), m.FaultCode.NONE), NODE)


def test_timed_faults_act_on_the_card_through_the_interface() -> None:
    card = FakeCard()
    inj = FaultInjector(
        ["reboot:t=0.01", "limit:t=0.02,side=min", "glitch:t=0.03,counts=7"], node_id=NODE
    )
    frames = [axis_frame(0, 5), axis_frame(1, 100)]
    assert inj.tx(card, frames, 0.0) == frames  # nothing due yet
    card.time_s = 0.01
    assert inj.tx(card, [], 0.0) == []
    assert card.reboots == 1 and card.latched == []
    card.time_s = 0.02
    assert inj.tx(card, [], 0.0) == [codec.encode(m.FaultEvent(0, m.FaultCode.LIMIT_MIN, 0), NODE)]
    assert card.latched == [(0, m.FaultCode.LIMIT_MIN)]
    card.time_s = 0.03
    assert inj.tx(card, frames, 0.0) == [axis_frame(0, 5), axis_frame(1, 107)]
    assert inj.stats.fired == ("reboot", "limit", "glitch")
    assert [(t, kind) for t, kind, _msg in card.events] == [
        (0.01, EVENT_KIND),
        (0.02, EVENT_KIND),
        (0.03, EVENT_KIND),
    ]


def test_frame_faults_use_the_card_clock_in_lockstep() -> None:
    card = FakeCard()
    inj = FaultInjector(["mute:t=0.04,until=0.05", "burst:t=0.06,n=2"], node_id=NODE)
    sync = codec.encode(m.Sync(1), NODE)
    frames = [axis_frame(1, 1)]
    card.time_s = 0.04
    assert inj.tx(card, frames, now_s=99.0) == []  # muted: the card's clock counts, not now_s
    card.time_s = 0.05
    assert inj.tx(card, frames, now_s=0.0) == frames
    card.time_s = 0.06
    # a lost Sync still moves the lockstep clock; its feedback is not sent
    assert inj.rx(card, sync[0], sync[1], 0.0) is RxVerdict.CLOCK_ONLY
    assert inj.tx(card, frames, 0.0) == []  # the burst's second frame
    assert inj.tx(card, frames, 0.0) == frames
    stats = inj.stats
    assert (stats.tx_muted, stats.rx_lost, stats.tx_lost) == (1, 1, 1)
    assert any("losing the next 2 frames" in msg for _t, _k, msg in card.events)

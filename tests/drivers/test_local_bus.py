"""drivers.local_bus: the two-ended in-process bus of a co-simulated card."""

from __future__ import annotations

import threading

import can
import pytest

from drivers.can_card import CanCard
from drivers.local_bus import LocalBus, local_bus_pair
from firmware_protocol import messages as m
from tests.drivers.conftest import AXES
from tests.drivers.fake_card import FakeCard


def _msg(arb_id: int, data: bytes = b"\x01") -> can.Message:
    return can.Message(arbitration_id=arb_id, data=data, is_extended_id=False)


def test_each_end_receives_what_the_other_sent_in_order() -> None:
    a, b = local_bus_pair("t")
    try:
        assert isinstance(a, can.BusABC) and isinstance(b, LocalBus)
        sent = [_msg(i) for i in range(1, 6)]
        for msg in sent:
            a.send(msg)
        b.send(_msg(0x70))
        assert b.pending == 5 and a.pending == 1
        got = [b.recv(0.0) for _ in sent]
        # the very objects sent (no copy), stamped like the virtual bus stamps its copies
        assert all(g is s for g, s in zip(got, sent, strict=True))
        assert all(g is not None and g.channel == "t" and g.timestamp > 0 for g in got)
        assert b.recv(0.0) is None  # nothing of its own comes back
        back = a.recv(0.0)
        assert back is not None and back.arbitration_id == 0x70
        assert "t" in a.channel_info
    finally:
        a.shutdown()
        b.shutdown()


def test_recv_waits_for_the_timeout_and_for_a_sender_in_another_thread() -> None:
    a, b = local_bus_pair()
    try:
        assert b.recv(0.001) is None  # waited, nothing came
        sender = threading.Timer(0.01, a.send, args=(_msg(0x55),))
        sender.start()
        try:
            got = b.recv(5.0)
        finally:
            sender.join()
        assert got is not None and got.arbitration_id == 0x55
    finally:
        a.shutdown()
        b.shutdown()


def test_filters_are_honoured() -> None:
    a, b = local_bus_pair()
    try:
        b.set_filters([{"can_id": 0x120, "can_mask": 0x7F0, "extended": False}])
        for arb_id in (0x101, 0x121, 0x202, 0x12F):
            a.send(_msg(arb_id))
        ids = []
        # (python-can's recv returns None at a non-matching frame once the timeout is
        # over, so the timeout must leave room to skip the ones filtered out)
        while (msg := b.recv(0.01)) is not None:
            ids.append(msg.arbitration_id)
        assert ids == [0x121, 0x12F]
    finally:
        a.shutdown()
        b.shutdown()


def test_a_shut_down_end_refuses_and_is_not_sent_to() -> None:
    a, b = local_bus_pair()
    a.send(_msg(0x10))
    b.shutdown()
    b.shutdown()  # idempotent
    assert b.pending == 0  # what it had not received is dropped
    with pytest.raises(can.CanOperationError):
        b.send(_msg(0x11))
    with pytest.raises(can.CanOperationError):
        b.recv(0.0)
    a.send(_msg(0x12))  # nobody listening: dropped, as on any bus
    assert b.pending == 0
    a.shutdown()


def test_a_card_and_its_co_simulated_peer_talk_over_it() -> None:
    host_bus, card_bus = local_bus_pair("card")
    fake = FakeCard(card_bus)
    try:
        with CanCard(host_bus, AXES, peer=fake, ack_timeout_s=0.05) as card:
            info = card.handshake(timeout_s=0.05)
            assert info.proto_major == m.PROTOCOL_VERSION[0] and info.boot_counter == 7
            card.enable(0x1)
            card.sync(7)
            fb = card.read_feedback(7, timeout_s=0.05)
            assert fb.k == 7 and len(fb.counts) == 4
        assert fake.received_of(m.AxisEnable)[-1] == m.AxisEnable(m.AXIS_MASK_ALL, 0)
    finally:
        fake.close()

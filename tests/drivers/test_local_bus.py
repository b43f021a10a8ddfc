"""drivers.local_bus and drivers.local_card: the in-process link of a co-simulated card."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

from drivers.errors import CardError, CardTimeout
from drivers.local_bus import ERROR_FRAME_ID, LocalBus, local_bus_pair
from drivers.local_card import LocalCard
from firmware_protocol import encode
from firmware_protocol import messages as m
from sim_backend.faults import ERROR_FRAME
from tests.drivers.conftest import AXES
from tests.drivers.fake_card import FakeCard, LinkAsCanBus


def test_each_end_receives_what_the_other_sent_in_order() -> None:
    a, b = local_bus_pair("t")
    try:
        assert isinstance(b, LocalBus)
        sent = [(i, bytes([i])) for i in range(1, 4)]
        for arb_id, data in sent:
            a.send(arb_id, data)
        a.send_many([(4, b"\x04"), (5, b"")])
        b.send(0x70, b"\x01")
        assert b.pending == 5 and a.pending == 1
        got = [b.recv(0.0) for _ in range(5)]
        assert got == [*sent, (4, b"\x04"), (5, b"")]
        assert got[0] is not None and got[0][1] is sent[0][1]  # the very bytes: no copy
        assert b.recv(0.0) is None  # nothing of its own comes back
        assert a.recv(0.0) == (0x70, b"\x01")
        assert "t" in a.channel_info
    finally:
        a.shutdown()
        b.shutdown()


def test_recv_waits_for_the_timeout_and_for_a_sender_in_another_thread() -> None:
    a, b = local_bus_pair()
    try:
        assert b.recv(0.001) is None  # waited, nothing came
        sender = threading.Timer(0.01, a.send, args=(0x55, b""))
        sender.start()
        try:
            got = b.recv(5.0)
        finally:
            sender.join()
        assert got == (0x55, b"")
    finally:
        a.shutdown()
        b.shutdown()


def test_a_shut_down_end_refuses_and_is_not_sent_to() -> None:
    a, b = local_bus_pair()
    a.send(0x10, b"")
    b.shutdown()
    b.shutdown()  # idempotent
    assert b.pending == 0 and b.is_shutdown  # what it had not received is dropped
    with pytest.raises(ConnectionError):
        b.send(0x11, b"")
    with pytest.raises(ConnectionError):
        b.send_many([(0x11, b"")])
    with pytest.raises(ConnectionError):
        b.recv(0.0)
    a.send(0x12, b"")  # nobody listening: dropped, as on any bus
    a.send_many([(0x12, b"")])
    assert b.pending == 0
    a.shutdown()


def test_the_error_frame_is_the_sim_s() -> None:
    assert ERROR_FRAME == (ERROR_FRAME_ID, b"")


def test_a_card_and_its_co_simulated_peer_talk_over_it() -> None:
    card_end, host_end = local_bus_pair("card")
    fake = FakeCard(LinkAsCanBus(card_end))
    try:
        with LocalCard(host_end, AXES, peer=fake, ack_timeout_s=0.05) as card:
            info = card.handshake(timeout_s=0.05)
            assert info.proto_major == m.PROTOCOL_VERSION[0] and info.boot_counter == 7
            card.enable(0x1)
            card.sync(7)
            fb = card.read_feedback(7, timeout_s=0.05)
            assert fb.k == 7 and len(fb.counts) == 4
        assert fake.received_of(m.AxisEnable)[-1] == m.AxisEnable(m.AXIS_MASK_ALL, 0)
        assert host_end.is_shutdown  # owned by default
    finally:
        fake.close()


def test_error_frames_are_counted_as_bus_errors_and_skipped() -> None:
    card_end, host_end = local_bus_pair()
    fake = FakeCard(LinkAsCanBus(card_end))
    seen: list[int] = []
    card = LocalCard(
        host_end, AXES, peer=fake, tap=lambda d, t, i, b: seen.append(i), ack_timeout_s=0.02
    )
    try:
        card.sync(3)  # the fake answers with its set; error frames before and among it
        queued = [host_end.recv(0.0) for _ in range(host_end.pending)]
        host_end._inbox.extend([ERROR_FRAME, ERROR_FRAME, *queued[:2], ERROR_FRAME, *queued[2:]])
        fb = card.read_feedback(3, timeout_s=0.05)
        assert fb.seq == 3
        stats = card.stats
        assert stats.bus_errors == 3 and stats.foreign == 3 and stats.frames_rx == 3 + 5
        assert ERROR_FRAME_ID not in seen  # not tapped, as on a python-can bus
        host_end._inbox.append(ERROR_FRAME)  # nothing after it: a timeout
        with pytest.raises(CardTimeout):
            card.read_feedback(4, timeout_s=0.002)
        assert card.stats.bus_errors == 4
    finally:
        card.close()
        fake.close()


def test_a_shut_down_link_is_a_card_error() -> None:
    card_end, host_end = local_bus_pair()
    card = LocalCard(host_end, AXES, owns_bus=False)
    host_end.shutdown()
    with pytest.raises(CardError, match="shut down"):
        card.sync(1)
    with pytest.raises(CardError, match="shut down"):
        card.read_feedback(1, timeout_s=0.001)
    card.close()  # never raises
    card_end.shutdown()


def test_a_borrowed_link_is_not_shut_down_on_close() -> None:
    card_end, host_end = local_bus_pair()
    LocalCard(host_end, AXES, owns_bus=False).close()
    assert not host_end.is_shutdown
    arb_id, data = encode(m.AxisEnable(m.AXIS_MASK_ALL, 0), 1)
    assert card_end.recv(0.0) == (arb_id, data)  # the one disable on close


def test_the_link_and_its_card_import_no_python_can() -> None:
    code = (
        "import sys, drivers.local_card, drivers.local_bus, sim_backend.link_node;"
        "print(sorted(m for m in sys.modules if m == 'can' or m.startswith('can.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"

"""drivers.local_bus and drivers.local_card: the in-process link of a co-simulated card."""

from __future__ import annotations

import subprocess
import sys
import threading
from typing import Any

import pytest

from drivers.errors import CardError, CardTimeout
from drivers.local_bus import ERROR_FRAME_ID, LocalBus, local_bus_pair
from drivers.local_card import LocalCard
from drivers.wire import AXIS_FEEDBACK_LAYOUT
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


def _scripts() -> list[tuple[str, object]]:
    """(name, how the FakeCard is changed before the Sync of cycle 5)."""

    def stale_axis(fake: FakeCard) -> None:
        arb_id, data = encode(m.AxisFeedback(2, 99, 4, m.StatusFlags(0), m.FaultCode.NONE), 1)
        fake.inject_before_feedback.append((arb_id, data))

    def heartbeat_first(fake: FakeCard) -> None:
        hb = m.CardHeartbeat(1, m.CardState.READY, 0, 7)
        fake.inject_before_feedback.append(encode(hb, 1))

    def faulted(fake: FakeCard) -> None:
        fake.status[0] = m.StatusFlags.ENABLED | m.StatusFlags.LIMIT_MAX
        fake.faults[0] = m.FaultCode.LIMIT_MAX

    def reserved_bit(fake: FakeCard) -> None:
        # a malformed axis-1 frame of this cycle ahead of the set: dropped, counted
        data = AXIS_FEEDBACK_LAYOUT.pack(77, 5, 0x40, 0)
        fake.inject_before_feedback.append(((m.MessageId.AXIS_FEEDBACK_0 + 1) << 4 | 1, data))

    def early_time(fake: FakeCard) -> None:
        fake.time_frame_early = True

    def wrapped(fake: FakeCard) -> None:
        fake.counts[:] = [2**31 - 1, -(2**31), 5, -5]

    return [
        ("plain", lambda fake: None),
        ("stale axis", stale_axis),
        ("heartbeat first", heartbeat_first),
        ("faulted", faulted),
        ("reserved bit", reserved_bit),
        ("early time", early_time),
        ("wrapped counts", wrapped),
    ]


@pytest.mark.parametrize(("name", "script"), _scripts(), ids=[n for n, _ in _scripts()])
def test_the_one_step_set_is_the_frame_by_frame_one(name: str, script: object) -> None:
    # Two LocalCards on two identical FakeCards: one takes a queued set in one step
    # (FramedCard._queued_set), the other is made to go frame by frame; every cycle's
    # Feedback (less the host's clock), the counters and the tapped frames agree.
    got: list[list[object]] = []
    for one_step in (True, False):
        card_end, host_end = local_bus_pair()
        fake = FakeCard(LinkAsCanBus(card_end))
        taps: list[tuple[str, int, bytes]] = []

        def tap(
            d: str, t: float, i: int, b: bytes, taps: list[tuple[str, int, bytes]] = taps
        ) -> None:
            taps.append((d, i, bytes(b)))

        card = LocalCard(host_end, AXES, peer=fake, tap=tap, ack_timeout_s=0.02)
        one_steps = [0]
        if one_step:
            inner = card._queued_set

            def counted(
                k: int, seq: int, queue: Any, inner: Any = inner, n: list[int] = one_steps
            ) -> Any:
                fb = inner(k, seq, queue)
                n[0] += fb is not None
                return fb

            card._queued_set = counted  # type: ignore[method-assign]
        else:
            card._rx_queue = None
        seen: list[object] = []
        try:
            for k in range(10):
                if k == 5:
                    script(fake)  # type: ignore[operator]
                card.sync(k)
                try:
                    fb = card.read_feedback(k, timeout_s=0.002)
                except CardTimeout:
                    seen.append("timeout")
                else:
                    fields = (fb.k, fb.seq, fb.card_time_s, fb.counts, fb.raw_counts, fb.y)
                    seen.append((*fields, fb.status, fb.boot_counter, fb.state))
                card.command(k, 0.25 * k)
            seen.append(card.stats)
            seen.append(taps)
        finally:
            card.close()
            fake.close()
        got.append(seen)
        if one_step:
            assert one_steps[0] >= 5  # the path under test was taken (before cycle 5 at least)
    assert got[0] == got[1], name


def test_the_python_can_classes_are_still_the_packages_own_on_first_use() -> None:
    import drivers
    import sim_backend
    from drivers import CanCard
    from drivers.can_card import CanCard as Direct
    from sim_backend import SimCanNode
    from sim_backend.can_node import SimCanNode as DirectNode

    assert CanCard is Direct and drivers.CanCard is Direct and "CanCard" in drivers.__all__
    assert SimCanNode is DirectNode and sim_backend.SimCanNode is DirectNode
    with pytest.raises(AttributeError):
        drivers.NoSuchCard  # noqa: B018
    with pytest.raises(AttributeError):
        sim_backend.NoSuchNode  # noqa: B018


@pytest.mark.parametrize("bad", ["short", "long", "not bytes"])
def test_a_queued_set_with_a_payload_of_another_size_goes_frame_by_frame(bad: str) -> None:
    # the one-step path checks each payload's size by its unpack: anything else leaves
    # the queue as it was for the frame-by-frame path
    from collections import deque

    _, host_end = local_bus_pair()
    card = LocalCard(host_end, AXES)
    frames = [
        encode(m.AxisFeedback(i, 10 * i, 0, m.StatusFlags(0), m.FaultCode.NONE), 1)
        for i in range(4)
    ]
    frames.append(encode(m.FeedbackTime(0, 5000, 1, m.CardState.READY), 1))
    good = deque(frames)
    assert card._queued_set(0, 0, good) is not None and not good
    arb_id, data = frames[2]
    frames[2] = (arb_id, {"short": data[:7], "long": data + b"\0", "not bytes": [0] * 8}[bad])
    queue = deque(frames)
    assert card._queued_set(0, 0, queue) is None and list(queue) == frames
    card.close()


def test_a_set_tap_sees_what_the_frame_tap_would() -> None:
    # A tap with a `frames` attribute (drivers.types.FrameSetTap) is given a cycle's
    # feedback set in one call: the frames, their order and times are those a tap
    # without one is given frame by frame.
    got: list[list[tuple[str, float, int, bytes]]] = []
    set_calls = [0]
    for with_set in (True, False):
        card_end, host_end = local_bus_pair()
        fake = FakeCard(LinkAsCanBus(card_end))
        taps: list[tuple[str, float, int, bytes]] = []

        def tap(d: str, t: float, i: int, b: bytes, taps: list[Any] = taps) -> None:
            taps.append((d, t, i, bytes(b)))

        def tap_set(d: str, t: float, frames: Any, taps: list[Any] = taps) -> None:
            set_calls[0] += 1
            taps.extend((d, t, i, bytes(b)) for i, b in frames)

        if with_set:
            tap.frames = tap_set  # type: ignore[attr-defined]
        card = LocalCard(host_end, AXES, peer=fake, tap=tap, clock=lambda: 1.5)
        try:
            for k in range(4):
                card.sync(k)
                card.read_feedback(k, timeout_s=0.002)
                card.command(k, 0.25 * k)
        finally:
            card.close()
            fake.close()
        got.append(taps)
    assert set_calls[0] >= 3  # the one-step set took the set tap
    assert got[0] == got[1] and len(got[0]) >= 4 * 7

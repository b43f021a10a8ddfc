"""CanCard against a scripted FakeCard on a python-can virtual bus."""

from __future__ import annotations

import logging
import math
import threading

import can
import pytest

from drivers.can_card import CanCard
from drivers.errors import CardError, CardFault, CardTimeout, ProtocolError, ProtocolMismatch
from drivers.types import AxisConfig, AxisStatus, Feedback, wrap_to_pi
from firmware_protocol import encode
from firmware_protocol import messages as m
from tests.drivers.conftest import AXES, COUNTS_PER_M, X_ZERO_COUNT, Rig, new_channel
from tests.drivers.fake_card import FakeCard

I32_MAX = 2**31 - 1
I32_MIN = -(2**31)


def cycle(rig: Rig, k: int, timeout_s: float = 0.05) -> Feedback:
    rig.card.sync(k)
    return rig.card.read_feedback(k, timeout_s)


# --- handshake --------------------------------------------------------------------


def test_handshake_ok(rig: Rig) -> None:
    info = rig.card.handshake(timeout_s=0.05)
    assert (info.proto_major, info.proto_minor) == (1, 0)
    assert info.fw_version == (2, 3, 4)
    assert info.axis_count == 4
    assert info.boot_counter == 7
    assert rig.card.info == info
    assert rig.fake.received_of(m.Hello) == [m.Hello(1, 1)]


def test_handshake_major_mismatch_refuses_card(rig: Rig) -> None:
    rig.fake.hello = m.HelloReply(2, 5, 9, 0, 0, 4, 1)
    with pytest.raises(ProtocolMismatch) as exc:
        rig.card.handshake(timeout_s=0.05)
    text = str(exc.value)
    assert "\n" not in text
    assert "2.5" in text and "1.1" in text
    # PROTOCOL.md §6.1: nothing but EStop goes to a refused card, not even the
    # disable on close.
    with pytest.raises(ProtocolMismatch):
        rig.card.enable()
    rig.card.close()
    assert rig.fake.received_of(m.AxisEnable) == []


def test_handshake_minor_mismatch_is_compatible(rig: Rig) -> None:
    rig.fake.hello = m.HelloReply(1, 3, 1, 0, 0, 4, 1)
    assert rig.card.handshake(timeout_s=0.05).proto_minor == 3


def test_handshake_too_few_axes(rig: Rig) -> None:
    rig.fake.hello = m.HelloReply(1, 0, 1, 0, 0, 1, 0)  # one axis, the rig needs two
    with pytest.raises(ProtocolMismatch, match="1 axes"):
        rig.card.handshake(timeout_s=0.05)


def test_handshake_no_reply_times_out(rig: Rig) -> None:
    rig.fake.respond_hello = False
    with pytest.raises(CardTimeout, match="HelloReply"):
        rig.card.handshake(timeout_s=0.02)
    assert rig.card.stats.timeouts == 1


def test_handshake_times_out_without_peer_on_a_silent_bus() -> None:
    channel = new_channel()
    other = can.Bus(interface="virtual", channel=channel)  # a bus with nobody answering
    card = CanCard(can.Bus(interface="virtual", channel=channel), AXES, ack_timeout_s=0.01)
    try:
        with pytest.raises(CardTimeout):
            card.handshake(timeout_s=0.01)
        card.close()
        # Nothing was enabled: close sends one disable and does not wait for an Ack.
        assert card.stats.timeouts == 1
        sent = [other.recv(0.0) for _ in range(2)]
        assert [msg.arbitration_id if msg else None for msg in sent] == [
            encode(m.Hello(1, 1), 1)[0],
            encode(m.AxisEnable(0xF, 0), 1)[0],
        ]
        assert sent[1] is not None and bytes(sent[1].data) == encode(m.AxisEnable(0xF, 0), 1)[1]
    finally:
        card.close()
        other.shutdown()


def test_close_of_an_enabled_card_waits_for_the_disable_ack(
    rig: Rig, caplog: pytest.LogCaptureFixture
) -> None:
    rig.card.handshake(timeout_s=0.05)
    rig.card.enable(0x1)
    assert rig.card.may_be_enabled
    rig.fake.ack_results[m.MessageId.AXIS_ENABLE] = (m.AckResult.REJECTED, 0x1)
    with caplog.at_level(logging.WARNING, logger="drivers.base"):
        rig.card.close()
    assert rig.card.closed
    assert rig.fake.received_of(m.AxisEnable)[-1] == m.AxisEnable(0xF, 0)
    assert any("could not disable" in r.getMessage() for r in caplog.records)


def test_an_acknowledged_disable_or_estop_clears_may_be_enabled(rig: Rig) -> None:
    rig.card.handshake(timeout_s=0.05)
    assert not rig.card.may_be_enabled
    rig.card.enable(0x1)
    rig.card.disable(0xF, timeout_s=0.05)
    assert not rig.card.may_be_enabled
    rig.card.enable(0x1)
    rig.card.estop(3, timeout_s=0.05)
    assert not rig.card.may_be_enabled
    assert rig.fake.received_of(m.EStop) == [m.EStop(3)]


def test_a_lost_enable_ack_leaves_the_drive_possibly_enabled(rig: Rig) -> None:
    rig.card.handshake(timeout_s=0.05)
    rig.fake.respond_acks = False
    with pytest.raises(CardTimeout):
        rig.card.enable(0x1)
    assert rig.card.may_be_enabled  # close() must disable it and wait for the Ack


# --- requests and Acks ---------------------------------------------------------------


def test_enable_ack_ok(rig: Rig) -> None:
    rig.card.enable(0x1)
    assert rig.fake.received_of(m.AxisEnable) == [m.AxisEnable(0x1, 1)]


@pytest.mark.parametrize(
    ("function", "detail", "request_it"),
    [
        # an enable Acked OK for no axis (issue 19), or for another axis
        (m.MessageId.AXIS_ENABLE, 0x0, lambda card: card.enable(0x1)),
        (m.MessageId.AXIS_ENABLE, 0x2, lambda card: card.enable(0x1)),
        # a disable of every axis Acked for axis 0 alone (an enable's Ack, say)
        (m.MessageId.AXIS_ENABLE, 0x1, lambda card: card.disable(0xF)),
        (m.MessageId.ESTOP, 0x1, lambda card: card.estop(0)),
        (m.MessageId.CLEAR_FAULT, 0x0, lambda card: card.clear_fault(0x3)),
        (m.MessageId.SET_WATCHDOG, 0x1, lambda card: card.set_watchdog(0.05)),
    ],
)
def test_an_ok_ack_for_another_mask_is_a_protocol_error(
    rig: Rig, function: m.MessageId, detail: int, request_it: object
) -> None:
    rig.fake.ack_results[function] = (m.AckResult.OK, detail)
    with pytest.raises(ProtocolError, match=f"for axes 0x{detail:X}, not 0x"):
        request_it(rig.card)  # type: ignore[operator]
    if rig.fake.received_of(m.AxisEnable) == [m.AxisEnable(0x1, 1)]:
        assert rig.card.may_be_enabled  # close() still disables it and waits for the Ack


def test_enable_fault_active_raises_card_fault(rig: Rig) -> None:
    rig.fake.ack_results[m.MessageId.AXIS_ENABLE] = (m.AckResult.FAULT_ACTIVE, 0x1)
    with pytest.raises(CardFault, match="FAULT_ACTIVE"):
        rig.card.enable(0x1)


def test_rejected_raises_card_error_not_fault(rig: Rig) -> None:
    rig.fake.ack_results[m.MessageId.CLEAR_FAULT] = (m.AckResult.REJECTED, 0x2)
    with pytest.raises(CardError, match="REJECTED") as exc:
        rig.card.clear_fault(0x3)
    assert not isinstance(exc.value, CardFault)
    assert "0x2" in str(exc.value)


def test_no_ack_times_out(rig: Rig) -> None:
    rig.fake.respond_acks = False
    with pytest.raises(CardTimeout, match="Ack"):
        rig.card.disable()


def test_watchdog_clear_fault_estop_send_the_right_frames(rig: Rig) -> None:
    rig.card.set_watchdog(0.25)
    rig.card.clear_fault(0xF)
    rig.card.estop(reason=9)
    assert rig.fake.received_of(m.SetWatchdog) == [m.SetWatchdog(250)]
    assert rig.fake.received_of(m.ClearFault) == [m.ClearFault(0xF)]
    assert rig.fake.received_of(m.EStop) == [m.EStop(9)]


def test_bad_arguments_are_rejected_before_sending(rig: Rig) -> None:
    with pytest.raises(ValueError):
        rig.card.enable(0x10)
    with pytest.raises(ValueError):
        rig.card.set_watchdog(0.001)
    with pytest.raises(ValueError):
        rig.card.command(0, math.nan)
    with pytest.raises(ValueError):
        rig.card.command(0, 3000.0)  # beyond ±2147 m/s^2 of an i32 in µm/s^2
    with pytest.raises(ProtocolError):
        rig.card.command(0, 1.0, axis=4)
    rig.fake.poll()
    assert rig.fake.received == []


def test_command_scaling(rig: Rig) -> None:
    rig.card.command(70_000, 1.5)
    rig.card.command(70_001, -0.25, axis=1, mode=m.CommandMode.VELOCITY)
    rig.fake.poll()
    # 1.5 m/s^2 = 1 500 000 µm/s^2; seq = 70 000 - 65 536 = 4464
    assert rig.fake.received_of(m.Command) == [
        m.Command(4464, 0, m.CommandMode.ACCELERATION, 1_500_000),
        m.Command(4465, 1, m.CommandMode.VELOCITY, -250_000),
    ]


# --- feedback ------------------------------------------------------------------------------


def test_feedback_assembly_and_si(rig: Rig) -> None:
    fake = rig.fake
    fake.counts = [X_ZERO_COUNT + 1_000, 1024, 11, -12]  # +0.1 m; a quarter turn = pi/2
    fake.status = [
        m.StatusFlags.ENABLED,
        m.StatusFlags.LIMIT_MAX,
        m.StatusFlags(0),
        m.StatusFlags.FAULT | m.StatusFlags.WATCHDOG,
    ]
    fake.faults = [m.FaultCode.NONE, m.FaultCode.NONE, m.FaultCode.NONE, m.FaultCode.WATCHDOG]
    fake.state = m.CardState.FAULT
    fake.card_time_us = 2_500_000
    fb = cycle(rig, 5)
    assert (fb.k, fb.seq) == (5, 5)
    assert fb.raw_counts == (1500, 1024, 11, -12)
    assert fb.counts == (1500, 1024, 11, -12)
    assert fb.y == pytest.approx((0.1, math.pi / 2))
    assert len(fb.y) == len(AXES)
    assert fb.card_time_s == pytest.approx(2.5)
    assert fb.state is m.CardState.FAULT
    assert fb.boot_counter == 7
    assert fb.status[0] == AxisStatus(True, False, False, False, False, m.FaultCode.NONE)
    assert not fb.status[0].any_fault
    assert fb.status[1].limit_max and fb.status[1].any_fault
    assert not fb.status[2].any_fault
    assert fb.status[3].watchdog and fb.status[3].fault is m.FaultCode.WATCHDOG
    assert fb.status[3].any_fault


@pytest.mark.parametrize(
    ("count", "theta_rad"),
    [
        (2048, math.pi),  # hanging down
        (-2048, math.pi),  # hanging down the other way round: still +pi, not -pi
        (2047, math.pi - 2 * math.pi / 4096),
        (-2047, -(math.pi - 2 * math.pi / 4096)),
        (3072, -math.pi / 2),  # three quarters of a turn
        (4096 + 100, 100 * 2 * math.pi / 4096),  # one full turn plus 100 counts
        (-1024, -math.pi / 2),
    ],
)
def test_angle_wrap(rig: Rig, count: int, theta_rad: float) -> None:
    rig.fake.counts[1] = count
    fb = cycle(rig, 1)
    assert fb.y[1] == pytest.approx(theta_rad, abs=1e-12)
    assert -math.pi < fb.y[1] <= math.pi


def test_wrap_to_pi_edges() -> None:
    assert wrap_to_pi(math.pi) == math.pi
    assert wrap_to_pi(-math.pi) == math.pi
    assert wrap_to_pi(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_to_pi(0.0) == 0.0


def test_count_wraps_around_int32(rig: Rig) -> None:
    fake = rig.fake
    fake.counts = [I32_MAX - 10, I32_MIN + 10, 0, 0]
    first = cycle(rig, 0)
    # axis 0 moves +25 across +2^31-1 -> -2^31; axis 1 moves -25 the other way
    fake.counts = [I32_MIN + 14, I32_MAX - 14, 0, 0]
    second = cycle(rig, 1)
    assert second.raw_counts[:2] == (I32_MIN + 14, I32_MAX - 14)
    assert second.counts[0] - first.counts[0] == 25
    assert second.counts[1] - first.counts[1] == -25
    assert second.counts[0] == I32_MAX + 15
    assert second.y[0] == pytest.approx((I32_MAX + 15 - X_ZERO_COUNT) / COUNTS_PER_M)


def test_card_time_wraps_around_u32(rig: Rig) -> None:
    fake = rig.fake
    fake.card_time_us = 2**32 - 2_000
    fake.time_step_us = 5_000
    first = cycle(rig, 0)
    second = cycle(rig, 1)  # the card sends 3000 µs: wrapped
    assert fake.card_time_us == 8_000
    assert first.card_time_s == pytest.approx((2**32 - 2_000) * 1e-6)
    assert second.card_time_s - first.card_time_s == pytest.approx(5_000e-6)


def test_seq_is_k_modulo_65536(rig: Rig) -> None:
    fb = cycle(rig, 65_536 * 3 + 17)
    assert fb.seq == 17
    assert fb.k == 65_536 * 3 + 17
    assert rig.fake.received_of(m.Sync) == [m.Sync(17)]


def test_stale_and_foreign_frames_are_dropped_and_counted(rig: Rig) -> None:
    fake = rig.fake
    fake.counts = [X_ZERO_COUNT, 0, 0, 0]
    k = 10
    # a late set of cycle 9 and a whole set of node 2 with the *same* seq as ours
    inject = [
        encode(m.AxisFeedback(0, 999_999, k - 1, m.StatusFlags(0), m.FaultCode.NONE), 1),
        encode(m.FeedbackTime(k - 1, 1, 7, m.CardState.READY), 1),
        encode(m.AxisFeedback(0, 888_888, k, m.StatusFlags(0), m.FaultCode.NONE), 2),
        encode(m.FeedbackTime(k, 1, 7, m.CardState.READY), 2),
    ]
    fake.inject_before_feedback = list(inject)
    fb = cycle(rig, k)
    assert fb.raw_counts[0] == X_ZERO_COUNT
    assert fb.y[0] == 0.0
    stats = rig.card.stats
    assert stats.stale == 2
    assert stats.foreign == 2
    assert stats.frames_rx == 5 + 4


def test_malformed_frame_is_counted_and_the_run_continues(
    rig: Rig, caplog: pytest.LogCaptureFixture
) -> None:
    rig.fake.inject_before_feedback = [(0x101, b"\x01\x02\x03")]  # AxisFeedback 0, DLC 3
    with caplog.at_level(logging.WARNING, logger="drivers.framed"):
        fb = cycle(rig, 3)
    assert fb.k == 3
    assert rig.card.stats.malformed == 1
    assert any("malformed" in r.getMessage() for r in caplog.records)
    assert cycle(rig, 4).k == 4


def test_missing_axis_frame_times_out(rig: Rig) -> None:
    rig.fake.skip_axes = {2}
    with pytest.raises(CardTimeout, match=r"missing axes \[2\]"):
        cycle(rig, 8, timeout_s=0.02)
    assert rig.card.stats.timeouts == 1
    rig.fake.skip_axes = set()
    assert cycle(rig, 9).k == 9  # the next cycle is fine again


def test_feedback_time_before_the_last_axis_still_completes(rig: Rig) -> None:
    rig.fake.time_frame_early = True
    rig.fake.counts[3] = 42
    assert cycle(rig, 2).raw_counts[3] == 42


def test_no_feedback_at_all_times_out(rig: Rig) -> None:
    rig.fake.respond_sync = False
    with pytest.raises(CardTimeout, match="no FeedbackTime"):
        cycle(rig, 0, timeout_s=0.01)


def test_read_feedback_without_peer() -> None:
    channel = new_channel()
    fake = FakeCard(can.Bus(interface="virtual", channel=channel))
    card = CanCard(can.Bus(interface="virtual", channel=channel), AXES, ack_timeout_s=0.01)
    try:
        fake.counts[0] = X_ZERO_COUNT + 250
        fake.send_feedback(seq=4)  # queued before the host waits: no peer needed
        fb = card.read_feedback(4, timeout_s=0.1)
        assert fb.y[0] == pytest.approx(0.025)
        assert fake.polls == 0
    finally:
        card.close()
        fake.close()


def test_reboot_is_reported_by_the_boot_counter(rig: Rig) -> None:
    rig.card.handshake(timeout_s=0.05)
    cycle(rig, 0)
    assert not rig.card.rebooted
    rig.fake.boot_counter = 8
    assert cycle(rig, 1).boot_counter == 8
    assert rig.card.rebooted


# --- side channels -------------------------------------------------------------------


def test_fault_events_and_heartbeats_are_kept(rig: Rig) -> None:
    event = m.FaultEvent(1, m.FaultCode.LIMIT_MAX, 123)
    beat = m.CardHeartbeat(5, m.CardState.FAULT, 0x2, 7)
    rig.fake.inject_before_feedback = [encode(event, 1), encode(beat, 1)]
    cycle(rig, 0)
    assert rig.card.last_card_heartbeat == beat
    assert rig.card.fault_events == [event]
    assert rig.card.take_fault_events() == [event]
    assert rig.card.take_fault_events() == []


def test_host_heartbeat_counter_wraps(rig: Rig) -> None:
    for _ in range(257):
        rig.card.heartbeat()
    rig.fake.poll()
    counters = [b.counter for b in rig.fake.received_of(m.HostHeartbeat)]
    assert counters == [*range(256), 0]


def test_tap_sees_rx_and_tx(rig: Rig) -> None:
    cycle(rig, 1)
    rig.card.command(1, 0.5)
    tx = [(arb, data) for d, _, arb, data in rig.frames if d == "tx"]
    rx = [arb for d, _, arb, _ in rig.frames if d == "rx"]
    assert tx == [
        encode(m.Sync(1), 1),
        encode(m.Command(1, 0, m.CommandMode.ACCELERATION, 500_000), 1),
    ]
    assert rx == [0x101, 0x111, 0x121, 0x131, 0x141]
    assert all(isinstance(f[3], bytes) for f in rig.frames)
    assert rig.card.stats.frames_tx == 2
    assert rig.card.stats.frames_rx == 5


def test_peer_is_polled_in_the_same_thread(rig: Rig) -> None:
    threads_before = threading.active_count()
    for k in range(20):
        cycle(rig, k)
    assert rig.fake.polls >= 20
    assert threading.active_count() == threads_before


def test_many_cycles_in_lockstep(rig: Rig) -> None:
    rig.fake.counts = [X_ZERO_COUNT, 0, 0, 0]
    for k in range(2_000):
        rig.fake.counts[0] += 7
        fb = cycle(rig, k)
        rig.card.command(k, 0.0)
    assert fb.counts[0] == X_ZERO_COUNT + 7 * 2_000
    assert rig.card.stats.stale == rig.card.stats.malformed == rig.card.stats.timeouts == 0


# --- lifecycle --------------------------------------------------------------------------------


def test_close_is_idempotent_and_sends_one_disable(rig: Rig) -> None:
    rig.card.close()
    rig.card.close()
    assert rig.card.closed
    assert rig.fake.received_of(m.AxisEnable) == [m.AxisEnable(m.AXIS_MASK_ALL, 0)]
    with pytest.raises(CardError, match="closed"):
        rig.card.sync(0)


def test_close_never_raises_when_the_card_is_silent(rig: Rig) -> None:
    rig.fake.respond_acks = False
    rig.card.close()
    assert rig.card.closed
    assert rig.fake.received_of(m.AxisEnable) == [m.AxisEnable(m.AXIS_MASK_ALL, 0)]


def test_close_shuts_an_owned_bus_but_not_a_borrowed_one() -> None:
    channel = new_channel()
    fake = FakeCard(can.Bus(interface="virtual", channel=channel))
    owned = can.Bus(interface="virtual", channel=channel)
    borrowed = can.Bus(interface="virtual", channel=channel)
    try:
        CanCard(owned, AXES, peer=fake, owns_bus=True).close()
        CanCard(borrowed, AXES, peer=fake, owns_bus=False).close()
        with pytest.raises(can.CanOperationError):
            owned.send(can.Message(arbitration_id=0x7, data=b"", is_extended_id=False))
        borrowed.send(can.Message(arbitration_id=0x7, data=b"", is_extended_id=False))
    finally:
        borrowed.shutdown()
        owned.shutdown()
        fake.close()


def test_context_manager_closes_and_disables() -> None:
    channel = new_channel()
    fake = FakeCard(can.Bus(interface="virtual", channel=channel))
    try:
        with CanCard(can.Bus(interface="virtual", channel=channel), AXES, peer=fake) as card:
            card.handshake(timeout_s=0.05)
            card.enable(0x1)
        assert card.closed
        assert fake.received_of(m.AxisEnable) == [
            m.AxisEnable(0x1, 1),
            m.AxisEnable(m.AXIS_MASK_ALL, 0),
        ]
    finally:
        fake.close()


def test_bad_construction() -> None:
    channel = new_channel()
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with pytest.raises(ValueError):
            CanCard(bus, [], owns_bus=False)
        with pytest.raises(ValueError):
            CanCard(bus, AXES, node_id=0, owns_bus=False)
        with pytest.raises(ValueError):
            AxisConfig("x", "deg", 1.0)  # type: ignore[arg-type]
        with pytest.raises(ValueError):
            AxisConfig("x", "m", 0.0)
    finally:
        bus.shutdown()

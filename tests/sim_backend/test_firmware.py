"""Tests of sim_backend.firmware.CardFirmware as a pure state machine (no bus): its frames
(handshake, feedback, enable, e-stop, bad input). The state machine below them (watchdog,
limit switches, heartbeat, reboot, time) is test_firmware_core.py."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import can_id, decode, encode
from firmware_protocol import messages as m
from sim_backend.firmware import CardFirmware
from sim_backend.params import (
    EncoderParams,
    PlantParams,
    SimParams,
)
from tests.sim_backend.sim_fixtures import (
    CART_MASS_KG,
    POLE_CPR,
    VEL,
    Host,
    feedback,
    make_params,
)

# --- handshake ---------------------------------------------------------------------


def test_hello_reply_defaults() -> None:
    host = Host(CardFirmware(make_params()))
    assert host.send(m.Hello(1, 0)) == [
        m.HelloReply(
            proto_major=m.PROTOCOL_VERSION[0],
            proto_minor=m.PROTOCOL_VERSION[1],
            fw_major=1,
            fw_minor=1,
            fw_patch=0,
            axis_count=4,
            boot_counter=1,
        )
    ]


def test_hello_reply_overrides_and_no_state_change() -> None:
    fw = CardFirmware(
        make_params(), protocol_version=(2, 3), fw_version=(4, 5, 6), boot_counter=200
    )
    host = Host(fw)
    before = fw.state
    # The card answers with its own version whatever the host speaks (§6.1).
    for hello in (m.Hello(1, 0), m.Hello(9, 9)):
        assert host.send(hello) == [m.HelloReply(2, 3, 4, 5, 6, 4, 200)]
    assert fw.state is before is m.CardState.READY


def test_bad_constructor_arguments() -> None:
    p = make_params()
    with pytest.raises(ValueError):
        CardFirmware(p, node_id=0)
    with pytest.raises(ValueError):
        CardFirmware(p, protocol_version=(256, 0))
    with pytest.raises(ValueError):
        CardFirmware(p, boot_counter=-1)
    with pytest.raises(ValueError):
        CardFirmware(p, watchdog_timeout_ms=5)
    with pytest.raises(ValueError):
        CardFirmware(p, initial_state=(1.0, 2.0, 3.0))


# --- feedback ----------------------------------------------------------------------


def test_sync_answers_four_axes_then_time_with_same_seq() -> None:
    fw = CardFirmware(make_params(), node_id=3)
    frames = fw.handle(*encode(m.Sync(65535), 3), 0.0)
    assert [arb for arb, _ in frames] == [can_id(0x10 + a, 3) for a in range(4)] + [can_id(0x14, 3)]
    msgs = [decode(*f)[1] for f in frames]
    axes, ft = feedback(msgs)
    assert [a.axis for a in axes] == [0, 1, 2, 3]
    assert {a.seq for a in axes} == {65535} and ft.seq == 65535
    assert ft.boot_counter == 1 and ft.state is m.CardState.READY and ft.card_time_us == 0


def test_encoder_counts_from_the_initial_state() -> None:
    # x = 0.1 m, theta = 0.2 rad, offsets (+100, -7), no noise:
    # axis 0 = floor(0.1 * 40000) + 100 = 4100
    # axis 1 = floor(0.2 * 10000 / (2 pi)) - 7 = floor(318.31) - 7 = 311
    fw = CardFirmware(make_params(offsets=(100, -7)), initial_state=(0.1, 0.0, [0.2], [0.0]))
    axes, _ = feedback(Host(fw).sync())
    assert [a.count for a in axes] == [4100, 311, 0, 0]
    assert all(a.status == m.StatusFlags(0) and a.fault is m.FaultCode.NONE for a in axes)


def test_velocity_command_sets_the_servo_reference_in_si() -> None:
    fw = CardFirmware(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.enable()
    for _ in range(200):  # 1 s: the rate limiter (15 m/s^2) reaches 0.2 m/s in 13 ms
        host.sync()
        host.command(0.2, VEL)
    truth = fw.truth()
    assert 0.15 < truth.x_m < 0.2  # about 0.2 m/s * 1 s, less the start-up lag
    assert truth.v_ref_mps == pytest.approx(0.2, abs=1e-9)
    assert truth.xdot_mps == pytest.approx(0.2, abs=0.02)


# --- e-stop, enable, clear ----------------------------------------------------------


def test_estop_latches_every_axis_until_clear() -> None:
    fw = CardFirmware(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.enable()
    for _ in range(3):
        host.sync()
        host.command(1.0)
    frames = host.send(m.EStop(7))
    assert frames == [m.FaultEvent(a, m.FaultCode.ESTOP, 10_000) for a in range(4)] + [
        m.Ack(0x01, m.AckResult.OK, 0x0F)
    ]
    assert not fw.drive_enabled and fw.fault_mask == 0x0F
    host.command(1.0)  # ignored
    axes, ft = feedback(host.sync())
    for a in axes:
        assert a.status == m.StatusFlags.ESTOP | m.StatusFlags.FAULT
        assert a.fault is m.FaultCode.ESTOP
    assert ft.state is m.CardState.FAULT
    assert fw.truth().drive_enabled is False
    assert any(e.kind == "estop" and "reason=7" in e.message for e in fw.events)
    assert host.enable() == m.Ack(0x22, m.AckResult.FAULT_ACTIVE, 1)
    assert host.send(m.ClearFault(0x0F)) == [m.Ack(0x23, m.AckResult.OK, 0x0F)]
    assert fw.state is m.CardState.READY and fw.fault_mask == 0
    assert host.enable() == m.Ack(0x22, m.AckResult.OK, 1)
    assert fw.state is m.CardState.RUNNING


def test_enable_rules() -> None:
    fw = CardFirmware(make_params())
    host = Host(fw)
    # Axes 1..3 carry encoders only: no drive to enable (all or nothing).
    assert host.enable(0b0110) == m.Ack(0x22, m.AckResult.REJECTED, 0b0110)
    assert host.enable(0b0011) == m.Ack(0x22, m.AckResult.REJECTED, 0b0010)
    assert not fw.drive_enabled
    # Disable is always accepted.
    assert host.send(m.AxisEnable(0x0F, 0)) == [m.Ack(0x22, m.AckResult.OK, 0x0F)]
    # A latched fault blocks enabling.
    (event,) = fw.inject_fault(0, m.FaultCode.DRIVE, "over-current")
    assert decode(*event)[1] == m.FaultEvent(0, m.FaultCode.DRIVE, 0)
    assert host.enable() == m.Ack(0x22, m.AckResult.FAULT_ACTIVE, 1)
    assert not fw.drive_enabled and fw.state is m.CardState.FAULT
    assert any(e.kind == "drive" and "over-current" in e.message for e in fw.events)


def test_commands_ignored_unless_enabled() -> None:
    fw = CardFirmware(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.sync()
    host.command(5.0)
    host.command(5.0, axis=2)
    assert fw.stats.ignored_commands == 2 and fw.stats.commands == 2
    for _ in range(20):
        host.sync()
    assert abs(fw.truth().x_m) < 1e-12  # the cart never moved (sin(pi) != 0 exactly)
    # After enabling, the old setpoint is gone: zero until the first Command (§6.3).
    host.enable()
    for _ in range(20):
        host.sync()
    assert fw.truth().v_ref_mps == pytest.approx(0.0, abs=1e-12)


# --- bad input ------------------------------------------------------------------------


def test_malformed_and_foreign_frames_are_counted_not_raised() -> None:
    fw = CardFirmware(make_params())
    sync_id = can_id(0x02, 1)
    assert fw.handle(sync_id, b"\x01\x02\x03", 0.0) == []  # wrong DLC
    assert fw.handle(can_id(0x02, 2), b"\x01\x00", 0.0) == []  # another card
    assert fw.handle(0x800, b"", 0.0) == []  # not an 11-bit id
    assert fw.handle(0x020, b"\x01\x00", 0.0) == []  # node 0 is never ours
    # Malformed acked requests are answered BAD_ARGUMENT (§6.3, §6.6).
    (ack,) = fw.handle(can_id(0x24, 1), struct.pack("<H", 5), 0.0)
    assert decode(*ack)[1] == m.Ack(0x24, m.AckResult.BAD_ARGUMENT, 0)
    (ack,) = fw.handle(can_id(0x22, 1), bytes([1, 2]), 0.0)
    assert decode(*ack)[1] == m.Ack(0x22, m.AckResult.BAD_ARGUMENT, 0)
    # An unknown request is rejected (§3.12).
    (ack,) = fw.handle(can_id(0x40, 1), b"", 0.0)
    assert decode(*ack)[1] == m.Ack(0x40, m.AckResult.REJECTED, 0)
    # A card-to-host frame with our id is never answered.
    assert fw.handle(*encode(m.CardHeartbeat(0, m.CardState.READY, 0, 1), 1), 0.0) == []
    s = fw.stats
    assert (s.frames_rx, s.malformed, s.foreign, s.ignored_frames, s.syncs) == (8, 4, 3, 1, 0)
    assert not fw.drive_enabled and fw.time_s == 0.0


@settings(max_examples=300, deadline=None)
@given(
    arb_id=st.integers(min_value=0, max_value=0x7FF),
    data=st.binary(max_size=8),
)
def test_any_frame_gives_only_valid_answers(arb_id: int, data: bytes) -> None:
    fw = CardFirmware(make_params())
    for out_id, out_data in fw.handle(arb_id, data, 0.0):
        node, msg = decode(out_id, out_data)
        assert node == 1
        assert msg.DIRECTION is m.Direction.C2H
    assert fw.stats.frames_rx == 1


def test_double_rig_reports_both_links() -> None:
    single = make_params()
    link = single.plant.links[0]
    plant = PlantParams(CART_MASS_KG, (link, link))
    enc = (*single.encoders, EncoderParams(POLE_CPR))
    params = SimParams(plant, single.servo, single.rail, enc, kind="double")
    fw = CardFirmware(params, initial_state=(0.0, 0.0, [0.1, -0.2], [0.0, 0.0]))
    axes, _ = feedback(Host(fw).sync())
    # floor(0.1 * 1591.55) = 159, floor(-0.2 * 1591.55) = floor(-318.31) = -319
    assert [a.count for a in axes] == [0, 159, -319, 0]

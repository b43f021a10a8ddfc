"""Conformance of the card firmware to PROTOCOL.md, run against both implementations.

Every test here gets a factory ``make_fw`` for the Python card
(:class:`sim_backend.firmware.CardFirmware`) and for the C card
(:class:`sim_backend.c_firmware.CFirmware`, the portable C state machine of
``firmware_protocol/c``), and holds each to the same expected frames. Only the public
interface is used: ``handle``, ``advance_to``, ``reboot``, ``inject_fault``, the
accessors, the fault plan's injector, the physics for an operator's push. The
differential tests at the end feed both the same frames (random ones, a closed loop,
injected faults) and require the same answers byte for byte.
"""

from __future__ import annotations

import functools
import logging
import math
import struct
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol import can_id, decode, encode
from firmware_protocol import messages as m
from sim_backend.c_firmware import CFirmware
from sim_backend.c_sim import CSim
from sim_backend.faults import RxVerdict
from sim_backend.firmware import CardFirmware
from tests.sim_backend.sim_fixtures import (
    LIMIT_SWITCH_M,
    PERIOD_S,
    Host,
    fault_events,
    feedback,
    make_params,
)

ACC = m.CommandMode.ACCELERATION
VEL = m.CommandMode.VELOCITY
OK, REJECTED, BAD_ARGUMENT, FAULT_ACTIVE = (
    m.AckResult.OK,
    m.AckResult.REJECTED,
    m.AckResult.BAD_ARGUMENT,
    m.AckResult.FAULT_ACTIVE,
)

Factory = Callable[..., Any]

FIRMWARES = ["python", "c", "csim"]


def _factory(name: str, request: pytest.FixtureRequest) -> Factory:
    if name == "python":
        return CardFirmware
    if name == "csim":
        return functools.partial(CSim, library=request.getfixturevalue("c_sim_library"))
    return functools.partial(CFirmware, library=request.getfixturevalue("c_library"))


@pytest.fixture(params=FIRMWARES)
def make_fw(request: pytest.FixtureRequest) -> Factory:
    """A constructor of the card firmware under test (CardFirmware's signature)."""
    return _factory(request.param, request)


@pytest.fixture(params=["c", "csim"])
def both(request: pytest.FixtureRequest) -> tuple[Factory, Factory]:
    """The Python firmware's constructor and the C firmware's (on the Python plant, or the
    compiled sim), for the differential tests."""
    return _factory("python", request), _factory(request.param, request)


# --- handshake (PROTOCOL.md §6.1) -----------------------------------------------------


def test_hello_reply_defaults(make_fw: Factory) -> None:
    host = Host(make_fw(make_params()))
    assert host.send(m.Hello(1, 0)) == [m.HelloReply(1, 1, 1, 1, 0, 4, 1)]


def test_hello_reply_is_the_cards_own_version_and_changes_nothing(make_fw: Factory) -> None:
    fw = make_fw(make_params(), protocol_version=(2, 3), fw_version=(4, 5, 6), boot_counter=200)
    host = Host(fw)
    for hello in (m.Hello(1, 0), m.Hello(9, 9), m.Hello(0, 255)):
        assert host.send(hello) == [m.HelloReply(2, 3, 4, 5, 6, 4, 200)]
    assert fw.state is m.CardState.READY and fw.fault_mask == 0 and not fw.drive_enabled
    # Hello in RUNNING and in FAULT changes nothing either.
    host.enable()
    assert host.send(m.Hello())[0] == m.HelloReply(2, 3, 4, 5, 6, 4, 200)
    assert fw.state is m.CardState.RUNNING
    host.send(m.EStop())
    host.send(m.Hello())
    assert fw.state is m.CardState.FAULT


def test_bad_constructor_arguments(make_fw: Factory) -> None:
    p = make_params()
    for kw in (
        {"node_id": 0},
        {"node_id": 16},
        {"protocol_version": (256, 0)},
        {"fw_version": (1, 2)},
        {"boot_counter": -1},
        {"watchdog_timeout_ms": 5},
        {"watchdog_timeout_ms": 60_001},
        {"initial_state": (1.0, 2.0, 3.0)},
        {"initial_state": 0.1, "initial_angle_rad": 0.2},
    ):
        with pytest.raises(ValueError):
            make_fw(p, **kw)


# --- SYNC latching (§5) -------------------------------------------------------------


def test_sync_answers_four_axes_then_time_with_same_seq(make_fw: Factory) -> None:
    fw = make_fw(make_params(node_id=3))
    frames = fw.handle(*encode(m.Sync(65535), 3), 0.0)
    assert [arb for arb, _ in frames] == [can_id(0x10 + a, 3) for a in range(4)] + [can_id(0x14, 3)]
    axes, ft = feedback([decode(*f)[1] for f in frames])
    assert [a.axis for a in axes] == [0, 1, 2, 3]
    assert {a.seq for a in axes} == {65535}
    assert ft == m.FeedbackTime(65535, 0, 1, m.CardState.READY)


def test_encoder_counts_latched_from_the_plant(make_fw: Factory) -> None:
    # floor(0.1 * 40000) + 100 = 4100; floor(0.2 * 10000 / (2 pi)) - 7 = 311
    fw = make_fw(make_params(offsets=(100, -7)), initial_state=(0.1, 0.0, [0.2], [0.0]))
    axes, _ = feedback(Host(fw).sync())
    assert [a.count for a in axes] == [4100, 311, 0, 0]
    assert all(a.status == m.StatusFlags(0) and a.fault is m.FaultCode.NONE for a in axes)


def test_lockstep_latches_exactly_one_period_apart(make_fw: Factory) -> None:
    fw = make_fw(make_params(offsets=(13, 0)), initial_state=0.3)
    host = Host(fw)
    for k in range(70):
        axes, ft = feedback(host.sync())
        assert ft.card_time_us == 5000 * k
        truth = fw.truth_for(k)
        assert truth is not None and truth.t_s == pytest.approx(k * PERIOD_S, abs=1e-12)
        # both axes latched at that one instant
        assert axes[0].count == math.floor(truth.x_m * 40_000.0) + 13
        assert axes[1].count == math.floor(truth.theta_rad[0] * 10_000.0 / (2 * math.pi))
    assert fw.truth_for(5) is None and fw.truth_for(6) is not None  # the last 64
    # Other frames do not move time in lockstep.
    host.send(m.Hello(), now_s=123.0)
    host.send(m.HostHeartbeat(1), now_s=456.0)
    assert fw.time_s == pytest.approx(69 * PERIOD_S)
    assert fw.last_host_heartbeat == 1


def test_seq_wraps_and_any_seq_is_answered(make_fw: Factory) -> None:
    host = Host(make_fw(make_params()))
    for seq in (65534, 65535, 0, 1, 12345):
        axes, ft = feedback(host.send(m.Sync(seq)))
        assert ft.seq == seq and all(a.seq == seq for a in axes)


# --- command watchdog (§6.6) ----------------------------------------------------------


@pytest.mark.parametrize("timeout_ms", [None, 10, 37, 50, 1000])
def test_watchdog_trips_timeout_after_the_enable(make_fw: Factory, timeout_ms: int | None) -> None:
    fw = make_fw(make_params(), initial_state=math.pi)
    host = Host(fw)
    if timeout_ms is not None:
        assert host.send(m.SetWatchdog(timeout_ms)) == [m.Ack(0x24, OK, 0)]
    expected_ms = 100 if timeout_ms is None else timeout_ms
    assert fw.watchdog_timeout_ms == expected_ms
    assert host.enable() == m.Ack(0x22, OK, 1)
    k_trip = math.ceil(expected_ms / 5)
    for k in range(k_trip):
        axes, ft = feedback(host.sync())
        assert axes[0].status == m.StatusFlags.ENABLED, k
        assert ft.state is m.CardState.RUNNING
    frames = host.sync()
    (event,) = fault_events(frames)
    assert event == m.FaultEvent(0, m.FaultCode.WATCHDOG, expected_ms * 1000)
    axes, ft = feedback(frames)
    assert axes[0].status == m.StatusFlags.WATCHDOG | m.StatusFlags.FAULT
    assert axes[0].fault is m.FaultCode.WATCHDOG and ft.state is m.CardState.FAULT
    assert not fw.drive_enabled
    (ev,) = [e for e in fw.events if e.kind == "watchdog"]
    assert ev.t_s == pytest.approx(expected_ms / 1000)
    # Latched until ClearFault: Commands do not revive it, enabling is refused.
    for _ in range(3):
        host.command(1.0)
        axes, _ = feedback(host.sync())
        assert axes[0].fault is m.FaultCode.WATCHDOG
    assert host.enable() == m.Ack(0x22, FAULT_ACTIVE, 1)
    assert host.send(m.ClearFault(1)) == [m.Ack(0x23, OK, 1)]
    axes, ft = feedback(host.sync())
    assert axes[0].fault is m.FaultCode.NONE and ft.state is m.CardState.READY
    assert host.enable() == m.Ack(0x22, OK, 1)


def test_watchdog_fed_by_any_command_not_by_sync(make_fw: Factory) -> None:
    fw = make_fw(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.send(m.SetWatchdog(50))
    host.enable()
    for k in range(300):
        axes, _ = feedback(host.sync())
        assert axes[0].status == m.StatusFlags.ENABLED, k
        host.command(0.0, axis=0 if k % 2 else 1)  # axis 1 has no drive: still feeds it
    assert fw.stats.ignored_commands == 150 and fw.stats.commands == 300
    # Last Command after Sync 299 (t = 1.495 s): trip at 1.545 s, i.e. at Sync 309.
    for _ in range(9):
        assert fault_events(host.sync()) == []
    (event,) = fault_events(host.sync())
    assert event == m.FaultEvent(0, m.FaultCode.WATCHDOG, 1_545_000)


def test_set_watchdog_keeps_the_running_deadline(make_fw: Factory) -> None:
    fw = make_fw(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.enable()  # deadline t = 100 ms
    host.sync()
    host.send(m.SetWatchdog(20))  # from the next Command on
    for _ in range(19):
        assert fault_events(host.sync()) == []  # t = 95 ms
    (event,) = fault_events(host.sync())
    assert event.card_time_us == 100_000
    host.send(m.ClearFault(1))
    host.enable()  # t = 100 ms, now with 20 ms
    for _ in range(3):
        assert fault_events(host.sync()) == []
    (event,) = fault_events(host.sync())
    assert event.card_time_us == 120_000


def test_watchdog_in_real_time_between_frames(make_fw: Factory) -> None:
    fw = make_fw(make_params(), lockstep=False)
    host = Host(fw)
    _axes, ft = feedback(host.send(m.Sync(0), now_s=0.0123))
    assert ft.card_time_us == 12_000  # whole 1 ms sub-steps
    assert host.send(m.AxisEnable(1, 1), now_s=0.02) == [m.Ack(0x22, OK, 1)]
    frames = [decode(*f)[1] for f in fw.advance_to(0.25)]
    assert frames == [
        m.CardHeartbeat(0, m.CardState.RUNNING, 0, 1),
        m.FaultEvent(0, m.FaultCode.WATCHDOG, 120_000),
        m.CardHeartbeat(1, m.CardState.FAULT, 1, 1),
    ]
    assert fw.advance_to(0.1) == []  # never backwards
    with pytest.raises(ValueError):
        fw.advance_to(math.nan)


def test_watchdog_is_quiet_while_disabled(make_fw: Factory) -> None:
    fw = make_fw(make_params())
    frames = fw.advance_to(10.0) + Host(fw).sync()  # lockstep: advance_to is a no-op
    assert fault_events([decode(*f)[1] for f in frames[:-5]]) == []
    fw_rt = make_fw(make_params(), lockstep=False)
    beats = [decode(*f)[1] for f in fw_rt.advance_to(1.05)]
    assert beats == [m.CardHeartbeat(c, m.CardState.READY, 0, 1) for c in range(10)]


# --- enable, disable, commands (§6.3) -------------------------------------------------


def test_enable_rules(make_fw: Factory) -> None:
    fw = make_fw(make_params())
    host = Host(fw)
    assert host.enable(0b0110) == m.Ack(0x22, REJECTED, 0b0110)  # no drive on axes 1, 2
    assert host.enable(0b0011) == m.Ack(0x22, REJECTED, 0b0010)  # all or nothing
    assert not fw.drive_enabled
    assert host.send(m.AxisEnable(0, 1)) == [m.Ack(0x22, OK, 0)]
    assert not fw.drive_enabled
    assert host.send(m.AxisEnable(0x0F, 0)) == [m.Ack(0x22, OK, 0x0F)]  # disable: always
    (event,) = fw.inject_fault(0, m.FaultCode.DRIVE, "over-current")
    assert decode(*event)[1] == m.FaultEvent(0, m.FaultCode.DRIVE, 0)
    assert host.enable() == m.Ack(0x22, FAULT_ACTIVE, 1)
    assert not fw.drive_enabled and fw.state is m.CardState.FAULT
    assert any(e.kind == "drive" and "over-current" in e.message for e in fw.events)
    # a fault on an axis without a drive blocks enabling that axis only
    host.send(m.ClearFault(1))
    fw.inject_fault(2, m.FaultCode.DRIVE)
    assert host.enable(0b0001) == m.Ack(0x22, OK, 1)
    assert fw.state is m.CardState.FAULT and fw.drive_enabled  # FAULT: a latched fault


def test_enable_disable_and_state(make_fw: Factory) -> None:
    fw = make_fw(make_params(), initial_state=math.pi)
    host = Host(fw)
    assert fw.state is m.CardState.READY
    assert host.enable() == m.Ack(0x22, OK, 1)
    assert fw.state is m.CardState.RUNNING and fw.drive_enabled
    host.sync()  # the first Sync latches without advancing
    axes, ft = feedback(host.sync())
    assert fw.truth().drive_enabled  # the plant was driven during that period
    assert axes[0].status == m.StatusFlags.ENABLED and ft.state is m.CardState.RUNNING
    assert host.send(m.AxisEnable(1, 0)) == [m.Ack(0x22, OK, 1)]
    assert fw.state is m.CardState.READY and not fw.drive_enabled
    assert [e.kind for e in fw.events] == ["enable", "disable"]


def test_commands_ignored_unless_enabled_and_zero_after_enable(make_fw: Factory) -> None:
    fw = make_fw(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.send(m.SetWatchdog(1000))
    host.sync()
    host.command(5.0)
    host.command(5.0, axis=2)
    assert fw.stats.ignored_commands == 2 and fw.stats.commands == 2
    for _ in range(20):
        host.sync()
    assert abs(fw.truth().x_m) < 1e-12
    host.enable()
    for _ in range(20):
        host.sync()
    assert fw.truth().v_ref_mps == pytest.approx(0.0, abs=1e-12)  # zero until a Command
    for _ in range(200):
        host.sync()
        host.command(0.2, VEL)
    assert fw.truth().v_ref_mps == pytest.approx(0.2, abs=1e-9)  # SI = micro * 1e-6


# --- limit switches (§6.8, §6.5) ------------------------------------------------------


@pytest.mark.parametrize("sign", [+1, -1])
def test_limit_switch_disables_the_drive(make_fw: Factory, sign: int) -> None:
    fw = make_fw(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.enable()
    side = m.FaultCode.LIMIT_MAX if sign > 0 else m.FaultCode.LIMIT_MIN
    flag = m.StatusFlags.LIMIT_MAX if sign > 0 else m.StatusFlags.LIMIT_MIN
    k_trip = None
    for k in range(400):
        frames = host.sync()
        if fault_events(frames):
            k_trip = k
            break
        host.command(2.0 * sign)
    assert k_trip is not None and 118 <= k_trip <= 128
    (event,) = fault_events(frames)
    assert event.axis == 0 and event.fault is side
    axes, ft = feedback(frames)
    assert axes[0].fault is side and axes[0].status == flag | m.StatusFlags.FAULT
    assert ft.state is m.CardState.FAULT
    before, at = fw.truth_for(k_trip - 1), fw.truth_for(k_trip)
    assert sign * before.x_m < LIMIT_SWITCH_M <= sign * at.x_m
    # The latch instant is the first 1 ms sub-step on the switch.
    assert event.card_time_us % 1000 == 0
    assert (k_trip - 1) * 5000 < event.card_time_us <= k_trip * 5000
    for _ in range(100):
        host.sync()
    assert sign * fw.truth().x_m >= LIMIT_SWITCH_M
    assert host.send(m.ClearFault(1)) == [m.Ack(0x23, REJECTED, 1)]
    assert host.enable() == m.Ack(0x22, FAULT_ACTIVE, 1)
    fw.physics.set_state(0.0, 0.0, [math.pi], [0.0])  # an operator pushes it back
    assert host.send(m.ClearFault(1)) == [m.Ack(0x23, OK, 1)]
    assert host.enable() == m.Ack(0x22, OK, 1)


def test_limit_switch_seen_but_not_latched_while_disabled(make_fw: Factory) -> None:
    fw = make_fw(make_params(), initial_state=(0.38, 0.0, [math.pi], [0.0]))
    host = Host(fw)
    for _ in range(5):
        axes, ft = feedback(host.sync())
        assert axes[0].status == m.StatusFlags.LIMIT_MAX and axes[0].fault is m.FaultCode.NONE
    assert ft.state is m.CardState.READY
    # Enabling on the switch is allowed; the card trips at its next check.
    assert host.enable() == m.Ack(0x22, OK, 1)
    frames = host.sync()
    (event,) = fault_events(frames)
    # Syncs 0..4 latched t = 0..20 ms; the next period's first sub-step trips it.
    assert event == m.FaultEvent(0, m.FaultCode.LIMIT_MAX, 4 * 5000 + 1000)


@pytest.mark.parametrize("axis", [1, 2, 3])
def test_clear_fault_looks_at_the_axis_own_switch(make_fw: Factory, axis: int) -> None:
    """§6.5: a limit fault the port latched on axis 1..3 (which has no switches) is
    cleared while the cart's own switch of that direction is pressed; the cart's own
    fault is not (both firmwares once disagreed here: issue #19)."""
    fw = make_fw(make_params(), initial_state=(-0.38, 0.0, [math.pi], [0.0]))
    host = Host(fw)
    axes, _ = feedback(host.sync())
    assert axes[0].status & m.StatusFlags.LIMIT_MIN
    fw.inject_fault(axis, m.FaultCode.LIMIT_MIN)
    fw.inject_fault(0, m.FaultCode.LIMIT_MIN)
    assert fw.fault_mask == 1 | 1 << axis
    assert host.send(m.ClearFault(1 << axis)) == [m.Ack(0x23, OK, 1 << axis)]
    assert fw.faults[axis] is m.FaultCode.NONE
    assert host.send(m.ClearFault(1 | 1 << axis)) == [m.Ack(0x23, REJECTED, 1)]
    assert fw.faults[0] is m.FaultCode.LIMIT_MIN


# --- homing mode (§6.9, protocol 1.1) ---------------------------------------------------


def _drive_onto_the_switch(host: Host, sign: int, v_mps: float) -> list[m.Message]:
    """Velocity commands towards the ``sign`` switch until it trips; the tripping frames."""
    for _ in range(2000):
        frames = host.sync()
        if fault_events(frames):
            return frames
        host.command(sign * v_mps, VEL)
    raise AssertionError("no switch")


@pytest.mark.parametrize("sign", [+1, -1])
def test_homing_mode_drives_off_a_switch_only_away_from_it(make_fw: Factory, sign: int) -> None:
    fw = make_fw(make_params(), initial_state=math.pi)
    host = Host(fw)
    assert host.enable() == m.Ack(0x22, OK, 1)
    assert host.send(m.Homing(1, 1)) == [m.Ack(0x26, OK, 1)]
    side = m.FaultCode.LIMIT_MAX if sign > 0 else m.FaultCode.LIMIT_MIN
    flag = m.StatusFlags.LIMIT_MAX if sign > 0 else m.StatusFlags.LIMIT_MIN
    # 1 m/s asked, 0.1 m/s given: the speed bound of the mode
    frames = _drive_onto_the_switch(host, sign, 1.0)
    assert max(abs(fw.truth_for(k).xdot_mps) for k in range(host.k - 40, host.k)) <= 0.1001
    # the switch trips as always (§6.8)
    (event,) = fault_events(frames)
    assert event.fault is side and not fw.drive_enabled
    assert host.send(m.ClearFault(1)) == [m.Ack(0x23, REJECTED, 1)]
    # ... and the cart may be enabled on it, to back off; the fault stays latched meanwhile
    assert host.enable() == m.Ack(0x22, OK, 1)
    axes, ft = feedback(host.sync())
    assert axes[0].fault is side and ft.state is m.CardState.FAULT
    assert axes[0].status == m.StatusFlags.ENABLED | flag | m.StatusFlags.FAULT
    # towards the switch: held (no new trip, the cart does not go further)
    x_on = fw.truth().x_m
    for _ in range(100):
        host.command(sign * 0.05, VEL)
        assert fault_events(host.sync()) == []
    assert sign * fw.truth().x_m <= sign * x_on + 1e-4 and fw.drive_enabled
    # away from it: the fault is released when the switch opens, the drive stays on
    for _ in range(200):
        host.command(-sign * 0.05, VEL)
        axes, ft = feedback(host.sync())
        if axes[0].fault is m.FaultCode.NONE:
            break
    assert axes[0].fault is m.FaultCode.NONE and ft.state is m.CardState.RUNNING
    assert axes[0].status == m.StatusFlags.ENABLED
    assert sign * fw.truth().x_m < LIMIT_SWITCH_M and fw.drive_enabled
    assert [e.kind for e in fw.events if e.kind in ("homing", "release")] == ["homing", "release"]
    assert host.send(m.Homing(1, 0)) == [m.Ack(0x26, OK, 1)]


def test_homing_mode_requests(make_fw: Factory) -> None:
    fw = make_fw(make_params(), initial_state=math.pi)
    host = Host(fw)
    # only axes with a drive; off is always accepted
    assert host.send(m.Homing(0b0110, 1)) == [m.Ack(0x26, REJECTED, 0b0110)]
    assert host.send(m.Homing(0b0111, 0)) == [m.Ack(0x26, OK, 0b0111)]
    # malformed: on = 2
    assert [decode(*f)[1] for f in fw.handle(can_id(0x26, 1), b"\x01\x02", 0.0)] == [
        m.Ack(0x26, BAD_ARGUMENT, 0)
    ]
    # without the mode a latched limit fault on a pressed switch refuses the enable
    fw2 = make_fw(make_params(), initial_state=(0.38, 0.0, [math.pi], [0.0]))
    h2 = Host(fw2)
    h2.sync()  # (the first Sync latches without advancing)
    h2.enable()
    assert fault_events(h2.sync()) and h2.enable() == m.Ack(0x22, FAULT_ACTIVE, 1)
    # ... and EStop ends the mode: after it, the enable on the switch is refused again
    assert h2.send(m.Homing(1, 1)) == [m.Ack(0x26, OK, 1)]
    assert h2.enable() == m.Ack(0x22, OK, 1)
    h2.send(m.EStop())
    h2.send(m.ClearFault(0x0F))
    h2.enable()
    assert fault_events(h2.sync()) and h2.enable() == m.Ack(0x22, FAULT_ACTIVE, 1)
    # ... and so does the host's disable (a session's end); the LIMIT_MAX fault is latched
    assert h2.send(m.Homing(1, 1)) == [m.Ack(0x26, OK, 1)]
    assert h2.enable() == m.Ack(0x22, OK, 1)
    h2.send(m.AxisEnable(1, 0))
    assert h2.enable() == m.Ack(0x22, FAULT_ACTIVE, 1)
    # an ACCELERATION command in the mode holds the cart (velocity 0)
    assert host.enable() == m.Ack(0x22, OK, 1)
    assert host.send(m.Homing(1, 1)) == [m.Ack(0x26, OK, 1)]
    for _ in range(100):
        host.sync()
        host.command(5.0, ACC)
    assert abs(fw.truth().xdot_mps) < 0.01 and abs(fw.truth().x_m) < 0.01


def test_a_protocol_1_0_card_rejects_the_homing_mode(make_fw: Factory) -> None:
    fw = make_fw(make_params(), protocol_version=(1, 0))
    host = Host(fw)
    assert host.send(m.Hello(1, 1))[0].proto_minor == 0
    assert host.send(m.Homing(1, 1)) == [m.Ack(0x26, REJECTED, 0)]


# --- e-stop and clear-fault (§6.4, §6.5) ------------------------------------------------


def test_estop_latches_every_axis_until_clear(make_fw: Factory) -> None:
    fw = make_fw(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.enable()
    for _ in range(3):
        host.sync()
        host.command(1.0)
    frames = host.send(m.EStop(7))
    assert frames == [m.FaultEvent(a, m.FaultCode.ESTOP, 10_000) for a in range(4)] + [
        m.Ack(0x01, OK, 0x0F)
    ]
    assert not fw.drive_enabled and fw.fault_mask == 0x0F
    host.command(1.0)
    axes, ft = feedback(host.sync())
    assert all(a.status == m.StatusFlags.ESTOP | m.StatusFlags.FAULT for a in axes)
    assert all(a.fault is m.FaultCode.ESTOP for a in axes) and ft.state is m.CardState.FAULT
    assert any(e.kind == "estop" and "reason=7" in e.message for e in fw.events)
    assert host.enable() == m.Ack(0x22, FAULT_ACTIVE, 1)
    assert host.send(m.ClearFault(0b0011)) == [m.Ack(0x23, OK, 0b0011)]
    assert fw.fault_mask == 0b1100 and fw.state is m.CardState.FAULT
    assert host.send(m.ClearFault(0x0F)) == [m.Ack(0x23, OK, 0x0F)]
    assert fw.state is m.CardState.READY and fw.fault_mask == 0
    assert not fw.drive_enabled  # clearing never enables
    assert host.enable() == m.Ack(0x22, OK, 1)


def test_estop_overwrites_a_latched_fault(make_fw: Factory) -> None:
    fw = make_fw(make_params())
    host = Host(fw)
    fw.inject_fault(0, m.FaultCode.DRIVE)
    host.send(m.EStop())
    assert fw.faults == (m.FaultCode.ESTOP,) * 4
    assert fw.stats.faults_latched == 5


def test_an_estop_is_one_warning_however_many_axes_and_repeats(
    make_fw: Factory, caplog: pytest.LogCaptureFixture
) -> None:
    """A host whose disable went unacknowledged sends an EStop every period: the card
    says so once (a warning), the other axes and the repeats at debug; its events and
    FaultEvent frames still name every axis every time."""
    fw = make_fw(make_params())
    host = Host(fw)
    host.enable()
    with caplog.at_level(logging.DEBUG, logger="sim_backend"):
        for _ in range(3):
            frames = host.send(m.EStop(1))
            assert len(fault_events(frames)) == 4
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "axis 0: ESTOP latched" in warnings[0].getMessage()
    assert sum("ESTOP latched" in r.getMessage() for r in caplog.records) == 12
    assert sum(e.kind == "estop" for e in fw.events) == 12
    # cleared, a new EStop is a new warning
    host.send(m.ClearFault(0x0F))
    caplog.clear()
    with caplog.at_level(logging.DEBUG, logger="sim_backend"):
        host.send(m.EStop(1))
    assert sum(r.levelno >= logging.WARNING for r in caplog.records) == 1


def test_clear_fault_of_healthy_axes_is_ok(make_fw: Factory) -> None:
    fw = make_fw(make_params())
    host = Host(fw)
    assert host.send(m.ClearFault(0)) == [m.Ack(0x23, OK, 0)]
    assert host.send(m.ClearFault(0x0F)) == [m.Ack(0x23, OK, 0x0F)]
    assert [e.kind for e in fw.events] == []


# --- heartbeat, reboot (§6.7, §6.2) ---------------------------------------------------


def test_heartbeat_every_100_ms_of_card_time(make_fw: Factory) -> None:
    host = Host(make_fw(make_params()))
    beats = []
    for k in range(61):
        frames = host.sync()
        for i, f in enumerate(frames):
            if isinstance(f, m.CardHeartbeat):
                beats.append((k, f))
                assert i == 0
    assert [k for k, _ in beats] == [20, 40, 60]
    assert [b for _, b in beats] == [m.CardHeartbeat(c, m.CardState.READY, 0, 1) for c in range(3)]


def test_heartbeat_carries_state_and_fault_mask(make_fw: Factory) -> None:
    fw = make_fw(make_params(), boot_counter=9)
    host = Host(fw)
    fw.inject_fault(3, m.FaultCode.BUS)
    beats = [f for _ in range(21) for f in host.sync() if isinstance(f, m.CardHeartbeat)]
    assert beats == [m.CardHeartbeat(0, m.CardState.FAULT, 0b1000, 9)]


def test_reboot_new_boot_counter_and_clean_state(make_fw: Factory) -> None:
    fw = make_fw(make_params(), boot_counter=255)
    host = Host(fw)
    host.send(m.SetWatchdog(1000))
    host.enable()
    for _ in range(10):
        host.sync()
    host.send(m.EStop())
    host.send(m.HostHeartbeat(5))
    fw.reboot()
    assert fw.boot_counter == 0
    assert fw.state is m.CardState.READY and fw.fault_mask == 0 and not fw.drive_enabled
    assert fw.watchdog_timeout_ms == 100 and fw.last_host_heartbeat is None
    assert fw.card_time_us == 0
    (reply,) = host.send(m.Hello())
    assert reply == m.HelloReply(1, 1, 1, 1, 0, 4, 0)
    axes, ft = feedback(host.sync())
    assert ft.card_time_us == 5000 and ft.boot_counter == 0
    assert all(a.fault is m.FaultCode.NONE for a in axes)
    assert fw.time_s == pytest.approx(10 * PERIOD_S)  # the plant goes on
    assert fw.events[-1].kind == "reboot"
    # the heartbeat restarts too: counter 0, 100 ms after the reboot
    beats = [f for _ in range(19) for f in host.sync() if isinstance(f, m.CardHeartbeat)]
    assert beats == [m.CardHeartbeat(0, m.CardState.READY, 0, 0)]


def test_reboot_disables_a_running_drive(make_fw: Factory) -> None:
    fw = make_fw(make_params(), initial_state=math.pi)
    host = Host(fw)
    host.enable()
    host.sync()
    host.command(1.0)
    fw.reboot()
    assert not fw.drive_enabled
    host.sync()
    assert fw.truth().drive_enabled is False


# --- malformed and foreign frames (§1, §4) ---------------------------------------------


def test_malformed_and_foreign_frames_are_counted_not_raised(make_fw: Factory) -> None:
    fw = make_fw(make_params())
    sync_id = can_id(0x02, 1)
    assert fw.handle(sync_id, b"\x01\x02\x03", 0.0) == []  # wrong DLC
    assert fw.handle(can_id(0x02, 2), b"\x01\x00", 0.0) == []  # another card
    assert fw.handle(0x800, b"", 0.0) == []  # not an 11-bit id
    assert fw.handle(0x020, b"\x01\x00", 0.0) == []  # node 0
    (ack,) = fw.handle(can_id(0x24, 1), struct.pack("<H", 5), 0.0)
    assert decode(*ack)[1] == m.Ack(0x24, BAD_ARGUMENT, 0)
    (ack,) = fw.handle(can_id(0x22, 1), bytes([1, 2]), 0.0)
    assert decode(*ack)[1] == m.Ack(0x22, BAD_ARGUMENT, 0)
    (ack,) = fw.handle(can_id(0x40, 1), b"", 0.0)
    assert decode(*ack)[1] == m.Ack(0x40, REJECTED, 0)
    assert fw.handle(*encode(m.CardHeartbeat(0, m.CardState.READY, 0, 1), 1), 0.0) == []
    s = fw.stats
    assert (s.frames_rx, s.malformed, s.foreign, s.ignored_frames, s.syncs) == (8, 4, 3, 1, 0)
    assert not fw.drive_enabled and fw.time_s == 0.0


@pytest.mark.parametrize(
    ("arb_id", "data", "answer"),
    [
        (can_id(0x01, 1), b"", m.Ack(0x01, BAD_ARGUMENT, 0)),  # EStop without reason
        (can_id(0x23, 1), b"\x10", m.Ack(0x23, BAD_ARGUMENT, 0)),  # mask bit 4
        (can_id(0x24, 1), struct.pack("<H", 60_001), m.Ack(0x24, BAD_ARGUMENT, 0)),
        (can_id(0x22, 1), b"\x01", m.Ack(0x22, BAD_ARGUMENT, 0)),  # short
        (can_id(0x18, 1), struct.pack("<HBBi", 0, 4, 0, 0), None),  # axis 4: dropped
        (can_id(0x18, 1), struct.pack("<HBBi", 0, 0, 2, 0), None),  # mode 2: dropped
        (can_id(0x20, 1), b"\x01", None),  # Hello, short: dropped, no answer
        (can_id(0x30, 1), b"", None),  # HostHeartbeat, short
        (can_id(0x7F, 1), b"", m.Ack(0x7F, REJECTED, 0)),  # unknown function
        (can_id(0x00, 1), b"\x00", m.Ack(0x00, REJECTED, 0)),  # reserved function 0
    ],
)
def test_malformed_requests_are_dropped(
    make_fw: Factory, arb_id: int, data: bytes, answer: m.Message | None
) -> None:
    fw = make_fw(make_params())
    Host(fw).enable()
    got = [decode(*f)[1] for f in fw.handle(arb_id, data, 0.0)]
    assert got == ([] if answer is None else [answer])
    assert fw.stats.malformed == 1
    assert fw.drive_enabled and fw.fault_mask == 0  # a malformed EStop does nothing
    assert fw.stats.commands == 0


def test_bad_payload_types_are_malformed(make_fw: Factory) -> None:
    fw = make_fw(make_params())
    assert fw.handle(can_id(0x02, 1), "ab", 0.0) == []  # type: ignore[arg-type]
    assert fw.handle(can_id(0x02, 1), b"\x00" * 9, 0.0) == []
    assert fw.stats.malformed == 2 and fw.stats.syncs == 0


# The fixtures are stateless constructors: sharing them between examples is fine.
_FIXTURES_OK = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]


@settings(max_examples=150, deadline=None, suppress_health_check=_FIXTURES_OK)
@given(arb_id=st.integers(0, 0x7FF), data=st.binary(max_size=8))
def test_any_frame_gives_only_valid_answers(make_fw: Factory, arb_id: int, data: bytes) -> None:
    fw = make_fw(make_params())
    for out_id, out_data in fw.handle(arb_id, data, 0.0):
        node, msg = decode(out_id, out_data)
        assert node == 1 and msg.DIRECTION is m.Direction.C2H
    assert fw.stats.frames_rx == 1


# --- the two firmwares, side by side --------------------------------------------------


def _h2c_frames() -> st.SearchStrategy[tuple[int, bytes]]:
    """Frames a host (or a broken host) might send: valid requests of every kind for
    node 1, some for node 2, and noise."""
    node1 = st.sampled_from(
        [
            m.Sync(0),
            m.Hello(),
            m.AxisEnable(1, 1),
            m.AxisEnable(1, 0),
            m.AxisEnable(0x0F, 1),
            m.ClearFault(0x0F),
            m.ClearFault(1),
            m.SetWatchdog(10),
            m.SetWatchdog(30),
            m.EStop(2),
            m.HostHeartbeat(7),
        ]
    ).map(lambda msg: encode(msg, 1))
    commands = st.builds(
        lambda axis, mode, sp: encode(m.Command(0, axis, mode, sp), 1),
        st.integers(0, 3),
        st.sampled_from(list(m.CommandMode)),
        st.integers(-20_000_000, 20_000_000),
    )
    syncs = st.integers(0, 0xFFFF).map(lambda seq: encode(m.Sync(seq), 1))
    noise = st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8))
    return st.one_of(syncs, syncs, commands, commands, node1, noise)


@settings(max_examples=60, deadline=None, suppress_health_check=_FIXTURES_OK)
@given(frames=st.lists(_h2c_frames(), max_size=150), lockstep=st.booleans())
def test_same_frames_same_answers(
    both: tuple[Factory, Factory], frames: list[tuple[int, bytes]], lockstep: bool
) -> None:
    py_fw, c_fw = (
        make(make_params(noise_counts=0.3), seed=5, initial_state=0.2, lockstep=lockstep)
        for make in both
    )
    for i, (arb_id, data) in enumerate(frames):
        now_s = 0.003 * i
        assert py_fw.handle(arb_id, data, now_s) == c_fw.handle(arb_id, data, now_s), i
    assert py_fw.stats == c_fw.stats
    assert py_fw.truth() == c_fw.truth()
    assert (py_fw.state, py_fw.faults, py_fw.watchdog_timeout_ms) == (
        c_fw.state,
        c_fw.faults,
        c_fw.watchdog_timeout_ms,
    )
    assert [(e.t_s, e.kind) for e in py_fw.events] == [(e.t_s, e.kind) for e in c_fw.events]


def _closed_loop(fw: Any, cycles: int) -> tuple[list[bytes], list[tuple[int, bytes]]]:
    """A cart position servo on the encoder counts, hanging pendulum swinging: the
    commands depend on the feedback, so any difference in the card shows up in them."""
    commands: list[bytes] = []
    card_frames: list[tuple[int, bytes]] = []
    card_frames += fw.handle(*encode(m.SetWatchdog(50), 1))
    card_frames += fw.handle(*encode(m.AxisEnable(1, 1), 1))
    x_prev = None
    for k in range(cycles):
        frames = fw.handle(*encode(m.Sync(k & 0xFFFF), 1))
        card_frames += frames
        msgs = [decode(*f)[1] for f in frames]
        (ax0,) = [f for f in msgs if isinstance(f, m.AxisFeedback) and f.axis == 0]
        x = ax0.count / 40_000.0
        v = 0.0 if x_prev is None else (x - x_prev) / PERIOD_S
        x_prev = x
        x_ref = 0.15 * math.sin(2 * math.pi * 0.5 * k * PERIOD_S)
        u = 60.0 * (x_ref - x) - 12.0 * v
        cmd = encode(m.Command(k & 0xFFFF, 0, ACC, round(u * 1e6)), 1)
        commands.append(cmd[1])
        if k < cycles - 30:  # then fall silent: the watchdog ends it
            card_frames += fw.handle(*cmd)
    return commands, card_frames


def test_closed_loop_gives_the_same_commands_byte_for_byte(
    both: tuple[Factory, Factory],
) -> None:
    kw: dict[str, Any] = {"seed": 11, "initial_state": math.pi + 0.3}
    py_cmds, py_frames = _closed_loop(both[0](make_params(noise_counts=0.8), **kw), 1200)
    c_cmds, c_frames = _closed_loop(both[1](make_params(noise_counts=0.8), **kw), 1200)
    assert len(py_cmds) == 1200 and py_cmds == c_cmds
    assert py_frames == c_frames
    assert len({c for c in py_cmds}) > 1000  # the loop really moved
    watchdog = [decode(*f)[1] for f in py_frames if f[0] == can_id(0x03, 1)]
    assert watchdog == [m.FaultEvent(0, m.FaultCode.WATCHDOG, (1200 - 31) * 5000 + 50_000)]


@pytest.mark.parametrize(
    "spec",
    ["limit:t=0.5", "limit:t=0.5,side=min", "busoff:t=0.5", "reboot:t=0.5", "glitch:t=0.3"],
)
def test_faults_the_card_injects(both: tuple[Factory, Factory], spec: str) -> None:
    """The fault plan's card-side faults (limit switch, bus-off, reboot, encoder glitch)
    through the injector, as a node applies them, on both firmwares."""

    def run(make: Factory) -> tuple[list[Any], Any]:
        fw = make(make_params(), initial_state=math.pi, faults=[spec])
        inj = fw.fault_injector
        assert inj is not None
        out: list[Any] = []

        def send(msg: m.Message) -> None:
            frame = encode(msg, 1)
            verdict = inj.rx(fw, *frame, 0.0)
            answer = [] if verdict is RxVerdict.DROP else fw.handle(*frame, 0.0)
            out.extend(inj.tx(fw, answer, 0.0, verdict))

        send(m.SetWatchdog(1000))
        send(m.AxisEnable(1, 1))
        for k in range(200):
            send(m.Sync(k))
            send(m.Command(k, 0, ACC, 0))
        return out, fw

    (py_out, py_fw), (c_out, c_fw) = run(both[0]), run(both[1])
    assert py_out == c_out
    assert py_fw.stats == c_fw.stats
    assert [(e.t_s, e.kind, e.message) for e in py_fw.events] == [
        (e.t_s, e.kind, e.message) for e in c_fw.events
    ]
    kind = spec.split(":")[0]
    if kind in ("limit", "busoff"):
        assert not c_fw.drive_enabled and c_fw.state is m.CardState.FAULT
        expected = {"limit": m.FaultCode.LIMIT_MAX, "busoff": m.FaultCode.BUS}[kind]
        if "side=min" in spec:
            expected = m.FaultCode.LIMIT_MIN
        assert c_fw.faults[0] is expected
    if kind == "reboot":
        assert c_fw.boot_counter == 2 and not c_fw.drive_enabled

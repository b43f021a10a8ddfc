"""hil doctor against the simulated rig: each check passes, and fails with a hint."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from click.testing import CliRunner

from drivers.types import AxisStatus, Feedback
from firmware_protocol import CardState, FaultCode
from hil.cli.app import cli
from hil.rig.config import load_rig, with_assignments
from hil.rig.doctor import _status_check, run_doctor


def _by_name(checks):  # type: ignore[no-untyped-def]
    return {c.name: c for c in checks}


@pytest.mark.parametrize("rig_name", ["single", "double"])
def test_all_checks_pass_on_the_simulated_rig(rig_name: str) -> None:
    checks = run_doctor("vcan", load_rig(rig_name), cycles=10)
    # The latency verdict depends on the machine's load; its content does not.
    assert all(c.ok for c in checks if c.name != "feedback latency"), checks
    assert "10/10 SYNCs answered" in _by_name(checks)["feedback latency"].detail
    names = [c.name for c in checks]
    assert names[:3] == ["interface", "handshake", "feedback latency"]
    assert "limits and faults" in names


def test_miscalibrated_encoder_fails_with_hint() -> None:
    rig = load_rig("single")
    half_turn = int(rig.encoders[1].counts_per_unit * math.pi)  # reads ~0 instead of ~pi
    rig = with_assignments(rig, [("sim.encoder_offset_counts", [0, half_turn])])
    c = _by_name(run_doctor("vcan", rig, cycles=5))["theta encoder"]
    assert not c.ok and "zero_count" in c.hint


def test_cart_outside_the_rail_fails() -> None:
    rig = load_rig("single")
    off = int(rig.encoders[0].counts_per_unit * (rig.rail.soft_limit_m + 0.01))
    rig = with_assignments(rig, [("sim.encoder_offset_counts", [off, 0])])
    c = _by_name(run_doctor("vcan", rig, cycles=5))["cart position"]
    assert not c.ok and "middle of the rail" in c.hint


def test_handshake_mismatch_fails() -> None:
    checks = run_doctor(
        "vcan", load_rig("single"), cycles=5, sim_options={"protocol_version": (2, 0)}
    )
    assert checks[-1].name == "handshake" and not checks[-1].ok


def test_limit_switch_and_fault_are_reported() -> None:
    pressed = AxisStatus(False, False, True, False, False, FaultCode.LIMIT_MAX)
    ok = AxisStatus(False, False, False, False, False, FaultCode.NONE)
    fb = Feedback(
        k=0,
        seq=0,
        card_time_s=0.0,
        counts=(0,) * 4,
        raw_counts=(0,) * 4,
        y=(0.0, math.pi),
        status=(pressed, ok, ok, ok),
        boot_counter=1,
        state=CardState.FAULT,
        rx_time_s=0.0,
    )
    c = _status_check(fb)
    assert not c.ok and "LIMIT_MAX" in c.detail and "limit switch" in c.hint


def test_missing_socketcan_fails_interface_check() -> None:
    if Path("/sys/class/net/can0").exists():
        pytest.skip("this machine has a can0")
    res = CliRunner().invoke(cli, ["doctor", "--backend", "can0"])
    assert res.exit_code == 1
    assert "not found" in res.output and "vcan" in res.output


def test_cli_exit_0_when_healthy() -> None:
    res = CliRunner().invoke(cli, ["doctor", "--backend", "vcan", "--cycles", "5"])
    assert res.exit_code in (0, 1), res.output  # 1 only if the latency check failed
    assert "handshake" in res.output and "✗" not in res.output.split("feedback latency")[0]


@pytest.mark.parametrize("lies", [False, True])
def test_a_card_that_reports_its_drive_enabled_fails_the_doctor(lies: bool) -> None:
    """Issue 19: doctor enables nothing, so a card reporting a drive enabled does not do
    what the host asks: the "drive off" check fails (with a hint); an honest one passes.
    The card is a test double that speaks the protocol, behind ``virtual:CHANNEL``."""
    import uuid

    import can

    from firmware_protocol import messages as m
    from tests.drivers.hostile_card import HostileCard, PollThread

    rig = load_rig("single")
    channel = f"doctor-{uuid.uuid4().hex}"
    fake = HostileCard(can.Bus(interface="virtual", channel=channel), lie_enabled=lies)
    fake.counts[1] = round(math.pi * rig.encoders[1].counts_per_unit)  # hanging
    try:
        with PollThread(fake):
            checks = _by_name(run_doctor(f"virtual:{channel}", rig, cycles=10))
    finally:
        fake.close()
    c = checks["drive off"]
    assert c.ok is not lies, c
    if lies:
        assert "axis 0 enabled, but nothing enabled it" in c.detail and "firmware" in c.hint
    else:
        assert c.detail == "every drive disabled in all 10 feedback sets"
    assert checks["handshake"].ok
    assert all(not e.enable for e in fake.received_of(m.AxisEnable))  # doctor enables none

"""Each host-side safety trip raises with its kind; limits clamp."""

from __future__ import annotations

import math
import tomllib

import pytest

from drivers.types import AxisStatus, Feedback
from firmware_protocol import CardState, FaultCode
from hil.control.safety import SafetyMonitor
from hil.errors import CardFault, SafetyStop
from hil.rig.config import parse_rig
from tests.hil.rig_fixtures import MINIMAL_SINGLE

OK = AxisStatus(False, False, False, False, False, FaultCode.NONE)


def _rig():  # type: ignore[no-untyped-def]
    return parse_rig(tomllib.loads(MINIMAL_SINGLE), "unit.toml")


def _fb(y: tuple[float, ...], status: tuple[AxisStatus, ...] = (OK,) * 4) -> Feedback:
    return Feedback(
        k=0,
        seq=0,
        card_time_s=0.0,
        counts=(0,) * 4,
        raw_counts=(0,) * 4,
        y=y,
        status=status,
        boot_counter=1,
        state=CardState.RUNNING,
        rx_time_s=0.0,
    )


def test_nominal_feedback_passes() -> None:
    SafetyMonitor(_rig()).check_feedback(_fb((0.1, 0.05)))


@pytest.mark.parametrize(
    ("y", "kind"),
    [
        ((0.36, 0.0), "soft_limit"),  # soft limit is 0.35 m
        ((-0.36, 0.0), "soft_limit"),
        ((0.0, 0.51), "fallen"),  # theta_max is 0.5 rad
        ((0.0, -math.pi), "fallen"),
        ((math.nan, 0.0), "non_finite"),
        ((0.0, math.inf), "non_finite"),
    ],
)
def test_feedback_trips(y: tuple[float, float], kind: str) -> None:
    with pytest.raises(SafetyStop) as info:
        SafetyMonitor(_rig()).check_feedback(_fb(y))
    assert info.value.kind == kind


@pytest.mark.parametrize(
    "status",
    [
        AxisStatus(False, True, False, False, False, FaultCode.LIMIT_MIN),
        AxisStatus(False, False, False, True, False, FaultCode.WATCHDOG),
        AxisStatus(False, False, False, False, True, FaultCode.ESTOP),
        AxisStatus(False, False, False, False, False, FaultCode.DRIVE),
    ],
)
def test_card_fault_flags_trip(status: AxisStatus) -> None:
    with pytest.raises(CardFault, match=status.fault.name):
        SafetyMonitor(_rig()).check_feedback(_fb((0.0, 0.0), (status, OK, OK, OK)))


def test_limit_clamps_and_saturation_trips() -> None:
    mon = SafetyMonitor(_rig())  # u_max 8 m/s^2, saturation_trip_s 0.05 s = 10 periods
    lim = mon.limit(3.0)
    assert (lim.u, lim.saturated) == (3.0, False)
    lim = mon.limit(-20.0)
    assert (lim.u, lim.u_raw, lim.saturated) == (-8.0, -20.0, True)
    mon.limit(0.0)  # an unsaturated cycle resets the run
    for _ in range(10):
        assert mon.limit(100.0).u == 8.0
    with pytest.raises(SafetyStop) as info:
        mon.limit(100.0)
    assert info.value.kind == "saturation"
    assert mon.saturated_cycles == 12


def test_non_finite_command_trips() -> None:
    with pytest.raises(SafetyStop) as info:
        SafetyMonitor(_rig()).limit(math.nan)
    assert info.value.kind == "non_finite"


def test_reboot_and_lost_drive_are_card_faults() -> None:
    mon = SafetyMonitor(_rig())
    on = AxisStatus(True, False, False, False, False, FaultCode.NONE)
    mon.check_feedback(_fb((0.0, 0.0), (OK,) * 4))  # not armed: a disabled drive is fine
    mon.arm(boot_counter=1)
    mon.check_feedback(_fb((0.0, 0.0), (on, OK, OK, OK)))
    with pytest.raises(CardFault, match="disabled"):
        mon.check_feedback(_fb((0.0, 0.0), (OK,) * 4))
    rebooted = Feedback(
        k=0,
        seq=0,
        card_time_s=0.0,
        counts=(0,) * 4,
        raw_counts=(0,) * 4,
        y=(0.0, 0.0),
        status=(on, OK, OK, OK),
        boot_counter=2,
        state=CardState.READY,
        rx_time_s=0.0,
    )
    with pytest.raises(CardFault, match="rebooted"):
        mon.check_feedback(rebooted)


@pytest.mark.parametrize(
    ("y1", "ok"),
    [((0.019, 0.0), True), ((0.021, 0.0), False), ((0.0, 0.19), True), ((0.0, -0.21), False)],
)
def test_encoder_glitch(y1: tuple[float, float], ok: bool) -> None:
    mon = SafetyMonitor(_rig())  # default limits: 0.02 m and 0.2 rad per period
    mon.check_outputs((0.0, 0.0))
    if ok:
        mon.check_outputs(y1)
    else:
        with pytest.raises(SafetyStop) as info:
            mon.check_outputs(y1)
        assert info.value.kind == "encoder_glitch"


DISABLED = AxisStatus(False, False, False, False, False, FaultCode.NONE)
ENABLED = AxisStatus(True, False, False, False, False, FaultCode.NONE)
ESTOP = AxisStatus(True, False, False, False, True, FaultCode.NONE)


def test_every_cycle_s_status_is_checked_after_one_that_passed() -> None:
    # The monitor remembers the last status that passed (the card hands the same
    # AxisStatus objects while nothing changes): a status that differs is checked anew.
    mon = SafetyMonitor(_rig())
    mon.arm(1, drive_enabled=True)
    for _ in range(3):
        mon.check_feedback(_fb((0.0, 0.0), (ENABLED, OK, OK, OK)))
    with pytest.raises(CardFault, match="estop"):
        mon.check_feedback(_fb((0.0, 0.0), (ESTOP, OK, OK, OK)))
    with pytest.raises(CardFault, match="drive disabled"):
        mon.check_feedback(_fb((0.0, 0.0), (DISABLED, OK, OK, OK)))
    mon.check_feedback(_fb((0.0, 0.0), (ENABLED, OK, OK, OK)))


def test_a_status_that_passed_is_checked_again_once_the_expectations_change() -> None:
    mon = SafetyMonitor(_rig())
    drive_off = (DISABLED, OK, OK, OK)
    mon.arm(1, drive_enabled=False)  # waiting to catch: the drive is off on purpose
    mon.check_feedback(_fb((0.0, 0.0), drive_off))
    mon.arm(1, drive_enabled=True)  # the same status is now a fault
    with pytest.raises(CardFault, match="drive disabled"):
        mon.check_feedback(_fb((0.0, 0.0), drive_off))
    limit = AxisStatus(False, True, False, False, False, FaultCode.LIMIT_MIN)
    mon.expect_limit("min")
    mon.check_feedback(_fb((0.0, 0.0), (limit, OK, OK, OK)))
    mon.expect_limit(None)  # the same status trips again
    with pytest.raises(CardFault, match="LIMIT_MIN"):
        mon.check_feedback(_fb((0.0, 0.0), (limit, OK, OK, OK)))


def test_a_status_equal_to_one_that_passed_but_not_the_same_objects_passes() -> None:
    mon = SafetyMonitor(_rig())
    mon.arm(1, drive_enabled=True)
    mon.check_feedback(_fb((0.0, 0.0), (ENABLED, OK, OK, OK)))
    copies = tuple(AxisStatus(*(getattr(s, f) for f in s.__slots__)) for s in (ENABLED, OK, OK, OK))
    assert copies == (ENABLED, OK, OK, OK) and copies[0] is not ENABLED
    mon.check_feedback(_fb((0.0, 0.0), copies))


def test_limit_returns_a_limited_command_equal_to_the_constructor_s() -> None:
    from hil.control.safety import LimitedCommand

    mon = SafetyMonitor(_rig())
    u_max = _rig().safety.u_max_mps2
    assert mon.limit(0.5) == LimitedCommand(u=0.5, u_raw=0.5, saturated=False)
    assert mon.limit(2 * u_max) == LimitedCommand(u=u_max, u_raw=2 * u_max, saturated=True)
    assert mon.limit(-2 * u_max) == LimitedCommand(u=-u_max, u_raw=-2 * u_max, saturated=True)


def test_a_status_that_may_change_in_place_is_checked_every_time() -> None:
    mon = SafetyMonitor(_rig())
    mon.arm(1, drive_enabled=True)
    status = [ENABLED, OK, OK, OK]  # a list: the same object could change in place
    fb = _fb((0.0, 0.0), status)  # type: ignore[arg-type]
    mon.check_feedback(fb)
    status[0] = ESTOP
    with pytest.raises(CardFault, match="estop"):
        mon.check_feedback(fb)


def test_the_angle_limit_names_the_angle_beyond_it_on_the_double_rig() -> None:
    from hil.rig.config import load_rig

    rig = load_rig("double")
    theta_max = rig.safety.theta_max_rad
    for y, name in (
        ((0.0, 0.0, theta_max + 0.01), "theta2"),
        ((0.0, -theta_max - 0.01, 0.0), "theta1"),
        ((0.0, theta_max + 0.02, -theta_max - 0.01), "theta1"),
    ):
        with pytest.raises(SafetyStop, match=name) as info:
            SafetyMonitor(rig).check_outputs(y)
        assert info.value.kind == "fallen"
    SafetyMonitor(rig).check_outputs((0.0, theta_max, -theta_max))  # at the limit: no trip
    monitor = SafetyMonitor(rig)
    monitor.set_checks(angle_limit=False)
    monitor.check_outputs((0.0, 3.0, -3.0))  # the angle limit off


def test_limit_gives_what_the_constructor_gives() -> None:
    from hil.control.safety import LimitedCommand

    monitor = SafetyMonitor(_rig())
    u_max = monitor.u_max_mps2
    for u_raw, want in (
        (0.5, (0.5, False)),
        (u_max + 1, (u_max, True)),
        (-u_max - 1, (-u_max, True)),
    ):
        lim = monitor.limit(u_raw)
        assert lim == LimitedCommand(want[0], u_raw, want[1]) and type(lim) is LimitedCommand


def test_the_single_rigs_written_out_checks_trip_as_the_general_ones() -> None:
    # A tuple (x, theta) takes check_outputs' written-out way, a list the general one:
    # the same trips with the same messages, in the same order, across periods.
    rig = _rig()
    nan = math.nan
    cases = [
        [(0.0, 0.0), (0.019, 0.1)],
        [(0.0, 0.0), (0.03, nan)],  # non-finite first, before the glitch
        [(0.0, 3.1), (0.0, -3.1)],  # an angle's step wraps at ±pi: no glitch
        [(0.0, 0.0), (0.0, 0.21)],
        [(0.0, 0.0), (0.039, 0.0)],  # within two periods' step
        [(0.0, 0.0), (0.041, 0.0)],
        [(rig.rail.soft_limit_m + 0.001, 0.0)],
        [(0.0, rig.safety.theta_max_rad + 0.001)],
    ]
    for ys in cases:
        outcomes = []
        for as_tuple in (True, False):
            mon = SafetyMonitor(rig)
            try:
                for y in ys:
                    mon.check_outputs(y if as_tuple else list(y), 2)
            except SafetyStop as err:
                outcomes.append((err.kind, err.message))
            else:
                outcomes.append(None)
        assert outcomes[0] == outcomes[1], ys
    angle_off = SafetyMonitor(rig)
    angle_off.set_checks(angle_limit=False)
    angle_off.check_outputs((0.0, 3.0))


def test_clamp_is_limits_command_and_flag() -> None:
    # clamp() (the loop's) is limit() without the LimitedCommand: the same values, the
    # same saturation count and trips.
    rig = _rig()
    u_max = rig.safety.u_max_mps2
    by_limit, by_clamp = SafetyMonitor(rig), SafetyMonitor(rig)
    for u_raw in (0.5, u_max * 2, -u_max * 3, 0.0, -0.25):
        lim = by_limit.limit(u_raw)
        assert by_clamp.clamp(u_raw) == (lim.u, lim.saturated) and lim.u_raw == u_raw
    assert by_clamp.saturated_cycles == by_limit.saturated_cycles == 2
    for mon in (by_limit, by_clamp):
        with pytest.raises(SafetyStop, match="non_finite"):
            mon.clamp(math.nan)


def test_the_double_rigs_written_out_checks_trip_as_the_general_ones() -> None:
    from hil.rig.config import load_rig

    rig = load_rig("double")
    nan, th = math.nan, rig.safety.theta_max_rad
    cases = [
        [(0.0, 0.0, 0.0), (0.019, 0.1, -0.1)],
        [(0.0, 0.0, 0.0), (0.03, 0.0, nan)],
        [(0.0, 3.1, -3.1), (0.0, -3.1, 3.1)],  # the steps wrap at ±pi
        [(0.0, 0.0, 0.0), (0.0, 0.0, 0.41)],
        [(0.0, 0.0, 0.0), (0.0, 0.41, 0.0)],
        [(0.0, 0.0, 0.0), (0.041, 0.0, 0.0)],
        [(rig.rail.soft_limit_m + 0.001, 0.0, 0.0)],
        [(0.0, 0.0, th + 0.001)],
        [(0.0, -th - 0.01, th + 0.02)],
    ]
    for ys in cases:
        outcomes = []
        for as_tuple in (True, False):
            mon = SafetyMonitor(rig)
            try:
                for y in ys:
                    mon.check_outputs(y if as_tuple else list(y), 2)
            except SafetyStop as err:
                outcomes.append((err.kind, err.message))
            else:
                outcomes.append(None)
        assert outcomes[0] == outcomes[1], ys
    assert SafetyMonitor(rig)._written_out == 3 and SafetyMonitor(_rig())._written_out == 2

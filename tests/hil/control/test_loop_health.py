"""The loop-health policy (hil.control.loop_health) on synthetic lateness sequences."""

from __future__ import annotations

import math
import re

import pytest

from hil.control.design import build_controller
from hil.control.loop_health import (
    REALTIME_LOST,
    LoopHealth,
    assumes_fixed_period,
    check_interval,
)
from hil.errors import SafetyStop
from hil.rig.config import load_rig

RIG = load_rig("single")
T = RIG.period_s


def _health(**kw: float) -> LoopHealth:
    s = RIG.safety
    args = {
        "late_limit_us": s.late_limit_us,
        "late_cycles_in_a_row": s.late_cycles_in_a_row,
        "late_share_max": s.late_share_max,
        "late_window_s": s.late_window_s,
    }
    args.update(kw)
    return LoopHealth(T, **args)  # type: ignore[arg-type]


def _feed(h: LoopHealth, seq: list[tuple[float, int]]) -> tuple[int | None, list[str]]:
    """Feed ``(late_us, skipped)`` cycles; the index that tripped (None) and the
    warnings seen before it."""
    warnings: list[str] = []
    for i, (late_us, skipped) in enumerate(seq):
        try:
            h.cycle(late_us, skipped)
        except SafetyStop as err:
            assert err.kind == REALTIME_LOST
            return i, warnings
        if h.warning:
            warnings.append(h.warning)
    return None, warnings


def test_the_defaults_are_the_documented_ones() -> None:
    s = RIG.safety
    assert (s.late_limit_us, s.late_cycles_in_a_row, s.late_share_max, s.late_window_s) == (
        2500.0,
        10,
        0.2,
        1.0,
    )
    assert s.interval_slack_periods == 0.7


def test_a_quiet_loop_with_rare_stalls_never_trips() -> None:
    # an hour at 200 Hz: lateness of a busy PC (a few hundred µs), a late wake-up of 3 ms
    # every 50 cycles, and a 60 ms stall (12 slots skipped) every 10 s
    seq = []
    for k in range(720_000):
        if k % 2000 == 1999:
            seq.append((60_000.0, 12))
        elif k % 50 == 49:
            seq.append((3000.0, 0))
        else:
            seq.append((300.0 + (k % 7) * 50.0, 0))
    h = _health()
    tripped, warnings = _feed(h, seq)
    assert tripped is None
    assert warnings == []
    assert h.late_slots == 720_000 // 2000 * 13 + (720_000 // 50 - 720_000 // 2000)


def test_half_the_slots_skipped_trips_within_a_window() -> None:
    # a process stopped half the time (SIGSTOP/SIGCONT duty cycle of 100 ms): every 10
    # cycles one wakes 50 ms late and 10 slots are skipped
    seq = [(50_000.0, 10) if k % 10 == 0 else (100.0, 0) for k in range(10_000)]
    h = _health()
    tripped, warnings = _feed(h, seq)
    assert tripped is not None
    # the window is 200 slots, 40 late ones trip: within 40 cycles (4 stops)
    assert tripped <= 40
    assert warnings, "the display warns before the trip"


def test_every_other_cycle_late_trips_on_the_share() -> None:
    seq = [(3000.0, 0) if k % 2 else (100.0, 0) for k in range(1000)]
    h = _health()
    tripped, _ = _feed(h, seq)
    assert tripped is not None
    assert h.in_a_row <= 1  # the share, not the run, tripped it
    assert h.late_in_window == h.late_slots_max == 40


def test_late_cycles_in_a_row_trip() -> None:
    h = _health(late_share_max=1.0)
    tripped, warnings = _feed(h, [(100.0, 0)] * 5 + [(4000.0, 0)] * 20)
    assert tripped == 5 + 10 - 1
    assert len(warnings) >= 4  # from 5 in a row on (half the limit)


def test_an_overrun_counts_as_late_even_on_time() -> None:
    h = _health(late_share_max=1.0)
    tripped, _ = _feed(h, [(10.0, 1)] * 20)
    assert tripped == 9


def test_nine_late_in_a_row_then_one_on_time_does_not_trip_the_run_limit() -> None:
    h = _health(late_share_max=1.0)
    tripped, _ = _feed(h, ([(4000.0, 0)] * 9 + [(100.0, 0)]) * 100)
    assert tripped is None


def test_the_warning_event_comes_once_a_window() -> None:
    h = _health(late_share_max=1.0, late_cycles_in_a_row=1000)
    texts = []
    for k in range(1000):  # 5 s of 99 cycles in 100 late
        h.cycle(4000.0 if k % 100 else 100.0)
        text = h.take_warning()
        if text:
            texts.append(text)
    assert 4 <= len(texts) <= 6, texts
    assert "late" in texts[0]


def test_reset_forgets_the_window() -> None:
    h = _health()
    for _ in range(30):
        h.cycle(100.0, 1)
        h.cycle(100.0, 0)
    assert h.late_in_window == 30
    h.reset()
    assert (h.late_in_window, h.in_a_row, h.slots, h.warning) == (0, 0, 0, "")


@pytest.mark.parametrize(
    "kw",
    [
        {"late_limit_us": 0.0},
        {"late_limit_us": math.nan},
        {"late_cycles_in_a_row": 0},
        {"late_share_max": 0.0},
        {"late_share_max": 1.5},
        {"late_window_s": math.inf},
    ],
)
def test_bad_settings_raise(kw: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        _health(**kw)


# --- a fixed T across a skipped slot -------------------------------------------------------


def test_only_a_controller_that_declares_it_assumes_a_fixed_period() -> None:
    # hil's own controllers use the card's interval (Measurement.periods, the estimate)
    assert not assumes_fixed_period(build_controller("lqr", RIG))
    for overrides in ({}, {"nodes": "PID"}, {"d_input": "velocity_estimate", "nodes": "PID"}):
        assert not assumes_fixed_period(build_controller("pidnnc", RIG, overrides=overrides))

    class FixedT:
        fixed_period = True

    class Wrapped:  # as GuardedController holds a plug-in
        fixed_period = False

        def __init__(self, inner: object) -> None:
            self.inner = inner

    class Truthy:
        fixed_period = 1  # a declaration is True or nothing

    assert assumes_fixed_period(FixedT())
    assert assumes_fixed_period(Wrapped(FixedT()))
    assert not assumes_fixed_period(Wrapped(object()))
    assert not assumes_fixed_period(Truthy())


def test_check_interval_trips_beyond_the_slack() -> None:
    check_interval(1, 1, 0.7, T)
    check_interval(1.4, 1, 0.7, T)  # a Sync sent 2 ms late
    check_interval(1.6, 1, 0.7, T)  # 2.5 ms late and the card clock's 1 ms tick
    check_interval(2, 2, 0.7, T)  # one missed feedback set: its own policy
    with pytest.raises(SafetyStop) as err:
        check_interval(2, 1, 0.7, T)  # one slot skipped
    assert err.value.kind == REALTIME_LOST
    assert "10.0 ms (2.00 periods) over 1 host cycle" in str(err.value)


@pytest.mark.parametrize(
    ("key", "value", "says"),
    [
        ("late_limit_us", 5000.0, "must be shorter than [rig] period_s"),
        ("late_limit_us", math.nan, "finite"),
        ("late_window_s", 0.001, "must be at least [rig] period_s"),
        ("late_share_max", 1.5, "late_share_max"),
        ("late_cycles_in_a_row", 0, "late_cycles_in_a_row"),
        ("interval_slack_periods", -1.0, "interval_slack_periods"),
        ("late_limits_us", 1.0, "did you mean"),
    ],
)
def test_the_settings_are_checked_in_the_rig_file(key: str, value: float, says: str) -> None:
    from hil.errors import ConfigError
    from hil.rig.config import with_assignments

    with pytest.raises(ConfigError, match=re.escape(says)):
        with_assignments(RIG, [(f"safety.{key}", value)])


def test_a_step_that_overran_its_budget_counts_its_cycle_late() -> None:
    """``note_overrun`` (the guarded controller's ``on_overrun``) makes the cycle being
    counted a late one, however early it woke; the next cycle is judged on its own."""
    h = _health(late_share_max=1.0)
    seq_trip = None
    for i in range(20):
        h.note_overrun()
        try:
            h.cycle(10.0, 0)
        except SafetyStop as err:
            assert err.kind == REALTIME_LOST and "cycles in a row late" in err.message
            seq_trip = i
            break
    assert seq_trip == RIG.safety.late_cycles_in_a_row - 1
    h = _health(late_share_max=1.0)
    h.note_overrun()
    h.cycle(10.0, 0)
    assert h.in_a_row == 1
    h.cycle(10.0, 0)  # no overrun noted: on time again
    assert h.in_a_row == 0


def test_wait_until_sleeps_short_of_the_deadline_then_spins_to_it() -> None:
    """The loop's and ``hil doctor``'s bare loop's one wait: one sleep that stops
    ``spin_s`` short, then clock reads until the deadline; the lateness is what the
    clock says past it."""
    from hil.control.loop_health import wait_until

    t = [10.0]
    slept: list[float] = []

    def clock() -> float:
        t[0] += 1e-5
        return t[0]

    def sleep(dt_s: float) -> None:
        slept.append(dt_s)
        t[0] += dt_s

    late = wait_until(10.005, clock, sleep, 0.0003)
    assert len(slept) == 1 and slept[0] == pytest.approx(0.005 - 1e-5 - 0.0003)
    assert 0.0 <= late <= 2e-5
    slept.clear()
    assert wait_until(9.0, clock, sleep, 0.0003) > 1.0  # already past: no sleep, the lateness
    assert slept == []


@pytest.mark.parametrize(
    ("slot", "elapsed_s", "expected"),
    [(3, 0.0172, (0, 4)), (3, 0.0151, (0, 4)), (3, 0.0251, (2, 6)), (0, 0.0, (0, 1))],
)
def test_rejoin_grid_skips_the_slots_an_overrun_covered(
    slot: int, elapsed_s: float, expected: tuple[int, int]
) -> None:
    from hil.control.loop_health import rejoin_grid

    assert rejoin_grid(slot, elapsed_s, 0.005) == expected

"""hil doctor's real-time checks (hil.run.rt_check), on a simulated clock and for real."""

from __future__ import annotations

import os

import pytest
from click.testing import CliRunner

from hil.cli.app import cli
from hil.rig.config import load_rig
from hil.run import rt_check

RIG = load_rig("single")


class Clock:
    """Simulated time: reads move it 2 µs on, sleeps by what was asked plus ``extra_s``."""

    def __init__(self, extra_s: float) -> None:
        self.t_s = 50.0
        self.extra_s = extra_s

    def now(self) -> float:
        self.t_s += 2e-6
        return self.t_s

    def sleep(self, dt_s: float) -> None:
        self.t_s += dt_s + self.extra_s


def test_a_quiet_bare_loop_passes() -> None:
    clock = Clock(0.0002)
    c = rt_check.bare_loop_check(RIG, 1.0, clock=clock.now, sleep=clock.sleep)
    assert c.ok, c
    assert c.name == "real time: bare loop"
    assert "200 cycles of 5 ms" in c.detail and "0 of 200 slots late" in c.detail


def test_a_loop_that_wakes_3_ms_late_fails_with_the_reason() -> None:
    clock = Clock(0.003)
    c = rt_check.bare_loop_check(RIG, 1.0, clock=clock.now, sleep=clock.sleep)
    assert not c.ok
    assert "would trip: the loop fell behind" in c.detail
    assert "--rt" in c.hint


def test_a_loop_late_now_and_then_warns_as_a_failure() -> None:
    n = [0]

    def sleep(dt_s: float) -> None:
        n[0] += 1
        clock.t_s += dt_s + (0.003 if n[0] % 8 == 0 else 0.0)  # 12.5 % of slots late

    clock = Clock(0.0)
    c = rt_check.bare_loop_check(RIG, 1.0, clock=clock.now, sleep=sleep)
    assert not c.ok
    assert "would warn" in c.detail


def test_refused_privileges_are_named(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(rt_check, "_memlock_unlimited", lambda: False)
    c = rt_check.rt_privileges_check()
    assert c.ok  # --rt never makes a run fail: this informs
    assert "refused: SCHED_FIFO 80 (Operation not permitted)" in c.detail
    assert "locked memory (RLIMIT_MEMLOCK is not unlimited)" in c.detail
    assert "CAP_SYS_NICE" in c.hint


def test_the_probe_leaves_this_thread_as_it_was() -> None:
    before = os.sched_getscheduler(0)
    rt_check.rt_privileges_check()
    assert os.sched_getscheduler(0) == before


def test_hil_doctor_shows_both_real_time_checks() -> None:
    res = CliRunner().invoke(
        cli, ["doctor", "--backend", "vcan", "--cycles", "5"], env={"COLUMNS": "300"}
    )
    assert res.exit_code in (0, 1), res.output  # 1: a check a loaded machine can fail
    assert "real time: bare loop" in res.output
    assert "real time: --rt privileges" in res.output
    assert "--rt would get" in res.output

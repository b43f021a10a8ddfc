"""The loop-health policy in a run: a starved loop trips ``realtime_lost`` with the drive
off, a controller that declares a fixed T trips across a skipped slot (the PIDNNC does
not: it uses the card's interval), ``--duration`` is card time.

As in test_loop_sample_time.py, a real-time simulated card and the loop share one
simulated clock, polled in the host's thread: deterministic, no wall time involved. The
clock's ``sleep`` oversleeps as a starved host does.
"""

from __future__ import annotations

import itertools
import uuid
from dataclasses import dataclass
from typing import Any

import can
import pytest

from drivers.can_card import CanCard
from hil.control.controllers.base import Controller, ControlOutput, Measurement
from hil.control.design import build_controller
from hil.control.estimator import estimator_for_rig
from hil.control.loop import ControlLoop
from hil.errors import SafetyStop
from hil.rig.backends import axis_configs, sim_params
from hil.rig.config import RigConfig, load_rig, with_assignments
from hil.runlog.rebuild import replay_commands
from sim_backend.can_node import SimCanNode
from sim_backend.firmware import CardFirmware

# a watchdog well beyond the stalls below: what trips is the host's policy, not the card
# (a 200 ms watchdog is legal with more room to the switches and a lower clamp: the blind
# interval's bound, docs/rig-file.md)
RIG = with_assignments(
    load_rig("single"),
    [("rail.soft_limit_m", 0.1), ("safety.u_max_mps2", 5.0), ("safety.watchdog_ms", 200)],
)
T = RIG.period_s


class StarvedClock:
    """Simulated monotonic time, s. Every read moves it on by 2 µs; :meth:`sleep` by what
    was asked plus ``oversleep_s(n)`` for the n-th sleep (a host that wakes late)."""

    def __init__(self, oversleep: Any = None) -> None:
        self.t_s = 1000.0
        self.n = 0
        self.oversleep = oversleep

    def now(self) -> float:
        self.t_s += 2e-6
        return self.t_s

    def sleep(self, dt_s: float) -> None:
        self.t_s += dt_s
        self.n += 1
        if self.oversleep is not None:
            self.t_s += self.oversleep(self.n)


class Events:
    def __init__(self) -> None:
        self.topics: dict[str, list[dict[str, Any]]] = {}

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None:
        self.topics.setdefault(topic, []).append(payload)

    def kinds(self) -> list[str]:
        return [e["kind"] for e in self.topics.get("/events", [])]


@dataclass
class Run:
    loop: ControlLoop
    rec: Events
    firmware: CardFirmware
    error: BaseException | None


def _run(
    controller: str | Controller,
    oversleep: Any,
    duration_s: float = 1.0,
    rig: RigConfig = RIG,
    on_status: Any = None,
) -> Run:
    clock = StarvedClock()
    fw = CardFirmware(
        sim_params(rig),
        lockstep=False,
        initial_angle_rad=0.05,
        watchdog_timeout_ms=rig.safety.watchdog_ms,
    )
    channel = f"loop-health-{uuid.uuid4().hex}"
    node = SimCanNode(
        can.Bus(interface="virtual", channel=channel), fw, owns_bus=True, clock=clock.now
    )
    card = CanCard(
        can.Bus(interface="virtual", channel=channel),
        axis_configs(rig),
        node_id=rig.node_id,
        peer=node,
        clock=clock.now,
    )
    rec = Events()
    loop = ControlLoop(
        card,
        build_controller(controller, rig) if isinstance(controller, str) else controller,
        rig,
        recorder=rec,
        clock=clock.now,
        sleep=clock.sleep,
        on_status=on_status,
        status_every=1,
    )
    clock.oversleep = oversleep
    error: BaseException | None = None
    try:
        loop.run(duration_s)
    except Exception as err:  # inspected by the tests
        error = err
    finally:
        card.close()
        node.close()
    return Run(loop, rec, fw, error)


def _drive_disabled_by_the_host(run: Run) -> None:
    assert run.rec.kinds()[-1] == "disabled", run.rec.kinds()
    assert not run.firmware.drive_enabled


def test_a_loop_stopped_half_the_time_trips_realtime_lost_with_the_drive_off() -> None:
    # every 10th sleep lasts 50 ms longer: the process stopped half the time
    warnings: list[str] = []
    run = _run(
        "lqr",
        lambda n: 0.050 if n % 10 == 0 else 0.0,
        duration_s=5.0,
        on_status=lambda st: warnings.append(st.health_warning),
    )
    assert isinstance(run.error, SafetyStop), run.error
    # what the live display is given: empty while healthy, then the warning
    assert warnings[0] == "" and "loop falling behind" in warnings[-1]
    assert run.error.kind == "realtime_lost"
    assert run.loop.summary.stop_kind == "realtime_lost"
    kinds = run.rec.kinds()
    # the warning first (what the live display shows), then the trip
    assert kinds.index("realtime_warning") < kinds.index("realtime_lost")
    _drive_disabled_by_the_host(run)
    assert run.loop.summary.cycles < 100  # well inside the first second


def test_a_loop_always_a_little_too_late_trips_on_cycles_in_a_row() -> None:
    run = _run("lqr", lambda n: 0.003, duration_s=5.0)  # every wake-up 3 ms late
    assert isinstance(run.error, SafetyStop), run.error
    assert "cycles in a row late" in run.error.message
    # cycle 0's deadline is the start (no sleep, on time), then 10 late ones
    assert run.loop.summary.cycles == 1 + RIG.safety.late_cycles_in_a_row
    _drive_disabled_by_the_host(run)


def test_a_quiet_loop_runs_to_the_end() -> None:
    # 300 µs late wake-ups and one 40 ms stall: tolerated
    run = _run("lqr", lambda n: 0.040 if n == 50 else 0.0003)
    assert run.error is None, run.error
    assert run.loop.summary.stop_kind is None
    assert "realtime_lost" not in run.rec.kinds()


class FixedPeriodLqr:
    """The LQR, declared to need a fixed T (as a plug-in may)."""

    fixed_period = True
    name = "fixed_period_lqr"

    def __init__(self, rig: RigConfig) -> None:
        self._inner = build_controller("lqr", rig)

    def reset(self) -> None:
        self._inner.reset()

    def step(self, meas: Measurement) -> ControlOutput:
        return self._inner.step(meas)

    def describe(self) -> dict[str, Any]:
        return {**self._inner.describe(), "fixed_period": True}


@pytest.mark.parametrize("controller", ["pidnnc", "lqr", "fixed_period"])
def test_a_skipped_slot_trips_a_declared_fixed_period_controller_only(controller: str) -> None:
    # one 7 ms stall: one slot skipped, the next sample 2.4 periods after the last
    stall = lambda n: 0.007 if n == 40 else 0.0  # noqa: E731
    ctl = FixedPeriodLqr(RIG) if controller == "fixed_period" else controller
    run = _run(ctl, stall, duration_s=0.5)
    if controller == "fixed_period":
        assert isinstance(run.error, SafetyStop), run.error
        assert run.error.kind == "realtime_lost"
        assert "declares a fixed T = 5 ms" in run.error.message
        assert 38 <= run.loop.summary.cycles <= 41
        _drive_disabled_by_the_host(run)
    else:  # the PIDNNC's I and D nodes use the card's interval, the LQR's estimate too
        assert run.error is None, run.error
        assert run.loop.summary.missed_deadlines >= 1
        intervals = [
            b["card_time_s"] - a["card_time_s"]
            for a, b in itertools.pairwise(run.rec.topics["/feedback"])
        ]
        assert max(intervals) > 2 * T  # the run went across the skipped slot
        # and the offline replay, given the same intervals, reproduces every command
        cycles, stops = replay_commands(
            run.rec.topics["/feedback"],
            build_controller(controller, RIG),
            estimator_for_rig(RIG),
            RIG,
        )
        assert not stops
        logged = run.rec.topics["/command"]
        assert [(c.u, c.u_raw) for c in cycles] == [(m["u"], m["u_raw"]) for m in logged]


def test_duration_is_card_time() -> None:
    # 1 s with a 60 ms stall: the run ends after 1 s of the card's clock, not 200 cycles
    run = _run("lqr", lambda n: 0.060 if n == 50 else 0.0, duration_s=1.0)
    assert run.error is None, run.error
    fb = run.rec.topics["/feedback"]
    card_s = fb[-1]["card_time_s"] - fb[0]["card_time_s"] + T
    assert card_s == pytest.approx(1.0, abs=T)
    assert run.loop.summary.duration_s == pytest.approx(card_s)
    assert run.loop.summary.cycles == 200 - run.loop.summary.missed_deadlines
    assert run.loop.summary.missed_deadlines >= 11


def test_a_plug_in_whose_steps_overrun_their_budget_trips_realtime_lost() -> None:
    """Issue #23: a step longer than its budget is counted and tripped by the loop-health
    policy (real time): every step of this guarded LQR overruns a 1 ns budget, so the
    policy sees late cycles in a row and stops the run with the drive disabled."""
    from hil.control.controllers.plugin import build

    ctl = build("lqr", RIG)
    ctl.budget_s = 1e-9  # any step takes longer
    run = _run(ctl, lambda n: 0.0, duration_s=2.0)
    assert isinstance(run.error, SafetyStop), run.error
    assert run.error.kind == "realtime_lost"
    assert "cycles in a row late" in run.error.message
    assert ctl.overruns >= RIG.safety.late_cycles_in_a_row
    _drive_disabled_by_the_host(run)
    # the same controller on time: within budget, no trip
    ok = build("lqr", RIG)
    ok.budget_s = 10.0
    run = _run(ok, lambda n: 0.0, duration_s=0.5)
    assert run.error is None and ok.overruns == 0

"""The loop's velocity estimate and glitch limits use the card's time between samples.

A host stall (the OS did not wake the host in time) delays the Sync, so the card latches
late and the card's clock shows the real interval; the host's cycle count does not. These
runs put a real-time simulated card and the loop on one simulated clock, polled in the
host's thread: deterministic, no wall time involved. The card latches each Sync at the
simulated time it receives it.
"""

from __future__ import annotations

import itertools
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
import pytest

from drivers.can_card import CanCard
from hil.control.controllers.base import FloatArray
from hil.control.design import build_controller
from hil.control.estimator import (
    MIN_SAMPLE_PERIODS,
    BackwardDifference,
    sample_periods,
)
from hil.control.loop import ControlLoop
from hil.rig.backends import axis_configs, sim_params
from hil.rig.config import RigConfig, load_rig, with_assignments
from sim_backend.can_node import SimCanNode
from sim_backend.firmware import CardFirmware

RIG = load_rig("single")
T = RIG.period_s


class SimClock:
    """Simulated monotonic time, s. Every read moves it on by ``tick_s`` (the host's own
    work, so that the loop's spin-wait ends); :meth:`sleep` moves it by what was asked,
    and once, at ``stall_at_s``, by ``stall_s`` more: the host woke late."""

    def __init__(self, tick_s: float = 2e-6) -> None:
        self.t_s = 1000.0
        self.tick_s = tick_s
        self.stall_at_s: float | None = None
        self.stall_s = 0.0

    def now(self) -> float:
        self.t_s += self.tick_s
        return self.t_s

    def sleep(self, dt_s: float) -> None:
        self.t_s += dt_s
        if self.stall_at_s is not None and self.t_s >= self.stall_at_s:
            self.t_s += self.stall_s
            self.stall_at_s = None


class MemoryRecorder:
    """The loop's Recorder, kept in memory."""

    def __init__(self) -> None:
        self.topics: dict[str, list[dict[str, Any]]] = {}

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None:
        self.topics.setdefault(topic, []).append(payload)

    def by_k(self, topic: str) -> dict[int, dict[str, Any]]:
        return {m["k"]: m for m in self.topics.get(topic, [])}


class RecordingEstimator(BackwardDifference):
    """Backward differences that keep every estimate they return."""

    def __init__(self, period_s: float, n_outputs: int) -> None:
        super().__init__(period_s, n_outputs)
        self.x_hats: list[FloatArray] = []

    def update(self, y: FloatArray, *args: Any, **kwargs: Any) -> FloatArray:
        x_hat = super().update(y, *args, **kwargs)
        self.x_hats.append(x_hat.copy())
        return x_hat


@dataclass
class StallRun:
    loop: ControlLoop
    rec: MemoryRecorder
    est: RecordingEstimator
    firmware: CardFirmware
    error: BaseException | None


def _stall_run(
    stall_after_s: float | None, stall_s: float, rig: RigConfig = RIG, duration_s: float = 0.6
) -> StallRun:
    clock = SimClock()
    fw = CardFirmware(
        sim_params(rig),
        lockstep=False,
        initial_angle_rad=0.12,
        watchdog_timeout_ms=rig.safety.watchdog_ms,
    )
    channel = f"sample-time-{uuid.uuid4().hex}"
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
    est = RecordingEstimator(rig.period_s, rig.n_outputs)
    rec = MemoryRecorder()

    def truth(k: int, t_s: float) -> dict[str, Any] | None:  # the loop's /sim/truth record
        t = node.truth_for(k & 0xFFFF)
        return None if t is None else {"k": k, "t": t_s, **t.to_dict()}

    loop = ControlLoop(
        card,
        build_controller("lqr", rig),
        rig,
        recorder=rec,
        clock=clock.now,
        sleep=clock.sleep,
        estimator=est,
        truth=truth,
    )
    if stall_after_s is not None:
        # the handshake takes no simulated time to speak of: this is loop time
        clock.stall_at_s = clock.t_s + stall_after_s
        clock.stall_s = stall_s
    error: BaseException | None = None
    try:
        loop.run(duration_s)
    except Exception as err:  # inspected by the tests
        error = err
    finally:
        card.close()
        node.close()
    return StallRun(loop, rec, est, fw, error)


@pytest.fixture(scope="module")
def stalled() -> Iterator[StallRun]:
    yield _stall_run(0.2, 0.015)


def _first_late_sample(run: StallRun) -> int:
    """The first cycle whose card time is more than a period after the previous one."""
    fb = run.rec.topics["/feedback"]
    for prev, cur in itertools.pairwise(fb):
        if cur["card_time_s"] - prev["card_time_s"] > 1.5 * T:
            assert cur["k"] == prev["k"] + 1, "a stall, not a missed sample"
            return int(cur["k"])
    raise AssertionError("no stall in the card's times")


def test_a_host_stall_shows_in_the_card_time_not_in_the_cycle_count(stalled: StallRun) -> None:
    assert stalled.error is None, stalled.error
    assert stalled.loop.summary.missed_deadlines >= 2  # the loop saw it was late
    assert stalled.loop.summary.missed_feedback == 0
    k = _first_late_sample(stalled)
    fb = stalled.rec.by_k("/feedback")
    dt = fb[k]["card_time_s"] - fb[k - 1]["card_time_s"]
    assert dt == pytest.approx(0.015 + T, abs=1.01e-3)  # the card clock counts whole ms


def test_velocity_after_a_host_stall_divides_by_the_card_time(stalled: StallRun) -> None:
    k = _first_late_sample(stalled)
    fb = stalled.rec.by_k("/feedback")
    truth = stalled.rec.by_k("/sim/truth")
    dt = fb[k]["card_time_s"] - fb[k - 1]["card_time_s"]
    # the cart's true mean velocity between the two latches
    v_true = (truth[k]["x_m"] - truth[k - 1]["x_m"]) / dt
    assert abs(v_true) > 0.1, "the cart must be moving for the test to mean anything"
    ks = [m["k"] for m in stalled.rec.topics["/feedback"]]
    x_hat = stalled.est.x_hats[ks.index(k)]
    # one encoder count (25 µm) over the interval, plus a little
    assert x_hat[1] == pytest.approx(v_true, abs=2.5e-5 / dt + 1e-3)
    # and so the command stays near its neighbours (no kick of several m/s^2)
    u = stalled.rec.by_k("/command")
    assert abs(u[k]["u"] - u[k - 1]["u"]) < 1.0
    assert abs(u[k + 1]["u"] - u[k]["u"]) < 1.0


def test_a_long_host_stall_is_no_encoder_glitch() -> None:
    # 60 ms without the host (a long GC, a VM deschedule), the card's watchdog at 109 ms
    # (the longest the preset's rail allows, docs/rig-file.md):
    # the cart moves more than max_step_m (20 mm) between the two samples, but no more
    # than it can in 65 ms, so it is no glitch.
    rig = with_assignments(RIG, [("safety.watchdog_ms", 109)])
    run = _stall_run(0.15, 0.060, rig=rig)
    k = _first_late_sample(run)
    fb = run.rec.by_k("/feedback")
    step_m = abs(fb[k]["y"][0] - fb[k - 1]["y"][0])
    assert step_m > rig.safety.max_step_m, "the test needs a step beyond the per-period limit"
    assert run.error is None, run.error
    assert "encoder_glitch" not in [e["kind"] for e in run.loop.summary.events]
    # --duration is time on the card's clock: the slots the stall skipped are not made up
    summary = run.loop.summary
    assert summary.missed_deadlines >= 11
    assert summary.cycles == round(0.6 / T) - summary.missed_deadlines
    assert summary.duration_s == pytest.approx(0.6, abs=T / 2 + 1e-3)
    fb = run.rec.topics["/feedback"]
    assert fb[-1]["card_time_s"] - fb[0]["card_time_s"] + T == pytest.approx(0.6, abs=T)


def test_without_a_stall_every_sample_is_one_period_apart() -> None:
    run = _stall_run(None, 0.0)
    assert run.error is None, run.error
    fb = run.rec.topics["/feedback"]
    gaps = {
        sample_periods(cur["card_time_s"], prev["card_time_s"], T)
        for prev, cur in itertools.pairwise(fb)
    }
    # whole ms on the card clock: a Sync at a ms boundary may latch a tick early or late
    assert 1 in gaps
    assert all(g == 1 or abs(abs(g - 1) - 0.2) < 1e-6 for g in gaps), gaps


# --- sample_periods -----------------------------------------------------------------------


def test_sample_periods_whole_periods_are_exact_ints() -> None:
    # lockstep card times (µs converted to s) are whole periods apart up to rounding
    assert sample_periods(2.005, 2.0, 0.005) == 1
    assert isinstance(sample_periods(2.005, 2.0, 0.005), int)
    assert sample_periods(2.015, 2.0, 0.005) == 3
    assert sample_periods(0.02, None, 0.005, cycles=2) == 2  # no previous sample
    assert sample_periods(0.001, 2.0, 0.005, cycles=1) == 1  # the clock went back (reboot)


def test_sample_periods_off_grid_and_floor() -> None:
    assert sample_periods(0.0208, 0.0, 0.005) == pytest.approx(4.16)
    assert sample_periods(0.0051, 0.0, 0.005) == pytest.approx(1.02)
    # two latches 1 ms apart: divided by half a period, not a fifth of one
    assert sample_periods(0.001, 0.0, 0.005) == MIN_SAMPLE_PERIODS


def test_backward_difference_divides_by_fractional_periods() -> None:
    est = BackwardDifference(0.005, 1)
    est.update(np.array([0.0]))
    assert est.update(np.array([0.0208]), 4.16)[1] == pytest.approx(1.0)

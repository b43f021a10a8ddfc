"""The facts of the discussion (hil.campaigns.experiments.discussion) on runs made by hand."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hil.campaigns.experiments.discussion import (
    _long_run_summary,
    _sweep_summary,
    beats_lqr,
    relation,
)
from hil.campaigns.experiments.metrics import RunMetrics
from hil.campaigns.experiments.scenarios import Scenario, ScenarioRun

_METRICS = RunMetrics(
    duration_s=10.0,
    completed=True,
    steady_offset_m=0.010,
    steady_std_m=0.0,
    max_abs_x_m=0.02,
    max_dev_after_pulse_m=0.050,
    recovery_time_s=2.0,
    recovered=True,
    rms_theta_rad=(0.0,),
    max_abs_theta_rad=(0.0,),
    safety_events=(),
)


def _run(eta: float | None, **metrics: object) -> ScenarioRun:
    controller = "lqr" if eta is None else "pidnnc"
    scenario = Scenario("single", controller, eta, 10.0)
    m = replace(_METRICS, **metrics)  # type: ignore[arg-type]
    return ScenarioRun(scenario, Path("x.mcap"), m, np.zeros(1), np.zeros((1, 2)))


def _stopped(eta: float) -> ScenarioRun:
    return _run(eta, completed=False, safety_events=("fallen: theta",), recovery_time_s=None)


def test_relation_uses_the_1_mm_threshold() -> None:
    assert relation(0.0100, 0.0105) == "within"
    assert relation(0.0100, 0.0110) == "within"  # 1 mm exactly is still within
    assert relation(0.0100, 0.0125) == "smaller"
    assert relation(0.0125, 0.0100) == "larger"


def test_beats_lqr() -> None:
    lqr = _run(None)
    # steady offset: |x_ss| must be smaller by more than 1 mm
    assert beats_lqr(_run(1.0, steady_offset_m=0.008), lqr, pulse=False)
    assert not beats_lqr(_run(1.0, steady_offset_m=0.0095), lqr, pulse=False)
    assert beats_lqr(_run(1.0, steady_offset_m=-0.008), lqr, pulse=False)
    # pulse: a peak smaller by more than 1 mm and a recovery no slower
    assert beats_lqr(_run(1.0, max_dev_after_pulse_m=0.040), lqr, pulse=True)
    assert not beats_lqr(_run(1.0, max_dev_after_pulse_m=0.040, recovery_time_s=2.5), lqr, True)
    assert not beats_lqr(_run(1.0, max_dev_after_pulse_m=0.0495), lqr, pulse=True)
    # a stopped run never beats it
    assert not beats_lqr(_stopped(1.0), lqr, pulse=False)


def test_sweep_summary() -> None:
    lqr = _run(None)
    sweep = [
        _run(1e-3),  # no effect
        _run(1e-1, steady_offset_m=0.013),  # +3 mm: the first positive effect
        _stopped(1e1),  # the first positive trip
        _run(-1e-3, steady_offset_m=0.0095),  # -0.5 mm: no effect
        _run(-1e-1, steady_offset_m=0.007, max_dev_after_pulse_m=0.030),
        _run(-1e1, steady_offset_m=0.002, max_dev_after_pulse_m=0.045),
    ]
    s = _sweep_summary(sweep, lqr)
    assert (s.onset_positive_eta, s.trip_positive_eta) == (1e-1, 1e1)
    assert (s.onset_negative_eta, s.trip_negative_eta) == (-1e-1, None)
    assert (s.n_reducing_positive, s.n_reducing_negative) == (0, 2)
    assert s.smallest_peak is sweep[4] and s.smallest_offset is sweep[5]
    assert not s.opposite_signs
    # the smallest peak at eta > 0, the smallest offset at eta < 0
    s = _sweep_summary([_run(1e-1, max_dev_after_pulse_m=0.020), sweep[5]], lqr)
    assert s.smallest_peak is not None and s.smallest_peak.scenario.eta == 1e-1
    assert s.smallest_offset is sweep[5]
    assert s.opposite_signs


def test_long_run_summary_compares_the_weights_at_the_mark_and_the_end() -> None:
    t = np.arange(0.0, 4.0, 1.0)  # 0, 1, 2, 3 s
    y = np.column_stack([[0.0, 0.01, 0.02, 0.03], np.zeros(4)])
    w2 = np.array([[10.0, 20.0], [10.0, 20.0], [10.5, 20.0], [11.0, 18.0]])
    run = replace(_run(1.0), t_s=t, y=y, w2=w2)
    s = _long_run_summary(run, duration_s=2.0, window_s=1.0)
    assert s.mark_s == 2.0
    assert s.x_mark_m == pytest.approx(0.015)  # mean x over t in [1, 2]
    assert s.w2_mark == (10.5, 20.0) and s.w2_end == (11.0, 18.0)
    assert s.w2_change == pytest.approx(0.1)  # w22: 20 -> 18 (w21 moved 0.5/10.5)
    assert s.weights_drifting
    w2[-1] = [10.5, 19.0]  # 5 % exactly is not "more than 5 %"
    s = _long_run_summary(replace(run, w2=w2), duration_s=2.0, window_s=1.0)
    assert s.w2_change == pytest.approx(0.05) and not s.weights_drifting
    s = _long_run_summary(replace(run, w2=None), duration_s=2.0, window_s=1.0)
    assert s.w2_change is None and not s.weights_drifting

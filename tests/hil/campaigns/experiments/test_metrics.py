"""The metric functions of hil.campaigns.experiments.metrics on signals and a log written by
hand, with the expected figures worked out by hand."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hil.campaigns.experiments.metrics import (
    metrics_from_log,
    recovery_time,
    rms,
    steady_state_offset,
)
from hil.campaigns.experiments.settings import Pulse
from hil.runlog.mcap_read import read_run
from hil.runlog.recording import McapRecorder


def test_steady_state_offset_is_the_mean_over_the_last_window() -> None:
    t = np.arange(0.0, 10.01, 0.5)  # 0, 0.5, ..., 10
    x = np.where(t >= 8.0, 0.01, 0.0)
    # window 2 s: the samples at 8.0, 8.5, 9.0, 9.5, 10.0, all 0.01
    assert steady_state_offset(t, x, 2.0) == pytest.approx(0.01)
    # a ramp x = t: the last 1 s holds 9.0, 9.5, 10.0 -> mean 9.5
    assert steady_state_offset(t, t, 1.0) == pytest.approx(9.5)
    # window 0: the last sample only
    assert steady_state_offset(t, t, 0.0) == pytest.approx(10.0)
    assert math.isnan(steady_state_offset([], [], 1.0))
    with pytest.raises(ValueError):
        steady_state_offset([0.0, 1.0], [0.0], 1.0)


def test_recovery_time_by_hand() -> None:
    t = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0]
    x = [0.0, 0.0, 0.0, 0.0, 0.0, 0.02, 0.01, 0.006, 0.004, 0.001, 0.0]
    # Event at t = 5; the last sample outside +-5 mm is t = 7 (6 mm), so back at t = 8: 3 s.
    assert recovery_time(t, x, 5.0, 0.0, band_m=0.005) == pytest.approx(3.0)
    # A second excursion at t = 9 pushes the recovery to t = 10: 5 s.
    x2 = [*x[:9], 0.007, 0.0]
    assert recovery_time(t, x2, 5.0, 0.0, band_m=0.005) == pytest.approx(5.0)
    # Relative to a non-zero steady state: x_ref = 0.004 makes t = 6 (6 mm away) the last out.
    assert recovery_time(t, x, 5.0, 0.004, band_m=0.005) == pytest.approx(2.0)
    # Never leaves the band: 0. Still out at the end: None. No sample after the event: None.
    assert recovery_time(t, [0.001] * len(t), 5.0, 0.0) == 0.0
    assert recovery_time(t, [*x[:10], 0.03], 5.0, 0.0) is None
    assert recovery_time(t, x, 11.0, 0.0) is None
    with pytest.raises(ValueError):
        recovery_time(t, x, 5.0, 0.0, band_m=0.0)


def test_rms() -> None:
    assert rms([3.0, -4.0]) == pytest.approx(math.sqrt((9 + 16) / 2))
    assert math.isnan(rms([]))


def test_metrics_from_a_hand_written_log(tmp_path: Path) -> None:
    """A synthetic log: x steps to 0.01 m at t = 1 s, one angle of +-0.002 rad, a trip."""
    path = tmp_path / "synthetic.mcap"
    period = 0.005
    with McapRecorder(path) as rec:
        for k in range(400):  # 2 s
            t = k * period
            x = 0.01 if t >= 1.0 else 0.0
            th = 0.002 if k % 2 == 0 else -0.002
            rec.write("/feedback", round(t * 1e9), {"k": k, "t": t, "y": [x, th]})
        rec.write("/events", 0, {"t": 0.0, "kind": "handshake", "message": "ok"})
        rec.write("/events", 0, {"t": 1.995, "kind": "fallen", "message": "theta beyond"})
        rec.write("/sim/events", 0, {"t": 0.0, "kind": "enable", "message": "on"})
    m = metrics_from_log(
        read_run(path),
        expected_duration_s=2.0,
        steady_window_s=0.5,
        settle_s=0.5,
        pulse=Pulse(1.0, 0.05, 0.1),
    )
    assert m.steady_offset_m == pytest.approx(0.01)
    assert m.steady_std_m == pytest.approx(0.0, abs=1e-15)
    assert m.max_abs_x_m == pytest.approx(0.01)
    assert m.rms_theta_rad == pytest.approx((0.002,))
    assert m.max_abs_theta_rad == pytest.approx((0.002,))
    # max |x - x_ss| after t = 1 s is 0: x is exactly 0.01 from there on
    assert m.max_dev_after_pulse_m == pytest.approx(0.0, abs=1e-15)
    assert m.safety_event and m.safety_events == ("fallen: theta beyond",)
    assert not m.completed
    assert m.recovered is False and m.recovery_time_s is None  # a stopped run did not recover
    assert m.final_weights is None and m.learning_active_fraction is None

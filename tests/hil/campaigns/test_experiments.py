"""The paper-reproduction experiments (hil.campaigns.experiments): metrics on hand-made signals, the
scenario rigs, a quick end-to-end run of the whole tool, and issue #3's done criterion."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hil.campaigns.experiments import (
    ExperimentSettings,
    Pulse,
    Scenario,
    calibrate_bias,
    fine_encoder_tables,
    metrics_from_log,
    recovery_time,
    rms,
    run_paper_experiments,
    run_scenario,
    scenario_rig_tables,
    steady_state_offset,
    write_rig_file,
)
from hil.control.design import lqr_design
from hil.rig.config import load_rig
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run
from hil.runlog.recording import McapRecorder

# --- metric functions on signals computed by hand ------------------------------------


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


# --- the scenario rigs -----------------------------------------------------------------


@pytest.mark.parametrize("kind", ["single", "double"])
def test_scenario_rig_round_trips_and_carries_the_bias(tmp_path: Path, kind: str) -> None:
    settings = ExperimentSettings.quick_settings()
    tables, bias = scenario_rig_tables(kind, settings)  # type: ignore[arg-type]
    rig = write_rig_file(tables, tmp_path / f"{kind}.toml")
    assert rig.to_dict()["tables"] == tables
    assert rig.table("model") == load_rig(kind).table("plant")
    true_mass = rig.table("plant")["links"][0]["mass_kg"]
    assert true_mass == pytest.approx(1.1 * load_rig(kind).table("plant")["links"][0]["mass_kg"])
    assert rig.table("sim")["encoder_offset_counts"][bias.axis] == bias.offset_counts
    # First principles: at rest u = -K X = 0 with true angles 0, so the loop reads the
    # offset delta on the top angle and x_ss = -k_top delta / k_x. Rounding delta to whole
    # counts moves x_ss by at most half a count's worth.
    K = lqr_design(rig).gains
    cpr = rig.encoders[bias.axis].counts_per_unit
    delta = bias.offset_counts / cpr
    assert bias.predicted_offset_m == pytest.approx(-K[-2] * delta / K[0])
    half_count_m = abs(K[-2] / K[0]) * 0.5 / cpr
    assert abs(bias.predicted_offset_m - bias.target_offset_m) <= half_count_m + 1e-12


def test_fine_encoder_tables_keep_the_offset_angle() -> None:
    tables, bias = scenario_rig_tables("double", ExperimentSettings.quick_settings())
    fine = fine_encoder_tables(tables, 100.0)
    for coarse_enc, fine_enc in zip(tables["encoders"], fine["encoders"], strict=True):
        assert fine_enc["counts_per_unit"] == pytest.approx(100 * coarse_enc["counts_per_unit"])
    counts = fine["sim"]["encoder_offset_counts"][bias.axis]
    assert counts == 100 * bias.offset_counts
    assert tables["encoders"][0]["counts_per_unit"] == 40000.0  # the input is not modified


def test_calibrate_bias_sign() -> None:
    rig = load_rig("single")
    assert calibrate_bias(rig, 0.01).offset_counts > 0
    assert calibrate_bias(rig, -0.01).offset_counts < 0


def test_pidnnc_at_eta_zero_is_the_lqr_on_the_scenario_rig(tmp_path: Path) -> None:
    settings = ExperimentSettings.quick_settings()
    tables, _bias = scenario_rig_tables("single", settings)
    rig_path = tmp_path / "single.toml"
    write_rig_file(tables, rig_path)
    pulse = Pulse(0.5, 0.05, 0.1, "pole")
    rig = str(rig_path)
    lqr = run_scenario(Scenario("single", "lqr", None, 1.0, pulse), rig, tmp_path, settings)
    pid = run_scenario(Scenario("single", "pidnnc", 0.0, 1.0, pulse), rig, tmp_path, settings)
    assert lqr.mcap_path.is_file() and pid.mcap_path.is_file()
    assert lqr.y.shape == pid.y.shape == (200, 2)
    np.testing.assert_allclose(pid.y, lqr.y, rtol=0, atol=1e-12)
    assert pid.metrics.max_rel_weight_change == 0.0
    assert lqr.metrics.max_dev_after_pulse_m is not None and lqr.metrics.completed


# --- the whole tool, quick ----------------------------------------------------------


def test_quick_run_writes_reports_figures_and_runs(tmp_path: Path) -> None:
    out = tmp_path / "docs"
    lines: list[str] = []
    report = run_paper_experiments(
        out, quick=True, runs_dir=tmp_path / "runs", progress=lines.append, date="2000-01-02"
    )
    assert report == out / "paper-reproduction.md"
    text = report.read_text(encoding="utf-8")
    assert text.splitlines()[2] == (
        "Generated by `python tools/reproduce_paper.py` on 2000-01-02; do not edit by hand."
    )
    gains = (out / "paper-gains.md").read_text(encoding="utf-8")
    assert "Generated by `python tools/reproduce_paper.py` on 2000-01-02" in gains
    pngs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert pngs == [
        "eta_sweep.png",
        "fig3a_single_no_disturbance.png",
        "fig3b_single_pulse.png",
        "fig3c_single_eta_sign.png",
        "fig6a_double_no_disturbance.png",
        "fig6b_double_pulse.png",
        "weights_drift.png",
    ]
    for name in pngs:
        assert (out / "figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"figures/{name}" in text
    for heading in ("Fig. 3(a)", "Fig. 3(b)", "Fig. 3(c)", "Fig. 6(a)", "Fig. 6(b)", "η sweep"):
        assert f"## {heading}" in text
    # one MCAP per distinct run, and each run reported its metrics
    mcaps = list((tmp_path / "runs").glob("*.mcap"))
    assert len(mcaps) == len(lines) > 10
    assert all("x_ss =" in line for line in lines)


# --- issue #3's done criterion ------------------------------------------------------


@pytest.mark.parametrize("rig", ["single", "double"])
def test_done_criterion_pidnnc_balances_30_s(tmp_path: Path, rig: str) -> None:
    path = tmp_path / f"{rig}.mcap"
    result = run_once(
        RunOptions(
            backend="vcan",
            rig=rig,
            controller="pidnnc",
            lockstep=True,
            duration_s=30,
            log_path=path,
        )
    )
    assert result.error is None
    runlog = read_run(path)
    kinds = {m["kind"] for m in runlog.topic("/events")}
    assert kinds <= {"handshake", "enabled", "disabled"}
    sim_kinds = {m["kind"] for m in runlog.topic("/sim/events")}
    assert sim_kinds <= {"enable", "disable"}
    fb = runlog.topic("/feedback")
    assert len(fb) == 6000
    late = [m["y"][1:] for m in fb if m["t"] >= 3.0]
    assert late
    assert max(abs(v) for angles in late for v in angles) < 0.02

"""The scenario rigs of hil.campaigns.experiments.scenarios (bias, fine encoders) and one
scenario run through the lockstep sim."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.campaigns.experiments.scenarios import (
    Scenario,
    calibrate_bias,
    fine_encoder_tables,
    run_scenario,
    scenario_rig_tables,
    write_rig_file,
)
from hil.campaigns.experiments.settings import ExperimentSettings, Pulse
from hil.control.design import lqr_design
from hil.rig.config import load_rig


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

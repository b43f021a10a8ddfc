"""The studies of issue #15: the presets' adaptive cap is the one the reproduction derives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.campaigns.experiments.scenarios import (
    Scenario,
    run_scenario,
    scenario_rig_tables,
    write_rig_file,
)
from hil.campaigns.experiments.settings import ExperimentSettings, Kind
from hil.control.adaptive_eta import derive_cap
from hil.control.design import lqr_design
from hil.rig.config import load_rig


@pytest.mark.parametrize("kind", ["single", "double"])
def test_the_presets_eta_max_is_the_derived_cap(tmp_path: Path, kind: Kind) -> None:
    # docs/pidnnc.md, "The adaptive cap": the design model's weight margin and the errors
    # of the LQR's 30 s run (no disturbance) on the reproduction's scenario rig.
    settings = ExperimentSettings.full()
    tables, _bias = scenario_rig_tables(kind, settings)
    rig = write_rig_file(tables, tmp_path / "rig.toml")
    lqr = Scenario(kind, "lqr", None, settings.duration_s, None, settings.initial_angle_rad)
    run = run_scenario(lqr, str(tmp_path / "rig.toml"), tmp_path, settings)
    d = lqr_design(rig)
    cap = derive_cap(d.Ad, d.Bd, d.gains, rig.period_s, -np.asarray(run.y))
    assert cap.rounded <= cap.eta_max < 2.5 * cap.rounded
    assert load_rig(kind).table("pidnnc")["eta_max"] == pytest.approx(cap.rounded)

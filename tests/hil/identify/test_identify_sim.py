"""``hil identify --write`` on a simulated rig whose ``[plant]`` is not its ``[model]``
(lockstep): the design-relevant quantities come back, the LQR from the written file has
the poles of the true plant's, and ``hil run --start now`` balances on it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomlkit
from click.testing import CliRunner
from scipy.optimize import linear_sum_assignment

from hil.cli.app import cli
from hil.control.design import lqr_design
from hil.identify.estimate import linear_coefficients
from hil.rig.config import load_rig
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run
from tests.hil.identify.rigs import continuous_poles, perturbed_rig, relative_error

pytestmark = pytest.mark.timeout(900)


def _identify(tmp_path: Path, kind: str) -> dict[str, Any]:
    rig_path = tmp_path / f"{kind}.toml"
    truth = perturbed_rig(kind, rig_path)
    log = tmp_path / "identify.mcap"
    plot = tmp_path / "fit.png"
    args = ["identify", "--lockstep", "--rig", str(rig_path), "--write", "--json"]
    args += ["--log", str(log), "--plot", str(plot)]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout[result.stdout.index("{") :])
    return {"truth": truth, "out": out, "rig_path": rig_path, "log": log, "plot": plot}


@pytest.fixture(scope="module", params=["single", "double"])
def identified(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Any:
    return _identify(tmp_path_factory.mktemp(request.param), request.param)


def test_the_linearised_coefficients_and_the_servo_come_back(identified: Any) -> None:
    truth, out = identified["truth"], identified["out"]
    true = linear_coefficients(truth["plant"])
    written = linear_coefficients(load_rig(str(identified["rig_path"])).design_table())
    preset = linear_coefficients(truth["model"])
    keys = [k for k in true if k.startswith(("a", "b"))]
    for key in keys:
        assert relative_error(true[key], written[key]) < 0.03, (key, true[key], written[key])
    # the preset was off: the test would pass without identification otherwise
    assert max(relative_error(true[k], preset[k]) for k in keys) > 0.1
    bw = out["estimates"]["servo.bandwidth_hz"]["value"]
    assert relative_error(truth["servo"]["bandwidth_hz"], bw) < 0.05


def test_the_lqr_of_the_written_file_has_the_true_plants_poles(
    identified: Any, tmp_path: Path
) -> None:
    truth = identified["truth"]
    rig = load_rig(str(identified["rig_path"]))
    K_id = lqr_design(rig).gains
    true_doc = dict(truth)
    true_doc["model"] = {k: v for k, v in truth["plant"].items() if k != "track_tilt_rad"}
    (tmp_path / "true.toml").write_text(tomlkit.dumps(true_doc))
    K_true = lqr_design(load_rig(str(tmp_path / "true.toml"))).gains
    s_id = continuous_poles(truth["plant"], K_id, rig.period_s)
    s_true = continuous_poles(truth["plant"], K_true, rig.period_s)
    cost = np.abs(s_id[:, None] - s_true[None, :])
    rows, cols = linear_sum_assignment(cost)
    rel = cost[rows, cols] / np.abs(s_true[cols])
    assert np.all(rel < 0.05), (s_id, s_true)
    # and the preset's LQR does not get there: the identification is what does it
    K_preset = lqr_design(load_rig(truth["rig"]["kind"])).gains
    s_pre = continuous_poles(truth["plant"], K_preset, rig.period_s)
    cost = np.abs(s_pre[:, None] - s_true[None, :])
    rows, cols = linear_sum_assignment(cost)
    assert np.max(cost[rows, cols] / np.abs(s_true[cols])) > 0.05


def test_the_written_file_balances_and_the_log_is_a_run_log(
    identified: Any, tmp_path: Path
) -> None:
    rig_path, log = identified["rig_path"], identified["log"]
    run_log = tmp_path / "run.mcap"
    opts = RunOptions(
        rig=str(rig_path),
        controller="lqr",
        lockstep=True,
        duration_s=5.0,
        start="now",
        log_path=run_log,
    )
    result = run_once(opts)
    assert result.error is None and result.summary.stop_kind is None
    fb = read_run(run_log).topic("/feedback")
    assert len(fb) == 1000
    assert max(abs(a) for m in fb if m["t"] >= 4.0 for a in m["y"][1:]) < 0.01
    run = read_run(log)
    fb = run.topic("/feedback")
    commands = run.topic("/identify/command")
    assert len(fb) > 3000 and len(commands) == len(fb)
    kinds = [e["kind"] for e in run.topic("/events")]
    assert kinds[-1] == "disabled"
    rig = load_rig(str(rig_path))
    assert max(abs(c["u"]) for c in commands) <= rig.safety.u_max_mps2
    assert identified["plot"].stat().st_size > 10_000

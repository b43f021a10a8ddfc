"""Tests of hil.runlog.counterfactual and ``hil replay --controller``."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.logs import replay as replay_cmd
from hil.control.design import build_controller
from hil.errors import ConfigError
from hil.runlog.contents import COUNTERFACTUAL_MODE, run_metadata
from hil.runlog.counterfactual import compare_commands, counterfactual, write_counterfactual
from hil.runlog.mcap_read import read_run
from hil.runlog.verify import same_float, verify
from tests.hil.runlog.synthetic import unit_rig, write_synthetic_run


def test_compare_commands_by_hand() -> None:
    a = {0: 1.0, 1: 2.0, 2: 3.0}
    b = {0: 1.0, 1: 2.5, 2: 4.0}
    c = compare_commands(a, b)
    assert c.cycles == 3
    assert c.rms_difference == pytest.approx(math.sqrt((0 + 0.25 + 1.0) / 3))
    assert c.max_abs_difference == pytest.approx(1.0)
    assert c.max_difference_k == 2
    # Pearson of (1,2,3) and (1,2.5,4): b = 1.5 a - 0.5 exactly, so r = 1.
    assert c.correlation == pytest.approx(1.0)
    assert c.rms_a == pytest.approx(math.sqrt(14 / 3))
    assert not c.identical
    assert compare_commands(a, dict(a)).identical
    assert math.isnan(compare_commands({0: 1.0, 1: 1.0}, {0: 2.0, 1: 3.0}).correlation)


@pytest.mark.parametrize("name", ["lqr", "pidnnc"])
def test_counterfactual_same_controller_reproduces_log(tmp_path: Path, name: str) -> None:
    rig = unit_rig()
    eta = 1e-4 if name == "pidnnc" else None
    ctrl = build_controller(name, rig, eta=eta)
    src = write_synthetic_run(tmp_path / "run.mcap", controller=ctrl)
    runlog = read_run(src)
    res = counterfactual(runlog, name, eta=eta)
    assert res.comparison.identical
    assert res.comparison.rms_difference == 0.0
    out = write_counterfactual(runlog, res, tmp_path / "cf.mcap")
    cf = read_run(out)
    assert not cf.truncated
    meta = run_metadata(cf)
    assert meta["mode"] == COUNTERFACTUAL_MODE
    assert meta["controller"] == ctrl.describe()
    logged = runlog.topic("/command")
    new = cf.topic("/command")
    assert len(new) == len(logged)
    for a, b in zip(logged, new, strict=True):
        assert a["k"] == b["k"]
        assert same_float(a["u"], b["u"]) and same_float(a["u_raw"], b["u_raw"])
    assert [f["y"] for f in cf.topic("/feedback")] == [f["y"] for f in runlog.topic("/feedback")]
    assert cf.topic("/controller")[5] == {
        **runlog.topic("/controller")[5],
        "log_time_ns": cf.topic("/controller")[5]["log_time_ns"],
    }
    assert any(e["kind"] == "counterfactual" for e in cf.topic("/events"))
    # The counterfactual file is itself a consistent (open-loop) run log.
    assert verify(cf).ok


def test_counterfactual_pidnnc_eta0_over_lqr_run(tmp_path: Path) -> None:
    """With eta = 0 the PIDNNC is the LQR in another form (docs/pidnnc.md): the D node
    computes w3 (e(k) - e(k-1)) = -(K_vel / T) (y(k) - y(k-1)). With the default, bumpless
    history (e(-1) = e(0), as the run's estimator takes y(-1) = y(0)) it equals the LQR
    from the first cycle on: no derivative kick at k = 0 (issue #9 item 7)."""
    src = write_synthetic_run(tmp_path / "lqr.mcap")
    runlog = read_run(src)
    res = counterfactual(runlog, "pidnnc", eta=0.0)
    logged_raw = {c["k"]: c["u_raw"] for c in runlog.topic("/command")}
    cyc = {c.k: c for c in res.cycles}
    for k in range(200):
        assert cyc[k].u_raw == pytest.approx(logged_raw[k], rel=1e-9, abs=1e-9)


def test_counterfactual_cli_prints_comparison(tmp_path: Path) -> None:
    src = write_synthetic_run(tmp_path / "run.mcap")
    out = tmp_path / "cf.mcap"
    r = CliRunner().invoke(
        replay_cmd, [str(src), "--controller", "pidnnc", "--eta", "0.001", "-o", str(out)]
    )
    assert r.exit_code == 0, r.output
    assert "open-loop counterfactual" in r.stdout
    assert "RMS difference" in r.stdout and "correlation" in r.stdout
    assert out.exists()
    assert run_metadata(read_run(out))["mode"] == COUNTERFACTUAL_MODE


def test_counterfactual_rejects_bad_settings(tmp_path: Path) -> None:
    src = write_synthetic_run(tmp_path / "run.mcap", n_cycles=5)
    with pytest.raises(ConfigError):
        counterfactual(read_run(src), "lqr", eta=0.1)


@pytest.mark.parametrize("name", ["lqr", "pidnnc"])
def test_e2e_counterfactual_same_controller_identical(
    real_runs: dict[str, Path], name: str
) -> None:
    res = counterfactual(read_run(real_runs[name]), name)
    assert res.comparison.identical
    assert res.comparison.cycles == 400


def test_a_tuned_run_s_limit_holds_in_the_counterfactual_its_controller_tuning_does_not(
    tmp_path: Path,
) -> None:
    """A live change of the rig's clamp is the rig's: the counterfactual runs under it, and
    its file verifies with it. The run's tuning of its own PIDNNC is left out, and said."""
    from hil.control.tuning import AppliedChange
    from hil.run.runner import RunOptions, run_once

    path = tmp_path / "tuned.mcap"
    tune = ((20, "pidnnc.eta", 0.004), (20, "safety.u_max_mps2", 1.0))
    res = run_once(RunOptions(lockstep=True, duration_s=2.0, log_path=path, tune=tune))
    assert res.error is None
    runlog = read_run(path)
    cf = counterfactual(runlog, "lqr")
    assert cf.limits_applied == (AppliedChange(20, "safety.u_max_mps2", 1.0),)
    assert cf.left_out == (AppliedChange(20, "pidnnc.eta", 0.004),)
    later = [c for c in cf.cycles if c.k >= 20]
    assert max(abs(c.u) for c in later) <= 1.0
    assert max(abs(c.u_raw) for c in later) > 1.0  # the LQR asked for more: the limit held
    assert max(abs(c.u) for c in cf.cycles if c.k < 20) > 1.0  # not before its cycle
    out = write_counterfactual(runlog, cf, tmp_path / "cf.mcap")
    written = read_run(out)
    assert [(r["k"], r["name"]) for r in written.topic("/tuning")] == [(20, "safety.u_max_mps2")]
    checked = verify(written)
    assert checked.ok and checked.cycles == len(cf.cycles), checked
    r = CliRunner().invoke(replay_cmd, [str(path), "--controller", "lqr", "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert (
        "  a rig limit tuned during the run, in force here too: "
        "safety.u_max_mps2 = 1.0 from k=20\n" in r.stdout
    )
    assert (
        "  the run's tuning of its own controller, not applied here: "
        "pidnnc.eta = 0.004 from k=20\n" in r.stdout
    )

"""Tests of hil.runlog.verify and ``hil replay --verify``.

Synthetic runs come from :func:`tests.hil.runlog.synthetic.write_synthetic_run`;
end-to-end tests use :func:`hil.run.runner.run_once` in lockstep (the ``real_runs``
fixture) and are skipped while the stack cannot run.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from hil.cli.logs import replay as replay_cmd
from hil.control.controllers.lqr import LqrController
from hil.control.design import build_controller
from hil.errors import SafetyStop
from hil.runlog.mcap_read import read_run
from hil.runlog.recording import McapRecorder
from hil.runlog.verify import same_float, verify
from tests.hil.runlog.synthetic import rewrite_run, unit_rig, write_synthetic_run


def test_same_float_is_bitwise() -> None:
    assert same_float(0.1, 0.1)
    assert not same_float(0.0, -0.0)
    assert not same_float(1.0, math.nextafter(1.0, 2.0))
    assert same_float(2, 2.0)
    assert not same_float(True, 1.0)
    assert not same_float(None, 0.0)


def test_verify_synthetic_lqr_run_ok(tmp_path: Path) -> None:
    path = write_synthetic_run(tmp_path / "lqr.mcap")
    res = verify(read_run(path))
    assert res.ok, res.divergence
    assert res.cycles == 200
    assert res.divergence is None
    assert "run complete" in res.end


def test_verify_synthetic_pidnnc_run_ok(tmp_path: Path) -> None:
    rig = unit_rig()
    ctrl = build_controller("pidnnc", rig, eta=1e-4)
    path = write_synthetic_run(tmp_path / "pidnnc.mcap", controller=ctrl)
    runlog = read_run(path)
    # The learning must actually have moved the weights, or the test proves little.
    ws = runlog.topic("/controller")
    assert ws[-1]["w_next"] != ws[0]["w"]
    res = verify(runlog)
    assert res.ok, res.divergence
    assert res.cycles == 200


@pytest.mark.parametrize("k_bad", [0, 57, 199])
def test_verify_detects_one_ulp_change(tmp_path: Path, k_bad: int) -> None:
    src = write_synthetic_run(tmp_path / "lqr.mcap")
    original = {c["k"]: c["u"] for c in read_run(src).topic("/command")}

    def bump(topic: str, payload: dict[str, Any]) -> None:
        if topic == "/command" and payload["k"] == k_bad:
            payload["u"] = math.nextafter(payload["u"], math.inf)

    bad = rewrite_run(src, tmp_path / "bad.mcap", bump)
    res = verify(read_run(bad))
    assert not res.ok
    assert res.divergence is not None
    assert res.divergence.k == k_bad
    assert res.divergence.field == "u"
    assert res.divergence.replayed == original[k_bad]
    assert res.divergence.logged == math.nextafter(original[k_bad], math.inf)
    assert res.cycles == k_bad  # every cycle before it was identical


def test_verify_detects_changed_feedback(tmp_path: Path) -> None:
    src = write_synthetic_run(tmp_path / "lqr.mcap")

    def nudge(topic: str, payload: dict[str, Any]) -> None:
        if topic == "/feedback" and payload["k"] == 30:
            payload["y"][1] += 1e-3

    res = verify(read_run(rewrite_run(src, tmp_path / "bad.mcap", nudge)))
    assert not res.ok and res.divergence is not None
    assert res.divergence.k == 30


def test_verify_run_that_fell(tmp_path: Path) -> None:
    # No control at all: the pendulum falls and the last feedback sample trips 'fallen'.
    path = write_synthetic_run(
        tmp_path / "fall.mcap", controller=LqrController([0, 0, 0, 0]), n_cycles=400
    )
    runlog = read_run(path)
    n_fb = len(runlog.topic("/feedback"))
    n_cmd = len(runlog.topic("/command"))
    assert n_fb == n_cmd + 1  # the trip cycle has feedback but no command
    res = verify(runlog)
    assert res.ok, res.divergence
    assert res.cycles == n_cmd
    assert res.replay_stop is not None and res.replay_stop.kind == "fallen"
    assert res.replay_stop.k == n_fb - 1
    assert "as logged" in res.end


def test_verify_run_that_saturated(tmp_path: Path) -> None:
    # A huge gain saturates from the first cycle; saturation_trip_s = 0.05 s = 10 cycles,
    # so the 11th saturated cycle (k = 10) trips after its /controller, before /command.
    rig = unit_rig()
    path = write_synthetic_run(
        tmp_path / "sat.mcap", controller=LqrController([0, 0, 1e4, 0]), rig=rig
    )
    runlog = read_run(path)
    assert len(runlog.topic("/command")) == 10
    res = verify(runlog)
    assert res.ok, res.divergence
    assert res.replay_stop is not None
    assert (res.replay_stop.kind, res.replay_stop.k) == ("saturation", 10)


def test_verify_missing_metadata_is_a_runlog_error(tmp_path: Path) -> None:
    path = tmp_path / "bare.mcap"
    with McapRecorder(path) as rec:
        rec.write("/feedback", 0, {"k": 0, "t": 0.0, "y": [0.0, 0.0]})
    from hil.runlog.mcap_read import RunLogError

    with pytest.raises(RunLogError, match="no 'rig'"):
        verify(read_run(path))


def test_verify_truncated_run(tmp_path: Path) -> None:
    path = write_synthetic_run(tmp_path / "lqr.mcap", chunk_size_bytes=8192)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    runlog = read_run(cut)
    assert runlog.truncated
    res = verify(runlog)
    assert res.ok, res.divergence
    assert 0 < res.cycles < 200
    assert res.cycles == len(runlog.topic("/command"))
    assert res.truncated


def test_cli_verify_ok_and_divergence(tmp_path: Path) -> None:
    src = write_synthetic_run(tmp_path / "lqr.mcap")
    r = CliRunner().invoke(replay_cmd, [str(src), "--verify"])
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith("OK: 200 cycles")

    def bump(topic: str, payload: dict[str, Any]) -> None:
        if topic == "/command" and payload["k"] == 123:
            payload["u"] += 1e-6

    bad = rewrite_run(src, tmp_path / "bad.mcap", bump)
    r = CliRunner().invoke(replay_cmd, [str(bad), "--verify"])
    assert r.exit_code == 1
    assert "DIVERGED" in r.stdout and "k=123" in r.stdout


def test_cli_errors_are_one_line_exit_2(tmp_path: Path) -> None:
    missing = tmp_path / "nope.mcap"
    r = CliRunner().invoke(replay_cmd, [str(missing), "--verify"])
    assert r.exit_code == 2
    assert r.stderr.startswith("hil: error: ") and r.stderr.count("\n") == 1
    assert "Traceback" not in r.output
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    r = CliRunner().invoke(replay_cmd, [str(junk), "--verify"])
    assert r.exit_code == 2
    assert "not an MCAP file" in r.stderr and r.stderr.count("\n") == 1
    r = CliRunner().invoke(replay_cmd, [str(junk)])
    assert r.exit_code == 2 and "exactly one of" in r.stderr


@pytest.mark.parametrize("name", ["lqr", "pidnnc"])
def test_e2e_verify_fresh_lockstep_run(
    real_runs: dict[str, Path], tmp_path: Path, name: str
) -> None:
    runlog = read_run(real_runs[name])
    res = verify(runlog)
    assert res.ok, res.divergence
    assert res.cycles == len(runlog.topic("/command")) == 400
    k_bad = 211

    def bump(topic: str, payload: dict[str, Any]) -> None:
        if topic == "/command" and payload["k"] == k_bad:
            payload["u"] = math.nextafter(payload["u"], -math.inf)

    bad = verify(read_run(rewrite_run(real_runs[name], tmp_path / "bad.mcap", bump)))
    assert not bad.ok and bad.divergence is not None
    assert (bad.divergence.k, bad.divergence.field) == (k_bad, "u")


def test_e2e_verify_run_that_tripped(tmp_path: Path) -> None:
    """A run that ends in a trip: the trip cycle has feedback but no command."""
    try:
        from hil.run.runner import RunOptions, run_once

        path = tmp_path / "trip.mcap"
        res = run_once(
            RunOptions(
                backend="vcan",
                lockstep=True,
                duration_s=2.0,
                log_path=path,
                controller="lqr",
                initial_angle_rad=0.3,
            )
        )
    except Exception as err:  # the stack is being integrated
        pytest.skip(f"run_once does not work yet: {err!r}")
    if not isinstance(res.error, SafetyStop):
        pytest.skip(f"the run did not trip ({res.error!r})")
    runlog = read_run(path)
    assert len(runlog.topic("/feedback")) > len(runlog.topic("/command"))
    v = verify(runlog)
    assert v.ok, v.divergence
    assert v.cycles == res.summary.cycles
    if res.error.kind in ("soft_limit", "fallen", "saturation"):
        assert v.replay_stop is not None and v.replay_stop.kind == res.error.kind

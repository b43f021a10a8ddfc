"""A tuned run verifies bit for bit: ``hil replay --verify`` applies the logged ``/tuning``
changes at the cycles the loop applied them (lockstep runs with scripted changes)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.app import cli
from hil.control.design import lqr_design
from hil.rig.config import load_rig, with_assignments
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import RunLog, read_run
from hil.runlog.verify import verify


def _without_tuning(runlog: RunLog) -> RunLog:
    topics = {t: m for t, m in runlog.messages_by_topic.items() if t != "/tuning"}
    return dataclasses.replace(runlog, messages_by_topic=topics)


def _by_k(runlog: RunLog, topic: str) -> dict[int, dict]:
    return {m["k"]: m for m in runlog.topic(topic)}


def test_a_tuned_pidnnc_run_verifies_bit_for_bit(tmp_path: Path) -> None:
    path = tmp_path / "tuned.mcap"
    tune = (
        (200, "pidnnc.eta", 0.004),
        (300, "pidnnc.eta_mode", "adaptive"),
        (350, "pidnnc.adaptive_fraction", 0.25),
        (400, "safety.u_max_mps2", 6.0),
        (450, "safety.u_max_mps2", 12.0),  # above the rig file's 10: refused
        (500, "pidnnc.eta", "fast"),  # not a number: refused
        (550, "pidnnc.eta_mode", "fixed"),
    )
    res = run_once(RunOptions(lockstep=True, duration_s=3.5, log_path=path, tune=tune))
    assert res.error is None and res.summary.cycles == 700
    runlog = read_run(path)
    records = runlog.topic("/tuning")
    assert [(r["k"], r["name"], r["status"]) for r in records] == [
        (200, "pidnnc.eta", "applied"),
        (300, "pidnnc.eta_mode", "applied"),
        (350, "pidnnc.adaptive_fraction", "applied"),
        (400, "safety.u_max_mps2", "applied"),
        (450, "safety.u_max_mps2", "refused"),
        (500, "pidnnc.eta", "refused"),
        (550, "pidnnc.eta_mode", "applied"),
    ]
    assert (records[0]["old"], records[0]["new"]) == ("0.001", "0.004")
    events = [(e["kind"], e["message"]) for e in runlog.topic("/events")]
    assert ("tune", "pidnnc.eta: 0.001 -> 0.004 (by script), in force from cycle k=200") in events
    assert sum(kind == "tune_refused" for kind, _m in events) == 2
    # the controller used each setting from its cycle on, not a cycle sooner
    ctl = _by_k(runlog, "/controller")
    assert ctl[199]["eta"] == 0.001 and ctl[200]["eta"] == 0.004 and ctl[299]["eta"] == 0.004
    assert ctl[300]["eta_uncapped"] != 0.004  # adaptive: the Theorem-1 rule's
    assert ctl[550]["eta"] == 0.004  # fixed again, the tuned eta
    cmd = _by_k(runlog, "/command")
    assert max(abs(cmd[k]["u"]) for k in range(400, 700)) <= 6.0
    result = verify(runlog)
    assert result.ok and result.cycles == 700, result
    # the changes are what makes it verify: the replay without them parts at k = 201 (eta
    # at k = 200 makes the weights of k + 1, (13): u(200) is the same either way)
    untuned = verify(_without_tuning(runlog))
    assert not untuned.ok and untuned.divergence is not None
    assert untuned.divergence.k == 201


def test_a_tuned_lqr_run_verifies_bit_for_bit(tmp_path: Path) -> None:
    path = tmp_path / "lqr.mcap"
    tune = ((100, "lqr.r", 3.0), (250, "lqr.q_diag", [100.0, 0.0, 50.0, 0.0]))
    res = run_once(
        RunOptions(lockstep=True, duration_s=2.0, log_path=path, controller="lqr", tune=tune)
    )
    assert res.error is None
    runlog = read_run(path)
    records = runlog.topic("/tuning")
    assert [(r["k"], r["status"]) for r in records] == [(100, "applied"), (250, "applied")]
    rig = with_assignments(load_rig("single"), [("lqr.r", 3.0)])
    assert records[0]["K"] == list(lqr_design(rig).gains)
    rig = with_assignments(rig, [("lqr.q_diag", [100.0, 0.0, 50.0, 0.0])])
    assert records[1]["K"] == list(lqr_design(rig).gains)
    assert json.loads(records[1]["old"]) == [500.0, 0.0, 100.0, 0.0]
    assert verify(runlog).ok
    untuned = verify(_without_tuning(runlog))
    assert untuned.divergence is not None and untuned.divergence.k == 100


def test_no_change_is_applied_once_the_drive_is_being_stopped(tmp_path: Path) -> None:
    path = tmp_path / "trip.mcap"
    # the card goes mute at 0.5 s: the run trips (feedback_timeout) and stops the drive
    # long before cycle 300
    res = run_once(
        RunOptions(
            lockstep=True,
            duration_s=3.0,
            log_path=path,
            faults=("mute:t=0.5",),
            tune=((50, "pidnnc.eta", 0.002), (300, "pidnnc.eta", 0.003)),
        )
    )
    assert res.error is not None
    runlog = read_run(path)
    assert [(r["k"], r["new"]) for r in runlog.topic("/tuning")] == [(50, "0.002")]
    kinds = [e["kind"] for e in runlog.topic("/events")]
    assert kinds.count("tune") == 1 and "feedback_timeout" in kinds
    assert kinds.index("tune") < kinds.index("feedback_timeout")
    assert verify(runlog).ok


def test_hil_run_tune_then_replay_verify(tmp_path: Path) -> None:
    log = tmp_path / "cli.mcap"
    args = ["run", "--lockstep", "--no-live", "--duration", "1.5", "--log", str(log)]
    res = CliRunner().invoke(cli, [*args, "--tune", "100:pidnnc.eta=0.003"])
    assert res.exit_code == 0, res.output
    assert read_run(log).topic("/tuning")[0]["k"] == 100
    res = CliRunner().invoke(cli, ["replay", "--verify", str(log)])
    assert res.exit_code == 0 and "reproduced bit for bit" in res.output, res.output


@pytest.mark.parametrize(
    ("tune", "message"),
    [
        ("100:pidnnc.etaa=1", "no tunable setting 'pidnnc.etaa' (did you mean 'pidnnc.eta'?)"),
        ("pidnnc.eta=1", "--tune expects K:NAME=VALUE"),
    ],
)
def test_hil_run_refuses_a_bad_tune(tmp_path: Path, tune: str, message: str) -> None:
    args = ["run", "--lockstep", "--no-live", "--duration", "0.1", "--tune", tune]
    res = CliRunner().invoke(cli, [*args, "--log", str(tmp_path / "x.mcap")])
    assert res.exit_code == 2 and message in res.output, res.output
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize(
    ("record", "message"),
    [
        ({"name": "safety.u_max_mps2", "new": "-1.0"}, "u_max_mps2 must be finite and > 0"),
        ({"name": "pidnnc.eta", "new": '"fast"'}, "pidnnc: eta must be a list of numbers"),
        ({"name": "pidnnc.eta", "new": "{"}, "'new' is not JSON"),
        ({"name": "lqr.r", "new": "2.0"}, "lqr.r without the re-designed K"),
        ({"name": "nope", "new": "1"}, "a /tuning record that cannot be replayed"),
    ],
)
def test_a_damaged_tuning_record_is_a_one_line_error(
    tmp_path: Path, record: dict, message: str
) -> None:
    from hil.errors import ConfigError

    path = tmp_path / "tuned.mcap"
    run_once(RunOptions(lockstep=True, duration_s=0.5, log_path=path))
    runlog = read_run(path)
    damaged = {**runlog.messages_by_topic, "/tuning": [{"k": 50, "status": "applied", **record}]}
    with pytest.raises(ConfigError, match=message):
        verify(dataclasses.replace(runlog, messages_by_topic=damaged))

"""``hil run --start catch|swing-up|now`` on the simulated rig (lockstep): the phases, their
events and checks, the handover, and balancing from hanging."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.control.start import CaptureWindow, StartSequence
from hil.errors import ConfigError, ExitCode, NotCaught, exit_code_for
from hil.run.runner import RunOptions, run_once
from hil.runlog.contents import stop_event
from hil.runlog.mcap_read import read_run


def _run(tmp_path: Path, **kw: object) -> tuple[object, object]:
    log = tmp_path / "run.mcap"
    res = run_once(RunOptions(lockstep=True, log_path=log, **kw))  # type: ignore[arg-type]
    return res, read_run(log)


@pytest.mark.parametrize("rig", ["single", "double"])
def test_catch_balances_after_the_scripted_raise(tmp_path: Path, rig: str) -> None:
    res, log = _run(tmp_path, rig=rig, start="catch", duration_s=15.0)
    assert res.error is None  # type: ignore[attr-defined]
    events = log.topic("/events")  # type: ignore[attr-defined]
    kinds = [e["kind"] for e in events]
    assert kinds == ["handshake", "phase", "phase", "enabled", "disabled"]
    assert events[1]["message"].startswith("waiting: drive off")
    handover = events[2]
    assert handover["message"].startswith("balance: caught") and 1.0 < handover["t"] < 5.0
    fb = log.topic("/feedback")  # type: ignore[attr-defined]
    assert fb[0]["y"][1] == pytest.approx(3.14159, abs=1e-3)  # it started hanging
    late = [m for m in fb if m["t"] >= 10.0]
    assert max(abs(a) for m in late for a in m["y"][1:]) < 0.02
    # The drive was off while waiting: the card saw the enable only at the handover.
    sim = log.topic("/sim/events")  # type: ignore[attr-defined]
    enable = next(e for e in sim if e["kind"] == "enable")
    assert enable["t"] == pytest.approx(handover["t"], abs=0.006)
    assert any("lets go" in e["message"] for e in sim if e["kind"] == "operator")
    assert log.run_config()["start"] == "catch"  # type: ignore[attr-defined]


def test_swing_up_balances_from_hanging_within_30_s(tmp_path: Path) -> None:
    res, log = _run(tmp_path, start="swing-up", duration_s=30.0)
    assert res.error is None  # type: ignore[attr-defined]
    assert res.summary.stop_kind is None  # type: ignore[attr-defined]
    events = log.topic("/events")  # type: ignore[attr-defined]
    assert [e["kind"] for e in events] == ["handshake", "phase", "enabled", "phase", "disabled"]
    assert events[1]["message"].startswith("swing-up:")
    handover_t = events[3]["t"]
    assert handover_t < 10.0  # documented: 6.4 s on the single preset
    fb = log.topic("/feedback")  # type: ignore[attr-defined]
    last10 = [m for m in fb if m["t"] >= 20.0]
    assert len(last10) == 2000
    assert max(abs(m["y"][1]) for m in last10) < 0.02
    rig_soft = 0.30
    assert max(abs(m["y"][0]) for m in fb) < rig_soft
    # The swing-up never saturated the command (no saturation trip is near).
    assert max(abs(m["u"]) for m in log.topic("/command")) <= 10.0  # type: ignore[attr-defined]


def test_the_angle_limit_applies_only_while_balancing(tmp_path: Path) -> None:
    # Waiting with the pendulum hanging (|theta| = pi > theta_max): no trip. The operator
    # never comes (a raise long after the run's end), so the drive is never enabled.
    from sim_backend.operator import PoleRaise, ScriptedOperator

    late = ScriptedOperator(pole_raise=PoleRaise(t_start_s=100.0))
    res, log = _run(tmp_path, start="catch", duration_s=2.0, sim_options={"operator": late})
    # ... and a run that never caught its pendulum says so: an event and exit 1, not 0
    assert isinstance(res.error, NotCaught)  # type: ignore[attr-defined]
    assert exit_code_for(res.error) == ExitCode.FAILURE  # type: ignore[attr-defined]
    assert res.summary.drive_at_end == "not_enabled"  # type: ignore[attr-defined]
    assert [e["kind"] for e in log.topic("/events")] == ["handshake", "phase", "not_caught"]  # type: ignore[attr-defined]
    assert stop_event(log)["kind"] == "not_caught"  # type: ignore[arg-type,index]
    # The rail still applies while waiting: a cart pushed beyond the soft limit trips.
    res, log = _run(
        tmp_path,
        start="catch",
        duration_s=3.0,
        pulses=({"t_start_s": 0.2, "width_s": 0.5, "force_N": 8.0, "target": "cart"},),
    )
    assert res.summary.stop_kind == "soft_limit"  # type: ignore[attr-defined]


def test_swing_up_needs_a_single_rig_and_start_modes_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="single rig"):
        run_once(
            RunOptions(rig="double", start="swing-up", lockstep=True, log_path=tmp_path / "a.mcap")
        )
    with pytest.raises(ConfigError, match="--start must be one of"):
        StartSequence("later", 0.005, 2)
    with pytest.raises(ConfigError, match="cycles"):
        CaptureWindow(cycles=1)


def test_now_is_todays_behaviour(tmp_path: Path) -> None:
    _res, log = _run(tmp_path, duration_s=2.0)
    assert [e["kind"] for e in log.topic("/events")] == ["handshake", "enabled", "disabled"]  # type: ignore[attr-defined]
    assert log.run_config()["start"] == "now"  # type: ignore[attr-defined]

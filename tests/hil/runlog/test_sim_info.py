"""Tests of hil.runlog.sim_info, hil.runlog.contents.log_kind and ``hil info`` on a
``hil sim`` log (the ``sim_log`` fixture: a real sim with a host run against it)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.logs import info as info_cmd
from hil.runlog.contents import SIM_FORMAT, log_kind
from hil.runlog.mcap_read import read_run
from hil.runlog.recording import McapRecorder
from hil.runlog.sim_info import format_sim_info, sim_info
from tests.hil.runlog.sim_logs import SIM_CYCLES

PERIOD_S = 0.005  # the single preset's


def test_log_kind(sim_log: Path, real_runs: dict[str, Path], tmp_path: Path) -> None:
    assert log_kind(read_run(sim_log)) == "sim"
    # A host run of the simulated card has /sim/* topics too, and is a run.
    host = read_run(real_runs["lqr"])
    assert "/sim/truth" in host.messages_by_topic
    assert log_kind(host) == "run"
    # A sim log cut before its metadata record: known by its topics alone.
    bare = tmp_path / "bare.mcap"
    with McapRecorder(bare) as rec:
        rec.write("/sim/truth", 0, {"k": 0, "t": 0.0})
        rec.write("/events", 0, {"t": 0.0, "kind": "start", "message": "hil sim"})
    assert log_kind(read_run(bare)) == "sim"


def test_sim_info_of_a_real_sim_log(sim_log: Path) -> None:
    si = sim_info(read_run(sim_log))
    assert not si.truncated and si.kind == "sim" and si.format == SIM_FORMAT
    assert (si.rig_name, si.rig_kind, si.period_s, si.node_id) == ("single", "single", 0.005, 1)
    assert si.transport == "pty" and si.backend_uri == f"serial:{si.endpoint}"
    assert si.lockstep is True and si.hold is False
    # Lockstep: Sync k latches the plant at k T; the Command of cycle k arrives then.
    assert (si.syncs, si.commands) == (SIM_CYCLES, SIM_CYCLES)
    assert si.first_command_s == 0.0
    assert si.last_command_s == pytest.approx((SIM_CYCLES - 1) * PERIOD_S)
    assert si.sim_time_s == pytest.approx((SIM_CYCLES - 1) * PERIOD_S)
    assert [e["kind"] for e in si.card_events] == ["enable", "disable"]
    assert si.stop_message is not None and si.stop_message.startswith("stopped (stopped)")
    assert f"{SIM_CYCLES} Syncs, {SIM_CYCLES} Commands" in si.stop_message
    assert si.topics == {
        "/events": 2,
        "/sim/command": SIM_CYCLES,
        "/sim/events": 2,
        "/sim/truth": SIM_CYCLES,
    }


def test_cli_info_of_a_sim_log(sim_log: Path) -> None:
    r = CliRunner().invoke(info_cmd, [str(sim_log)])
    assert r.exit_code == 0, r.output
    lines = r.stdout.splitlines()
    assert lines[0] == f"sim log:    {sim_log}"
    assert "the simulated card's own log, not a host run" in lines[1]
    text = r.stdout
    assert "mode:" not in text and "controller:" not in text  # nothing of a host run
    assert "transport:  pty on /dev/" in text
    assert "clock:      lockstep (each Sync advances one period)" in text
    assert f"duration:   {(SIM_CYCLES - 1) * PERIOD_S:.3f} s of simulation time" in text
    assert (
        f"host:       {SIM_CYCLES} Syncs, {SIM_CYCLES} Commands (Commands from t = 0.000 s "
        f"to {(SIM_CYCLES - 1) * PERIOD_S:.3f} s)"
    ) in text
    assert "card events: 2" in text and "enable: axis 0 drive enabled" in text
    assert r.stderr == ""
    r = CliRunner().invoke(info_cmd, [str(sim_log), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["kind"] == "sim" and d["syncs"] == SIM_CYCLES and d["transport"] == "pty"


def test_info_of_a_truncated_sim_log(sim_log: Path, tmp_path: Path) -> None:
    data = sim_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 3 // 4])
    runlog = read_run(cut)
    assert runlog.truncated and runlog.message_count > 0
    si = sim_info(runlog)
    assert si.truncated and si.syncs <= SIM_CYCLES
    text = "\n".join(format_sim_info(si))
    assert text.startswith(f"sim log:    {cut}")
    assert f"truncated: {runlog.recovered_count} messages recovered" in text
    if si.stop_message is None:
        assert "stop:       unknown (the file ends before the sim process did)" in text


def test_sim_info_of_a_sim_without_host(tmp_path: Path) -> None:
    from hil.sim.sim_process import SimOptions, run_sim

    log = tmp_path / "idle.mcap"
    res = run_sim(
        SimOptions(transport="pty", lockstep=True, log_path=log, duration_s=0.2),
        handle_signals=False,
    )
    assert res.stop_reason == "duration" and res.error is None
    text = "\n".join(format_sim_info(sim_info(read_run(log))))
    assert "host:       0 Syncs, 0 Commands (no host ran against it)" in text
    assert "card events: 0" in text

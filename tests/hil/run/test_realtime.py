"""hil.run.realtime (``hil run --rt``): each request applied and undone, or refused with a
warning; never a failed run."""

from __future__ import annotations

import gc
import logging
import os
import resource
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.app import cli
from hil.errors import ConfigError, ExitCode
from hil.run import realtime as rt
from hil.run.runner import RunOptions, run_once


def test_cpu_lists_and_the_cpu_chosen(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert rt._parse_cpu_list("2-3,5\n") == [2, 3, 5]
    assert rt._parse_cpu_list("\n") == []
    isolated = tmp_path / "isolated"
    isolated.write_text("3-4\n")
    monkeypatch.setattr(rt, "_ISOLATED", isolated)
    assert rt.choose_cpu() == 3  # an isolated CPU first
    isolated.write_text("\n")
    assert rt.choose_cpu() == max(os.sched_getaffinity(0))


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError):
        rt.RtSettings(priority=0)
    with pytest.raises(ValueError):
        rt.RtSettings(cpu=-1)


def test_what_is_obtained_is_undone_on_the_way_out() -> None:
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    cpus = os.sched_getaffinity(0)
    assert gc.isenabled()
    cpu = min(cpus)
    with rt.realtime(rt.RtSettings(cpu=cpu, lock_memory=False)) as report:
        assert not gc.isenabled()
        if f"pinned to CPU {cpu}" in report.applied:
            assert os.sched_getaffinity(0) == {cpu}
        if any(a.startswith("SCHED_FIFO") for a in report.applied):
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
        assert len(report.applied) + len(report.refused) == 3
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert os.sched_getaffinity(0) == cpus
    assert os.sched_getscheduler(0) == policy and os.sched_getparam(0) == param


def test_refusals_are_one_warning_each_and_the_block_still_runs(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(*_args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    monkeypatch.setattr(resource, "getrlimit", lambda _which: (64 * 1024, 64 * 1024))
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    ran = False
    with caplog.at_level(logging.WARNING, logger="hil.run.realtime"):
        with rt.realtime(rt.RtSettings(cpu=0)) as report:
            ran = True
    assert ran
    assert report.applied == ["garbage collector frozen and disabled"]
    assert [r.split(":")[0] for r in report.refused] == [
        "SCHED_FIFO priority 80",
        "locked memory",
        "pinning to CPU 0",
    ]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 3 and all("\n" not in w for w in warnings)
    assert "RLIMIT_MEMLOCK is 64 kB" in warnings[1]
    assert gc.isenabled()


def test_rt_is_refused_for_lockstep_and_rt_cpu_needs_rt(tmp_path: Path) -> None:
    opts = RunOptions(lockstep=True, log_path=tmp_path / "x.mcap", rt=rt.RtSettings())
    with pytest.raises(ConfigError, match="--rt is for real-time runs"):
        run_once(opts)
    assert not (tmp_path / "x.mcap").exists()
    res = CliRunner().invoke(cli, ["run", "--lockstep", "--rt-cpu", "0", "--log", "y.mcap"])
    assert res.exit_code == ExitCode.USAGE and "--rt-cpu needs --rt" in res.output

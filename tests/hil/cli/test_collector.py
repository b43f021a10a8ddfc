"""``hil run``'s garbage collector: paused while the run starts, the start-up's objects
frozen before the first cycle, unfrozen again where the process is not the command's."""

from __future__ import annotations

import gc
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.app import cli
from hil.cli.collector import start_up_collector


@pytest.fixture
def collector() -> Iterator[None]:
    was_enabled = gc.isenabled()
    yield
    gc.unfreeze()
    if was_enabled:
        gc.enable()


@pytest.mark.usefixtures("collector")
def test_paused_for_the_start_up_then_frozen_and_on_again() -> None:
    gc.enable()
    with start_up_collector(own_process=False) as started:
        assert not gc.isenabled()
        started()
        assert gc.isenabled() and gc.get_freeze_count() > 0
        started()  # once only
        assert gc.isenabled()
    assert gc.isenabled() and gc.get_freeze_count() == 0  # another's process: unfrozen


@pytest.mark.usefixtures("collector")
def test_own_process_keeps_the_start_up_frozen_and_a_paused_collector_stays_paused() -> None:
    gc.enable()
    with start_up_collector(own_process=True):
        assert not gc.isenabled()  # never started: leaving ends the start-up
    assert gc.isenabled() and gc.get_freeze_count() > 0
    gc.unfreeze()
    gc.disable()
    with start_up_collector(own_process=False) as started:
        started()
        assert not gc.isenabled()  # it was off before: it stays off
    assert not gc.isenabled()


def test_hil_run_in_another_process_leaves_no_object_frozen(tmp_path: Path) -> None:
    was_enabled = gc.isenabled()
    res = CliRunner().invoke(
        cli,
        ["run", "--lockstep", "--duration", "0.05", "--no-live", "--log", str(tmp_path / "r.mcap")],
    )
    assert res.exit_code == 0, res.output
    assert gc.get_freeze_count() == 0 and gc.isenabled() == was_enabled


_RUN = r"""
import gc, json, runpy, sys
import hil.control.loop as loop

seen = {}
real_run = loop.ControlLoop.run
def run(self, *args, **kwargs):
    seen["loop"] = [gc.isenabled(), gc.get_freeze_count() > 0]
    return real_run(self, *args, **kwargs)
loop.ControlLoop.run = run
import hil.run.runner as runner
real_build = runner.build_for_run
def build_for_run(*args, **kwargs):
    seen["set-up"] = gc.isenabled()
    return real_build(*args, **kwargs)
runner.build_for_run = build_for_run
sys.argv = ["hil", "run", "--lockstep", "--duration", "0.05", "--no-live", "--log", sys.argv[1]]
try:
    runpy.run_module("hil.cli", run_name="__main__", alter_sys=True)
except SystemExit as stop:
    seen["exit"] = stop.code or 0
seen["end"] = [gc.isenabled(), gc.get_freeze_count() > 0]
print(json.dumps(seen))
"""


def test_the_hil_command_pauses_the_collector_until_the_loop(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", _RUN, str(tmp_path / "r.mcap")],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    assert seen == {"set-up": False, "loop": [True, True], "exit": 0, "end": [True, True]}

"""A real-time ``hil run`` starved of its CPU trips ``realtime_lost`` (exit 7), drive off.

The starvation is deterministic: the test stops the run's process with SIGSTOP for
100 ms, lets it go for 50 ms, and again, until it ends (the cpulimit way). Two thirds of
the period slots then pass with the loop stopped, far beyond ``late_share_max`` (20 %),
whatever else the machine does: a busy machine only makes the loop later. The card's
watchdog and feedback timeout are set beyond the stops so that what trips is the host's
loop-health policy (the in-process simulated card's clock skips a pause of its process).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from hil.errors import ExitCode
from hil.runlog.mcap_read import read_run
from tests.hil.rig_fixtures import RELAXED_TIMING

REPO = Path(__file__).resolve().parents[3]


def test_a_run_stopped_two_thirds_of_the_time_trips_realtime_lost(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "hil.cli", "run", "--backend", "vcan"),
            *("--duration", "60", "--no-live", "--log", str(log)),
            *(arg for a in RELAXED_TIMING for arg in ("--set", a)),
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120  # the start (imports) on a loaded machine
        while not log.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        stops = 0
        while proc.poll() is None and time.monotonic() < deadline:
            os.kill(proc.pid, signal.SIGSTOP)
            time.sleep(0.100)
            os.kill(proc.pid, signal.SIGCONT)
            stops += 1
            time.sleep(0.050)
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
            proc.kill()
            proc.wait()
    assert proc.returncode == int(ExitCode.SAFETY_STOP), err
    assert "hil: error: realtime_lost: " in err
    events = read_run(log).topic("/events")
    kinds = [e["kind"] for e in events]
    assert "realtime_lost" in kinds, kinds
    assert kinds[-1] == "disabled", kinds
    assert kinds.index("enabled") < kinds.index("realtime_lost")
    assert stops > 0

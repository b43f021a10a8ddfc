"""One clock for everything in a log (issue #19): the events of a real-time run are on the
``/feedback`` clock, not ``cycles x T``, and in order; ``hil zero/home/jog`` stamp their
handshake on the session's clock, not the machine's uptime.

Real runs on the simulated rig, read back from their MCAP logs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hil.control.phases import LoopStatus
from hil.rig.config import load_rig, parse_assignment
from hil.run.runner import RunOptions, run_once
from hil.run.zero import measure_zero
from hil.runlog.mcap_read import read_run
from tests.hil.rig_fixtures import LOOP_HEALTH_OFF

STALL_S = 0.3


def _stalled_run(path: Path) -> Any:
    """A real-time run whose host stalls once for 0.3 s (the slots it overlapped are
    skipped, so ``cycles x T`` falls behind the clock), then, 40 cycles later, the stop
    key."""
    stop: list[Callable[..., None]] = []
    stalled = [False]

    def on_status(status: LoopStatus) -> None:
        if stalled[0] and status.k >= 80:
            stop[0]("the stop key", operator=True)
        elif status.k >= 40 and not stalled[0]:
            stalled[0] = True
            time.sleep(STALL_S)

    return run_once(
        RunOptions(
            backend="vcan",
            duration_s=2.0,
            log_path=path,
            # about the clock of the events, not deadlines: a loaded machine
            assignments=tuple(parse_assignment(a) for a in LOOP_HEALTH_OFF),
        ),
        on_status=on_status,
        register_stop=stop.append,
    )


def test_events_of_a_real_time_run_are_on_the_feedback_clock(tmp_path: Path) -> None:
    path = tmp_path / "stalled.mcap"
    res = _stalled_run(path)
    assert res.error is None, res.error
    runlog = read_run(path)
    feedback = runlog.topic("/feedback")
    events = runlog.topic("/events")
    kinds = [e["kind"] for e in events]
    assert kinds[-2:] == ["operator_stop", "disabled"], kinds
    last_fb = feedback[-1]
    # cycles x T lags the clock by the stall: the old stamps were that far behind
    assert last_fb["t"] > last_fb["k"] * 0.005 + 0.8 * STALL_S
    for ev in events:
        if ev["kind"] not in ("handshake", "enabled"):
            # payload time and log time: the same clock
            assert abs(ev["log_time_ns"] - feedback[0]["log_time_ns"] - ev["t"] * 1e9) < 2e6
    stop, disabled = events[-2], events[-1]
    assert last_fb["t"] <= stop["t"] <= disabled["t"], (last_fb["t"], stop["t"], disabled["t"])
    assert last_fb["log_time_ns"] <= stop["log_time_ns"] <= disabled["log_time_ns"]
    times = [e["log_time_ns"] for e in events]
    assert times == sorted(times)


def test_zero_stamps_its_handshake_on_the_session_clock(tmp_path: Path) -> None:
    """Real time (not lockstep): the handshake came at the machine's uptime (3,379 s)."""
    path = tmp_path / "zero.mcap"
    measure_zero("vcan", load_rig("single"), duration_s=0.3, log_path=path)
    runlog = read_run(path)
    events = runlog.topic("/events")
    feedback = runlog.topic("/feedback")
    assert events[0]["kind"] == "handshake"
    assert 0.0 <= events[0]["t"] < 1.0, events[0]
    assert events[0]["t"] <= feedback[0]["t"]
    assert events[0]["log_time_ns"] <= feedback[0]["log_time_ns"]
    assert all(0.0 <= e["t"] <= feedback[-1]["t"] + 1.0 for e in events), events

"""CAN exports of lockstep runs on the simulated time axis (issue #10, item 4): real
lockstep runs of the whole stack, read back with python-can and replayed by can.player."""

from __future__ import annotations

import csv
import itertools
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from firmware_protocol import EStop, Sync, encode
from hil.run.runner import RunOptions, run_once
from hil.runlog.export import LOCKSTEP_FRAME_STEP_S, can_messages, export_run, is_lockstep
from hil.runlog.mcap_read import read_run
from hil.runlog.recording import McapRecorder

SYNC_ID, _ = encode(Sync(seq=0), node_id=1)
ESTOP_ID, _ = encode(EStop(reason=1), node_id=1)
PERIOD_S = 0.005


def _lockstep_run(path: Path, duration_s: float) -> Path:
    res = run_once(RunOptions(backend="vcan", lockstep=True, duration_s=duration_s, log_path=path))
    assert res.error is None, res.error
    return path


@pytest.fixture(scope="module")
def run10(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _lockstep_run(tmp_path_factory.mktemp("ls") / "ls10.mcap", 10.0)


def _read(path: Path) -> list[can.Message]:
    with can.LogReader(path) as reader:
        return list(reader)


@pytest.mark.parametrize("fmt", ["blf", "asc"])
def test_lockstep_export_spans_the_run_with_a_sync_every_period(
    run10: Path, tmp_path: Path, fmt: str
) -> None:
    runlog = read_run(run10)
    assert is_lockstep(runlog)
    got = _read(export_run(runlog, fmt, tmp_path / f"ls.{fmt}").path)
    span = got[-1].timestamp - got[0].timestamp
    # The last frames are the shutdown's: in the last cycle (9.995 s), in which the card
    # saw them (its clock moves only on Sync), after that cycle's own frames.
    assert 10.0 - PERIOD_S < span < 10.0
    syncs = [m.timestamp for m in got if m.arbitration_id == SYNC_ID and not m.is_rx]
    assert len(syncs) >= 1999
    intervals = [b - a for a, b in itertools.pairwise(syncs)]
    assert statistics.median(intervals) == pytest.approx(PERIOD_S, abs=1e-6)
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)


def test_lockstep_frames_stay_inside_their_cycle_and_keep_order(run10: Path) -> None:
    runlog = read_run(run10)
    msgs = can_messages(runlog)
    # Cycle k's frames: rx and tx messages logged at k * T; every frame stamped in
    # [k T, (k + 1) T), SYNC first in every cycle after the handshake cycle 0.
    by_ns: dict[int, int] = {}
    for topic in ("/can/rx", "/can/tx"):
        for m in runlog.topic(topic):
            by_ns[int(m["log_time_ns"])] = by_ns.get(int(m["log_time_ns"]), 0) + len(m["frames"])
    assert len(msgs) == sum(by_ns.values())
    i = 0
    for ns in sorted(by_ns):
        group = msgs[i : i + by_ns[ns]]
        i += by_ns[ns]
        k_s = ns / 1e9
        assert [m.timestamp for m in group] == pytest.approx(
            [k_s + j * LOCKSTEP_FRAME_STEP_S for j in range(len(group))], abs=1e-12
        )
        assert all(k_s <= m.timestamp < k_s + PERIOD_S for m in group)
        if 0 < ns < 10 * 10**9:
            assert group[0].arbitration_id == SYNC_ID
            # rx answers come after the SYNC they answer (measured order kept).
            assert not group[0].is_rx and any(m.is_rx for m in group)


def test_lockstep_export_lines_up_with_the_signal_table(run10: Path, tmp_path: Path) -> None:
    runlog = read_run(run10)
    with export_run(runlog, "csv", tmp_path / "s.csv").path.open(newline="") as fh:
        t_s = {int(r["k"]): float(r["t_s"]) for r in csv.DictReader(fh)}
    sync_at = {
        round(m.timestamp / PERIOD_S): m.timestamp
        for m in can_messages(runlog)
        if m.arbitration_id == SYNC_ID and not m.is_rx
    }
    for k in (1, 2, 1000, 1999):
        assert sync_at[k] == pytest.approx(t_s[k], abs=1e-9)
        assert t_s[k] == pytest.approx(k * PERIOD_S, abs=1e-12)


def test_real_time_log_keeps_measured_stamps(tmp_path: Path) -> None:
    # No lockstep metadata, wall-clock log times: the measured frame times, on Unix time.
    t0_ns = 1_700_000_000 * 10**9
    path = tmp_path / "rt.mcap"
    with McapRecorder(path) as rec:
        rec.run_config({"lockstep": False})
        for k in range(3):
            frame = {"t": 0.5 + k * 0.005 + 1e-4 * k, "id": 0x21, "data": "0100"}
            rec.write("/can/tx", t0_ns + k * 5_000_000, {"k": k, "frames": [frame]})
    runlog = read_run(path)
    assert not is_lockstep(runlog)
    stamps = [m.timestamp for m in can_messages(runlog)]
    # The measured spacing (5.1 ms, not the 5 ms log-time grid), moved to Unix time.
    assert [s - stamps[0] for s in stamps] == pytest.approx([0.0, 0.0051, 0.0102], abs=1e-6)
    assert stamps[0] == pytest.approx(1.7e9, abs=1e-3)


def test_can_player_replays_a_lockstep_export_at_real_speed(tmp_path: Path) -> None:
    run = _lockstep_run(tmp_path / "ls1.mcap", 1.0)
    blf = export_run(read_run(run), "blf", tmp_path / "ls1.blf").path
    cmd = [sys.executable, "-m", "can.player", "-i", "virtual", "-c", "export-test", str(blf)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
    wall_s = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr
    # Coarse: the 1 s of frames take ~1 s (1.15 s measured with the interpreter start);
    # the old wall-clock stamps of a lockstep run replayed in ~0.07 s. The lower bound is
    # the check (no load makes the player faster); the upper one only catches stamps
    # scaled wrong, not a loaded machine's slow start (it once took over 3 s here).
    assert 0.8 < wall_s < 30.0


def test_the_shutdown_is_exported_at_the_cycles_in_which_the_card_saw_it(tmp_path: Path) -> None:
    # Issue #22: the card stops transmitting at 5 s; the host's disable goes unanswered
    # and it sends 12 EStops one period apart, a Sync between two (in lockstep one Sync
    # is one period of the card's clock). Read back by python-can's own ASCReader.
    path = tmp_path / "mute.mcap"
    res = run_once(
        RunOptions(
            backend="vcan", lockstep=True, duration_s=10.0, log_path=path, faults=("mute:t=5",)
        )
    )
    assert res.summary.drive_at_end == "unconfirmed"
    runlog = read_run(path)
    asc = export_run(runlog, "asc", tmp_path / "mute.asc").path
    with can.ASCReader(asc) as reader:
        got = list(reader)
    estops = [m.timestamp for m in got if m.arbitration_id == ESTOP_ID and not m.is_rx]
    assert len(estops) == 12
    # a period apart, give or take their rank in their cycles (the first follows the
    # disable too); they were 10 us apart, all 12 in one cycle, before issue #22
    assert [b - a for a, b in itertools.pairwise(estops)] == pytest.approx(
        [PERIOD_S] * 11, abs=LOCKSTEP_FRAME_STEP_S + 1e-9
    )
    # each EStop in the cycle of the Sync before it, stamped where the card noted it
    syncs = [m.timestamp for m in got if m.arbitration_id == SYNC_ID and not m.is_rx]
    for t in estops:
        sync_t = max(s for s in syncs if s <= t)
        assert 0 < t - sync_t < PERIOD_S
    card = sorted({e["t"] for e in runlog.topic("/sim/events") if e["kind"] == "estop"})
    assert len(card) == 12
    assert [math.floor(t / PERIOD_S + 1e-6) for t in estops] == [round(t / PERIOD_S) for t in card]
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)

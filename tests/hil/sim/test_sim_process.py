"""``hil sim``: the simulated rig as its own process.

In-process runs of :class:`hil.sim.sim_process.SimProcess` (lockstep recording, the hold),
the CLI's errors and exit codes, and the host-death scenario with two real processes:
``hil sim --transport pty`` and ``hil run --backend serial:PATH``, the host SIGKILLed
while balancing. The runs that a card's firmware decides (the lockstep log, the hold,
the host's death) run on both firmwares, the Python model and the C card
(``--firmware c``). Times are measured on the sim's own clock (its log), never on the
wall clock; waits are bounded only so that a broken build fails instead of hanging.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from drivers.registry import socketcan_up
from drivers.serial_card import open_serial_card
from hil.cli.sim import register, sim
from hil.errors import ConfigError, ExitCode
from hil.rig.backends import FIRMWARES, axis_configs
from hil.rig.config import load_rig, parse_assignment, with_assignments
from hil.runlog.mcap_read import RunLog, RunLogError, read_run
from hil.sim.sim_log import SIM_METADATA
from hil.sim.sim_process import SimOptions, SimProcess, SimResult
from tests.hil.rig_fixtures import LOOP_HEALTH_OFF, RELAXED_TIMING

REPO = Path(__file__).resolve().parents[3]
SIM = [sys.executable, "-m", "hil.cli", "sim"]
HIL = [sys.executable, "-m", "hil.cli"]
WAIT_S = 5.0  # generous: only a failing test waits this long
START_S = 60.0  # a process' start (imports) on a loaded 2-core machine
# Real-time runs of two processes share a noisy 2-core machine with whatever else runs
# there: stalls of tens of ms happen. The preset's 10 ms feedback timeout and 50 ms
# watchdog are for a real rig; these tests are about the plumbing, so they relax both
# (on the host, and on the sim, whose boot watchdog the host overwrites anyway), within
# what the rig's physics allows (tests/hil/rig_fixtures.py); the loop-health policy of
# docs/safety.md "Loop health" is relaxed too.
RELAXED_SAFETY = (*RELAXED_TIMING, *LOOP_HEALTH_OFF)
_ANNOUNCE = re.compile(r"^hil sim: .* on (\S+) \(use: hil run --backend (\S+)\)$")


def start_sim(*args: str, stderr_path: Path | None = None) -> tuple[subprocess.Popen[str], str]:
    """Start ``hil sim ARGS`` and return it with the path from its first stdout line."""
    err = open(stderr_path, "w") if stderr_path is not None else subprocess.DEVNULL
    proc = subprocess.Popen([*SIM, *args], stdout=subprocess.PIPE, stderr=err, text=True, cwd=REPO)
    if stderr_path is not None:
        err.close()  # type: ignore[union-attr]
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], START_S)
        assert ready, "hil sim did not announce its port"
        line = proc.stdout.readline().strip()
        match = _ANNOUNCE.match(line)
        assert match, f"unexpected first line {line!r} (exit {proc.poll()})"
        path, uri = match.groups()
        assert uri.endswith(path) and os.path.exists(path)
        return proc, path
    except BaseException:
        proc.kill()
        proc.wait()
        raise


def stop_sim(proc: subprocess.Popen[str], sig: int) -> tuple[int, str]:
    """Send ``sig`` and wait; returns (exit code, rest of stdout)."""
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=30)
    return proc.returncode, out


def _kill(proc: subprocess.Popen[str] | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()


def _read_live(path: Path) -> RunLog | None:
    """A log another process is still writing, or None if it is not readable yet."""
    if not path.exists():
        return None
    try:
        return read_run(path)
    except RunLogError:
        return None


# --- in-process -----------------------------------------------------------------------


@pytest.fixture(params=["python", "c"])
def firmware(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """The sim's ``--firmware``; for ``c`` the session's C library, for this process and
    the ``hil sim`` processes it starts (``$HIL_CFIRMWARE_LIB``, so nothing is compiled)."""
    if request.param == "c":
        monkeypatch.setenv("HIL_CFIRMWARE_LIB", str(request.getfixturevalue("c_library")))
    return str(request.param)


def _run_in_thread(
    proc: SimProcess, stop: threading.Event
) -> tuple[threading.Thread, list[SimResult]]:
    results: list[SimResult] = []
    thread = threading.Thread(target=lambda: results.append(proc.run(stop)), daemon=True)
    thread.start()
    return thread, results


def test_lockstep_sim_logs_truth_commands_and_events(tmp_path: Path, firmware: str) -> None:
    log = tmp_path / "sim.mcap"
    proc = SimProcess(SimOptions(transport="pty", lockstep=True, log_path=log, firmware=firmware))
    stop = threading.Event()
    thread, results = _run_in_thread(proc, stop)
    rig = proc.rig
    n = 20
    try:
        card = open_serial_card(proc.endpoint, 1_000_000, axis_configs(rig), ack_timeout_s=WAIT_S)
        try:
            card.handshake(timeout_s=WAIT_S)
            card.set_watchdog(1.0)
            card.enable(0x1)
            for k in range(n):
                card.sync(k)
                card.read_feedback(k, WAIT_S)
                card.command(k, 0.1 * k)
            card.disable(0x1)
        finally:
            card.close()
    finally:
        stop.set()
        thread.join(30)
        proc.close()
    (res,) = results
    assert res.stop_reason == "stopped" and res.error is None
    assert (res.stats.syncs, res.stats.commands) == (n, n)
    run = read_run(log)
    assert not run.truncated
    truth = run.topic("/sim/truth")
    assert [t["k"] for t in truth] == list(range(n))
    for t in truth:
        # lockstep (PROTOCOL.md §5): the k-th Sync is the plant at k * period, and the
        # log time is the simulation time
        assert t["t"] == pytest.approx(t["k"] * rig.period_s, abs=1e-12)
        assert t["log_time_ns"] == round(t["t"] * 1e9)
        assert len(t["state"]) == 4 and t["state"][2] == t["theta_rad"][0]
    assert truth[0]["theta_rad"][0] == 0.05  # the initial angle, latched at the first Sync
    cmds = run.topic("/sim/command")
    assert [c["k"] for c in cmds] == list(range(n))
    assert [c["setpoint_micro"] for c in cmds] == [round(0.1 * k * 1e6) for k in range(n)]
    assert [e["kind"] for e in run.topic("/sim/events")] == ["enable", "disable"]
    assert [e["kind"] for e in run.topic("/events")] == ["start", "stop"]
    meta = run.metadata[SIM_METADATA]
    assert meta["lockstep"] == "true" and meta["backend_uri"] == f'"serial:{proc.endpoint}"'
    assert meta["firmware"] == f'"{firmware}"'


@pytest.mark.parametrize("hold", [True, False])
def test_real_time_hold_until_enable(tmp_path: Path, hold: bool, firmware: str) -> None:
    theta0 = 0.05
    opts = SimOptions(transport="pty", hold=hold, initial_angle_rad=theta0, firmware=firmware)
    proc = SimProcess(opts)
    stop = threading.Event()
    thread, results = _run_in_thread(proc, stop)
    try:
        axes = axis_configs(proc.rig)
        card = open_serial_card(proc.endpoint, 1_000_000, axes, ack_timeout_s=WAIT_S)
        try:
            card.handshake(timeout_s=WAIT_S)
            # Unheld, theta = theta0 cosh(sqrt(26.2 /s^2) t) is 0.06 rad after 0.1 s and
            # grows from there; sleeping longer on a slow machine only makes it larger.
            time.sleep(0.3)
            card.sync(0)
            fb = card.read_feedback(0, WAIT_S)
        finally:
            card.close()
    finally:
        stop.set()
        thread.join(30)
        proc.close()
    assert results and results[0].error is None
    if hold:
        assert fb.y[1] == pytest.approx(theta0, abs=1.0 / axes[1].counts_per_unit)
    else:
        assert abs(fb.y[1]) > theta0 * math.cosh(math.sqrt(26.2) * 0.2)


# --- the CLI --------------------------------------------------------------------------


def _cli() -> click.Group:
    @click.group()
    def group() -> None:
        pass

    register(group)
    register(group)  # idempotent
    return group


@pytest.mark.parametrize(
    ("args", "code", "needle"),
    [
        (["--rig", "nope.toml"], ExitCode.USAGE, "neither a preset"),
        (["--set", "plant.cart_mass_kg=-3"], ExitCode.USAGE, "cart_mass_kg"),
        (["--duration", "0"], ExitCode.USAGE, "--duration"),
    ],
)
def test_bad_input_is_one_line_and_its_exit_code(
    tmp_path: Path, args: list[str], code: int, needle: str
) -> None:
    from hil.cli.app import cli  # its one-line usage errors (a bad --duration is one)

    res = CliRunner().invoke(cli, ["sim", "--log", str(tmp_path / "x.mcap"), *args])
    assert res.exit_code == code, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hil: error: ") and needle in lines[0]
    assert res.stdout == "" and not (tmp_path / "x.mcap").exists()


def test_vcan0_missing_is_exit_3(tmp_path: Path) -> None:
    if socketcan_up("vcan0"):
        pytest.skip("this machine has vcan0 up")
    res = CliRunner().invoke(
        _cli(), ["sim", "--transport", "vcan0", "--log", str(tmp_path / "x.mcap")]
    )
    assert res.exit_code == ExitCode.BACKEND_UNAVAILABLE
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "vcan0" in lines[0] and lines[0].startswith("hil: error: ")
    assert not (tmp_path / "x.mcap").exists()


def test_firmware_c_without_a_compiler_is_exit_3(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("HIL_CFIRMWARE_LIB", raising=False)
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))  # no cc, gcc, clang here
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path / "cache"))
    res = CliRunner().invoke(_cli(), ["sim", "--firmware", "c", "--log", str(tmp_path / "x.mcap")])
    assert res.exit_code == ExitCode.BACKEND_UNAVAILABLE, res.output
    lines = res.stderr.strip().splitlines()
    assert lines == [
        "hil: error: --firmware c needs a C compiler (none of $CC, cc, gcc, clang found on PATH)"
    ]
    assert res.stdout == "" and not (tmp_path / "x.mcap").exists()


def test_the_firmware_option_offers_every_firmware() -> None:
    (option,) = [p for p in sim.params if p.name == "firmware"]
    assert isinstance(option.type, click.Choice)
    # the host builds, and the STM32F4 image on QEMU (hil sim only: tests/hil/sim/test_qemu_sim.py)
    assert tuple(option.type.choices) == (*FIRMWARES, "qemu")


def test_an_unknown_firmware_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="unknown firmware 'fortran'"):
        SimProcess(SimOptions(firmware="fortran"))


def test_duration_ends_with_exit_0_and_a_complete_log(tmp_path: Path) -> None:
    log = tmp_path / "sim.mcap"
    res = CliRunner().invoke(_cli(), ["sim", "--duration", "0.3", "--log", str(log)])
    assert res.exit_code == 0, res.output
    first, last = res.stdout.strip().splitlines()
    assert _ANNOUNCE.match(first) and "stopped (duration)" in last
    run = read_run(log)
    assert not run.truncated
    assert [e["kind"] for e in run.topic("/events")] == ["start", "stop"]


def _why_no_trip(sim_log: Path, sim_err: Path) -> str:
    run = _read_live(sim_log)
    if run is None:
        return f"no watchdog trip; sim log unreadable; stderr: {sim_err.read_text()}"
    cmds, truth = run.topic("/sim/command"), run.topic("/sim/truth")
    return (
        f"no watchdog trip; events {run.topic('/sim/events')}, last command "
        f"{cmds[-1] if cmds else None}, last truth t {truth[-1]['t'] if truth else None}; "
        f"stderr: {sim_err.read_text()}"
    )


# --- host death -----------------------------------------------------------------------


def test_host_death_trips_the_card_watchdog(tmp_path: Path, firmware: str) -> None:
    sim_log, host_log = tmp_path / "sim.mcap", tmp_path / "host.mcap"
    rig = with_assignments(load_rig("single"), [parse_assignment(a) for a in RELAXED_SAFETY])
    watchdog_s = rig.safety.watchdog_ms / 1000.0
    substep_s = 1.0 / float(rig.table("sim")["rk4_hz"])
    sets = [arg for a in RELAXED_SAFETY for arg in ("--set", a)]
    sim, path = start_sim(
        "--transport",
        "pty",
        "--firmware",
        firmware,
        "--log",
        str(sim_log),
        *sets,
        stderr_path=tmp_path / "sim.err",
    )
    host: subprocess.Popen[str] | None = None
    try:
        with open(tmp_path / "host.err", "w") as host_err:
            host = subprocess.Popen(
                [
                    *HIL,
                    "run",
                    "--backend",
                    f"serial:{path}",
                    "--duration",
                    "30",
                    "--log",
                    str(host_log),
                    "--no-live",
                    "--controller",
                    "lqr",
                    # a real backend to hil run: it would ask, and catch by default
                    "--yes",
                    "--start",
                    "now",
                    *sets,
                ],
                stdout=subprocess.DEVNULL,
                stderr=host_err,
                text=True,
                cwd=REPO,
            )
        # balancing: 1.5 s of cycles on disk, the last half second upright
        deadline = time.monotonic() + START_S
        while True:
            assert host.poll() is None, (tmp_path / "host.err").read_text()
            assert time.monotonic() < deadline, "the host never balanced"
            # parse only once the file can hold 1.5 s (about 1.1 kB a cycle): cheap polling
            big = host_log.exists() and host_log.stat().st_size > 300_000
            run = _read_live(host_log) if big else None
            fb = run.topic("/feedback") if run is not None else []
            if len(fb) >= 300 and max(abs(f["y"][1]) for f in fb[-100:]) < 0.05:
                break
            time.sleep(0.25)
        os.kill(host.pid, signal.SIGKILL)
        # killed by us, not ended on its own (which would have disabled the drive)
        assert host.wait(30) == -signal.SIGKILL, (tmp_path / "host.err").read_text()
        # the card notices on its own: wait for the trip to reach the sim's log
        deadline = time.monotonic() + 30
        while True:
            assert sim.poll() is None, (tmp_path / "sim.err").read_text()
            assert time.monotonic() < deadline, _why_no_trip(sim_log, tmp_path / "sim.err")
            sim_run = _read_live(sim_log)
            if sim_run is not None and any(
                e["kind"] == "watchdog" for e in sim_run.topic("/sim/events")
            ):
                break
            time.sleep(0.05)
        rc, out = stop_sim(sim, signal.SIGTERM)
    finally:
        _kill(host)
        _kill(sim)
    assert rc == ExitCode.INTERRUPTED, (tmp_path / "sim.err").read_text()
    assert "stopped (SIGTERM)" in out

    sim_run = read_run(sim_log)
    assert not sim_run.truncated  # SIGTERM: finalised
    assert sim_run.metadata[SIM_METADATA]["firmware"] == f'"{firmware}"'
    events = sim_run.topic("/sim/events")
    # enabled by the host, then disabled by the watchdog; the dead host disabled nothing
    assert [e["kind"] for e in events] == ["enable", "watchdog"], (
        events,
        (tmp_path / "host.err").read_text(),
    )
    trip = events[1]
    assert "watchdog" in trip["message"] and "drive disabled" in trip["message"]
    # the firmware asked for tripped: its own log line (the C card's glue logs it)
    source = "sim_backend.c_firmware" if firmware == "c" else "sim_backend.firmware_core"
    assert f"WARNING {source}: card 1 at t=" in (tmp_path / "sim.err").read_text()
    cmds = sim_run.topic("/sim/command")
    truth = sim_run.topic("/sim/truth")
    assert len(cmds) >= 300 and all(c["t"] < trip["t"] for c in cmds)
    # on the sim's clock: the last Command the card got, then silence until the trip
    gap_s = trip["t"] - cmds[-1]["t"]
    assert watchdog_s - substep_s <= gap_s <= watchdog_s + substep_s + 1e-9, (gap_s, trip)
    # The host may die between a Sync and its Command: at most that one Sync more, and
    # it did not feed the watchdog (PROTOCOL.md §6.6). The pendulum was up and driven.
    assert truth[-1]["k"] <= cmds[-1]["k"] + 1 and truth[-1]["t"] < trip["t"]
    assert truth[-1]["drive_enabled"]
    assert abs(truth[-1]["theta_rad"][0]) < 0.05

    host_run = read_run(host_log)
    assert host_run.truncated  # SIGKILL: never finalised, still readable
    ks = [f["k"] for f in host_run.topic("/feedback")]
    # a prefix of the run; a cycle whose feedback was missed (tolerated) has no sample, the
    # first ones included (a loaded machine can miss k = 0), but never more than the run's
    # feedback_timeout_periods in a row
    timeout_periods = rig.safety.feedback_timeout_periods
    assert len(ks) >= 300 and ks[0] < timeout_periods
    assert all(b > a for a, b in itertools.pairwise(ks))
    # the host logged no more cycles than the card received Commands
    assert ks[-1] <= cmds[-1]["k"]

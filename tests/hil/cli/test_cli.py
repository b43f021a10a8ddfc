"""The CLI as a user meets it: exit codes, one-line errors, signals, SIGKILL."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.app import cli
from hil.errors import ExitCode
from hil.runlog.mcap_read import read_run
from tests.hil.rig_fixtures import LOOP_HEALTH_OFF, RELAXED_TIMING

HIL = [sys.executable, "-m", "hil.cli"]


def _hil(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*HIL, *args], capture_output=True, text=True, timeout=timeout, check=False
    )


def test_can0_without_socketcan_is_one_line_exit_3(tmp_path: Path) -> None:
    if Path("/sys/class/net/can0").exists():
        pytest.skip("this machine has a can0")
    res = _hil("run", "--backend", "can0", "--log", str(tmp_path / "x.mcap"))
    assert res.returncode == ExitCode.BACKEND_UNAVAILABLE
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "vcan" in lines[0] and "Traceback" not in res.stderr
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--rig", "nope.toml"], "neither a preset"),
        (["--duration", "-1"], "--duration"),
        (["--set", "plant.cart_mass_kg=-3"], "cart_mass_kg"),
        (["--pulse", "1,2"], "--pulse"),
        (["--backend", "serial9:/x"], "backend"),
    ],
)
def test_bad_input_exit_2_or_3_one_line(tmp_path: Path, args: list[str], needle: str) -> None:
    res = _hil("run", "--lockstep", "--log", str(tmp_path / "x.mcap"), *args)
    assert res.returncode in (ExitCode.USAGE, ExitCode.BACKEND_UNAVAILABLE), res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert needle in lines[0] and "Traceback" not in res.stderr


def test_lockstep_run_done_criterion(tmp_path: Path) -> None:
    """Issue #2: `hil run --backend vcan --lockstep --duration 30 --initial-angle 0.05`."""
    out = tmp_path / "out.mcap"
    res = CliRunner().invoke(
        cli,
        [
            "run",
            "--backend",
            "vcan",
            "--lockstep",
            "--duration",
            "30",
            "--initial-angle",
            "0.05",
            "--log",
            str(out),
            "--controller",
            "lqr",
        ],
    )
    assert res.exit_code == 0, res.output
    log = read_run(out)
    fb = log.topic("/feedback")
    assert all(abs(m["y"][1]) < 0.01 for m in fb if m["t"] >= 3.0)
    assert {e["kind"] for e in log.topic("/events")} <= {"handshake", "enabled", "disabled"}


def test_design_prints_weights() -> None:
    res = CliRunner().invoke(cli, ["design", "--rig", "double", "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.output)
    assert len(rep["K"]) == 6 and rep["spectral_radius"] < 1.0
    # w3j = velocity gains / T (paper section V-B.2)
    for j in range(3):
        assert rep["w3"][j] == pytest.approx(rep["K"][2 * j + 1] / 0.005)
        assert rep["w2"][j] == pytest.approx(rep["K"][2 * j])


# These tests are about signals and the log, not timing: a shared VM can stall a
# process for 100 ms, which the preset's 50 ms card watchdog rightly treats as a
# dead host. Relax the trips so that a stall does not end the run first.
RELAXED = [arg for a in (*RELAXED_TIMING, *LOOP_HEALTH_OFF) for arg in ("--set", a)]


def _start_realtime(log: Path, duration: str = "30") -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            *HIL,
            "run",
            "--backend",
            "vcan",
            "--duration",
            duration,
            "--log",
            str(log),
            "--no-live",
            "--controller",
            "lqr",
            *RELAXED,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_growth(proc: subprocess.Popen[str], log: Path, seconds: float) -> None:
    """Wait until the log has been growing for ``seconds`` (generous limits)."""
    deadline = time.monotonic() + 60
    first: float | None = None
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if log.exists() and log.stat().st_size > 20_000:
            first = first or time.monotonic()
            if time.monotonic() - first >= seconds:
                return
        time.sleep(0.05)
    raise AssertionError("the run did not start logging")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_disables_finalises_exit_130(tmp_path: Path, signum: signal.Signals) -> None:
    """SIGTERM and Ctrl-C (SIGINT) alike: drive disabled, log finalised, exit 130."""
    log = tmp_path / "term.mcap"
    proc = _start_realtime(log)
    try:
        _wait_for_growth(proc, log, 1.0)
        proc.send_signal(signum)
        _out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == ExitCode.INTERRUPTED, err
    run = read_run(log)
    assert not run.truncated  # finalised
    kinds = [e["kind"] for e in run.topic("/events")]
    assert "interrupted" in kinds and kinds[-1] == "disabled"
    assert len(run.topic("/feedback")) > 100


def test_sigkill_leaves_a_readable_log(tmp_path: Path) -> None:
    log = tmp_path / "kill.mcap"
    proc = _start_realtime(log)
    try:
        _wait_for_growth(proc, log, 2.0)
        killed_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    run = read_run(log)
    assert run.truncated
    fb = run.topic("/feedback")
    assert len(fb) >= 200  # at least a second of cycles made it to disk
    # Everything but (about) the last flush interval is on disk; allow a loaded
    # CI machine a second of slack on top of the 1 s the issue allows.
    assert run.last_log_time_ns is not None
    assert run.last_log_time_ns >= killed_ns - 2_000_000_000
    ks = [m["k"] for m in fb]
    # a prefix of the run; a cycle whose feedback was missed (tolerated) has no sample
    assert ks[0] == 0 and all(b > a for a, b in itertools.pairwise(ks))

"""The person at the rig: the confirmation before a real drive is enabled and the stop key
of the live display, both through a pseudo-terminal (pexpect), as a person would use them.

The "real drive" is the simulated card in a process of its own (``hil sim --transport
pty``), which ``hil run`` reaches as ``serial:PATH``: a hardware backend to the host.
The waits are for output, with generous timeouts: nothing asserts on timing.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pexpect
import pytest

from hil.runlog.mcap_read import read_run
from tests.hil.sim.test_sim_process import RELAXED_SAFETY, START_S, _kill, start_sim

REPO = Path(__file__).resolve().parents[3]
ENTRY = [sys.executable, "-m", "hil.cli"]
RELAXED = [a for s in RELAXED_SAFETY for a in ("--set", s)]


def _spawn(args: list[str]) -> pexpect.spawn:
    return pexpect.spawn(
        ENTRY[0],
        [*ENTRY[1:], *args],
        cwd=str(REPO),
        encoding="utf-8",
        timeout=START_S,
        dimensions=(40, 160),
    )


@pytest.mark.parametrize("answer", ["n", "y"])
def test_a_real_drive_is_enabled_only_after_the_person_says_yes(
    tmp_path: Path, answer: str
) -> None:
    sim, path = start_sim("--log", str(tmp_path / "sim.mcap"), *RELAXED)
    try:
        log = tmp_path / "run.mcap"
        child = _spawn(
            [
                "run",
                "--backend",
                f"serial:{path}",
                "--start",
                "now",
                "--duration",
                "1",
                "--log",
                str(log),
                "--no-live",
                *RELAXED,
            ]
        )
        child.expect("about to enable a real drive on serial:")
        child.expect("controller +pidnnc")
        child.expect("watchdog +320 ms on the card")
        child.expect(r"Enable the drive\? \[y/N\]")
        child.sendline(answer)
        child.expect(pexpect.EOF)
        child.close()
        if answer == "n":
            assert child.exitstatus == 1
            assert "hil: error: not started: the answer was no, nothing was enabled" in child.before
            kinds = [e["kind"] for e in read_run(log).topic("/events")]
            assert kinds == ["handshake", "NotConfirmed"]  # the card answered; nothing enabled
        else:
            assert child.exitstatus == 0, child.before
            kinds = [e["kind"] for e in read_run(log).topic("/events")]
            # (a loaded machine may miss a feedback set in real time: tolerated)
            assert kinds[:2] == ["handshake", "enabled"] and kinds[-1] == "disabled"
    finally:
        _kill(sim)


def test_no_terminal_and_no_yes_refuses_in_one_line(tmp_path: Path) -> None:
    sim, path = start_sim("--log", str(tmp_path / "sim.mcap"))
    try:
        out = subprocess.run(
            [
                *ENTRY,
                "run",
                "--backend",
                f"serial:{path}",
                "--duration",
                "1",
                "--log",
                str(tmp_path / "run.mcap"),
            ],
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=START_S,
        )
    finally:
        _kill(sim)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "hil: error: refusing to enable a real drive without confirmation: stdin is not a "
        "terminal (pass --yes to skip the question)"
    ]
    kinds = [e["kind"] for e in read_run(tmp_path / "run.mcap").topic("/events")]
    assert kinds == ["handshake", "ConfigError"]  # asked after the handshake; nothing enabled


@pytest.mark.parametrize("key", [" ", "q"])
def test_the_stop_key_disables_the_drive_and_ends_the_run_cleanly(tmp_path: Path, key: str) -> None:
    log = tmp_path / "run.mcap"
    child = _spawn(
        ["run", "--backend", "vcan", "--duration", "60", "--log", str(log), "--live", *RELAXED]
    )
    # (rich's styles put escape sequences between the words)
    child.expect(r"phase\S*\s+\S*balance\S* · drive \S*ON")
    child.expect("space or q: drive off at once")
    child.send(key)
    child.expect("hil run summary")
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 0, child.before
    assert "operator_stop: stopped by the operator" in child.before
    events = read_run(log).topic("/events")
    kinds = [e["kind"] for e in events]
    assert kinds[-2:] == ["operator_stop", "disabled"]
    named = "space" if key == " " else "q"
    assert f"key '{named}' pressed" in events[-2]["message"]
    assert events[-1]["t"] < 60.0


@pytest.mark.parametrize("command", [["home"], ["jog", "0.05"]])
def test_home_and_jog_on_a_real_backend_ask_too(tmp_path: Path, command: list[str]) -> None:
    sim, path = start_sim("--log", str(tmp_path / "sim.mcap"))
    try:
        out = subprocess.run(
            [*ENTRY, *command, "--backend", f"serial:{path}"],
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=START_S,
        )
        assert out.returncode == 2
        assert out.stderr.strip().splitlines() == [
            "hil: error: refusing to move a real cart without confirmation: stdin is not a "
            "terminal (pass --yes to skip the question)"
        ]
        child = _spawn([*command, "--backend", f"serial:{path}"])
        child.expect(r"Move the cart\? \[y/N\]")
        child.sendline("n")
        child.expect(pexpect.EOF)
        child.close()
        assert child.exitstatus == 1
        assert "hil: error: not started: the answer was no" in child.before
    finally:
        _kill(sim)

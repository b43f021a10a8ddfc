"""Every stop signal ends a command that drives the rig with the drive disabled by the host,
the log finalised with the signal's name, and exit 130 (issue 19; docs/safety.md "Signals
and a card that lies").

Each command runs on a pseudo-terminal (pexpect) against the simulated card in a process of
its own (``hil sim --transport pty``), reached as ``serial:PATH``: a hardware backend to the
host. The sim's own log must show the drive "disabled by the host", never its watchdog. The
waits are for output or log growth, with generous timeouts: nothing asserts on timing.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pexpect
import pytest
from click.testing import CliRunner

from hil.cli.app import cli
from hil.runlog.mcap_read import read_run
from tests.hil.cli.test_operator import ENTRY, RELAXED, REPO
from tests.hil.sim.test_sim_process import START_S, _kill, _read_live, start_sim, stop_sim


def _spawn(args: list[str]) -> pexpect.spawn:
    """``hil ARGS`` on a pseudo-terminal (its Python stacks on SIGABRT, for a hang)."""
    return pexpect.spawn(
        ENTRY[0],
        [*ENTRY[1:], *args],
        cwd=str(REPO),
        env={**os.environ, "PYTHONFAULTHANDLER": "1"},
        encoding="utf-8",
        timeout=START_S,
        dimensions=(40, 160),
    )


def _wait_for_feedback(child: pexpect.spawn, log: Path, n: int) -> None:
    """Until the command's log holds ``n`` feedback sets (the drive on, the loop running)."""
    deadline = time.monotonic() + START_S
    while True:
        if not child.isalive():
            child.expect(pexpect.EOF)
            raise AssertionError(f"the command ended first: {child.before}")
        assert time.monotonic() < deadline, "the command never logged its feedback"
        big = log.exists() and log.stat().st_size > 50_000
        run = _read_live(log) if big else None
        if run is not None and len(run.topic("/feedback")) >= n:
            return
        time.sleep(0.2)


def _expect_end(child: pexpect.spawn) -> None:
    """Wait for the command's end; if it hangs, its Python stacks (faulthandler) fail the
    test."""
    try:
        child.expect(pexpect.EOF, timeout=START_S)
    except pexpect.TIMEOUT:
        os.kill(child.pid, signal.SIGABRT)  # PYTHONFAULTHANDLER: the stacks on the pty
        child.expect(pexpect.EOF)
        raise AssertionError(f"the command did not end: {child.before}") from None
    finally:
        child.close()


def _sim_drive_events(sim_log: Path) -> list[tuple[str, str]]:
    return [
        (e["kind"], e["message"])
        for e in read_run(sim_log).topic("/sim/events")
        if e["kind"] in ("enable", "disable", "watchdog", "estop")
    ]


def _stop(child: pexpect.spawn, how: str) -> int:
    """Send the stop ``how`` and return the exit code."""
    if how == "hang-up":  # the terminal goes away (an ssh drop): SIGHUP from the kernel
        # Through the file object, so that nothing closes the fd number again later
        # (by then another test's pty may have it).
        child.ptyproc.fileobj.close()
        _, status = os.waitpid(child.pid, 0)
        child.closed = child.ptyproc.closed = True
        return os.waitstatus_to_exitcode(status)
    if how == "SIGHUP":
        os.kill(child.pid, signal.SIGHUP)
    elif how == "Ctrl-\\":
        child.sendcontrol("\\")
    elif how == "Ctrl-Z":
        child.sendcontrol("z")
    _expect_end(child)
    return int(child.exitstatus)


@pytest.mark.parametrize(
    ("how", "name"),
    [("SIGHUP", "SIGHUP"), ("Ctrl-\\", "SIGQUIT"), ("Ctrl-Z", "SIGTSTP"), ("hang-up", "SIGHUP")],
)
def test_a_stop_signal_disables_the_drive_and_finalises_the_log(
    tmp_path: Path, how: str, name: str
) -> None:
    """``hil run`` balancing on a "real" drive; then SIGHUP (``kill -HUP``), Ctrl-\\
    (SIGQUIT), Ctrl-Z (SIGTSTP: a stop, never a suspension) or the terminal closing."""
    sim_log = tmp_path / "sim.mcap"
    sim, path = start_sim("--log", str(sim_log), *RELAXED)
    child: pexpect.spawn | None = None
    try:
        log = tmp_path / "run.mcap"
        child = _spawn(
            [
                *("run", "--backend", f"serial:{path}", "--start", "now", "--yes"),
                *("--duration", "120", "--log", str(log), "--no-live", *RELAXED),
            ]
        )
        child.expect("--yes given: enabling without asking")
        _wait_for_feedback(child, log, 200)
        assert _stop(child, how) == 130
        run = read_run(log)  # complete: the recorder closed it
        events = run.topic("/events")
        kinds = [e["kind"] for e in events]
        assert kinds[:2] == ["handshake", "enabled"] and kinds[-1] == "disabled", kinds
        (stop,) = [e for e in events if e["kind"] == "interrupted"]
        assert stop["message"] == name
        info = CliRunner().invoke(cli, ["info", str(log)])
        assert "stop:       interrupted" in info.output and name in info.output
        code, _ = stop_sim(sim, signal.SIGTERM)
        assert code == 130
        assert _sim_drive_events(sim_log) == [
            ("enable", "axis 0 drive enabled"),
            ("disable", "axis 0 drive disabled by the host"),
        ]
    finally:
        _kill(sim)
        if child is not None and not child.closed:
            child.close(force=True)


def test_a_run_resumed_after_sigstop_does_not_drive_on(tmp_path: Path) -> None:
    """SIGSTOP, which no handler sees, then SIGCONT 1.5 s later: the card's watchdog
    stopped the cart meanwhile, and the resumed run trips at once instead of driving on:
    on the 300 period slots it missed (loop health, ``realtime_lost``, exit 7), on the
    watchdog in its first feedback (card fault, exit 6) or, when the link is clogged after
    the stop, on a write that times out (card timeout, exit 4)."""
    sim_log = tmp_path / "sim.mcap"
    sim, path = start_sim("--log", str(sim_log), *RELAXED)
    child: pexpect.spawn | None = None
    try:
        log = tmp_path / "run.mcap"
        child = _spawn(
            [
                *("run", "--backend", f"serial:{path}", "--start", "now", "--yes"),
                *("--duration", "120", "--log", str(log), "--no-live", *RELAXED),
            ]
        )
        child.expect("--yes given: enabling without asking")
        _wait_for_feedback(child, log, 200)
        os.kill(child.pid, signal.SIGSTOP)
        time.sleep(1.5)  # > the 320 ms watchdog, whatever the load
        os.kill(child.pid, signal.SIGCONT)
        _expect_end(child)
        assert child.exitstatus in (4, 6, 7), child.before
        events = read_run(log).topic("/events")
        kinds = [e["kind"] for e in events]
        assert kinds[:2] == ["handshake", "enabled"] and "interrupted" not in kinds
        if child.exitstatus == 6:
            (trip,) = [e for e in events if e["kind"] == "CardFault"]
            assert "WATCHDOG" in trip["message"]
        if child.exitstatus == 7:
            assert "realtime_lost" in kinds
        stop_sim(sim, signal.SIGTERM)
        kinds = [kind for kind, _ in _sim_drive_events(sim_log)]
        assert kinds == ["enable", "watchdog"]  # nothing enabled it again
    finally:
        _kill(sim)
        if child is not None and not child.closed:
            child.close(force=True)


def test_ctrl_c_at_the_question_aborts_and_nothing_is_enabled(tmp_path: Path) -> None:
    """Ctrl-C at "Enable the drive? [y/N]" ends ``hil run`` at once with 130; the drive was
    never enabled (the sim saw no enable), and the log says why."""
    sim_log = tmp_path / "sim.mcap"
    sim, path = start_sim("--log", str(sim_log), *RELAXED)
    child: pexpect.spawn | None = None
    try:
        log = tmp_path / "run.mcap"
        child = _spawn(
            [
                *("run", "--backend", f"serial:{path}", "--start", "now", "--duration", "5"),
                *("--log", str(log), "--no-live", *RELAXED),
            ]
        )
        child.expect(r"Enable the drive\? \[y/N\]")
        child.sendintr()
        _expect_end(child)
        assert child.exitstatus == 130, child.before
        assert "hil: error: SIGINT at the question: not started, nothing was enabled" in (
            child.before
        )
        events = read_run(log).topic("/events")
        assert [(e["kind"], e["message"]) for e in events] == [
            ("handshake", events[0]["message"]),
            ("interrupted", "SIGINT"),
        ]
        stop_sim(sim, signal.SIGTERM)
        assert _sim_drive_events(sim_log) == []
    finally:
        _kill(sim)
        if child is not None and not child.closed:
            child.close(force=True)


def test_jog_stopped_by_sighup_disables_the_drive(tmp_path: Path) -> None:
    """``hil jog`` (and so ``zero`` and ``home``, the same session) on a "real" drive:
    SIGHUP while the cart moves ends it with the drive disabled by the host, exit 130."""
    sim_log = tmp_path / "sim.mcap"
    sim, path = start_sim("--log", str(sim_log), *RELAXED)
    child: pexpect.spawn | None = None
    try:
        log = tmp_path / "jog.mcap"
        child = _spawn(
            [
                *("jog", "0.08", "--speed", "0.01", "--backend", f"serial:{path}", "--yes"),
                *("--log", str(log), *RELAXED),
            ]
        )
        _wait_for_feedback(child, log, 200)
        assert _stop(child, "SIGHUP") == 130
        events = read_run(log).topic("/events")
        assert [e["kind"] for e in events][-2:] == ["stopped", "disabled"]
        assert events[-2]["message"] == "jog stopped: interrupted by SIGHUP"
        stop_sim(sim, signal.SIGTERM)
        assert _sim_drive_events(sim_log) == [
            ("enable", "axis 0 drive enabled"),
            ("disable", "axis 0 drive disabled by the host"),
        ]
    finally:
        _kill(sim)
        if child is not None and not child.closed:
            child.close(force=True)


def test_replay_to_a_card_stopped_by_sighup_disables_the_drive(tmp_path: Path) -> None:
    """``hil replay --to``: the simulated card behind an emulated slcan adapter (``hil sim
    --transport slcan-pty``) gets a logged run's frames at the run's own timing; SIGHUP
    once the replayed enable is in ends the replay with the drive disabled, exit 130."""
    from hil.run.runner import RunOptions, run_once
    from tests.hil.rig_fixtures import RELAXED_ASSIGNMENTS

    run_log = tmp_path / "run.mcap"
    res = run_once(
        RunOptions(
            backend="vcan",
            lockstep=True,
            duration_s=20.0,
            log_path=run_log,
            controller="lqr",
            assignments=RELAXED_ASSIGNMENTS,  # its SetWatchdog outlasts a stall here
        )
    )
    assert res.error is None, res.error
    sim_log = tmp_path / "sim.mcap"
    sim, path = start_sim("--transport", "slcan-pty", "--log", str(sim_log), *RELAXED)
    child: pexpect.spawn | None = None
    try:
        child = _spawn(
            ["replay", str(run_log), "--to", f"slcan:{path}", "--force", "--cycle-timing"]
        )
        deadline = time.monotonic() + START_S
        while not any(kind == "enable" for kind, _ in _sim_drive_events_live(sim_log)):
            assert child.isalive() and time.monotonic() < deadline, child.before
            time.sleep(0.2)
        assert _stop(child, "SIGHUP") == 130
        stop_sim(sim, signal.SIGTERM)
        events = _sim_drive_events(sim_log)
        assert events[:2] == [
            ("enable", "axis 0 drive enabled"),
            ("disable", "axis 0 drive disabled by the host"),
        ]
        # (the replay's end waits 5 ms for each Ack: over an emulated slcan adapter on a
        # loaded machine it may miss them and EStop as well; never the watchdog)
        assert {kind for kind, _ in events[2:]} <= {"estop"}
    finally:
        _kill(sim)
        if child is not None and not child.closed:
            child.close(force=True)


def _sim_drive_events_live(sim_log: Path) -> list[tuple[str, str]]:
    run = _read_live(sim_log)
    if run is None:
        return []
    return [(e["kind"], e["message"]) for e in run.topic("/sim/events")]

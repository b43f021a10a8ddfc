"""The whole lab procedure against ``hil sim`` as a process of its own, nobody at the rig.

doctor -> zero -> home -> jog -> run --start catch -> info, each a separate ``hil``
process, against one ``hil sim --lockstep --operator raise-at=T`` process, over the serial
framing on a pty and over the slcan emulator (issue #26). The card's homing mode (protocol
1.1) takes the cart off the switches; the sim's scripted person raises the pendulum at
T s of simulation time, while the catch waits. In lockstep the sim stands still between
the commands, so T falls inside the catch run however loaded the machine is: the
commands before it take about 26 s of simulation time (zero 3 s, home at 0.05 m/s about
21 s, jog about 1.5 s, their handshakes), and about 48 s when a stall made ``_hil`` run
``hil home`` again (a home cut short at its end by a stall was run again from 24.5 s to
46 s: with the raise at 30 s it came during the second home and the catch run never saw
it, exit 9), so T is 50 s and the catch run lasts 35 s.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from hil.runlog.mcap_read import read_run
from tests.hil.rig_fixtures import LOOP_HEALTH_OFF
from tests.hil.sim.test_sim_process import (
    HIL,
    REPO,
    WAIT_S,
    _kill,
    _read_live,
    start_sim,
    stop_sim,
)

#: The relaxed timing of docs/sim.md and docs/lab.md (a shared machine stalls), within the
#: blind-interval bound of both presets (1/2 u_max t^2 <= limit_switch_m - soft_limit_m:
#: t <= 0.11 s on the single rig, 0.10 s on the double).
RELAXED = ("--set", "safety.watchdog_ms=100", "--set", "safety.feedback_timeout_periods=19")
# The procedure, not the deadlines: the loop-health policy off for the run (a loaded
# machine). LOOP_HEALTH_OFF's share of 1 still trips on one stall as long as its window
# (1 s): a first cycle of 1.16 s (the controller's first step on a starved machine, the
# drive still off, waiting for the catch) tripped realtime_lost, exit 7; a 60 s window
# (the longest) cannot fill in a 35 s run.
RELAXED_RUN = (
    *RELAXED,
    *(arg for a in (*LOOP_HEALTH_OFF, "safety.late_window_s=60") for arg in ("--set", a)),
)
RAISE_AT_S = 50.0
RUN_S = 35.0
COMMAND_TIMEOUT_S = 180.0


#: What the end of a command says when neither the disable nor an EStop was acknowledged
#: in the retry window, or only an EStop was (docs/safety.md, "When the disable's Ack is
#: late or lost"): exit 8.
DISABLE_UNCONFIRMED = ("drive not confirmed disabled", "the EStop that followed was")
DRIVE_EVENTS = frozenset({"enable", "disable", "estop", "watchdog", "limit_min", "limit_max"})


def _drive_off_on_the_card(sim_log: Path) -> bool:
    """Whether the sim's own log ends with the drive off: its last drive event after the
    last enable is a disable, an EStop or a watchdog (waits for a sim that was starved
    to read the host's frames, bounded)."""
    deadline = time.monotonic() + WAIT_S
    while True:
        log = _read_live(sim_log)
        kinds = [e["kind"] for e in log.topic("/sim/events")] if log is not None else []
        drive = [k for k in kinds if k in DRIVE_EVENTS]
        if drive and drive[-1] != "enable":
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)


def _stalled(done: subprocess.CompletedProcess[str], sim_log: Path) -> bool:
    """Whether ``done`` ended as a stall of the shared machine beyond the relaxed timing
    ends, and nothing else: no feedback for 19 cycles (exit 4, the drive disabled); or,
    for ``hil zero``, ``home`` and ``jog``, that with the sim's card starved so long
    that neither the disable's Ack nor an EStop's came in the host's retry window, or
    only an EStop's (exit 8 with the stall in its one line). The host is right to say
    then that it could not confirm the drive off (docs/safety.md, "When the disable's
    Ack is late or lost": past the window only a card's watchdog would stop a drive); a
    lockstep sim's card stands still while starved and acts on the queued Disable when
    it runs again, so for exit 8 its own log must show the drive off, or the test fails
    here. (``hil run``'s exit 8 comes only after the catch, which a retry cannot repeat:
    the scripted person raises the pendulum once.)"""
    if done.returncode == 4:
        return "no valid feedback for" in done.stderr
    if done.returncode != 8 or "no valid feedback for" not in done.stderr:
        return False
    if not any(m in done.stderr for m in DISABLE_UNCONFIRMED):
        return False
    assert _drive_off_on_the_card(sim_log), "exit 8 and the sim's card still enabled"
    return True


def _hil(*args: str, sim_log: Path) -> subprocess.CompletedProcess[str]:
    """``hil ARGS``; once more if a stall of the shared machine stopped it (``_stalled``:
    the documented ends of a stall beyond the relaxed timing, the drive disabled), as a
    person rehearsing on a loaded machine would."""
    for attempt in range(2):
        done = subprocess.run(
            [*HIL, *args],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=COMMAND_TIMEOUT_S,
            stdin=subprocess.DEVNULL,
        )
        if attempt == 1 or not _stalled(done, sim_log):
            return done
    raise AssertionError("unreachable")


def _last_home(sim: list[dict[str, Any]]) -> list[str]:
    """The kinds of the sim's events from the last ``hil home``'s homing mode on (a home
    a stall cut short was run again: ``_hil``)."""
    starts = [i for i, e in enumerate(sim) if e["kind"] == "homing" and "mode on" in e["message"]]
    assert starts, "no homing mode"
    return [e["kind"] for e in sim[starts[-1] :]]


@pytest.mark.parametrize(("transport", "scheme"), [("pty", "serial"), ("slcan-pty", "slcan")])
def test_the_lab_procedure_against_a_sim_process_with_nobody_at_the_rig(
    tmp_path: Path, transport: str, scheme: str
) -> None:
    sim_log = tmp_path / "sim.mcap"
    proc = None
    try:
        proc, path = start_sim(
            "--transport",
            transport,
            "--lockstep",
            "--operator",
            f"raise-at={RAISE_AT_S:g}",
            *RELAXED,
            "--log",
            str(sim_log),
        )
        uri = f"{scheme}:{path}"
        doctor = _hil("doctor", "--backend", uri, *RELAXED, "--json", sim_log=sim_log)
        assert doctor.returncode in (0, 1), doctor.stdout + doctor.stderr
        checks = {c["name"]: c for c in json.loads(doctor.stdout)["checks"]}
        # Every check passes but the two whose verdict is the machine's load, not the
        # card's or the procedure's: the feedback latency (median round trip under half a
        # period) and the bare loop's lateness (the loop-health policy's warning share),
        # either of which a loaded 2-core machine may fail.
        load_bound = {"feedback latency", "real time: bare loop"}
        assert load_bound <= set(checks) and "hanging down" in checks["theta encoder"]["detail"]
        failed = {n: c["detail"] for n, c in checks.items() if not c["ok"]}
        assert set(failed) <= load_bound, failed
        assert doctor.returncode == (1 if failed else 0)
        zero = _hil("zero", "--backend", uri, *RELAXED, sim_log=sim_log)
        assert zero.returncode == 0, zero.stdout + zero.stderr
        home = _hil("home", "--backend", uri, *RELAXED, "--speed", "0.05", "--yes", sim_log=sim_log)
        assert home.returncode == 0, home.stdout + home.stderr
        assert "(within ±5 mm)" in home.stdout and "by hand" not in home.stdout
        jog = _hil("jog", "0.05", "--backend", uri, *RELAXED, "--yes", sim_log=sim_log)
        assert jog.returncode == 0, jog.stdout + jog.stderr
        run_log = tmp_path / "run.mcap"
        run = _hil(
            "run",
            "--backend",
            uri,
            *RELAXED_RUN,
            "--start",
            "catch",
            "--duration",
            f"{RUN_S:g}",
            "--yes",
            "--log",
            str(run_log),
            sim_log=sim_log,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        info = _hil("info", str(run_log), sim_log=sim_log)
        assert info.returncode == 0, info.stdout + info.stderr
        assert "stop:       none (ran to the end)" in info.stdout
        code, _out = stop_sim(proc, signal.SIGTERM)
        proc = None
        assert code == 130
    finally:
        _kill(proc)
    events = read_run(run_log).topic("/events")
    caught = [e for e in events if e["message"].startswith("balance: caught")]
    assert len(caught) == 1
    sim = read_run(sim_log).topic("/sim/events")
    kinds = _last_home(sim)
    # nobody pushed the cart: the homing mode took it off both switches
    assert kinds.count("release") == 2 and kinds.count("limit_min") == 1
    operator = [e["message"] for e in sim if e["kind"] == "operator"]
    assert operator and all("cart" not in m for m in operator)
    assert any("raises it" in m for m in operator)
    raise_t = next(e["t"] for e in sim if e["kind"] == "operator")
    assert raise_t == pytest.approx(RAISE_AT_S, abs=0.01)


@pytest.mark.parametrize("firmware", ["python", "c"])
def test_home_against_a_sim_process_needs_nobody_in_both_firmwares(
    tmp_path: Path, firmware: str
) -> None:
    """`hil home` against `hil sim` as its own process (pty), for the Python and the C
    card: the homing mode (protocol 1.1) takes the cart off both switches, nobody
    pushes, and the sim's log shows both releases."""
    sim_log = tmp_path / "sim.mcap"
    proc = None
    try:
        proc, path = start_sim(
            *("--transport", "pty", "--lockstep", "--firmware", firmware, *RELAXED),
            *("--log", str(sim_log)),
        )
        home = _hil(
            *("home", "--backend", f"serial:{path}", *RELAXED, "--speed", "0.05", "--yes"),
            sim_log=sim_log,
        )
        assert home.returncode == 0, home.stdout + home.stderr
        assert "(within ±5 mm)" in home.stdout and "by hand" not in home.stdout
        code, _out = stop_sim(proc, signal.SIGTERM)
        proc = None
        assert code == 130
    finally:
        _kill(proc)
    sim = read_run(sim_log).topic("/sim/events")
    kinds = _last_home(sim)
    assert kinds.count("release") == 2 and kinds.count("limit_min") == 1
    assert not any(e["kind"] == "operator" for e in sim)  # no scripted person at all

"""A ``hil sim --lockstep`` process starved while a host drives it: what the disable does.

Starts ``hil sim --transport T --lockstep`` with the relaxed timing of docs/sim.md
(100 ms watchdog, 19-period feedback timeout), runs ``hil home`` (``hil zero/home/jog``'s
session) or ``hil run --start now`` (the loop) against it, and, DELAY s after the sim's
log shows the enable, stops the sim (SIGSTOP) for each STALL s, as a loaded machine
starves a Python card over a pty. Prints, per stall, the host's exit code and one line,
the host's end events (``hil run``'s log) and the sim's own drive events: when and how
the card disabled. The figures of docs/safety.md ("When the disable's Ack is late or
lost") come from::

    python tools/stall_sim.py --command home 0.1 0.2 0.3 0.4
    python tools/stall_sim.py --command run 0.15 0.2 0.25 0.3
"""

from __future__ import annotations

import argparse
import os
import re
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil.runlog.mcap_read import RunLogError, read_run

HIL = [sys.executable, "-m", "hil.cli"]
RELAXED = ("--set", "safety.watchdog_ms=100", "--set", "safety.feedback_timeout_periods=19")
LOOP_HEALTH_OFF = (
    *("--set", "safety.late_share_max=1", "--set", "safety.late_cycles_in_a_row=1000000"),
    *("--set", "safety.interval_slack_periods=1000"),
)
SCHEMES = {"pty": "serial", "slcan-pty": "slcan"}
DRIVE = ("enable", "disable", "estop", "watchdog")
END = ("feedback_timeout", "disable_failed", "disabled", "estop", "estop_failed")
_ANNOUNCE = re.compile(r"\(use: hil run --backend \S+:(\S+)\)")


def _sim_events(path: Path) -> list[dict[str, object]]:
    try:
        return list(read_run(path).topic("/sim/events"))
    except (RunLogError, OSError):
        return []  # not readable yet


def one(transport: str, command: str, delay_s: float, stall_s: float, tmp: Path) -> None:
    """One stall; prints what happened."""
    sim_log, run_log = tmp / f"sim-{stall_s:g}.mcap", tmp / f"run-{stall_s:g}.mcap"
    sim = subprocess.Popen(
        [*HIL, "sim", "--transport", transport, "--lockstep", *RELAXED, "--log", str(sim_log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert sim.stdout is not None
        ready, _, _ = select.select([sim.stdout], [], [], 60.0)
        match = _ANNOUNCE.search(sim.stdout.readline()) if ready else None
        if match is None:
            raise SystemExit("hil sim did not announce its port")
        uri = f"{SCHEMES[transport]}:{match.group(1)}"
        if command == "run":
            args = ["run", "--backend", uri, *RELAXED, *LOOP_HEALTH_OFF, "--start", "now"]
            args += ["--duration", "6", "--yes", "--log", str(run_log)]
        else:
            args = ["home", "--backend", uri, *RELAXED, "--speed", "0.05", "--yes"]
        host = subprocess.Popen(
            [*HIL, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        deadline = time.monotonic() + 60.0
        while not any(e["kind"] == "enable" for e in _sim_events(sim_log)):
            if host.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"the host never enabled the drive (exit {host.poll()})")
            time.sleep(0.02)
        time.sleep(delay_s)
        os.kill(sim.pid, signal.SIGSTOP)
        time.sleep(stall_s)
        os.kill(sim.pid, signal.SIGCONT)
        _out, err = host.communicate(timeout=120)
        time.sleep(1.0)  # the sim acts on what queued while it was stopped
        sim.send_signal(signal.SIGTERM)
        sim.communicate(timeout=30)
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
    line = next((ln for ln in err.splitlines() if ln.startswith("hil: error:")), "")
    print(f"stall {stall_s:g} s: exit {host.returncode}: {line[:160]}")
    if run_log.exists():
        for e in read_run(run_log).topic("/events"):
            if e["kind"] in END:
                print(f"  host t={float(e['t']):.3f} s {e['kind']}: {str(e['message'])[:110]}")
    drive = [e for e in _sim_events(sim_log) if e["kind"] in DRIVE]
    shown = [e for e in drive if e["kind"] != "estop" or "axis 0" in str(e["message"])]
    estops = sum(e["kind"] == "estop" for e in shown)
    for e in shown:
        if e["kind"] != "estop":
            print(f"  sim  t={float(e['t']):.3f} s {e['kind']}: {e['message']}")
    print(f"  sim  {estops} EStops received")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stalls_s", nargs="+", type=float, metavar="STALL")
    parser.add_argument("--command", choices=("home", "run"), default="home")
    parser.add_argument("--transport", choices=tuple(SCHEMES), default="pty")
    parser.add_argument("--delay", type=float, default=1.0, help="s after the enable")
    opts = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for stall_s in opts.stalls_s:
            one(opts.transport, opts.command, opts.delay, stall_s, Path(tmp))


if __name__ == "__main__":
    main()

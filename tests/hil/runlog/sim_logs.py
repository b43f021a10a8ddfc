"""A real ``hil sim`` log, made in-process: the sim on a pty in lockstep, a host run
against it (:func:`write_sim_log`)."""

from __future__ import annotations

import threading
from pathlib import Path

SIM_CYCLES = 40
"""Cycles the host runs against the sim in :func:`write_sim_log`."""


def write_sim_log(log: Path) -> Path:
    """Run the sim (pty, lockstep) logging to ``log``; a host handshakes, enables, runs
    :data:`SIM_CYCLES` cycles commanding 0.1 m/s^2, disables and leaves; then the sim is
    stopped (its stop event)."""
    from drivers.serial_card import open_serial_card
    from hil.rig.backends import axis_configs
    from hil.sim.sim_process import SimOptions, SimProcess, SimResult

    wait_s = 5.0  # only a failing test waits this long
    proc = SimProcess(SimOptions(transport="pty", lockstep=True, log_path=log))
    stop = threading.Event()
    results: list[SimResult] = []
    thread = threading.Thread(target=lambda: results.append(proc.run(stop)), daemon=True)
    thread.start()
    try:
        card = open_serial_card(
            proc.endpoint, 1_000_000, axis_configs(proc.rig), ack_timeout_s=wait_s
        )
        try:
            card.handshake(timeout_s=wait_s)
            card.set_watchdog(1.0)
            card.enable(0x1)
            for k in range(SIM_CYCLES):
                card.sync(k)
                card.read_feedback(k, wait_s)
                card.command(k, 0.1)
            card.disable(0x1)
        finally:
            card.close()
    finally:
        stop.set()
        thread.join(30)
        proc.close()
    assert results and results[0].error is None, results
    return log

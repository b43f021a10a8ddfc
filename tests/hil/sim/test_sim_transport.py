"""Tests of hil.sim.sim_transport: the transports of ``hil sim``.

The pty transports are exercised by tests/hil/sim/test_sim_process.py (and the slcan
adapter by tests/sim_backend/test_slcan_node.py); here the vcan0 path, whose SocketCAN
bus is replaced by python-can's virtual bus.
"""

from __future__ import annotations

import threading
import uuid
from pathlib import Path
from typing import Any

import can
import pytest

from drivers.can_card import CanCard
from hil.rig.backends import axis_configs
from hil.runlog.mcap_read import read_run
from hil.sim import sim_transport
from hil.sim.sim_process import SimOptions, SimProcess
from tests.hil.sim.test_sim_process import WAIT_S, _run_in_thread


def test_can_transport_logs_through_the_tapped_bus(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The vcan0 path, with python-can's virtual bus standing in for SocketCAN."""
    channel = f"sim-test-{uuid.uuid4().hex}"
    host_bus = can.Bus(interface="virtual", channel=channel)
    real_bus = can.Bus

    def fake_bus(**kwargs: Any) -> can.BusABC:
        assert kwargs == {"interface": "socketcan", "channel": "vcan0"}
        return real_bus(interface="virtual", channel=channel)

    monkeypatch.setattr(sim_transport, "socketcan_up", lambda name: name == "vcan0")
    monkeypatch.setattr(sim_transport.can, "Bus", fake_bus)
    log = tmp_path / "sim.mcap"
    proc = SimProcess(SimOptions(transport="vcan0", lockstep=True, log_path=log))
    assert proc.backend_uri == "vcan0" and "vcan0" in proc.announcement
    stop = threading.Event()
    thread, results = _run_in_thread(proc, stop)
    try:
        card = CanCard(host_bus, axis_configs(proc.rig), ack_timeout_s=WAIT_S, owns_bus=False)
        card.handshake(timeout_s=WAIT_S)
        card.set_watchdog(1.0)
        card.enable(0x1)
        for k in range(5):
            card.sync(k)
            card.read_feedback(k, WAIT_S)
            card.command(k, 0.25)
        card.close()
    finally:
        stop.set()
        thread.join(30)
        proc.close()
        host_bus.shutdown()
    (res,) = results
    assert res.error is None and res.stats.syncs == 5
    run = read_run(log)
    assert [t["k"] for t in run.topic("/sim/truth")] == list(range(5))
    # the last Command can be in flight when the stop event is set
    assert [c["setpoint"] for c in run.topic("/sim/command")][:4] == [0.25] * 4
    assert [e["kind"] for e in run.topic("/sim/events")][:1] == ["enable"]

"""A live client that joins mid-run gets the run's state so far (issue #22): ``/run/state``
of the live view (hil.runlog.live_state), with a real WebSocket client (``websockets``,
as Foxglove is one) against foxglove-sdk's server, on a real lockstep run."""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from hil.runlog.live_state import STATE_SPEC, STATE_TOPIC, RunState
from tests.hil.runlog.test_foxglove import foxglove_schema_errors

WAIT_S = 60.0


def _join(url: str, topic: str, got: dict[str, Any], done: threading.Event) -> None:
    """Connect, subscribe to ``topic`` and collect its messages into ``got["messages"]``
    (as they come) until 1 s after ``done`` is set (bounded by :data:`WAIT_S`)."""
    websockets = pytest.importorskip("websockets")
    from hil.runlog.live import SUBPROTOCOL

    got.update(messages=[], schema=None)

    async def client() -> None:
        async with websockets.connect(url, subprotocols=[SUBPROTOCOL]) as ws:
            deadline = time.monotonic() + WAIT_S
            done_at: float | None = None
            while time.monotonic() < deadline:
                if done.is_set():
                    done_at = done_at or time.monotonic()
                    if time.monotonic() > done_at + 1.0:
                        break
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    for ch in msg.get("channels", []) if msg["op"] == "advertise" else []:
                        if ch["topic"] == topic:
                            got["schema"] = ch
                            sub = {"id": 3, "channelId": ch["id"]}
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
                    continue
                opcode, _sub, log_time_ns = struct.unpack_from("<BIQ", frame)
                if opcode == 1:
                    got["messages"].append((log_time_ns, json.loads(frame[13:])))

    try:
        asyncio.run(client())
    except websockets.ConnectionClosed:
        pass  # the view closed: the run is over


def test_a_client_that_joins_at_5_s_sees_the_enable_and_the_current_phase(
    tmp_path: Path,
) -> None:
    pytest.importorskip("foxglove")
    from hil.control.loop import LoopStatus
    from hil.run.runner import RunOptions, run_once
    from hil.runlog.live import LiveView

    joined: dict[str, Any] = {}
    got: dict[str, Any] = {"messages": []}
    done = threading.Event()

    with LiveView(port=0) as view:

        def on_status(status: LoopStatus) -> None:
            # The loop's own thread, at t = 5 s of the run (lockstep: the run's clock): it
            # waits here until the newcomer has its first /run/state, then runs on.
            if "client" in joined or status.t_s < 5.0:
                return
            joined["t_s"] = status.t_s
            client = joined["client"] = threading.Thread(
                target=_join, args=(view.url, STATE_TOPIC, got, done)
            )
            client.start()
            deadline = time.monotonic() + WAIT_S
            while not got["messages"] and client.is_alive() and time.monotonic() < deadline:
                time.sleep(0.02)
            assert got["messages"], "the late client got no /run/state"

        path = tmp_path / "catch.mcap"
        try:
            # --start catch: drive off until the scripted operator raises the pole (~1 s),
            # then the handover to balancing, the drive enabled
            res = run_once(
                RunOptions(
                    backend="vcan", lockstep=True, duration_s=6.0, log_path=path, start="catch"
                ),
                on_status=on_status,
                sinks=[view],
            )
        finally:
            done.set()
            if "client" in joined:
                joined["client"].join(WAIT_S)
    assert res.error is None, res.error
    assert joined["t_s"] == pytest.approx(5.0, abs=0.1)
    schema = json.loads(got["schema"]["schema"])
    assert schema == STATE_SPEC.schema and not foxglove_schema_errors(schema)
    assert got["schema"]["schemaName"] == "hil.RunState"
    validator = jsonschema.Draft202012Validator(schema)
    states = [state for _ns, state in got["messages"]]
    for state in states:
        assert not list(validator.iter_errors(state))
    first = states[0]
    # the enable came long before the client (at the handover, ~1.2 s)
    assert first["drive"] == "enabled"
    enable = first["drive_event"]
    assert enable["kind"] == "enabled" and 0.5 < enable["t"] < 5.0
    assert first["phase"] == "balance" and first["phase_event"]["t"] == enable["t"]
    assert first["phase_event"]["message"].startswith("balance: caught")
    assert first["run"]["rig"] == "single" and first["run"]["controller"] == "pidnnc"
    assert first["run"]["start"] == "catch" and first["run"]["lockstep"] is True
    assert first["card"].startswith("card protocol")
    assert "last_trip" not in first
    # what the log has: the same enable, the same handover
    from hil.runlog.mcap_read import read_run

    events = read_run(path).topic("/events")
    enabled = next(e for e in events if e["kind"] == "enabled")
    assert (enable["t"], enable["message"]) == (enabled["t"], enabled["message"])
    # and the joined client is kept up to date: the end of the run, drive disabled
    assert states[-1]["drive"] == "disabled" and states[-1]["phase"] == "balance"


def test_run_state_folds_trips_faults_and_the_drive() -> None:
    def log(kind: str, t: float, level: int = 2, message: str = "") -> bytes:
        return json.dumps({"name": kind, "t": t, "level": level, "message": message}).encode()

    state = RunState()
    assert state.state == {"drive": "not_enabled"}
    assert state.fold("/events", log("enabled", 0.0, message="drive enabled on axis 0"))
    assert state.state["phase"] == "balance"  # --start now: balancing from the enable
    assert not state.fold("/feedback", b"{}") and not state.fold("/events", b"not json")
    assert state.fold("/sim/events", log("fault_injected", 2.0, 3, "mute:t=2"))
    assert state.state["last_fault"]["topic"] == "/sim/events"
    assert state.fold("/events", log("feedback_timeout", 2.01, 4, "no feedback"))
    assert state.fold("/events", log("estop_failed", 2.07, 5, "EStop not acknowledged"))
    s = state.state
    assert s["drive"] == "unconfirmed" and s["last_trip"]["kind"] == "feedback_timeout"
    assert s["last_fault"]["kind"] == "estop_failed" and s["t"] == 2.07


def test_an_old_client_that_offers_only_foxglove_websocket_v1_gets_http_400() -> None:
    # docs/replay.md ("Watching a run live"): foxglove-sdk 0.30 speaks foxglove.sdk.v1 only.
    pytest.importorskip("foxglove")
    websockets = pytest.importorskip("websockets")
    from hil.runlog.live import SUBPROTOCOL, LiveView

    async def status(url: str, subprotocol: str) -> int | str:
        try:
            async with websockets.connect(url, subprotocols=[subprotocol]) as ws:
                return str(json.loads(await asyncio.wait_for(ws.recv(), WAIT_S))["op"])
        except websockets.InvalidStatus as err:
            return int(err.response.status_code)

    with LiveView(port=0) as view:
        assert asyncio.run(status(view.url, "foxglove.websocket.v1")) == 400
        assert asyncio.run(status(view.url, SUBPROTOCOL)) == "serverInfo"

"""Live tuning from Foxglove (hil.runlog.live_params), tested with a real WebSocket client
(``websockets``, as Foxglove is one) against foxglove-sdk's server and a lockstep run."""

from __future__ import annotations

import asyncio
import json
import threading
from pathlib import Path
from typing import Any

import pytest

from hil.control.design import build_controller
from hil.control.tuning import Tuner
from hil.rig.config import load_rig

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")


class Client:
    """A Foxglove WebSocket client: parameters asked for and set, the answers read."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.statuses: list[str] = []

    @classmethod
    async def connect(cls, url: str) -> Client:
        from hil.runlog.live import SUBPROTOCOL

        ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=30)
        client = cls(ws)
        client.info = await client.reply("serverInfo")
        return client

    async def reply(self, op: str, request_id: str | None = None) -> dict[str, Any]:
        while True:
            frame = await asyncio.wait_for(self.ws.recv(), 30)
            if isinstance(frame, bytes):
                continue
            msg = json.loads(frame)
            if msg["op"] == "status":
                self.statuses.append(msg["message"])
                assert msg["level"] == 2  # error
            if msg["op"] == op and (request_id is None or msg.get("id") == request_id):
                return msg

    async def get(self, names: list[str] | None = None) -> dict[str, Any]:
        await self.ws.send(
            json.dumps({"op": "getParameters", "parameterNames": names or [], "id": "get"})
        )
        msg = await self.reply("parameterValues", "get")
        return {p["name"]: p.get("value") for p in msg["parameters"]}

    async def set(self, name: str, value: Any, request_id: str) -> dict[str, Any]:
        param: dict[str, Any] = {"name": name, "value": value}
        if isinstance(value, float):
            param["type"] = "float64"
        await self.ws.send(
            json.dumps({"op": "setParameters", "parameters": [param], "id": request_id})
        )
        msg = await self.reply("parameterValues", request_id)
        return {p["name"]: p.get("value") for p in msg["parameters"]}


def test_the_parameters_panel_gets_sets_and_is_refused_with_the_old_value() -> None:
    from hil.runlog.live import LiveView

    rig = load_rig("single")
    tuner = Tuner(rig, build_controller("pidnnc", rig))

    async def session(url: str) -> Client:
        c = await Client.connect(url)
        assert "parameters" in c.info["capabilities"]
        assert await c.get() == {}  # no run attached yet: nothing to tune
        assert await c.set("pidnnc.eta", 0.002, "early") == {}
        view.attach_tuner(tuner)
        assert await c.get() == {
            "pidnnc.eta": 0.001,
            "pidnnc.eta_mode": "fixed",
            "pidnnc.adaptive_fraction": 0.5,
            "pidnnc.eta_max": 0.5,
            "safety.u_max_mps2": 10.0,
        }
        assert await c.set("pidnnc.eta", 0.002, "a") == {"pidnnc.eta": 0.002}
        assert await c.set("safety.u_max_mps2", 12.0, "b") == {"safety.u_max_mps2": 10.0}
        assert await c.set("pidnnc.eta", "fast", "c") == {"pidnnc.eta": 0.002}
        assert await c.set("pidnnc.eta_mode", 3, "d") == {"pidnnc.eta_mode": "fixed"}
        assert await c.set("pidnnc.adaptive_fraction", 1.5, "e") == {
            "pidnnc.adaptive_fraction": 0.5
        }
        assert await c.set("lqr.r", 2.0, "f") == {}  # not this run's: no value to give
        assert await c.get(["pidnnc.eta", "safety.u_max_mps2"]) == {
            "pidnnc.eta": 0.002,
            "safety.u_max_mps2": 10.0,
        }
        await c.ws.close()
        return c

    with LiveView(port=0, parameters=True, topics=("/feedback",)) as view:
        client = asyncio.run(session(view.url))
    assert client.statuses[0].startswith("pidnnc.eta: no run to tune")
    assert [s.split(" not changed: ")[0] for s in client.statuses[1:]] == [
        "safety.u_max_mps2",
        "pidnnc.eta",
        "pidnnc.eta_mode",
        "pidnnc.adaptive_fraction",
        "lqr.r",
    ]
    assert "can only be lowered: 12 is above the rig file's 10" in client.statuses[1]
    assert "[pidnnc] eta must be a number, got 'fast'" in client.statuses[2]
    assert "does not apply to the pidnnc controller" in client.statuses[5]
    # one accepted change and five refusals wait for the loop's next cycle boundary
    assert [p.kind for p in tuner.pending] == ["tune"] + ["tune_refused"] * 5


def test_a_view_without_parameters_offers_none() -> None:
    from hil.runlog.live import LiveView

    async def session(url: str) -> list[str]:
        c = await Client.connect(url)
        await c.ws.close()
        return list(c.info["capabilities"])

    with LiveView(port=0, topics=("/feedback",)) as view:
        assert "parameters" not in asyncio.run(session(view.url))


def test_a_change_from_foxglove_during_a_run_is_applied_at_a_boundary_and_verifies(
    tmp_path: Path,
) -> None:
    """A lockstep run that waits at cycle 200 (its status callback) until the client has
    set its parameters: the change is in force from cycle 201, the next boundary."""
    from hil.run.runner import RunOptions, run_once
    from hil.runlog.live import LiveView
    from hil.runlog.mcap_read import read_run
    from hil.runlog.verify import verify

    at_200 = threading.Event()
    client_done = threading.Event()

    def on_status(status: Any) -> None:
        if status.k == 200:
            at_200.set()
            assert client_done.wait(60)

    answers: dict[str, Any] = {}

    async def session(url: str) -> None:
        c = await Client.connect(url)
        while not at_200.is_set():
            await asyncio.sleep(0.01)
        answers["eta"] = await c.set("pidnnc.eta", 0.005, "eta")
        answers["u_max"] = await c.set("safety.u_max_mps2", 50.0, "u_max")
        answers["values"] = await c.get()
        client_done.set()
        await c.ws.close()

    log = tmp_path / "live.mcap"
    opts = RunOptions(lockstep=True, duration_s=2.0, log_path=log)
    with LiveView(port=0, parameters=True) as view:
        client = threading.Thread(target=lambda: asyncio.run(session(view.url)))
        client.start()
        try:
            result = run_once(opts, on_status=on_status, sinks=[view])
        finally:
            client_done.set()
            client.join(60)
    assert result.error is None
    assert answers["eta"] == {"pidnnc.eta": 0.005}
    assert answers["u_max"] == {"safety.u_max_mps2": 10.0}  # refused: above the file's
    assert answers["values"]["pidnnc.eta"] == 0.005
    runlog = read_run(log)
    records = runlog.topic("/tuning")
    assert [(r["k"], r["name"], r["status"]) for r in records] == [
        (201, "pidnnc.eta", "applied"),
        (201, "safety.u_max_mps2", "refused"),
    ]
    assert records[0]["source"].startswith("foxglove client ")
    ctl = {m["k"]: m for m in runlog.topic("/controller")}
    assert ctl[200]["eta"] == 0.001 and ctl[201]["eta"] == 0.005
    kinds = [e["kind"] for e in runlog.topic("/events")]
    assert kinds.count("tune") == 1 and kinds.count("tune_refused") == 1
    assert verify(runlog).ok

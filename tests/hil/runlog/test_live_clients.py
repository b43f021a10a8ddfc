"""The live view caps its clients (hil.runlog.live, hil.runlog.live_door), tested with
real WebSocket clients (``websockets``, as Foxglove is one) against foxglove-sdk's server.
"""

from __future__ import annotations

import asyncio
import json
import threading
from typing import Any

import pytest

from hil.errors import ConfigError


def _connect_all(url: str, n: int) -> list[str]:
    """Open ``n`` connections at once; what each got: ``serverInfo`` or the HTTP status
    that refused it. All are closed before this returns."""
    websockets = pytest.importorskip("websockets")
    from hil.runlog.live import SUBPROTOCOL

    async def main() -> list[str]:
        results: list[str] = []
        open_ws = []
        for _ in range(n):
            try:
                ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=30)
            except websockets.InvalidStatus as err:
                results.append(f"HTTP {err.response.status_code}")
                continue
            open_ws.append(ws)
            results.append(json.loads(await asyncio.wait_for(ws.recv(), 30))["op"])
        for ws in open_ws:
            await ws.close()
        return results

    return asyncio.run(main())


def test_clients_beyond_the_cap_are_refused_and_a_freed_place_is_given_again() -> None:
    pytest.importorskip("foxglove")
    from hil.runlog.live import LiveView

    with LiveView(port=0, max_clients=2) as view:
        assert _connect_all(view.url, 3) == ["serverInfo", "serverInfo", "HTTP 503"]
        assert view.clients[1:] == (2, 1)
        # the two above closed: their places are free again (once the view saw them go)
        for _ in range(200):
            if view.clients[0] == 0:
                break
            threading.Event().wait(0.05)
        assert _connect_all(view.url, 2) == ["serverInfo", "serverInfo"]


@pytest.mark.parametrize("n", [0, 65, 2.5])
def test_the_cap_is_checked(n: Any) -> None:
    pytest.importorskip("foxglove")
    from hil.runlog.live import LiveView

    with pytest.raises(ConfigError, match=r"--foxglove-clients must be an integer 1\.\.64"):
        LiveView(port=0, max_clients=n)


def test_hil_run_refuses_a_cap_out_of_range() -> None:
    from click.testing import CliRunner

    from hil.cli.app import cli

    res = CliRunner().invoke(
        cli, ["run", "--lockstep", "--foxglove", "0", "--foxglove-clients", "0"]
    )
    assert res.exit_code == 2
    assert "--foxglove-clients" in res.output


def test_only_the_served_clients_subscribe_so_a_message_is_copied_at_most_cap_times() -> None:
    pytest.importorskip("foxglove")
    websockets = pytest.importorskip("websockets")
    from hil.runlog.live import SUBPROTOCOL, LiveView

    async def subscribe_all(url: str, n: int) -> tuple[int, int]:
        served = refused = 0
        open_ws = []
        for _ in range(n):
            try:
                ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=30)
            except websockets.InvalidStatus:
                refused += 1
                continue
            served += 1
            open_ws.append(ws)
            await asyncio.wait_for(ws.recv(), 30)  # serverInfo
            advertise = json.loads(await asyncio.wait_for(ws.recv(), 30))
            subs = [{"id": ch["id"], "channelId": ch["id"]} for ch in advertise["channels"]]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        for _ in range(200):  # the SDK's threads report the subscriptions
            if view._subscriptions._count and min(view._subscriptions._count.values()) >= 2:
                break
            await asyncio.sleep(0.05)
        counts = dict(view._subscriptions._count)
        for ws in open_ws:
            await ws.close()
        assert set(counts.values()) == {served}, counts
        return served, refused

    with LiveView(port=0, max_clients=2, topics=("/feedback", "/command")) as view:
        assert asyncio.run(subscribe_all(view.url, 4)) == (2, 2)

"""The live view caps its clients, and the loop's sending never calls into foxglove-sdk.

The cap is tested with real WebSocket clients (``websockets``, as Foxglove is one)
against the real foxglove-sdk server; where the SDK is called from is tested with a
stand-in for foxglove-sdk that records the calling thread.
"""

from __future__ import annotations

import asyncio
import json
import sys
import threading
import types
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


class _FakeFoxglove(types.ModuleType):
    """Stands in for foxglove-sdk: records the thread each message is logged from."""

    def __init__(self) -> None:
        super().__init__("foxglove")
        self.logged: list[tuple[str, bytes]] = []
        self.logged_event = threading.Event()
        fake = self

        class Channel:
            _next = 1

            def __init__(self, topic: str, **_kw: Any) -> None:
                self.topic = topic
                self._id = Channel._next
                Channel._next += 1
                self.base = types.SimpleNamespace(log=self._log)

            def id(self) -> int:
                return self._id

            def _log(self, data: bytes, log_time_ns: int) -> None:
                fake.logged.append((threading.current_thread().name, data))
                fake.logged_event.set()

            def close(self) -> None:
                pass

        class Server:
            port = 1  # the door forwards there; nothing connects in this test

            def stop(self) -> None:
                pass

        self.Channel = Channel
        self.Schema = lambda **_kw: None
        self.Context = lambda: None
        self.start_server = lambda **_kw: Server()


def test_the_loops_send_only_queues_and_the_view_thread_calls_the_sdk(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    fake = _FakeFoxglove()
    monkeypatch.setitem(sys.modules, "foxglove", fake)
    from hil.runlog.live import LiveView
    from hil.runlog.topics import spec_for

    with LiveView(port=0, topics=("/feedback", "/command")) as view:
        sends = {t: view.channel(t, spec_for(t)) for t in ("/feedback", "/command")}
        channel = types.SimpleNamespace(id=1, topic="/feedback")  # the first one opened
        view._subscriptions.on_subscribe(types.SimpleNamespace(id=9), channel)
        sends["/command"](b"not subscribed", 1)
        sends["/feedback"](b'{"k": 0}', 2)
        assert fake.logged_event.wait(30), "the view's sender thread hands it over"
    assert fake.logged == [("hil-live-send", b'{"k": 0}')]

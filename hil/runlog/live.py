"""Live view: the run's topics served over the Foxglove WebSocket protocol while it runs.

A :class:`LiveView` is a :class:`hil.runlog.recording.MessageSink`: the recorder hands it
every message it writes, already encoded (the same JSON bytes and schemas as the MCAP
file), and foxglove-sdk (PyPI ``foxglove-sdk``, the ``live`` extra) serves them to the
connected Foxglove clients. Open Foxglove, "Open connection", "Foxglove WebSocket",
``ws://127.0.0.1:8765``; docs/foxglove-layout.json works with the live connection and
with a file alike.

The server binds to loopback (127.0.0.1) unless a host is given: a run's data is not
published to the network by default.

Protocol. foxglove-sdk >= 0.30 speaks the WebSocket subprotocol ``foxglove.sdk.v1``, which
is the Foxglove WebSocket protocol of ``foxglove.websocket.v1`` under a new name: the
server sends ``serverInfo`` and ``advertise`` (one channel per topic, with its
``jsonschema`` schema), a client ``subscribe``s to channels and receives binary
message-data frames (opcode 1, subscription id, log time in ns, the JSON message).

Cost in the loop. While no client subscribes to a topic, a message of that topic costs one
set-membership test (the subscriptions are tracked through foxglove-sdk's
``ServerListener`` callbacks, which run on the SDK's threads). A subscribed message costs
one call into foxglove-sdk, which copies the bytes into each subscriber's queue and
returns; the sending happens on the SDK's own threads. The queue is bounded
(``backlog`` messages per client): a client that cannot keep up loses its oldest
messages, never the loop's time.

Handing a message over can wake the SDK's sender thread, and on a busy 2-core machine
that wake-up took ~50 µs from the thread that made it (tools/bench.py ``--live``: the
compute time, feedback to command, rose from ~150 to ~250 µs with a client subscribed to
every topic). The loop writes ``/feedback`` and ``/controller`` inside that window, so
messages of the *held* topics (:data:`HELD_TOPICS`) wait and go out just before the next
message of another topic (``/command``, written once the command is on the bus), which
put the compute time back where it is without a client. A held message waits until the
cycle's next message of another topic, 64 held messages, or :meth:`LiveView.close`.

Channels. The topics the run will write are advertised before the server starts, so a
client sees them all as soon as it connects. A channel created while a client is
connected races with that client's subscription in foxglove-sdk 0.30 ("attempted to
subscribe to unknown channel" under load, and the client never gets its messages); only
a topic not announced up front is created late.
"""

from __future__ import annotations

import ipaddress
import logging
import threading
from collections.abc import Callable, Iterable
from types import TracebackType
from typing import Any, Final, cast

from hil.errors import BackendUnavailable, ConfigError
from hil.runlog.topics import TOPICS, TopicSpec, spec_for

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "HELD_TOPICS",
    "SUBPROTOCOL",
    "LiveView",
    "parse_address",
]

log = logging.getLogger(__name__)

DEFAULT_HOST: Final = "127.0.0.1"
"""Where the live view listens unless told otherwise: loopback only."""

DEFAULT_PORT: Final = 8765
"""Foxglove's usual WebSocket port."""

SUBPROTOCOL: Final = "foxglove.sdk.v1"
"""The WebSocket subprotocol foxglove-sdk's server speaks."""

HELD_TOPICS: Final = frozenset({"/feedback", "/controller"})
"""Topics the loop writes between a cycle's feedback and its command: their messages are
handed to foxglove-sdk with the next message of another topic (module docstring)."""

_MAX_HELD: Final = 64
"""Held messages are handed over anyway once this many wait."""


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` as ``(host, port)``; the host defaults to :data:`DEFAULT_HOST`.

    An IPv6 host is written in brackets (``[::1]:8765``). Port 0 asks the OS for a free
    port (the server then reports the one it got).

    Raises:
        ConfigError: not ``[HOST:]PORT`` with a port 0..65535.
    """
    raw = text.strip()
    host, sep, port_text = raw.rpartition(":")
    if not sep:
        host, port_text = DEFAULT_HOST, raw
    elif host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        try:
            ipaddress.IPv6Address(host)
        except ValueError as err:
            raise ConfigError(f"--foxglove {text!r}: {host!r} is not an IPv6 address") from err
    elif ":" in host:
        raise ConfigError(f"--foxglove {text!r}: write an IPv6 host in brackets, [::1]:8765")
    if not host:
        raise ConfigError(f"--foxglove {text!r}: empty host; use [HOST:]PORT")
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise ConfigError(f"--foxglove {text!r}: the port must be an integer 0..65535")
    return host, port


class _Subscriptions:
    """foxglove-sdk ``ServerListener``: which channels have a subscriber right now.

    Called on the SDK's threads; the loop thread only reads :attr:`channel_ids`.
    """

    def __init__(self) -> None:
        self.channel_ids: set[int] = set()
        self._count: dict[int, int] = {}
        self._lock = threading.Lock()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            n = self._count.get(channel.id, 0) + 1
            self._count[channel.id] = n
            self.channel_ids.add(channel.id)
        log.info("live view: client %s subscribed to %s", client.id, channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            n = self._count.get(channel.id, 0) - 1
            if n > 0:
                self._count[channel.id] = n
            else:
                self._count.pop(channel.id, None)
                self.channel_ids.discard(channel.id)
        log.info("live view: client %s unsubscribed from %s", client.id, channel.topic)


class LiveView:
    """A Foxglove WebSocket server fed by a :class:`hil.runlog.recording.McapRecorder`.

    Pass it to the recorder (``McapRecorder(path, sinks=[view])``); close it after the
    recorder (use as a context manager). Not for more than one recorder at a time.

    Args:
        host: address to listen on (loopback by default).
        port: TCP port (0: any free port; see :attr:`port`).
        name: server name shown by Foxglove.
        backlog: messages queued per client before its oldest are dropped.
        held_topics: topics whose messages wait for the next message of another topic.
        topics: the topics to advertise from the start (the well-known :data:`TOPICS`
            unless told; e.g. :data:`hil.runlog.topics.RUN_TOPICS`).

    Raises:
        BackendUnavailable: foxglove-sdk (a dependency of hil) cannot be imported, or
            the server cannot listen there (the port is in use, no such address).
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        name: str = "hil",
        backlog: int = 1024,
        held_topics: frozenset[str] = HELD_TOPICS,
        topics: Iterable[str] = tuple(TOPICS),
    ) -> None:
        try:
            import foxglove
        except ImportError as err:
            raise BackendUnavailable(
                f"the live view needs foxglove-sdk, which cannot be imported ({err}): reinstall hil"
            ) from err
        self._foxglove = foxglove
        self._context = foxglove.Context()
        self._subscriptions = _Subscriptions()
        self._channels: list[Any] = []
        self._held_topics = held_topics
        self._held: list[tuple[Callable[[bytes, int], None], bytes, int]] = []
        self._failed = False
        self._closed = False
        self._senders: dict[str, Callable[[bytes, int], None]] = {}
        for topic in topics:  # before the server: see "Channels" in the module docstring
            self._senders[topic] = self._open_channel(topic, spec_for(topic))
        try:
            self._server = foxglove.start_server(
                name=name,
                host=host,
                port=port,
                context=self._context,
                server_listener=cast(Any, self._subscriptions),  # the callbacks it needs
                message_backlog_size=backlog,
            )
        except Exception as err:  # foxglove.FoxgloveError: the port is taken, no such address
            raise BackendUnavailable(f"cannot serve the live view on {host}:{port}: {err}") from err
        self._host = host
        self._port = int(self._server.port)
        log.info("live view on ws://%s:%d (Foxglove WebSocket)", host, self._port)

    @property
    def host(self) -> str:
        """The address listened on."""
        return self._host

    @property
    def port(self) -> int:
        """The TCP port listened on (the OS's choice if 0 was asked)."""
        return self._port

    @property
    def url(self) -> str:
        """``ws://HOST:PORT``, what Foxglove's "Open connection" asks for."""
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"ws://{host}:{self._port}"

    def channel(self, topic: str, spec: TopicSpec) -> Callable[[bytes, int], None]:
        """The non-blocking send function of ``topic`` (MessageSink); advertises it now if
        it was not among the topics announced up front."""
        send = self._senders.get(topic)
        if send is None:
            send = self._senders[topic] = self._open_channel(topic, spec)
        return send

    def _open_channel(self, topic: str, spec: TopicSpec) -> Callable[[bytes, int], None]:
        fox = self._foxglove
        ch = fox.Channel(
            topic,
            schema=fox.Schema(
                name=spec.schema_name, encoding="jsonschema", data=spec.schema_bytes()
            ),
            message_encoding="json",
            context=self._context,
        )
        self._channels.append(ch)
        channel_id = ch.id()
        subscribed = self._subscriptions.channel_ids
        send_raw = ch.base.log  # the SDK's own call, without the wrapper's type dispatch
        held = self._held
        release = self._release

        if topic in self._held_topics:

            def send(data: bytes, log_time_ns: int) -> None:
                if channel_id in subscribed:
                    held.append((send_raw, data, log_time_ns))
                    if len(held) >= _MAX_HELD:  # a writer of held topics only
                        release()

            return send

        def send_now(data: bytes, log_time_ns: int) -> None:
            if held:
                release()
            if channel_id not in subscribed or self._failed:
                return
            try:
                send_raw(data, log_time_ns)
            except Exception as err:
                self._fail(topic, err)

        return send_now

    def _release(self) -> None:
        """Hand the held messages to the SDK, in the order they were written."""
        held = list(self._held)
        self._held.clear()
        if self._failed:
            return
        for send_raw, data, log_time_ns in held:
            try:
                send_raw(data, log_time_ns)
            except Exception as err:
                self._fail("a held topic", err)
                return

    def _fail(self, topic: str, err: Exception) -> None:
        # The run and its log matter more than the view: stop feeding it.
        self._failed = True
        log.warning("live view: sending on %s failed (%s); view stopped", topic, err)

    def close(self) -> None:
        """Stop the server (clients are disconnected). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._release()
        # The server first: closing a channel while a client is connected unadvertises it
        # and races with that client's subscription.
        self._server.stop()
        for ch in self._channels:
            try:
                ch.close()
            except Exception as err:
                log.debug("live view: closing a channel: %s", err)

    def __enter__(self) -> LiveView:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

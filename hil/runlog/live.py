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
``ServerListener`` callbacks, which run on the SDK's threads). A subscribed message is
appended to a queue, and that is all the loop does: a sender thread of the view hands
the queue to foxglove-sdk every :data:`SEND_EVERY_S` (the SDK copies the bytes into each
subscriber's queue and its own threads send them). The loop therefore never calls into
the SDK, never wakes a thread, and its cost does not grow with the clients. The SDK's
queues are bounded (``backlog`` messages per client): a client that cannot keep up loses
its oldest messages, never the loop's time; the view's own queue is bounded too
(:data:`MAX_QUEUED`, the oldest dropped).

Clients are capped (``max_clients``, ``--foxglove-clients``, :data:`DEFAULT_MAX_CLIENTS`):
50 subscribed clients made the loop miss 14-45 % of its deadlines on a 2-core machine
(issue #19; docs/benchmark.md, "Live view with many clients"), because the SDK's threads
then need the CPU the loop needs. The view listens on the address itself and forwards
each accepted connection to foxglove-sdk's server, which listens on an ephemeral port of
the loopback interface; a connection beyond the cap is answered ``HTTP/1.1 503`` and
closed (a WebSocket client reports the status), with a warning in the log.

Channels. The topics the run will write are advertised before the server starts, so a
client sees them all as soon as it connects. A channel created while a client is
connected races with that client's subscription in foxglove-sdk 0.30 ("attempted to
subscribe to unknown channel" under load, and the client never gets its messages); only
a topic not announced up front is created late.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import threading
from collections import deque
from collections.abc import Callable, Iterable
from types import TracebackType
from typing import Any, Final, cast

from hil.errors import BackendUnavailable, ConfigError
from hil.runlog.topics import TOPICS, TopicSpec, spec_for

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_MAX_CLIENTS",
    "DEFAULT_PORT",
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

DEFAULT_MAX_CLIENTS: Final = 4
"""Clients served at once unless told otherwise (``--foxglove-clients``)."""

MAX_CLIENTS_LIMIT: Final = 64
"""The most clients ``--foxglove-clients`` accepts."""

SEND_EVERY_S: Final = 0.01
"""How often the sender thread hands the queued messages to foxglove-sdk, s."""

MAX_QUEUED: Final = 4096
"""Messages the view queues for its sender thread; beyond it the oldest are dropped."""

_REFUSAL: Final = (
    b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\n"
    b"Content-Length: 40\r\nConnection: close\r\n\r\n"
    b"hil live view: too many clients (cap).\r\n"
)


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


class _Door:
    """The view's listening socket: forwards up to ``max_clients`` connections at a time
    to foxglove-sdk's server at ``target`` and answers any more with HTTP 503.

    One accepting thread, and per connection two forwarding threads (one a direction);
    all of them wait in socket calls, which release the GIL, and never touch the loop.
    """

    def __init__(self, host: str, port: int, target: tuple[str, int], max_clients: int):
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((host, port))
            self._sock.listen(16)
        except OSError:
            self._sock.close()
            raise
        self._sock.settimeout(0.2)
        self.port = int(self._sock.getsockname()[1])
        self._target = target
        self._max = max_clients
        self._lock = threading.Lock()
        self._conns: set[socket.socket] = set()
        self.served = 0
        self.refused = 0
        self._closed = False
        self._thread = threading.Thread(target=self._accept, name="hil-live-door", daemon=True)
        self._thread.start()

    @property
    def clients(self) -> int:
        """Clients connected now."""
        with self._lock:
            return len(self._conns) // 2

    def _accept(self) -> None:
        while not self._closed:
            try:
                conn, addr = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return  # closed
            conn.settimeout(None)
            if self.clients >= self._max:
                self.refused += 1
                log.warning(
                    "live view: client %s refused, %d clients already (the cap, "
                    "--foxglove-clients)",
                    addr[0],
                    self._max,
                )
                try:
                    conn.sendall(_REFUSAL)
                except OSError:
                    pass
                conn.close()
                continue
            try:
                upstream = socket.create_connection(self._target, timeout=5.0)
                upstream.settimeout(None)
            except OSError as err:
                log.warning("live view: cannot reach the server: %s", err)
                conn.close()
                continue
            for sk in (conn, upstream):
                sk.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._conns.update((conn, upstream))
            self.served += 1
            for src, dst in ((conn, upstream), (upstream, conn)):
                threading.Thread(
                    target=self._pump, args=(src, dst), name="hil-live-pump", daemon=True
                ).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        buf = bytearray(65536)
        view = memoryview(buf)
        try:
            while True:
                n = src.recv_into(buf)
                if not n:
                    break
                dst.sendall(view[:n])
        except OSError:
            pass
        for sk in (src, dst):
            try:
                sk.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        with self._lock:
            for sk in (src, dst):
                if sk in self._conns:
                    self._conns.discard(sk)
                    sk.close()

    def close(self) -> None:
        """Stop accepting and drop every connection. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._sock.close()
        self._thread.join(2.0)
        with self._lock:
            conns = list(self._conns)
        for sk in conns:
            try:
                sk.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class LiveView:
    """A Foxglove WebSocket server fed by a :class:`hil.runlog.recording.McapRecorder`.

    Pass it to the recorder (``McapRecorder(path, sinks=[view])``); close it after the
    recorder (use as a context manager). Not for more than one recorder at a time.

    Args:
        host: address to listen on (loopback by default).
        port: TCP port (0: any free port; see :attr:`port`).
        name: server name shown by Foxglove.
        backlog: messages queued per client before its oldest are dropped.
        topics: the topics to advertise from the start (the well-known :data:`TOPICS`
            unless told; e.g. :data:`hil.runlog.topics.RUN_TOPICS`).
        max_clients: clients served at once, 1..:data:`MAX_CLIENTS_LIMIT`; more are
            refused (HTTP 503).

    Raises:
        ConfigError: ``max_clients`` out of range.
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
        topics: Iterable[str] = tuple(TOPICS),
        max_clients: int = DEFAULT_MAX_CLIENTS,
    ) -> None:
        if not (isinstance(max_clients, int) and 1 <= max_clients <= MAX_CLIENTS_LIMIT):
            raise ConfigError(
                f"--foxglove-clients must be an integer 1..{MAX_CLIENTS_LIMIT}, got {max_clients!r}"
            )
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
        self._queue: deque[tuple[Callable[[bytes, int], None], bytes, int]] = deque(
            maxlen=MAX_QUEUED
        )
        self._failed = False
        self._closed = False
        self._senders: dict[str, Callable[[bytes, int], None]] = {}
        for topic in topics:  # before the server: see "Channels" in the module docstring
            self._senders[topic] = self._open_channel(topic, spec_for(topic))
        inner_host = "::1" if ":" in host else "127.0.0.1"
        try:
            self._server = foxglove.start_server(
                name=name,
                host=inner_host,
                port=0,
                context=self._context,
                server_listener=cast(Any, self._subscriptions),  # the callbacks it needs
                message_backlog_size=backlog,
            )
        except Exception as err:  # foxglove.FoxgloveError: no such address
            raise BackendUnavailable(f"cannot serve the live view on {host}:{port}: {err}") from err
        try:
            self._door = _Door(host, port, (inner_host, int(self._server.port)), max_clients)
        except OSError as err:
            self._server.stop()
            raise BackendUnavailable(
                f"cannot serve the live view on {host}:{port}: {err.strerror or err}"
            ) from err
        self._host = host
        self._port = self._door.port
        self.max_clients = max_clients
        self._wake = threading.Event()
        self._sender = threading.Thread(target=self._send_loop, name="hil-live-send", daemon=True)
        self._sender.start()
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

    @property
    def clients(self) -> tuple[int, int, int]:
        """Clients connected now, served in all, and refused (beyond the cap)."""
        door = self._door
        return door.clients, door.served, door.refused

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
        put = self._queue.append

        def send(data: bytes, log_time_ns: int) -> None:
            # The loop's whole cost: a membership test and an append (module docstring).
            if channel_id in subscribed:
                put((send_raw, data, log_time_ns))

        return send

    def _send_loop(self) -> None:
        """The sender thread: hands the queue to foxglove-sdk every SEND_EVERY_S."""
        while not self._wake.wait(SEND_EVERY_S):
            self._flush()
        self._flush()

    def _flush(self) -> None:
        queue = self._queue
        pop = queue.popleft
        while queue:
            try:
                send_raw, data, log_time_ns = pop()
            except IndexError:
                return
            if self._failed:
                continue
            try:
                send_raw(data, log_time_ns)
            except Exception as err:
                self._fail(err)

    def _fail(self, err: Exception) -> None:
        # The run and its log matter more than the view: stop feeding it.
        self._failed = True
        log.warning("live view: sending failed (%s); view stopped", err)

    def close(self) -> None:
        """Stop the server (clients are disconnected). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._wake.set()
        self._sender.join(5.0)
        # The server first: closing a channel while a client is connected unadvertises it
        # and races with that client's subscription.
        self._door.close()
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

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
``jsonschema`` schema; the 3D scene's, ``/rig/scene``, foxglove-sdk's protobuf one), a client
``subscribe``s to channels and receives binary message-data frames (opcode 1, subscription
id, log time in ns, the JSON message or the scene's protobuf). A client that offers only
``foxglove.websocket.v1`` (Lichtblick before 1.22.1, an old Foxglove Studio) is answered
HTTP 400 (docs/replay.md, "Watching a run live").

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

Clients are capped (``max_clients``, ``--foxglove-clients``, :data:`DEFAULT_MAX_CLIENTS`):
50 subscribed clients made the loop miss 14-45 % of its deadlines on a 2-core machine
(issue #19; docs/benchmark.md, "Live view with many clients"), because the SDK's threads
then need the CPU the loop needs, and each message is copied once a subscriber. foxglove-sdk
0.30's server has no limit of its own and no hook to refuse a client, so it listens on an
ephemeral port of the loopback interface, and a front door, a process of its own
(:mod:`hil.runlog.live_door`, so that forwarding never holds the run's GIL), listens on
the address asked for and forwards each accepted connection to it; a connection beyond
the cap is answered ``HTTP/1.1 503`` and closed (a WebSocket client reports the status),
with a warning in the log. (Handing the messages to the SDK from a thread of the view
instead of the loop's was tried, and was worse: the loop then waited for the GIL that
thread held, and missed deadlines even under ``--rt``.)

Late joiners. A client that connects mid-run gets the run's state so far on ``/run/state``
(:mod:`hil.runlog.live_state`: the run's description, the card, the phase, the drive, the
last trip and fault), sent whenever it changes and again whenever a client subscribes.

Channels. The topics the run will write are advertised before the server starts, so a
client sees them all as soon as it connects. A channel created while a client is
connected races with that client's subscription in foxglove-sdk 0.30 ("attempted to
subscribe to unknown channel" under load, and the client never gets its messages); only
a topic not announced up front is created late.
"""

from __future__ import annotations

import ipaddress
import logging
import select
import subprocess
import sys
import threading
from collections.abc import Callable, Iterable
from types import TracebackType
from typing import Any, Final, cast

from hil.errors import BackendUnavailable, ConfigError
from hil.runlog.live_state import STATE_SPEC, STATE_TOPIC, RunState
from hil.runlog.topics import EVENT_TOPICS, TOPICS, TopicSpec, spec_for, typed_schema

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_MAX_CLIENTS",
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

DEFAULT_MAX_CLIENTS: Final = 4
"""Clients served at once unless told otherwise (``--foxglove-clients``)."""

MAX_CLIENTS_LIMIT: Final = 64
"""The most clients ``--foxglove-clients`` accepts."""

DOOR_START_S: Final = 30.0
"""How long the view waits for its front door (:mod:`hil.runlog.live_door`) to listen, s."""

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
        #: what to call (on the SDK's thread) when a client subscribes to a channel id
        self.on_subscribed: dict[int, Callable[[], None]] = {}
        self._count: dict[int, int] = {}
        self._lock = threading.Lock()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            n = self._count.get(channel.id, 0) + 1
            self._count[channel.id] = n
            self.channel_ids.add(channel.id)
        log.info("live view: client %s subscribed to %s", client.id, channel.topic)
        hook = self.on_subscribed.get(channel.id)
        if hook is not None:
            hook()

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
    """The front door (:mod:`hil.runlog.live_door`), a process of its own: listens on
    ``host:port``, forwards up to ``max_clients`` connections at a time to ``target``
    (foxglove-sdk's server) and answers any more with HTTP 503. A thread here reads its
    one-line events (it wakes only when a client comes or goes).

    Raises:
        OSError: the door cannot listen there (its reason), or did not start.
    """

    def __init__(self, host: str, port: int, target: tuple[str, int], max_clients: int):
        self._proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "hil.runlog.live_door",
                host,
                str(port),
                target[0],
                str(target[1]),
                str(max_clients),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self._proc.stdout is not None
        ready, _, _ = select.select([self._proc.stdout], [], [], DOOR_START_S)
        first = self._proc.stdout.readline().strip() if ready else ""
        if not first.startswith("port "):
            self._stop()
            raise OSError(first.removeprefix("error ") or "the live view's door did not start")
        self.port = int(first.split()[1])
        self._max = max_clients
        self._lock = threading.Lock()
        self._now = 0
        self.served = 0
        self.refused = 0
        self._reader = threading.Thread(target=self._read, name="hil-live-door", daemon=True)
        self._reader.start()

    @property
    def clients(self) -> int:
        """Clients connected now."""
        with self._lock:
            return self._now

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            what, _, who = line.strip().partition(" ")
            with self._lock:
                if what == "served":
                    self._now += 1
                    self.served += 1
                elif what == "left":
                    self._now -= 1
                elif what == "refused":
                    self.refused += 1
            if what == "refused":
                log.warning(
                    "live view: client %s refused, %d clients already (the cap, "
                    "--foxglove-clients)",
                    who,
                    self._max,
                )

    def _stop(self) -> None:
        proc = self._proc
        try:
            if proc.stdin is not None:
                proc.stdin.close()  # the door's signal to end
            proc.wait(5.0)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()

    def close(self) -> None:
        """End the door (its connections with it). Idempotent."""
        if self._proc.returncode is None:
            self._stop()
        if self._proc.stdout is not None:
            self._proc.stdout.close()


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
        max_clients: clients served at once, 1..:data:`MAX_CLIENTS_LIMIT`; more are
            refused (HTTP 503).
        parameters: serve the run's live tuning as Foxglove parameters
            (:mod:`hil.runlog.live_params`; the run attaches its tuner, :meth:`attach_tuner`).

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
        held_topics: frozenset[str] = HELD_TOPICS,
        topics: Iterable[str] = tuple(TOPICS),
        max_clients: int = DEFAULT_MAX_CLIENTS,
        parameters: bool = False,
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
        self._held_topics = held_topics
        self._held: list[tuple[Callable[[bytes, int], None], bytes, int]] = []
        self._failed = False
        self._closed = False
        self._senders: dict[str, Callable[[bytes, int], None]] = {}
        for topic in topics:  # before the server: see "Channels" in the module docstring
            self._senders[topic] = self._open_channel(topic, spec_for(topic))
        self._state = RunState()
        self._latched: tuple[bytes, int] | None = None
        self._send_state = self._open_channel(STATE_TOPIC, STATE_SPEC)
        state_channel = self._channels[-1]
        self._state_raw = state_channel.base.log
        self._subscriptions.on_subscribed[state_channel.id()] = self._resend_state
        inner_host = "::1" if ":" in host else "127.0.0.1"
        listener: Any = self._subscriptions
        self._parameters: Any = None
        if parameters:
            from hil.runlog.live_params import TuningParameters

            listener = self._parameters = TuningParameters(self._subscriptions, foxglove)
        try:
            self._server = foxglove.start_server(
                name=name,
                host=inner_host,
                port=0,
                capabilities=[foxglove.Capability.Parameters] if parameters else None,
                context=self._context,
                server_listener=cast(Any, listener),  # the callbacks it needs
                message_backlog_size=backlog,
            )
        except Exception as err:  # foxglove.FoxgloveError: the port is taken, no such address
            raise BackendUnavailable(f"cannot serve the live view on {host}:{port}: {err}") from err
        try:
            self._door = _Door(host, port, (inner_host, int(self._server.port)), max_clients)
        except OSError as err:
            self._server.stop()
            raise BackendUnavailable(
                f"cannot serve the live view on {host}:{port}: {err.strerror or err}"
            ) from err
        if self._parameters is not None:
            self._parameters.server = self._server
        self._host = host
        self._port = self._door.port
        self.max_clients = max_clients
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

    def attach_tuner(self, tuner: Any) -> None:
        """The run's :class:`hil.control.tuning.Tuner` (None: the run is over), served as
        parameters if the view was opened with ``parameters=True``."""
        if self._parameters is not None:
            self._parameters.attach(tuner)

    def channel(self, topic: str, spec: TopicSpec) -> Callable[[bytes, int], None]:
        """The non-blocking send function of ``topic`` (MessageSink); advertises it now if
        it was not among the topics announced up front."""
        send = self._senders.get(topic)
        if send is None:
            send = self._senders[topic] = self._open_channel(topic, spec)
        return send

    def _open_channel(self, topic: str, spec: TopicSpec) -> Callable[[bytes, int], None]:
        fox = self._foxglove
        schema = typed_schema(topic)  # the 3D scene: foxglove-sdk's protobuf schema
        ch = fox.Channel(
            topic,
            schema=schema
            or fox.Schema(name=spec.schema_name, encoding="jsonschema", data=spec.schema_bytes()),
            message_encoding="json" if schema is None else "protobuf",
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

        if topic in EVENT_TOPICS:

            def send_event(data: bytes, log_time_ns: int) -> None:
                send_now(data, log_time_ns)
                if self._state.fold(topic, data):
                    self._publish_state(log_time_ns)

            return send_event
        return send_now

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record of the log (the recorder hands each one over): the run's
        ``"run"`` record describes the run on ``/run/state``. Never raises."""
        if name != "run":
            return
        try:
            self._state.describe(data)
        except ValueError as err:
            log.debug("live view: run metadata not understood: %s", err)
            return
        self._publish_state(0)

    def _publish_state(self, log_time_ns: int) -> None:
        """The new snapshot of ``/run/state`` to its subscribers, kept for newcomers."""
        self._latched = (self._state.encode(), log_time_ns)
        self._send_state(*self._latched)

    def _resend_state(self) -> None:
        """A client subscribed to ``/run/state`` (on the SDK's thread): the snapshot again,
        from a thread of its own, so that the SDK has the subscription when it comes."""
        threading.Thread(target=self._send_latched, name="hil-live-state", daemon=True).start()

    def _send_latched(self) -> None:
        # No lock (the loop never waits for this thread): a snapshot that changed while
        # this one went out is sent again, so the last one a newcomer gets is the latest.
        sent = None
        while self._latched is not None and self._latched is not sent and not self._failed:
            sent = self._latched
            try:
                self._state_raw(*sent)
            except Exception as err:
                log.debug("live view: /run/state not sent: %s", err)
                return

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

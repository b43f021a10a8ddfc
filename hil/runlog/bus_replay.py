"""``hil replay --to``: the logged host-to-card frames re-sent on a CAN bus.

:func:`replay_to_bus` re-sends the logged ``/can/tx`` frames
(:func:`hil.runlog.contents.logged_frames`) on a python-can bus (:func:`parse_target`)
with their original relative timing (:func:`send_frames`), and always ends with the
drives stopped (:func:`stop_drives`).

Why the end is needed: the replayed frames enable the drive and command it; ``/can/tx``
ends with the last cycle's Command, so without an end the card keeps that acceleration
until its command watchdog trips (``safety.watchdog_ms``, up to 60 s) or a limit switch
does. The end is the host's own (PROTOCOL.md §6.3, §6.4): ``AxisEnable(0xF, enable=0)``
to every card the frames address, repeated while its Ack does not come within one
control period, and an ``EStop`` if it never does or is refused. The replay listens on
the bus it sends on, so it sees the Acks of a card on it; on a bus with no card (a bus
monitor) nothing answers, and the end is the three disables and three EStops, which do
no harm there. An EStop leaves ESTOP latched; the next ``hil run`` clears it
(ClearFault) before it enables the drive, so escalating costs nothing but is visible.

Nothing here prints; :mod:`hil.cli.logs` does.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import can

from firmware_protocol import ProtocolError, decode, encode
from firmware_protocol.messages import (
    AXIS_MASK_ALL,
    Ack,
    AckResult,
    AxisEnable,
    EStop,
    MessageId,
    SetWatchdog,
)
from hil.control.loop import DISABLE_ATTEMPTS
from hil.errors import BackendUnavailable, ConfigError, HilError
from hil.runlog.contents import logged_frames, require_host_log, run_metadata
from hil.runlog.mcap_read import RunLog, RunLogError

__all__ = [
    "DEFAULT_PERIOD_S",
    "DEFAULT_REPLAY_CHANNEL",
    "BusReplayResult",
    "BusTarget",
    "NodeShutdown",
    "ShutdownStep",
    "parse_target",
    "replay_to_bus",
    "send_frames",
    "stop_drives",
]

log = logging.getLogger(__name__)

DEFAULT_REPLAY_CHANNEL: Final = "hil-replay"
"""python-can virtual channel used by ``--to vcan``."""

DEFAULT_PERIOD_S: Final = 0.005
"""The Ack wait at the end of a replay when the log gives no control period, s."""

_DRAIN_MAX: Final = 1_000_000  # frames read at most before the end's first request


@dataclass(frozen=True)
class BusTarget:
    """Where :func:`replay_to_bus` sends.

    Attributes:
        uri: as given.
        interface: python-can interface name.
        channel: python-can channel.
        bitrate: bit/s for interfaces that take one (None: virtual/SocketCAN).
        hardware: True for a real bus (refused without ``force``).
    """

    uri: str
    interface: str
    channel: str
    bitrate: int | None
    hardware: bool


def parse_target(
    uri: str, *, channel: str = DEFAULT_REPLAY_CHANNEL, bitrate: int = 1_000_000
) -> BusTarget:
    """Parse ``--to``: ``vcan`` (python-can virtual bus ``channel``), ``virtual:NAME``,
    SocketCAN ``vcanN`` (kernel virtual, allowed) or a hardware URI of
    :func:`drivers.registry.parse_uri` (``canN``, ``slcan:...``, ``pcan:...``,
    ``can:IF:CH``), marked ``hardware``.

    Raises:
        BackendUnavailable: an unknown or malformed URI.
    """
    from drivers.registry import parse_uri

    uri = uri.strip()
    if uri == "vcan":
        return BusTarget(uri, "virtual", channel, None, hardware=False)
    parsed = parse_uri(uri)
    if parsed.scheme == "virtual" or (parsed.scheme == "can" and parsed.interface == "virtual"):
        return BusTarget(uri, "virtual", parsed.channel, None, hardware=False)
    if parsed.scheme == "socketcan":
        is_virtual = parsed.channel.startswith("vcan")
        return BusTarget(uri, "socketcan", parsed.channel, None, hardware=not is_virtual)
    rate = parsed.bitrate if parsed.bitrate is not None else bitrate
    return BusTarget(uri, parsed.interface, parsed.channel, rate, hardware=True)


def send_frames(
    bus: can.BusABC,
    frames: Sequence[can.Message],
    *,
    speed: float = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    on_sent: Callable[[int], None] | None = None,
) -> int:
    """Send ``frames`` in order, keeping their relative timestamps.

    Args:
        bus: an open bus.
        frames: messages with timestamps in seconds.
        speed: time scale; 2.0 replays twice as fast; 0 sends without waiting.
        clock: monotonic clock, s (injectable for tests).
        sleep: sleep function, s (injectable for tests).
        on_sent: called with the number of frames sent so far after each frame (so the
            caller knows it when a later send or sleep raises).

    Returns:
        The number of frames sent.

    Raises:
        ConfigError: a negative or non-finite speed.
        HilError: the bus refused a frame.
    """
    _check_speed(speed)
    if not frames:
        return 0
    t_first = frames[0].timestamp
    start = clock()
    for i, msg in enumerate(frames):
        if speed > 0.0:
            delay = start + (msg.timestamp - t_first) / speed - clock()
            if delay > 0.0:
                sleep(delay)
        try:
            bus.send(msg)
        except can.CanError as err:
            raise HilError(
                f"sending frame {i} (id 0x{msg.arbitration_id:x}) failed: {err}"
            ) from err
        if on_sent is not None:
            on_sent(i + 1)
    return len(frames)


def _check_speed(speed: float) -> None:
    if not (math.isfinite(speed) and speed >= 0.0):
        raise ConfigError(f"--speed must be >= 0, got {speed}")


# -- the end of every bus replay: drives disabled ------------------------------------------


@dataclass(frozen=True)
class ShutdownStep:
    """One frame sent to stop a drive, and what came back.

    Attributes:
        request: the frame, e.g. ``AxisEnable(axis_mask=0xF, enable=0)``.
        outcome: ``Ack OK (axes 0xF)``, ``no Ack within 5 ms``, ``Ack REJECTED (axes
            0x0)`` or ``send failed: ...``.
        acknowledged: the card answered OK: the step did what it asks.
        answered: the card answered (OK or a refusal).
    """

    request: str
    outcome: str
    acknowledged: bool
    answered: bool = False


@dataclass(frozen=True)
class NodeShutdown:
    """How the drives of one card were stopped at the end of a replay.

    Attributes:
        node_id: the card (the node id of the replayed frames).
        steps: the frames sent, in order.
        watchdog_ms: the card's watchdog timeout set by the replayed frames (the last
            SetWatchdog), ms; None if they set none.
    """

    node_id: int
    steps: tuple[ShutdownStep, ...]
    watchdog_ms: int | None = None

    @property
    def disabled(self) -> bool:
        """An AxisEnable(enable=0) or an EStop was acknowledged: the drives are off."""
        return any(s.acknowledged for s in self.steps)

    @property
    def estop_sent(self) -> bool:
        """The disable was not acknowledged, so an EStop was sent."""
        return any(s.request.startswith("EStop") for s in self.steps)

    def state(self) -> str:
        """The drives' state in words."""
        if self.disabled and not self.estop_sent:
            return "drive disabled"
        if self.disabled:
            return "drive stopped by EStop (ESTOP latched; hil run clears it)"
        wd = f"{self.watchdog_ms} ms" if self.watchdog_ms is not None else "its timeout"
        return (
            "NOT CONFIRMED: no card acknowledged (is one on the bus?); if one is there, "
            f"its command watchdog stops the drive after {wd}"
        )

    def sent(self) -> list[str]:
        """The frames sent and what came back, repeats counted (``... x3: ...``)."""
        out: list[str] = []
        groups: list[tuple[ShutdownStep, int]] = []
        for step in self.steps:
            if groups and (groups[-1][0].request, groups[-1][0].outcome) == (
                step.request,
                step.outcome,
            ):
                groups[-1] = (groups[-1][0], groups[-1][1] + 1)
            else:
                groups.append((step, 1))
        for step, n in groups:
            times = f" x{n}" if n > 1 else ""
            out.append(f"{step.request}{times}: {step.outcome}")
        return out

    def describe(self) -> str:
        """One line: the frames sent and the drives' state."""
        return f"node {self.node_id}: {'; '.join(self.sent())} -> {self.state()}"


@dataclass(frozen=True)
class BusReplayResult:
    """Outcome of :func:`replay_to_bus`.

    Attributes:
        frames_sent: logged frames re-sent.
        shutdown: how each card addressed by them was stopped afterwards.
    """

    frames_sent: int
    shutdown: tuple[NodeShutdown, ...]


class _Acks:
    """Tells the Acks of the end's requests from those of the replayed ones.

    A card answers its requests in order, so the Acks of one (node, function) arrive in
    the order of the requests: the first ``earlier[(node, function)]`` of them answer
    requests sent before the end (the replayed frames; a card still working through a
    backlog sends them late), any later one answers a request of the end. A lost Ack
    only shifts the count towards safety: the end asks again, then escalates.
    """

    def __init__(
        self, bus: can.BusABC, earlier: Mapping[tuple[int, int], int], clock: Callable[[], float]
    ) -> None:
        self._bus = bus
        self._earlier = dict(earlier)
        self._seen: dict[tuple[int, int], int] = {}
        self._clock = clock

    def _take(self, msg: can.Message) -> tuple[int, Ack] | None:
        """Count ``msg`` if it is an Ack; return it with its node if it answers the end."""
        if msg.is_extended_id or msg.is_error_frame or msg.arbitration_id >> 4 != MessageId.ACK:
            return None
        try:
            node_id, ack = decode(msg.arbitration_id, bytes(msg.data))
        except ProtocolError:
            return None
        if not isinstance(ack, Ack):
            return None
        key = (node_id, int(ack.function))
        self._seen[key] = self._seen.get(key, 0) + 1
        if self._seen[key] <= self._earlier.get(key, 0):
            return None
        return node_id, ack

    def drain(self) -> None:
        """Count what the bus has received so far (at most :data:`_DRAIN_MAX` frames)."""
        for _ in range(_DRAIN_MAX):
            msg = self._bus.recv(0.0)
            if msg is None:
                return
            self._take(msg)

    def wait(self, node_id: int, function: MessageId, timeout_s: float) -> Ack | None:
        """The next Ack of ``node_id`` to a ``function`` request of the end, or None."""
        deadline = self._clock() + timeout_s
        while True:
            remaining = deadline - self._clock()
            if remaining <= 0.0:
                return None
            msg = self._bus.recv(remaining)
            if msg is None:
                return None
            got = self._take(msg)
            if got is not None and got[0] == node_id and got[1].function == function:
                return got[1]


def _request(
    acks: _Acks,
    bus: can.BusABC,
    node_id: int,
    msg: AxisEnable | EStop,
    what: str,
    timeout_s: float | None,
) -> ShutdownStep:
    """Send ``msg`` to ``node_id`` and wait ``timeout_s`` for its Ack (None: no wait)."""
    arb_id, data = encode(msg, node_id)
    try:
        bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
    except (can.CanError, OSError) as err:
        step = ShutdownStep(what, f"send failed: {err}", acknowledged=False)
    else:
        if timeout_s is None:
            step = ShutdownStep(what, "sent, Ack not awaited (interrupted)", acknowledged=False)
        else:
            ack = acks.wait(node_id, msg.MESSAGE_ID, timeout_s)
            if ack is None:
                step = ShutdownStep(
                    what, f"no Ack within {timeout_s * 1e3:g} ms", acknowledged=False
                )
            else:
                ok = ack.result is AckResult.OK
                outcome = f"Ack {ack.result.name} (axes 0x{ack.detail:X})"
                step = ShutdownStep(what, outcome, acknowledged=ok, answered=True)
    log.info("end of replay, node %d: sent %s: %s", node_id, what, step.outcome)
    return step


_DISABLE_ALL: Final = AxisEnable(axis_mask=AXIS_MASK_ALL, enable=0)
_DISABLE_TEXT: Final = f"AxisEnable(axis_mask=0x{AXIS_MASK_ALL:X}, enable=0)"
_ESTOP: Final = EStop(reason=0)
_ESTOP_TEXT: Final = "EStop(reason=0)"


def _stop_node(
    acks: _Acks,
    bus: can.BusABC,
    node_id: int,
    ack_timeout_s: float,
    attempts: int,
    steps: list[ShutdownStep],
) -> None:
    """Append to ``steps`` as it goes (they survive a KeyboardInterrupt)."""
    for _ in range(attempts):
        step = _request(acks, bus, node_id, _DISABLE_ALL, _DISABLE_TEXT, ack_timeout_s)
        steps.append(step)
        if step.acknowledged:
            return
        if step.answered:
            break  # refused (PROTOCOL.md §6.3: only a card in BOOT): no use asking again
    # Disable unconfirmed or refused: the EStop disables every axis whatever the state.
    for _ in range(attempts):
        step = _request(acks, bus, node_id, _ESTOP, _ESTOP_TEXT, ack_timeout_s)
        steps.append(step)
        if step.acknowledged:
            return


def stop_drives(
    bus: can.BusABC,
    node_ids: Sequence[int],
    *,
    ack_timeout_s: float,
    attempts: int = DISABLE_ATTEMPTS,
    earlier_requests: Mapping[tuple[int, int], int] | None = None,
    watchdog_ms: Mapping[int, int] | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> tuple[NodeShutdown, ...]:
    """Disable every axis of each card in ``node_ids`` on ``bus``, confirmed by its Ack.

    Per card: ``AxisEnable(axis_mask=0xF, enable=0)``, repeated while no Ack comes within
    ``ack_timeout_s`` (``attempts`` times in all); if it stays unanswered or is refused,
    ``EStop(reason=0)`` (up to ``attempts`` times, until acknowledged). Acks are matched
    to requests by their order (``earlier_requests``), so that the late Ack of a
    replayed enable is not taken for the disable's. Every frame sent is logged. A second
    Ctrl-C while this runs skips the waiting, not the EStop.

    Args:
        bus: an open bus that receives the cards' frames.
        node_ids: the cards.
        ack_timeout_s: how long each request waits for its Ack, s.
        attempts: requests of each kind per card.
        earlier_requests: requests already sent on ``bus`` whose Acks may still come,
            by (node id, function code): the replayed AxisEnable and EStop frames.
        watchdog_ms: the cards' watchdog timeouts, ms, by node id (for the report).
        clock: monotonic clock, s.

    Returns:
        What was sent to each card, in the order of ``node_ids``.

    Raises:
        KeyboardInterrupt: after every card got at least its EStop.
    """
    acks = _Acks(bus, earlier_requests or {}, clock)
    acks.drain()
    out: list[NodeShutdown] = []
    interrupted: KeyboardInterrupt | None = None
    for node_id in node_ids:
        wd = (watchdog_ms or {}).get(node_id)
        steps: list[ShutdownStep] = []
        if interrupted is None:
            try:
                _stop_node(acks, bus, node_id, ack_timeout_s, attempts, steps)
            except KeyboardInterrupt as err:
                interrupted = err
            else:
                out.append(NodeShutdown(node_id, tuple(steps), wd))
                continue
        # Interrupted again: no more waiting for Acks, the EStop goes out at once.
        steps.append(_request(acks, bus, node_id, _ESTOP, _ESTOP_TEXT, None))
        out.append(NodeShutdown(node_id, tuple(steps), wd))
    if interrupted is not None:
        raise interrupted
    return tuple(out)


def _requests(frames: Sequence[can.Message]) -> dict[tuple[int, int], int]:
    """AxisEnable and EStop frames in ``frames`` (requests the end also sends), by
    (node id, function code)."""
    out: dict[tuple[int, int], int] = {}
    for m in frames:
        fn = m.arbitration_id >> 4
        if m.is_extended_id or fn not in (MessageId.AXIS_ENABLE, MessageId.ESTOP):
            continue
        key = (m.arbitration_id & 0xF, fn)
        out[key] = out.get(key, 0) + 1
    return out


def _node_ids(frames: Sequence[can.Message]) -> list[int]:
    return sorted(
        {
            m.arbitration_id & 0xF
            for m in frames
            if not m.is_extended_id and m.arbitration_id <= 0x7FF and (m.arbitration_id & 0xF) != 0
        }
    )


def _watchdogs(frames: Sequence[can.Message]) -> dict[int, int]:
    """The last SetWatchdog timeout of each node in ``frames``, ms."""
    out: dict[int, int] = {}
    for m in frames:
        if m.is_extended_id or m.arbitration_id >> 4 != MessageId.SET_WATCHDOG:
            continue
        try:
            node_id, msg = decode(m.arbitration_id, bytes(m.data))
        except ProtocolError:
            continue
        if isinstance(msg, SetWatchdog):
            out[node_id] = msg.timeout_ms
    return out


def _period_s(runlog: RunLog) -> float:
    meta = run_metadata(runlog)
    period = meta.get("period_s")
    rig = meta.get("rig")
    if not isinstance(period, int | float) and isinstance(rig, Mapping):
        period = rig.get("period_s")
    if isinstance(period, int | float) and not isinstance(period, bool) and 0.0 < period < 1.0:
        return float(period)
    return DEFAULT_PERIOD_S


def replay_to_bus(
    runlog: RunLog,
    target: BusTarget,
    *,
    force: bool = False,
    speed: float = 1.0,
    cycle_timing: bool = False,
    ack_timeout_s: float | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> BusReplayResult:
    """Re-send the run's ``/can/tx`` frames on ``target`` with their original timing
    (or the cycle grid's, see :func:`logged_frames`), then stop the drives.

    The end is :func:`stop_drives` for every node the frames address, whether the
    replay ran to the end, failed or was interrupted (Ctrl-C): a replayed run leaves a
    drive enabled and holding its last command otherwise, because the run's own
    disable at its end is not in ``/can/tx``.

    Args:
        runlog: the run.
        target: where to send.
        force: allow real hardware.
        speed: time scale (see :func:`send_frames`).
        cycle_timing: time the frames on the cycle grid.
        ack_timeout_s: the end's wait for each Ack, s; default one control period of
            the run (metadata ``period_s``; 5 ms if absent).
        clock: monotonic clock, s (injectable for tests).
        sleep: sleep function, s (injectable for tests).

    Returns:
        The frames sent and how the drives were stopped.

    Raises:
        ConfigError: ``target`` is real hardware and ``force`` is False; a bad speed.
        BackendUnavailable: the bus cannot be opened.
        HilError: a send failed (after the drives were stopped).
        RunLogError: a ``hil sim`` log, no ``/can/tx`` frames, or malformed ones.
        KeyboardInterrupt: interrupted (after the drives were stopped).
    """
    require_host_log(runlog, "hil replay --to")
    if target.hardware and not force:
        raise ConfigError(
            f"refusing to send logged frames to real hardware '{target.uri}' "
            "(they command a drive); pass --force if that is really wanted"
        )
    _check_speed(speed)
    frames = logged_frames(runlog, "/can/tx", cycle_timing=cycle_timing)
    if not frames:
        raise RunLogError(f"{runlog.path}: no host-to-card frames (/can/tx) to replay")
    nodes = _node_ids(frames)
    watchdogs = _watchdogs(frames)
    timeout_s = _period_s(runlog) if ack_timeout_s is None else ack_timeout_s
    kwargs: dict[str, Any] = {}
    if target.bitrate is not None:
        kwargs["bitrate"] = target.bitrate
    try:
        bus = can.Bus(interface=target.interface, channel=target.channel, **kwargs)
    except (ImportError, can.CanError, OSError, ValueError) as err:
        raise BackendUnavailable(
            f"cannot open {target.interface} channel '{target.channel}': {err}"
        ) from err
    sent = [0]

    def on_sent(n: int) -> None:
        sent[0] = n

    try:
        try:
            send_frames(bus, frames, speed=speed, clock=clock, sleep=sleep, on_sent=on_sent)
        except BaseException as err:
            shutdown = stop_drives(
                bus,
                nodes,
                ack_timeout_s=timeout_s,
                earlier_requests=_requests(frames[: sent[0]]),
                watchdog_ms=watchdogs,
                clock=clock,
            )
            why = "interrupted" if isinstance(err, KeyboardInterrupt) else f"{err}"
            log.warning(
                "replay stopped after %d of %d frames (%s); %s",
                sent[0],
                len(frames),
                why,
                "; ".join(s.describe() for s in shutdown) or "no card addressed",
            )
            raise
        shutdown = stop_drives(
            bus,
            nodes,
            ack_timeout_s=timeout_s,
            earlier_requests=_requests(frames[: sent[0]]),
            watchdog_ms=watchdogs,
            clock=clock,
        )
        for s in shutdown:
            log.info("end of replay: %s", s.describe())
        return BusReplayResult(frames_sent=sent[0], shutdown=shutdown)
    finally:
        bus.shutdown()

"""``hil replay --to``: the logged host-to-card frames re-sent on a CAN bus.

:func:`replay_to_bus` re-sends the logged ``/can/tx`` frames
(:func:`hil.runlog.contents.logged_frames`) on a python-can bus (:func:`parse_target`)
with their original relative timing (:func:`send_frames`), and always ends with the
drives stopped (:func:`hil.runlog.drive_stop.stop_drives`).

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

from hil.errors import BackendUnavailable, ConfigError, HilError
from hil.runlog.contents import logged_frames, require_host_log, run_metadata
from hil.runlog.drive_stop import NodeShutdown, node_ids, requests_in, stop_drives, watchdogs_in
from hil.runlog.mcap_read import RunLog, RunLogError

__all__ = [
    "DEFAULT_PERIOD_S",
    "DEFAULT_REPLAY_CHANNEL",
    "BusReplayResult",
    "BusTarget",
    "parse_target",
    "replay_to_bus",
    "send_frames",
]

log = logging.getLogger(__name__)

DEFAULT_REPLAY_CHANNEL: Final = "hil-replay"
"""python-can virtual channel used by ``--to vcan``."""

DEFAULT_PERIOD_S: Final = 0.005
"""The Ack wait at the end of a replay when the log gives no control period, s."""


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


@dataclass(frozen=True)
class BusReplayResult:
    """Outcome of :func:`replay_to_bus`.

    Attributes:
        frames_sent: logged frames re-sent.
        shutdown: how each card addressed by them was stopped afterwards.
    """

    frames_sent: int
    shutdown: tuple[NodeShutdown, ...]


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
    nodes = node_ids(frames)
    watchdogs = watchdogs_in(frames)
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
                earlier_requests=requests_in(frames[: sent[0]]),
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
            earlier_requests=requests_in(frames[: sent[0]]),
            watchdog_ms=watchdogs,
            clock=clock,
        )
        for s in shutdown:
            log.info("end of replay: %s", s.describe())
        return BusReplayResult(frames_sent=sent[0], shutdown=shutdown)
    finally:
        bus.shutdown()

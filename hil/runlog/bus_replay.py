"""``hil replay --to``: the logged host-to-card frames re-sent on a CAN bus.

:func:`replay_to_bus` re-sends the logged ``/can/tx`` frames
(:func:`hil.runlog.contents.logged_frames`) on a python-can bus (:func:`parse_target`)
with their original relative timing (:func:`send_frames`).

Nothing here prints; :mod:`hil.cli.logs` does.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final

import can

from hil.errors import BackendUnavailable, ConfigError, HilError
from hil.runlog.contents import logged_frames
from hil.runlog.mcap_read import RunLog

__all__ = [
    "DEFAULT_REPLAY_CHANNEL",
    "BusTarget",
    "parse_target",
    "replay_to_bus",
    "send_frames",
]

DEFAULT_REPLAY_CHANNEL: Final = "hil-replay"
"""python-can virtual channel used by ``--to vcan``."""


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
) -> int:
    """Send ``frames`` in order, keeping their relative timestamps.

    Args:
        bus: an open bus.
        frames: messages with timestamps in seconds.
        speed: time scale; 2.0 replays twice as fast; 0 sends without waiting.
        clock: monotonic clock, s (injectable for tests).
        sleep: sleep function, s (injectable for tests).

    Returns:
        The number of frames sent.

    Raises:
        ConfigError: a negative or non-finite speed.
        HilError: the bus refused a frame.
    """
    if not (math.isfinite(speed) and speed >= 0.0):
        raise ConfigError(f"--speed must be >= 0, got {speed}")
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
    return len(frames)


def replay_to_bus(
    runlog: RunLog,
    target: BusTarget,
    *,
    force: bool = False,
    speed: float = 1.0,
    cycle_timing: bool = False,
) -> int:
    """Re-send the run's ``/can/tx`` frames on ``target`` with their original timing
    (or the cycle grid's, see :func:`logged_frames`).

    Returns:
        The number of frames sent.

    Raises:
        ConfigError: ``target`` is real hardware and ``force`` is False.
        BackendUnavailable: the bus cannot be opened.
        HilError: a send failed.
        RunLogError: malformed frames in the log.
    """
    if target.hardware and not force:
        raise ConfigError(
            f"refusing to send logged frames to real hardware '{target.uri}' "
            "(they command a drive); pass --force if that is really wanted"
        )
    frames = logged_frames(runlog, "/can/tx", cycle_timing=cycle_timing)
    kwargs: dict[str, Any] = {}
    if target.bitrate is not None:
        kwargs["bitrate"] = target.bitrate
    try:
        bus = can.Bus(interface=target.interface, channel=target.channel, **kwargs)
    except (ImportError, can.CanError, OSError, ValueError) as err:
        raise BackendUnavailable(
            f"cannot open {target.interface} channel '{target.channel}': {err}"
        ) from err
    try:
        return send_frames(bus, frames, speed=speed)
    finally:
        bus.shutdown()

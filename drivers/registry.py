"""Open a card from a backend URI.

Known URIs (see :data:`KNOWN_URIS`):

* ``canN`` / ``vcanN`` / ``socketcan:NAME``: Linux SocketCAN interface NAME
  (the bit rate is set with ``ip link``, not here).
* ``virtual:CHANNEL``: python-can's in-process virtual bus.
* ``slcan:PATH[@BITRATE]``: a serial-line CAN adapter (e.g. ``slcan:/dev/ttyACM0@500000``).
* ``pcan:CHANNEL``: PEAK PCAN (e.g. ``pcan:PCAN_USBBUS1``).
* ``can:INTERFACE:CHANNEL``: any python-can interface by name.

The bare ``vcan`` URI (a simulated card) is resolved by :mod:`hil.rig.backends`,
which must start the simulator first. ``serial:PATH[@BAUD]`` is the card's own
serial transport (PROTOCOL.md §9), through :mod:`drivers.serial_card`.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Final

from drivers.base import Card
from drivers.errors import BackendUnavailable
from drivers.types import AxisConfig, FrameTap, Pollable
from firmware_protocol.messages import BITRATE

if TYPE_CHECKING:
    import can

__all__ = ["KNOWN_URIS", "BackendUri", "open_card", "parse_uri", "socketcan_up"]

log = logging.getLogger(__name__)

KNOWN_URIS: Final = (
    "canN",
    "vcanN",
    "socketcan:NAME",
    "virtual:CHANNEL",
    "slcan:PATH[@BITRATE]",
    "serial:PATH[@BAUD]",
    "pcan:CHANNEL",
    "can:INTERFACE:CHANNEL",
    "vcan (simulated card, via hil)",
)
"""Human-readable forms of the URIs understood (for error messages and --help)."""

SYS_CLASS_NET: Final = Path("/sys/class/net")
_IFF_UP: Final = 0x1
_IFNAME_RE: Final = re.compile(r"[A-Za-z0-9_.:-]{1,15}")  # Linux IFNAMSIZ - 1
_BARE_SOCKETCAN_RE: Final = re.compile(r"v?can\d+")


@dataclass(frozen=True, slots=True)
class BackendUri:
    """A parsed backend URI.

    Attributes:
        scheme: registry key (``socketcan``, ``virtual``, ``slcan``, ``pcan``, ``can``).
        interface: python-can interface name.
        channel: python-can channel (interface name, path, ...).
        bitrate: bit/s given in the URI, None if absent (open_card's default applies).
    """

    scheme: str
    interface: str
    channel: str
    bitrate: int | None = None


def _known() -> str:
    return ", ".join(KNOWN_URIS)


def _parse_socketcan(rest: str) -> BackendUri:
    if not _IFNAME_RE.fullmatch(rest):
        raise BackendUnavailable(f"invalid SocketCAN interface name {rest!r}")
    return BackendUri("socketcan", "socketcan", rest)


def _parse_virtual(rest: str) -> BackendUri:
    if not rest:
        raise BackendUnavailable("virtual: needs a channel name, e.g. virtual:rig1")
    return BackendUri("virtual", "virtual", rest)


def _parse_slcan(rest: str) -> BackendUri:
    path, at, rate = rest.rpartition("@")
    if not at:
        path, rate = rest, ""
    if not path:
        raise BackendUnavailable("slcan: needs a serial port, e.g. slcan:/dev/ttyACM0@1000000")
    bitrate: int | None = None
    if at:
        if not (rate.isascii() and rate.isdigit()) or int(rate) <= 0:
            raise BackendUnavailable(f"slcan: bit rate {rate!r} is not a positive integer")
        bitrate = int(rate)
    return BackendUri("slcan", "slcan", path, bitrate)


def _parse_pcan(rest: str) -> BackendUri:
    if not rest:
        raise BackendUnavailable("pcan: needs a channel, e.g. pcan:PCAN_USBBUS1")
    return BackendUri("pcan", "pcan", rest)


def _parse_generic(rest: str) -> BackendUri:
    interface, sep, channel = rest.partition(":")
    if not interface or not sep or not channel:
        raise BackendUnavailable(
            f"can: expects can:INTERFACE:CHANNEL (e.g. can:kvaser:0), got 'can:{rest}'"
        )
    return BackendUri("can", interface, channel)


def _parse_serial(rest: str) -> BackendUri:
    from drivers.serial_card import parse_serial_uri

    path, baud = parse_serial_uri(f"serial:{rest}")
    return BackendUri("serial", "serial", path, baud)


_PARSERS: Final[MappingProxyType[str, Callable[[str], BackendUri]]] = MappingProxyType(
    {
        "socketcan": _parse_socketcan,
        "virtual": _parse_virtual,
        "slcan": _parse_slcan,
        "pcan": _parse_pcan,
        "can": _parse_generic,
        "serial": _parse_serial,
    }
)


def parse_uri(uri: str) -> BackendUri:
    """Parse a backend URI that :func:`open_card` can open.

    Raises:
        BackendUnavailable: ``vcan`` (handled by hil.rig.backends), ``serial:``
            (issue #4), an unknown scheme (the message lists the known ones),
            or a malformed URI.
    """
    uri = uri.strip()
    if uri == "vcan":
        raise BackendUnavailable(
            "'vcan' is the simulated card: open it with hil.rig.backends.open_backend "
            "(hil run --backend vcan), not drivers.registry.open_card"
        )
    if _BARE_SOCKETCAN_RE.fullmatch(uri):
        return BackendUri("socketcan", "socketcan", uri)
    scheme, sep, rest = uri.partition(":")
    parser = _PARSERS.get(scheme) if sep else None
    if parser is None:
        raise BackendUnavailable(f"unknown backend URI {uri!r}; known: {_known()}")
    return parser(rest)


def socketcan_up(name: str, *, sys_class_net: Path = SYS_CLASS_NET) -> bool:
    """True if the network interface ``name`` exists and is administratively up
    (IFF_UP in ``/sys/class/net/NAME/flags``); False if missing or unreadable."""
    if not _IFNAME_RE.fullmatch(name):
        return False
    try:
        flags = int((sys_class_net / name / "flags").read_text().strip(), 0)
    except (OSError, ValueError):
        return False
    return bool(flags & _IFF_UP)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _open_bus(uri: BackendUri, bitrate: int, sys_class_net: Path) -> can.BusABC:
    """Open the python-can bus of ``uri``.

    Raises:
        BackendUnavailable: the interface is missing or python-can cannot open it.
    """
    # python-can (~0.1 s to import: its io loggers, asyncio) only where a bus is opened.
    try:
        import can
    except ImportError as err:
        raise BackendUnavailable(f"python-can cannot be imported: {_one_line(err)}") from err

    kwargs: dict[str, Any] = {}
    if uri.scheme == "socketcan":
        name = uri.channel
        if not (sys_class_net / name).exists():
            raise BackendUnavailable(
                f"SocketCAN interface '{name}' not found (no kernel CAN on this machine); "
                "use --backend vcan for the simulated rig"
            )
        if not socketcan_up(name, sys_class_net=sys_class_net):
            raise BackendUnavailable(
                f"SocketCAN interface '{name}' is down; bring it up with "
                f"'sudo ip link set {name} up type can bitrate {bitrate}'"
            )
    elif uri.scheme != "virtual":
        kwargs["bitrate"] = uri.bitrate if uri.bitrate is not None else bitrate
    try:
        return can.Bus(interface=uri.interface, channel=uri.channel, **kwargs)
    except (ImportError, can.CanError, OSError, ValueError) as err:
        raise BackendUnavailable(
            f"cannot open {uri.interface} channel '{uri.channel}': {_one_line(err)}"
        ) from err


def open_card(
    uri: str,
    axes: Sequence[AxisConfig],
    *,
    node_id: int = 1,
    tap: FrameTap | None = None,
    bitrate: int = BITRATE,
    peer: Pollable | None = None,
    sys_class_net: Path = SYS_CLASS_NET,
) -> Card:
    """Open the card behind ``uri`` (see the module docstring); the card owns
    the bus and shuts it down on close. No handshake is done here.

    Args:
        uri: backend URI, e.g. ``can0``, ``virtual:rig1``, ``slcan:/dev/ttyACM0@1000000``.
        axes: SI conversion of card axes 0, 1, ... in order.
        node_id: the card's node id, 1..15.
        tap: sees every frame sent and received.
        bitrate: bit/s for interfaces that set it (slcan, pcan, can:...), unless
            the URI gives one; SocketCAN's is set with ``ip link``.
        peer: a co-simulated card polled in this thread (lockstep).
        sys_class_net: where to look for SocketCAN interfaces (tests).

    Raises:
        BackendUnavailable: unknown or malformed URI, ``vcan``/``serial:``, a
            missing or down SocketCAN interface, or python-can failing to
            open the interface (missing driver library, device, ...).
        ValueError: bad ``axes`` or ``node_id``.
    """
    parsed = parse_uri(uri)
    if parsed.scheme == "serial":
        from drivers.serial_card import DEFAULT_BAUD, open_serial_card

        if peer is not None:
            raise BackendUnavailable("a co-simulated peer needs a CAN backend, not serial")
        return open_serial_card(
            parsed.channel, parsed.bitrate or DEFAULT_BAUD, axes, node_id=node_id, tap=tap
        )
    bus = _open_bus(parsed, bitrate, sys_class_net)
    from drivers.can_card import CanCard

    try:
        card = CanCard(bus, axes, node_id=node_id, peer=peer, tap=tap, owns_bus=True)
    except BaseException:
        bus.shutdown()
        raise
    log.info("opened card node %d on %s (%s)", node_id, uri, bus.channel_info)
    return card

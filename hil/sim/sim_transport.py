"""The transports of ``hil sim``: where the simulated card listens, and how to wait on it.

:func:`open_transport` puts a card's firmware (a :class:`sim_backend.firmware_api.Firmware`)
on one of :data:`TRANSPORTS`, with a frame tap (``tap(direction, t_s, arb_id, data)``, called in the
node's thread with the simulation time) for the sim's log:

* ``pty``: a pseudo-terminal speaking the card's serial framing (PROTOCOL.md §9,
  :class:`sim_backend.stream_node.StreamNode`); the host uses ``serial:PATH``.
* ``slcan-pty``: a pseudo-terminal with an emulated LAWICEL/slcan USB-CAN adapter in
  front of the card (:class:`sim_backend.slcan_node.SlcanNode`); the host uses
  ``slcan:PATH`` (python-can's own ``slcan`` interface).
* ``vcan0``: SocketCAN ``vcan0`` (:class:`sim_backend.can_node.SimCanNode`), if the
  kernel has it up; the host uses ``vcan0``. python-can buses have no tap of their own,
  so the bus is wrapped in one that reports every 11-bit data frame.

:func:`wait_for_frames` is the lockstep loop's wait for host traffic on a CAN node.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final, TypeAlias

import can

from drivers.registry import socketcan_up
from hil.errors import BackendUnavailable
from sim_backend.can_node import SimCanNode
from sim_backend.faults import Transport
from sim_backend.firmware_api import Firmware
from sim_backend.slcan_node import SlcanNode
from sim_backend.stream_node import StreamNode

__all__ = [
    "FAULT_TRANSPORTS",
    "TRANSPORTS",
    "OpenTransport",
    "SimNode",
    "node_fileno",
    "open_transport",
    "wait_for_frames",
]

TRANSPORTS: Final = ("pty", "slcan-pty", "vcan0")
"""The transports ``hil sim --transport`` accepts."""

FAULT_TRANSPORTS: Final[dict[str, Transport]] = {
    "pty": "serial",
    "slcan-pty": "slcan",
    "vcan0": "can",
}
"""The :mod:`sim_backend.faults` transport of each of :data:`TRANSPORTS` (which faults
it can carry)."""

_VCAN: Final = "vcan0"

SimNode: TypeAlias = StreamNode | SimCanNode
"""A simulated card on its transport."""

FrameTap: TypeAlias = Callable[[str, float, int, bytes], None]


@dataclass(frozen=True)
class OpenTransport:
    """A card on its transport.

    Attributes:
        node: the card's node (not started).
        endpoint: what the host opens (the pty's path, or ``vcan0``).
        backend_uri: the ``hil run --backend`` URI that reaches it.
        announcement: the line ``hil sim`` prints when it listens.
    """

    node: SimNode
    endpoint: str
    backend_uri: str
    announcement: str


class _TappedBus(can.BusABC):
    """A python-can bus that reports every 11-bit data frame to ``on_frame``."""

    def __init__(self, inner: can.BusABC, on_frame: Callable[[str, int, bytes], None]) -> None:
        self._inner = inner
        self._on_frame = on_frame
        super().__init__(channel=inner.channel_info)
        self.channel_info = inner.channel_info

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._inner.recv(timeout)
        if msg is not None and not (
            msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame
        ):
            self._on_frame("rx", msg.arbitration_id, bytes(msg.data))
        return msg, True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)
        self._on_frame("tx", msg.arbitration_id, bytes(msg.data))

    def fileno(self) -> int:
        return int(self._inner.fileno())

    def shutdown(self) -> None:
        try:
            self._inner.shutdown()
        finally:
            super().shutdown()


def open_transport(transport: str, firmware: Firmware, tap: FrameTap) -> OpenTransport:
    """Put ``firmware`` on ``transport`` (one of :data:`TRANSPORTS`), tapped by ``tap``.

    Raises:
        BackendUnavailable: no pseudo-terminal can be opened; vcan0 is missing, down or
            cannot be opened.
    """
    if transport == _VCAN:
        return _open_vcan(firmware, tap)
    cls = SlcanNode if transport == "slcan-pty" else StreamNode
    try:
        node = cls.open_pty(firmware, tap=tap)
    except OSError as err:
        raise BackendUnavailable(f"cannot open a pseudo-terminal: {err}") from err
    assert node.path is not None
    if transport == "slcan-pty":
        backend_uri = f"slcan:{node.path}"
        what = "slcan adapter"
    else:
        backend_uri = f"serial:{node.path}"
        what = "serial card"
    announcement = f"hil sim: {what} on {node.path} (use: hil run --backend {backend_uri})"
    return OpenTransport(node, node.path, backend_uri, announcement)


def _open_vcan(fw: Firmware, tap: FrameTap) -> OpenTransport:
    if not socketcan_up(_VCAN):
        raise BackendUnavailable(
            f"SocketCAN interface '{_VCAN}' is missing or down; create it with "
            f"'sudo ip link add dev {_VCAN} type vcan && sudo ip link set {_VCAN} up', "
            "or use --transport pty"
        )
    try:
        inner = can.Bus(interface="socketcan", channel=_VCAN)
    except (can.CanError, OSError, ImportError) as err:
        raise BackendUnavailable(f"cannot open SocketCAN {_VCAN}: {err}") from err

    def on_frame(direction: str, arb_id: int, data: bytes) -> None:
        # runs in the node's thread, the only one that advances the firmware
        tap(direction, fw.time_s, arb_id, data)

    announcement = f"hil sim: card on SocketCAN {_VCAN} (use: hil run --backend {_VCAN})"
    node = SimCanNode(_TappedBus(inner, on_frame), fw, owns_bus=True)
    return OpenTransport(node, _VCAN, _VCAN, announcement)


def node_fileno(node: SimNode) -> int | None:
    """The file descriptor a CAN node's frames arrive on, if its bus has one (else None)."""
    if not isinstance(node, SimCanNode):
        return None
    try:
        return int(node.bus.fileno())
    except (NotImplementedError, OSError, ValueError, can.CanError):
        return None


def wait_for_frames(fd: int | None, timeout_s: float) -> None:
    """Wait up to ``timeout_s`` (s) for ``fd`` to be readable; without one, sleep briefly
    (at most 1 ms, so that a lockstep card polled in a loop still answers promptly)."""
    if fd is None:
        time.sleep(min(timeout_s, 0.001))
        return
    select.select([fd], [], [], timeout_s)

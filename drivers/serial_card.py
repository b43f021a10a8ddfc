"""The card over a serial byte stream (USB CDC ACM, a UART adapter, any pyserial URL).

The protocol logic is :class:`drivers.framed.FramedCard`'s; this module only
moves frames, framed by :mod:`firmware_protocol.serial_framing`
(PROTOCOL.md §9). pyserial is imported only by :func:`open_serial_card`;
:class:`SerialCard` itself takes any object shaped like ``serial.SerialBase``
(:class:`SerialPort`).

URI form (for the registry): ``serial:PATH[@BAUD]``, e.g.
``serial:/dev/ttyUSB0@1000000``; ``PATH`` may also be a pyserial URL such as
``loop://`` or ``socket://host:port``. Default: 1 000 000 baud.
"""

from __future__ import annotations

import logging
import os
import select
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Final, Protocol

from drivers.errors import BackendUnavailable, CardError, CardTimeout
from drivers.framed import FramedCard
from drivers.types import AxisConfig, FrameTap
from firmware_protocol.serial_framing import DEFAULT_BAUD, Deframer, DeframerStats, encode_frame

__all__ = [
    "DEFAULT_BAUD",
    "SerialCard",
    "SerialPort",
    "open_serial_card",
    "parse_serial_uri",
]

log = logging.getLogger(__name__)

# Largest read per call, bytes: several cycles' worth of feedback (75 B each).
_READ_MAX: Final = 4096
_SYS_USB_SERIAL: Final = Path("/sys/bus/usb-serial/devices")
# An FTDI-style latency timer above this (ms) delays every feedback burst by
# up to that much: a large part of the 5 ms control period.
_LATENCY_TIMER_WARN_MS: Final = 2


class SerialPort(Protocol):
    """The part of ``serial.SerialBase`` a :class:`SerialCard` uses."""

    @property
    def in_waiting(self) -> int:
        """Bytes received and not yet read."""

    @property
    def timeout(self) -> float | None:
        """Read timeout, s (None: block)."""

    @timeout.setter
    def timeout(self, value: float | None) -> None: ...

    def read(self, size: int = 1) -> bytes:
        """Read up to ``size`` bytes, waiting at most ``timeout``."""

    def write(self, data: bytes, /) -> int | None:
        """Write ``data``; returns the count written."""

    def close(self) -> None:
        """Close the port."""


class SerialCard(FramedCard):
    """A motion card behind a serial port.

    Reading uses ``select`` on the port's file descriptor when it has one
    (POSIX ports), so the port's settings are never touched on the hot path;
    otherwise (pyserial URL handlers, Windows) the port's ``timeout`` is set
    before each blocking read. The first frame after opening, and the first
    after a failed write, is preceded by a lone 0x00 so that the card's
    receiver drops any partial frame (PROTOCOL.md §9).

    ``stats.malformed`` also counts frames the deframer dropped (CRC, COBS,
    oversize, inconsistent length); the breakdown is :attr:`framing_stats`.

    Args:
        port: an open pyserial port (or anything shaped like one).
        axes: SI conversion of card axes 0, 1, ... in order (1..4 of them).
        node_id: the card's node id, 1..15 (checked in every frame as on CAN).
        tap: sees every frame sent and received (``t_s`` from ``clock``).
        owns_port: close the port on :meth:`close`.
        ack_timeout_s: how long requests wait for their Ack, s.
        clock: host clock for timestamps, s.

    Raises:
        ValueError: no axes or more than four, or node_id outside 1..15.
    """

    def __init__(
        self,
        port: SerialPort,
        axes: Sequence[AxisConfig],
        *,
        node_id: int = 1,
        tap: FrameTap | None = None,
        owns_port: bool = True,
        ack_timeout_s: float = 0.1,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(axes, node_id=node_id, tap=tap, ack_timeout_s=ack_timeout_s, clock=clock)
        self._port = port
        self._owns_port = owns_port
        self._name = str(getattr(port, "port", None) or getattr(port, "name", None) or "serial")
        self._deframer = Deframer(self._name)
        self._frames: deque[tuple[int, bytes, float]] = deque()
        self._primed = False  # a 0x00 has been sent since open / the last write failure
        self._fd = _fileno(port)

    @property
    def port(self) -> SerialPort:
        """The underlying serial port."""
        return self._port

    @property
    def framing_stats(self) -> DeframerStats:
        """Counters of the byte-stream receiver (CRC/COBS/oversize errors, ...)."""
        return self._deframer.stats

    def __repr__(self) -> str:
        return f"SerialCard(port={self._name!r}, node_id={self._node_id})"

    # -- transport primitives -----------------------------------------------------

    def _send_frame(self, arb_id: int, data: bytes) -> None:
        frame = encode_frame(arb_id, data)
        if not self._primed:
            frame = b"\x00" + frame
        try:
            written = self._port.write(frame)
        except OSError as err:  # serial.SerialException is an OSError
            self._primed = False
            # pyserial's write timeout (SerialTimeoutException, by name: pyserial is
            # imported lazily): the card does not take its bytes, as if it were not there
            if type(err).__name__ == "SerialTimeoutException":
                raise CardTimeout(
                    f"serial write of 0x{arb_id:03X} on {self._name} timed out: the card "
                    "does not read its port"
                ) from err
            raise CardError(
                f"serial write of 0x{arb_id:03X} on {self._name} failed: {err}"
            ) from err
        if written is not None and written != len(frame):
            # A partial frame is garbage to the card; the next one resyncs it.
            self._primed = False
            raise CardError(
                f"serial write of 0x{arb_id:03X} on {self._name} was short: "
                f"{written} of {len(frame)} bytes"
            )
        self._primed = True

    def _recv_frame(self, timeout_s: float) -> tuple[int, bytes | bytearray, float] | None:
        frames = self._frames
        if frames:
            return frames.popleft()
        deadline = time.monotonic() + timeout_s
        while True:
            chunk = self._read_some(timeout_s)
            if chunk:
                t_s = self._clock()
                before = self._deframer.errors
                for arb_id, data in self._deframer.feed(chunk):
                    frames.append((arb_id, data, t_s))
                # Dropped frames show in the card's stats like undecodable ones.
                self._n_malformed += self._deframer.errors - before
                if frames:
                    return frames.popleft()
            timeout_s = deadline - time.monotonic()
            if timeout_s <= 0.0:
                return None

    def _read_some(self, timeout_s: float) -> bytes:
        """Whatever is available, waiting up to ``timeout_s`` for the first byte."""
        port = self._port
        try:
            n = port.in_waiting
            if n:
                return port.read(min(n, _READ_MAX))
            if timeout_s <= 0.0:
                return b""
            if self._fd is not None:
                readable, _, _ = select.select([self._fd], [], [], timeout_s)
                if not readable:
                    return b""
                # readable with nothing waiting means hang-up: read() raises then
                return port.read(min(max(port.in_waiting, 1), _READ_MAX))
            port.timeout = timeout_s
            first = port.read(1)
            if not first:
                return b""
            n = port.in_waiting
            return first + port.read(min(n, _READ_MAX)) if n else first
        except (OSError, ValueError) as err:  # ValueError: select on a closed fd
            raise CardError(f"serial read on {self._name} failed: {err}") from err

    def _close_transport(self) -> None:
        self._frames.clear()
        self._deframer.reset()
        if self._owns_port:
            self._port.close()


def _fileno(port: object) -> int | None:
    """The port's file descriptor if it has a real one (POSIX serial ports)."""
    fileno = getattr(port, "fileno", None)
    if fileno is None:
        return None
    try:
        fd = fileno()
    except (OSError, ValueError):  # io.UnsupportedOperation is both
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def parse_serial_uri(uri: str) -> tuple[str, int]:
    """Split ``serial:PATH[@BAUD]`` (the ``serial:`` prefix is optional) into
    ``(path, baud)``; the baud defaults to :data:`DEFAULT_BAUD`.

    Raises:
        BackendUnavailable: empty path, or a baud that is not a positive integer.
    """
    rest = uri.strip()
    if rest.startswith("serial:"):
        rest = rest[len("serial:") :]
    path, at, rate = rest.rpartition("@")
    if not at:
        path, rate = rest, ""
    if not path:
        raise BackendUnavailable(
            f"serial: needs a port, e.g. serial:/dev/ttyUSB0@{DEFAULT_BAUD}, got {uri!r}"
        )
    if not at:
        return path, DEFAULT_BAUD
    if not (rate.isascii() and rate.isdigit()) or int(rate) <= 0:
        raise BackendUnavailable(f"serial: baud {rate!r} is not a positive integer")
    return path, int(rate)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _latency_timer_ms(path: str, sys_usb_serial: Path = _SYS_USB_SERIAL) -> int | None:
    """The USB-serial latency timer (ms) of the device behind ``path``, None if
    it has none (not a USB-serial adapter, or not Linux)."""
    try:
        name = Path(os.path.realpath(path)).name
        return int((sys_usb_serial / name / "latency_timer").read_text().strip())
    except (OSError, ValueError):
        return None


def open_serial_card(
    path: str,
    baud: int,
    axes: Sequence[AxisConfig],
    *,
    node_id: int = 1,
    tap: FrameTap | None = None,
    ack_timeout_s: float = 0.1,
    write_timeout_s: float = 0.5,
    **port_kwargs: Any,
) -> SerialCard:
    """Open the serial port ``path`` at ``baud`` (8N1, no flow control) and
    return a :class:`SerialCard` that owns it. No handshake is done here.

    Args:
        path: device (``/dev/ttyUSB0``, ``COM3``) or pyserial URL (``loop://``).
        baud: line rate, baud (USB CDC ACM devices ignore it).
        axes: SI conversion of card axes 0, 1, ... in order.
        node_id: the card's node id, 1..15.
        tap: sees every frame sent and received.
        ack_timeout_s: how long requests wait for their Ack, s.
        write_timeout_s: how long a write may block, s.
        port_kwargs: passed on to ``serial.serial_for_url`` (``exclusive``
            defaults to True: a POSIX port is locked against a second opener).

    Raises:
        BackendUnavailable: pyserial missing, or the port cannot be opened
            (one line naming the port and the reason).
        ValueError: bad ``axes`` or ``node_id``.
    """
    try:
        import serial
    except ImportError as err:
        raise BackendUnavailable("the serial backend needs pyserial: pip install pyserial") from err
    # exclusive: a second process on the same port would interleave its bytes with ours
    port_kwargs.setdefault("exclusive", True)
    try:
        port = serial.serial_for_url(
            path, baudrate=baud, timeout=0, write_timeout=write_timeout_s, **port_kwargs
        )
        port.reset_input_buffer()  # bytes from before we opened belong to nobody
    except (OSError, ValueError) as err:  # serial.SerialException is an OSError
        raise BackendUnavailable(
            f"cannot open serial port '{path}' at {baud} baud: {_one_line(err)}"
        ) from err
    try:
        card = SerialCard(
            port, axes, node_id=node_id, tap=tap, owns_port=True, ack_timeout_s=ack_timeout_s
        )
    except BaseException:
        port.close()
        raise
    latency_ms = _latency_timer_ms(path)
    if latency_ms is not None and latency_ms > _LATENCY_TIMER_WARN_MS:
        log.warning(
            "%s: USB-serial latency timer is %d ms, which delays each feedback burst by up to "
            "that much; set it to 1 ms (echo 1 > /sys/bus/usb-serial/devices/%s/latency_timer)",
            path,
            latency_ms,
            Path(os.path.realpath(path)).name,
        )
    log.info("opened card node %d on serial port %s at %d baud", node_id, path, baud)
    return card

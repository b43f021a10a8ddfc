"""Put a simulated card (a :class:`sim_backend.firmware_api.Firmware`) on a byte stream.

The stream is the card's end of a serial cable: the master of a pseudo-terminal
(:meth:`StreamNode.open_pty`, the host opens the slave path), any file descriptor, or a
pyserial-shaped port object. How frames travel on it is a :class:`StreamCodec`:
:class:`CobsCodec` is the card's own serial transport (PROTOCOL.md §9, COBS + CRC-16,
:mod:`firmware_protocol.serial_framing`); :class:`sim_backend.slcan_node.SlcanNode` puts
the card behind an emulated LAWICEL/slcan USB-CAN adapter instead.

The structure mirrors :class:`sim_backend.can_node.SimCanNode`:

* **Cooperative**: :meth:`StreamNode.poll` waits up to ``timeout_s`` for bytes, then
  drains everything pending, feeds the firmware and writes its answers, all in the
  caller's thread (deterministic with a lockstep firmware).
* **Real time**: :meth:`StreamNode.start` runs the same loop in a daemon thread against
  the wall clock (``time.monotonic``), advancing the plant at least every
  ``rx_timeout_s`` so that heartbeats, the command watchdog and the limit switches act
  on time even when the host is silent; :meth:`StreamNode.stop` joins it.

Writes never block the card: a file descriptor is switched to non-blocking mode, and
when the host has not read more than ``max_backlog_bytes`` (pty links know it) whole
answers are dropped and counted in :attr:`StreamNode.tx_dropped` rather than written in
part. After a short write the next write starts with the codec's resynchronisation bytes
(COBS: a lone 0x00, PROTOCOL.md §9.5).

The firmware is guarded by one lock, so the host may read :meth:`StreamNode.truth_for`,
:attr:`StreamNode.events` and :attr:`StreamNode.stats` while the real-time thread runs.

A firmware built with a fault plan (``CardFirmware(..., faults=...)``,
:mod:`sim_backend.faults`) has its frames lost, delayed, muted or glitched here, and its
bytes corrupted (``corrupt``); the tap sees what the card transmitted, before the link
lost or corrupted it, and only the frames from the host that reached the card.
"""

from __future__ import annotations

import abc
import errno
import logging
import os
import select
import threading
import time
from collections.abc import Callable
from typing import ClassVar, Final, Protocol, Self

from firmware_protocol.serial_framing import Deframer, DeframerStats, encode_frame
from sim_backend.card_types import Frame
from sim_backend.faults import FaultInjector, RxVerdict, Transport
from sim_backend.firmware_api import Firmware
from sim_backend.node import FirmwareNode
from sim_backend.pty_link import PtyLink, open_pty

__all__ = [
    "DEFAULT_MAX_BACKLOG_BYTES",
    "DEFAULT_RX_TIMEOUT_S",
    "ByteTap",
    "CobsCodec",
    "PortLike",
    "StreamCodec",
    "StreamNode",
]

_log = logging.getLogger(__name__)

DEFAULT_RX_TIMEOUT_S: Final = 0.001
"""Real-time thread: longest wait for bytes before the plant is advanced anyway, s (one
RK4 sub-step at 1 kHz: the firmware's own time resolution)."""

DEFAULT_MAX_BACKLOG_BYTES: Final = 2048
"""Unread bytes on the host's side beyond which answers are dropped, not queued (about
27 cycles of COBS feedback; below the 4 KiB a Linux pty line discipline holds)."""

_READ_MAX: Final = 4096
_DROP_LOG_FIRST: Final = 5  # then every _DROP_LOG_EVERY-th drop is logged
_DROP_LOG_EVERY: Final = 1000

ByteTap = Callable[[str, float, int, bytes], None]
"""``tap(direction, t_s, arb_id, data)``: ``"rx"`` for a frame from the host (called
after the firmware handled it, so the truth of a Sync is already latched), ``"tx"`` for
a frame the card sent; ``t_s`` is the firmware's simulation time, s."""


class PortLike(Protocol):
    """The part of a pyserial port a :class:`StreamNode` uses (no file descriptor needed)."""

    @property
    def in_waiting(self) -> int:
        """Bytes received and not yet read."""

    @property
    def timeout(self) -> float | None:
        """Read timeout, s."""

    @timeout.setter
    def timeout(self, value: float | None) -> None: ...

    def read(self, size: int = 1) -> bytes:
        """Read up to ``size`` bytes, waiting at most ``timeout``."""

    def write(self, data: bytes, /) -> int | None:
        """Write ``data``; the count written (None: all of it)."""

    def close(self) -> None:
        """Close the port."""


class StreamCodec(abc.ABC):
    """How CAN frames travel on a byte stream (one instance per stream; not thread-safe)."""

    @abc.abstractmethod
    def decode(self, chunk: bytes) -> list[tuple[Frame | None, bytes]]:
        """Consume received bytes. Returns, in order, each complete item as
        ``(frame_for_the_card or None, bytes_to_answer_at_once)``. Never raises for
        the content of ``chunk``."""

    @abc.abstractmethod
    def encode(self, arb_id: int, data: bytes) -> bytes:
        """The bytes that carry one frame of the card to the host (may be empty: the
        codec drops it, e.g. a closed slcan channel)."""

    def resync(self) -> bytes:
        """Bytes to send before the first write and after a short one."""
        return b""

    def overrun(self) -> None:  # noqa: B027 - optional hook, most codecs ignore it
        """Told that answers were dropped because the host did not read them."""

    @property
    def errors(self) -> int:
        """Received items dropped as malformed so far."""
        return 0


class CobsCodec(StreamCodec):
    """The card's serial transport: COBS + CRC-16 frames, 0x00 delimited (PROTOCOL.md §9).

    Args:
        name: label for the deframer's log messages.
    """

    def __init__(self, name: str = "sim-card") -> None:
        self._deframer = Deframer(name)

    def decode(self, chunk: bytes) -> list[tuple[Frame | None, bytes]]:
        """Complete frames of ``chunk`` (bad ones are dropped and counted); no replies."""
        return [(frame, b"") for frame in self._deframer.feed(chunk)]

    def encode(self, arb_id: int, data: bytes) -> bytes:
        """One COBS frame with its delimiter (``serial_framing.encode_frame``)."""
        return encode_frame(arb_id, data)

    def resync(self) -> bytes:
        """A lone 0x00: the host drops any partial frame (PROTOCOL.md §9.5)."""
        return b"\x00"

    @property
    def errors(self) -> int:
        """Segments the deframer dropped (CRC, COBS, oversize, malformed)."""
        return self._deframer.errors

    @property
    def stats(self) -> DeframerStats:
        """The deframer's counters."""
        return self._deframer.stats


class _FdIO:
    """Non-blocking reads and writes on a file descriptor."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        if os.get_blocking(fd):
            os.set_blocking(fd, False)

    def read(self, timeout_s: float) -> bytes:
        fd = self.fd
        readable, _, _ = select.select([fd], [], [], max(timeout_s, 0.0))
        if not readable:
            return b""
        try:
            return os.read(fd, _READ_MAX)
        except BlockingIOError:
            return b""
        except OSError as err:
            if err.errno != errno.EIO:
                raise
            # A pty master whose slave nobody holds open: readable, but EIO at once.
            # Wait as if silent instead of spinning.
            if timeout_s > 0.0:
                time.sleep(timeout_s)
            return b""

    def write(self, data: bytes) -> int:
        try:
            return os.write(self.fd, data)
        except BlockingIOError:
            return 0
        except OSError as err:
            _log.debug("write on fd %d failed: %s", self.fd, err)
            return 0

    def close(self) -> None:
        os.close(self.fd)


class _PortIO:
    """Reads and writes on a pyserial-shaped port (its ``timeout`` set per blocking read)."""

    def __init__(self, port: PortLike) -> None:
        self.port = port

    def read(self, timeout_s: float) -> bytes:
        port = self.port
        n = port.in_waiting
        if n:
            return bytes(port.read(min(n, _READ_MAX)))
        if timeout_s <= 0.0:
            return b""
        port.timeout = timeout_s
        first = bytes(port.read(1))
        if not first:
            return b""
        n = port.in_waiting
        return first + bytes(port.read(min(n, _READ_MAX))) if n else first

    def write(self, data: bytes) -> int:
        try:
            written = self.port.write(data)
        except OSError as err:  # serial.SerialException is an OSError
            _log.debug("write on %r failed: %s", self.port, err)
            return 0
        return len(data) if written is None else written

    def close(self) -> None:
        self.port.close()


class StreamNode(FirmwareNode):
    """A card's :class:`Firmware` on a byte stream.

    Args:
        stream: a file descriptor (switched to non-blocking mode) or a pyserial-shaped
            port (:class:`PortLike`).
        firmware: the simulated card.
        codec: how frames travel (default :class:`CobsCodec`, PROTOCOL.md §9).
        owns_stream: close the stream in :meth:`close`.
        rx_timeout_s: real-time thread's longest wait for bytes, s.
        clock: monotonic clock in seconds (injectable for tests).
        tap: sees every frame received and sent (:data:`ByteTap`), in the node's thread.
            An exception from it propagates out of :meth:`poll`, or ends the real-time
            thread (see :attr:`error`).
        name: label for log messages.
        backlog: returns the bytes the host has not read yet (None: unknown, never drop).
        max_backlog_bytes: drop answers while ``backlog()`` exceeds this.

    Raises:
        TypeError: ``firmware`` is not a :class:`Firmware`.
        ValueError: ``rx_timeout_s`` or ``max_backlog_bytes`` not positive, or the
            firmware's fault plan has a fault this transport cannot carry (``busoff``).
        OSError: ``stream`` is an invalid file descriptor.
    """

    TRANSPORT: ClassVar[Transport] = "serial"
    """What the node's link is, for :meth:`sim_backend.faults.FaultPlan.check_transport`."""

    _KIND: ClassVar[str] = "StreamNode"
    _THREAD_PREFIX: ClassVar[str] = "sim-stream"
    _BAD_FIRMWARE: ClassVar[str] = "StreamNode(stream, firmware): got {}"

    def __init__(
        self,
        stream: int | PortLike,
        firmware: Firmware,
        *,
        codec: StreamCodec | None = None,
        owns_stream: bool = False,
        rx_timeout_s: float = DEFAULT_RX_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
        tap: ByteTap | None = None,
        name: str | None = None,
        backlog: Callable[[], int] | None = None,
        max_backlog_bytes: int = DEFAULT_MAX_BACKLOG_BYTES,
    ) -> None:
        # First: a subclass refuses a wrong codec before anything touches the stream.
        stream_codec = self._codec_for(codec, name, clock)
        super().__init__(firmware, rx_timeout_s=rx_timeout_s, clock=clock)
        if not max_backlog_bytes > 0:
            raise ValueError(f"max_backlog_bytes must be > 0, got {max_backlog_bytes!r}")
        self._faults: FaultInjector | None = firmware.fault_injector
        if self._faults is not None:
            self._faults.plan.check_transport(self.TRANSPORT)
        self._io: _FdIO | _PortIO = _FdIO(stream) if isinstance(stream, int) else _PortIO(stream)
        self._codec = stream_codec
        self._owns_stream = owns_stream
        self._tap = tap
        self._name = name or (f"fd {stream}" if isinstance(stream, int) else repr(stream))
        self._backlog = backlog
        self._max_backlog = int(max_backlog_bytes)
        self._link: PtyLink | None = None
        # inject_fault may write from another thread than the node's
        self._write_lock = threading.Lock()
        self._primed = False  # resync bytes sent since the start / the last short write
        self._frames_rx = 0
        self._frames_tx = 0
        self._tx_dropped = 0
        self._drops = 0

    @classmethod
    def _codec_for(
        cls, codec: StreamCodec | None, name: str | None, clock: Callable[[], float]
    ) -> StreamCodec:
        """The node's codec: ``codec``, else a new :class:`CobsCodec` (a subclass's hook
        for its own default and check; raises TypeError for a codec it cannot use)."""
        return codec if codec is not None else CobsCodec(name or "sim-card")

    @classmethod
    def open_pty(
        cls,
        firmware: Firmware,
        *,
        rx_timeout_s: float = DEFAULT_RX_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
        tap: ByteTap | None = None,
        max_backlog_bytes: int = DEFAULT_MAX_BACKLOG_BYTES,
    ) -> Self:
        """A node on a new pseudo-terminal (:func:`sim_backend.pty_link.open_pty`), which
        it owns; the host opens :attr:`path`.

        Raises:
            OSError: no pseudo-terminal available.
            TypeError, ValueError: as the constructor.
        """
        link = open_pty()
        try:
            node = cls(
                link.master_fd,
                firmware,
                rx_timeout_s=rx_timeout_s,
                clock=clock,
                tap=tap,
                name=link.slave_path,
                backlog=link.backlog_bytes,
                max_backlog_bytes=max_backlog_bytes,
            )
        except BaseException:
            link.close()
            raise
        node._link = link
        return node

    # --- cooperative mode ---------------------------------------------------------

    def poll(self, timeout_s: float = 0.0) -> None:
        """Wait up to ``timeout_s`` for bytes, then drain everything pending, feed the
        firmware and write its answers. With a real-time firmware the plant is first
        advanced to the clock. A no-op after :meth:`close`.

        Raises:
            RuntimeError: the real-time thread is running (two readers on one stream).
            OSError: reading the stream failed (other than EIO of a pty nobody holds).
            Whatever the tap raises.
        """
        if self._closed:
            return
        if self._thread is not None:
            raise RuntimeError("StreamNode.poll() while its real-time thread is running")
        chunk = self._io.read(timeout_s)
        self._service(chunk)
        while chunk:
            chunk = self._io.read(0.0)
            if chunk:
                self._service(chunk)

    # --- real-time mode -----------------------------------------------------------

    def _run(self) -> None:
        read = self._io.read
        stop = self._stop_event
        timeout = self._rx_timeout_s
        try:
            while not stop.is_set():
                self._service(read(timeout))
        except Exception as err:
            # A dead card must be visible: log it and keep the error for the owner.
            self._error = err
            _log.exception("sim card %d stream thread died", self._fw.node_id)

    # --- the work -----------------------------------------------------------------

    def _service(self, chunk: bytes) -> None:
        """Advance to the clock, handle the frames of ``chunk``, write all answers at once."""
        fw = self._fw
        lock = self._lock
        codec = self._codec
        tap = self._tap
        faults = self._faults
        taps: list[tuple[str, float, int, bytes]] | None = [] if tap is not None else None
        wire = bytearray()
        now_s = self._clock() - self._t0
        with lock:
            out = fw.advance_to(now_s)
            sent = out if faults is None else faults.tx(fw, out, now_s)
            t_s = fw.time_s
        if out or sent:
            self._encode(out, sent, t_s, wire, taps)
        if chunk:
            for frame, reply in codec.decode(chunk):
                if reply:
                    wire += reply
                if frame is None:
                    continue
                arb_id, data = frame
                with lock:
                    verdict = (
                        RxVerdict.DELIVER if faults is None else faults.rx(fw, arb_id, data, now_s)
                    )
                    if verdict is RxVerdict.DROP:
                        continue  # lost on the link: the card never saw it
                    out = fw.handle(arb_id, data, now_s)
                    sent = out if faults is None else faults.tx(fw, out, now_s, verdict)
                    t_s = fw.time_s
                self._frames_rx += 1
                if taps is not None:
                    taps.append(("rx", t_s, arb_id, bytes(data)))
                if out or sent:
                    self._encode(out, sent, t_s, wire, taps)
        if wire:
            self._write(bytes(wire))
        if taps:
            assert tap is not None
            for direction, t, arb_id, data in taps:
                tap(direction, t, arb_id, data)

    def _encode(
        self,
        frames: list[Frame],
        sent: list[Frame],
        t_s: float,
        wire: bytearray,
        taps: list[tuple[str, float, int, bytes]] | None,
    ) -> None:
        """Encode ``sent`` (``frames`` after the fault injector) to ``wire``; tap ``frames``."""
        encode = self._codec.encode
        for arb_id, data in sent:
            wire += encode(arb_id, data)
        if taps is not None:
            for arb_id, data in frames:
                taps.append(("tx", t_s, arb_id, data))
        self._frames_tx += len(frames)

    def _write(self, data: bytes) -> None:
        with self._write_lock:
            self._write_locked(data)

    def _write_locked(self, data: bytes) -> None:
        backlog = self._backlog
        if backlog is not None:
            try:
                pending = backlog()
            except OSError:
                pending = 0
            if pending > self._max_backlog:
                self._dropped(len(data), f"the host has {pending} bytes unread")
                return
        if not self._primed:
            data = self._codec.resync() + data
        faults = self._faults
        if faults is not None and faults.corrupts:
            # under the firmware's lock: corrupt() logs into the firmware's events
            with self._lock:
                data = faults.corrupt(self._fw, data)
        written = self._io.write(data)
        if written < len(data):
            # The rest is lost; the next write starts with the resync bytes.
            self._primed = False
            self._dropped(len(data) - written, f"short write ({written} of {len(data)} bytes)")
        else:
            self._primed = True

    def _dropped(self, n_bytes: int, why: str) -> None:
        self._tx_dropped += n_bytes
        self._drops += 1
        self._codec.overrun()
        if self._drops <= _DROP_LOG_FIRST or self._drops % _DROP_LOG_EVERY == 0:
            _log.warning(
                "sim card %d on %s: dropped %d bytes of answers (%s); %d drops so far",
                self._fw.node_id,
                self._name,
                n_bytes,
                why,
                self._drops,
            )

    # --- common -------------------------------------------------------------------

    def _transmit(self, frames: list[Frame]) -> None:
        wire = bytearray()
        for arb_id, data in frames:
            wire += self._codec.encode(arb_id, data)
        if wire:
            self._write(bytes(wire))

    @property
    def time_s(self) -> float:
        """The firmware's simulation time, s (thread-safe)."""
        with self._lock:
            return self._fw.time_s

    @property
    def codec(self) -> StreamCodec:
        """The stream codec (not thread-safe while the real-time thread runs)."""
        return self._codec

    @property
    def link(self) -> PtyLink | None:
        """The pty this node owns (:meth:`open_pty`), else None."""
        return self._link

    @property
    def path(self) -> str | None:
        """The path the host opens (the pty's slave), or None for a given stream."""
        return self._link.slave_path if self._link is not None else None

    @property
    def frames_rx(self) -> int:
        """Frames decoded from the stream and given to the firmware."""
        return self._frames_rx

    @property
    def frames_tx(self) -> int:
        """Frames the firmware sent (whether or not the codec forwarded them)."""
        return self._frames_tx

    @property
    def rx_errors(self) -> int:
        """Received items the codec dropped as malformed."""
        return self._codec.errors

    @property
    def tx_dropped(self) -> int:
        """Bytes of answers dropped (host not reading, or short writes)."""
        return self._tx_dropped

    def _release(self) -> None:
        """Close the node's pty, or the stream if ``owns_stream``."""
        if self._link is not None:
            self._link.close()
        elif self._owns_stream:
            try:
                self._io.close()
            except OSError as err:
                _log.warning("closing %s: %s", self._name, err)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._name!r}, node_id={self._fw.node_id})"

"""The simulated card behind an emulated USB-CAN adapter speaking LAWICEL / slcan.

:class:`SlcanNode` is a :class:`sim_backend.stream_node.StreamNode` whose codec,
:class:`SlcanCodec`, plays a serial-line CAN adapter (CANable, CANUSB, ...) with the
card alone on its CAN bus. On a pty (:meth:`SlcanNode.open_pty`) python-can's own
``slcan`` interface drives it: ``can.Bus(interface="slcan", channel=path,
bitrate=1000000)``, i.e. ``hil run --backend slcan:PATH``.

Commands are ASCII lines ended by CR (a LF after the CR is ignored). Replies: CR for
OK, BEL (0x07) for an error. Supported (what python-can's ``slcan.py`` sends, and a
little more):

========================  ===================================================  =========
command                   meaning                                              when
========================  ===================================================  =========
``O`` / ``L``             open the channel (``L``: listen only, no transmit)   closed
``C``                     close the channel (always OK, also when closed)      any
``S0`` .. ``S9``          bit rate 10k, 20k, 50k, 100k, 125k, 250k, 500k,      closed
                          750k, 1M, 83.3k (python-can's table)
``sxxyy``                 bit rate from SJA1000 BTR0/BTR1 at an 8 MHz CAN      closed
                          clock (python-can's ``BitTiming`` convention)
``V``                     version: ``V1013`` (hardware 10, software 13)        any
``N``                     serial number: ``N`` + 4 characters                 any
``F``                     status flags ``Fxx`` (bit 3: data overrun), cleared   open
``Z0`` / ``Z1``           timestamps off / on (4 hex digits of ms mod 60000)   closed
``tiiil<data>``           send a standard frame (id 3 hex, length 0..8)        open
(empty line)              no-op, OK (python-can sends one after ``S``)         any
========================  ===================================================  =========

Everything else is answered BEL: extended (``T``), remote (``r``/``R``) and CAN FD
(``d``/``D``/``b``/``B``) frames, because the card's bus is classic CAN with 11-bit ids
only (PROTOCOL.md §1), and the unsupported commands (acceptance filters, auto-poll,
UART speed...). A frame the card sends reaches the host as ``tiiil<data>\\r`` while the
channel is open and is dropped while it is closed.

The card's bus runs at 1 Mbit/s (PROTOCOL.md §1). Opened at any other bit rate the
adapter behaves as on a real mismatched bus: nothing gets through (its frames are
answered BEL, the card's are dropped) and a warning is logged. Before any ``S``/``s``
the adapter is at the card's bit rate.
"""

from __future__ import annotations

import logging
import string
import time
from collections.abc import Callable
from typing import ClassVar, Final, cast

import can

from firmware_protocol.messages import BITRATE
from sim_backend.card_types import Frame
from sim_backend.faults import Transport
from sim_backend.stream_node import (
    StreamCodec,
    StreamNode,
)

__all__ = ["BEL", "OK", "SLCAN_BITRATES", "STATUS_DATA_OVERRUN", "SlcanCodec", "SlcanNode"]

_log = logging.getLogger(__name__)

OK: Final = b"\r"
"""The adapter's OK reply."""
BEL: Final = b"\a"
"""The adapter's error reply."""

SLCAN_BITRATES: Final = {
    "0": 10_000,
    "1": 20_000,
    "2": 50_000,
    "3": 100_000,
    "4": 125_000,
    "5": 250_000,
    "6": 500_000,
    "7": 750_000,
    "8": 1_000_000,
    "9": 83_300,
}
"""``Sn`` codes to bit/s, as python-can's ``slcanBus._BITRATES`` (LAWICEL's S7 is 800k;
CANable's and python-can's is 750k)."""

STATUS_DATA_OVERRUN: Final = 0x08
"""``F`` status bit: frames were lost because the host did not read them."""

_SJA1000_CLOCK_HZ: Final = 8_000_000  # python-can's f_clock for sxxyy
_MAX_LINE: Final = 160  # longer than any valid command (a CAN FD frame is 138)
_HEX: Final = frozenset(string.hexdigits)
_REJECTED_FRAMES: Final = frozenset("TrRdDbB")
_MAX_STD_ID: Final = 0x7FF


def _is_hex(text: str) -> bool:
    return all(c in _HEX for c in text)


class SlcanCodec(StreamCodec):
    """The adapter's command parser and state (see the module docstring).

    Args:
        card_bitrate: the bit rate of the card's bus, bit/s.
        serial_number: 4 characters answered to ``N``.
        version: ``(hardware, software)`` answered to ``V``, each 0..99.
        clock: monotonic clock for the ``Z1`` timestamps, s.

    Raises:
        ValueError: ``serial_number`` not 4 printable ASCII characters, or a version
            outside 0..99.
    """

    def __init__(
        self,
        *,
        card_bitrate: int = BITRATE,
        serial_number: str = "SIM1",
        version: tuple[int, int] = (10, 13),
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if len(serial_number) != 4 or not all(32 < ord(c) < 127 for c in serial_number):
            raise ValueError(f"serial_number must be 4 printable characters: {serial_number!r}")
        if not all(0 <= v <= 99 for v in version) or len(version) != 2:
            raise ValueError(f"version must be two numbers 0..99, got {version!r}")
        self._card_bitrate = int(card_bitrate)
        self._serial = serial_number
        self._version = version
        self._clock = clock
        self._buf = b""
        self._overlong = False  # discarding a line longer than _MAX_LINE
        self._open = False
        self._listen_only = False
        self._bitrate = self._card_bitrate
        self._timestamps = False
        self._status = 0
        self._warned_mismatch = False
        self._commands = 0
        self._errors = 0
        self._rejected_frames = 0
        self._dropped_closed = 0
        self._dropped_mismatch = 0

    # --- state --------------------------------------------------------------------

    @property
    def channel_open(self) -> bool:
        """True between ``O``/``L`` and ``C``."""
        return self._open

    @property
    def listen_only(self) -> bool:
        """True if the channel was opened with ``L``."""
        return self._listen_only

    @property
    def bitrate(self) -> int:
        """The adapter's bit rate, bit/s."""
        return self._bitrate

    @property
    def timestamps(self) -> bool:
        """True after ``Z1``."""
        return self._timestamps

    @property
    def commands(self) -> int:
        """Command lines received (frames included)."""
        return self._commands

    @property
    def errors(self) -> int:
        """Command lines answered BEL."""
        return self._errors

    @property
    def rejected_frames(self) -> int:
        """Extended, remote and CAN FD frames refused."""
        return self._rejected_frames

    @property
    def dropped_frames(self) -> int:
        """Frames of the card not forwarded: channel closed, or a bit-rate mismatch."""
        return self._dropped_closed + self._dropped_mismatch

    def _bus_ok(self) -> bool:
        if self._bitrate == self._card_bitrate:
            return True
        if not self._warned_mismatch:
            self._warned_mismatch = True
            _log.warning(
                "slcan adapter opened at %d bit/s but the card's bus runs at %d bit/s: "
                "no frame gets through (use bitrate=%d)",
                self._bitrate,
                self._card_bitrate,
                self._card_bitrate,
            )
        return False

    # --- StreamCodec --------------------------------------------------------------

    def decode(self, chunk: bytes) -> list[tuple[Frame | None, bytes]]:
        """Parse the complete command lines of ``chunk`` (see the module docstring)."""
        data = self._buf + chunk if self._buf else chunk
        lines = data.split(b"\r")
        tail = lines.pop()
        items: list[tuple[Frame | None, bytes]] = []
        for line in lines:
            if self._overlong:
                self._overlong = False
                self._errors += 1
                items.append((None, BEL))
                continue
            items.append(self._command(line))
        if self._overlong:
            tail = b""
        elif len(tail) > _MAX_LINE:
            _log.warning("slcan: line of more than %d bytes without CR discarded", _MAX_LINE)
            self._overlong = True
            tail = b""
        self._buf = tail
        return items

    def encode(self, arb_id: int, data: bytes) -> bytes:
        """``tiiil<data>\\r`` (+ timestamp after ``Z1``) while open; ``b""`` otherwise."""
        if not self._open:
            self._dropped_closed += 1
            return b""
        if not self._bus_ok():
            self._dropped_mismatch += 1
            return b""
        line = f"t{arb_id:03X}{len(data)}{data.hex().upper()}"
        if self._timestamps:
            line += f"{int(self._clock() * 1000.0) % 60_000:04X}"
        return line.encode("ascii") + OK

    def overrun(self) -> None:
        """Set the ``F`` data-overrun flag."""
        self._status |= STATUS_DATA_OVERRUN

    # --- commands -----------------------------------------------------------------

    def _error(self, why: str, line: str) -> tuple[Frame | None, bytes]:
        self._errors += 1
        _log.debug("slcan: %r refused: %s", line, why)
        return None, BEL

    def _command(self, raw: bytes) -> tuple[Frame | None, bytes]:
        raw = raw.lstrip(b"\n")
        self._commands += 1
        if not raw:
            return None, OK
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            return self._error("not ASCII", repr(raw))
        cmd, arg = line[0], line[1:]
        if cmd == "t":
            return self._transmit(line, arg)
        if cmd in _REJECTED_FRAMES:
            self._rejected_frames += 1
            return self._error("only classic CAN frames with 11-bit ids", line)
        if cmd in ("O", "L") and not arg:
            if self._open:
                return self._error("channel already open", line)
            self._open = True
            self._listen_only = cmd == "L"
            self._warned_mismatch = False
            _log.info(
                "slcan: channel open at %d bit/s%s",
                self._bitrate,
                " (listen only)" if self._listen_only else "",
            )
            return None, OK
        if cmd == "C" and not arg:
            if self._open:
                _log.info("slcan: channel closed")
            self._open = False
            self._listen_only = False
            return None, OK
        if cmd == "S":
            return self._set_bitrate(line, SLCAN_BITRATES.get(arg))
        if cmd == "s":
            return self._set_btr(line, arg)
        if cmd == "V" and not arg:
            hw, sw = self._version
            return None, f"V{hw:02d}{sw:02d}".encode("ascii") + OK
        if cmd == "N" and not arg:
            return None, f"N{self._serial}".encode("ascii") + OK
        if cmd == "F" and not arg:
            if not self._open:
                return self._error("status needs an open channel", line)
            flags, self._status = self._status, 0
            return None, f"F{flags:02X}".encode("ascii") + OK
        if cmd == "Z" and arg in ("0", "1"):
            if self._open:
                return self._error("timestamps are set while closed", line)
            self._timestamps = arg == "1"
            return None, OK
        return self._error("unsupported command", line)

    def _set_bitrate(self, line: str, bitrate: int | None) -> tuple[Frame | None, bytes]:
        if bitrate is None:
            return self._error("unknown bit-rate code", line)
        if self._open:
            return self._error("bit rate is set while closed", line)
        self._bitrate = bitrate
        return None, OK

    def _set_btr(self, line: str, arg: str) -> tuple[Frame | None, bytes]:
        if len(arg) != 4 or not _is_hex(arg):
            return self._error("sxxyy needs 4 hex digits", line)
        try:
            timing = can.BitTiming.from_registers(
                f_clock=_SJA1000_CLOCK_HZ, btr0=int(arg[:2], 16), btr1=int(arg[2:], 16)
            )
        except ValueError as err:
            return self._error(f"invalid BTR registers: {err}", line)
        return self._set_bitrate(line, int(timing.bitrate))

    def _transmit(self, line: str, arg: str) -> tuple[Frame | None, bytes]:
        if not self._open:
            return self._error("channel closed", line)
        if self._listen_only:
            return self._error("listen-only channel", line)
        if len(arg) < 4 or not _is_hex(arg[:3]) or not arg[3].isdigit():
            return self._error("malformed frame", line)
        dlc = int(arg[3])
        payload = arg[4:]
        if dlc > 8 or len(payload) != 2 * dlc or not _is_hex(payload):
            return self._error("length and data do not match", line)
        arb_id = int(arg[:3], 16)
        if arb_id > _MAX_STD_ID:
            return self._error("id above 0x7FF", line)
        if not self._bus_ok():
            return self._error("bit rate does not match the bus", line)
        return (arb_id, bytes.fromhex(payload)), OK


class SlcanNode(StreamNode):
    """A card's firmware (a :class:`sim_backend.firmware_api.Firmware`) behind an emulated
    slcan adapter on a byte stream.

    Args:
        stream: a file descriptor or a pyserial-shaped port (see :class:`StreamNode`).
        firmware: the simulated card.
        codec: the adapter (default: a new :class:`SlcanCodec` at the card's bit rate).
        Others as :class:`StreamNode`.

    Raises:
        TypeError, ValueError, OSError: as :class:`StreamNode` (the fault plan may not
            ``corrupt`` the adapter's ASCII lines, nor ``busoff`` its bus).
    """

    TRANSPORT: ClassVar[Transport] = "slcan"

    @classmethod
    def _codec_for(
        cls, codec: StreamCodec | None, name: str | None, clock: Callable[[], float]
    ) -> SlcanCodec:
        if codec is None:
            codec = SlcanCodec(clock=clock)
        if not isinstance(codec, SlcanCodec):
            raise TypeError(f"SlcanNode needs a SlcanCodec, got {type(codec).__name__}")
        return codec

    @property
    def adapter(self) -> SlcanCodec:
        """The emulated adapter's state (not thread-safe while the thread runs)."""
        # _codec_for made sure the codec is one
        return cast(SlcanCodec, self._codec)

    @property
    def channel_open(self) -> bool:
        """True while the host has the CAN channel open."""
        return self.adapter.channel_open

    @property
    def bitrate(self) -> int:
        """The adapter's bit rate, bit/s."""
        return self.adapter.bitrate

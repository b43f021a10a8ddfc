"""Byte-stream framing of the protocol's frames, e.g. over USB CDC or a UART (PROTOCOL.md §9).

A frame ``(arb_id, data)`` -- exactly what :func:`firmware_protocol.encode`
returns -- travels as::

    COBS( arb_id u16 LE | dlc u8 | data[dlc] | CRC-16/CCITT-FALSE u16 LE ) 0x00

The CRC covers ``arb_id``, ``dlc`` and ``data``. COBS removes every 0x00 from
the frame, so the single 0x00 delimiter marks frame boundaries unambiguously
and a receiver resynchronises at the next 0x00 after any garbage.

:func:`encode_frame` builds one frame, :func:`decode_frame` strictly decodes one
(raising :class:`ProtocolError`), and :class:`Deframer` turns a byte stream
arriving in arbitrary chunks into frames, counting and dropping whatever is
bad without ever raising for it. The payload is not interpreted here: pass the
frames to :func:`firmware_protocol.decode`.

Stdlib only. CRC-16 is :func:`binascii.crc_hqx` with init 0xFFFF (PROTOCOL.md §9.3); COBS needs no
general 254-byte block handling because a frame is at most 13 bytes.
"""

from __future__ import annotations

import binascii
import logging
from dataclasses import dataclass
from typing import Final, NamedTuple

from firmware_protocol.codec import MAX_ARBITRATION_ID, MAX_DLC, encode
from firmware_protocol.errors import ProtocolError
from firmware_protocol.messages import Message

__all__ = [
    "CRC16_CHECK",
    "CRC16_INIT",
    "CRC16_POLY",
    "DEFAULT_BAUD",
    "DELIMITER",
    "MAX_ENCODED_SIZE",
    "MAX_RAW_SIZE",
    "MAX_WIRE_SIZE",
    "MIN_RAW_SIZE",
    "Deframer",
    "DeframerStats",
    "crc16_ccitt_false",
    "decode_frame",
    "encode_frame",
    "encode_message",
    "wire_size",
]

log = logging.getLogger(__name__)

DEFAULT_BAUD: Final = 1_000_000
"""Nominal serial line rate, baud (8N1: 10 bit times per byte)."""

DELIMITER: Final = 0x00
"""Frame delimiter; COBS guarantees it never occurs inside a frame."""

CRC16_POLY: Final = 0x1021
"""CRC-16/CCITT-FALSE generator polynomial x^16 + x^12 + x^5 + 1 (not reflected)."""
CRC16_INIT: Final = 0xFFFF
"""CRC-16/CCITT-FALSE initial value (no final XOR)."""
CRC16_CHECK: Final = 0x29B1
"""CRC-16/CCITT-FALSE of ``b"123456789"`` (the catalogue check value)."""

_HEADER_SIZE: Final = 3  # arb_id u16 + dlc u8
_CRC_SIZE: Final = 2
MIN_RAW_SIZE: Final = _HEADER_SIZE + _CRC_SIZE
"""Smallest unstuffed frame (DLC 0): 5 bytes."""
MAX_RAW_SIZE: Final = MIN_RAW_SIZE + MAX_DLC
"""Largest unstuffed frame (DLC 8): 13 bytes."""
MAX_ENCODED_SIZE: Final = MAX_RAW_SIZE + 1
"""Largest COBS-encoded frame without its delimiter: 14 bytes (one overhead
byte, since a frame is shorter than 254 bytes). Also the bound of the
:class:`Deframer`'s buffer."""
MAX_WIRE_SIZE: Final = MAX_ENCODED_SIZE + 1
"""Largest frame on the wire, delimiter included: 15 bytes."""

_DELIM_BYTES: Final = b"\x00"


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = CRC16_INIT) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, no final XOR).

    ``crc`` continues a previous computation (pass the last result). Returns
    the CRC as an int in 0..0xFFFF; ``crc16_ccitt_false(b"123456789") == 0x29B1``.
    """
    # binascii.crc_hqx is exactly this CRC (CRC-CCITT, MSB first, no final XOR) in C:
    # ~10x faster than a table loop in Python. The card's C side keeps its table.
    return binascii.crc_hqx(data, crc)


def _cobs_encode(raw: bytes) -> bytes:
    # Valid only for len(raw) < 254 (no block can reach the 0xFF code), which
    # every frame is: each zero-free run becomes (len + 1, run).
    out = bytearray()
    for block in raw.split(_DELIM_BYTES):
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def _cobs_decode(enc: bytes) -> bytes | None:
    """Decode one COBS block sequence (no 0x00 inside); None if inconsistent."""
    out = bytearray()
    i = 0
    n = len(enc)
    while i < n:
        code = enc[i]
        end = i + code
        if end > n:
            return None  # the code points past the end of the frame
        out += enc[i + 1 : end]
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(arb_id: int, data: bytes | bytearray | memoryview) -> bytes:
    """Frame ``(arb_id, data)`` for a byte stream, trailing 0x00 delimiter included.

    The result is ``len(data) + 7`` bytes long (at most :data:`MAX_WIRE_SIZE`).

    Raises:
        ProtocolError: ``arb_id`` not an int in 0..0x7FF, ``data`` not bytes-like
            or longer than 8 bytes.
    """
    if not isinstance(arb_id, int) or not 0 <= arb_id <= MAX_ARBITRATION_ID:
        raise ProtocolError(f"arbitration id {arb_id!r} is not an 11-bit id")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"payload must be bytes, got {type(data).__name__}")
    payload = bytes(data)
    dlc = len(payload)
    if dlc > MAX_DLC:
        raise ProtocolError(f"payload of {dlc} bytes exceeds the DLC limit {MAX_DLC}")
    raw = bytes((arb_id & 0xFF, arb_id >> 8, dlc)) + payload
    crc = crc16_ccitt_false(raw)
    return _cobs_encode(raw + bytes((crc & 0xFF, crc >> 8))) + _DELIM_BYTES


def encode_message(msg: Message, node_id: int) -> bytes:
    """:func:`firmware_protocol.encode` then :func:`encode_frame`: one message as stream bytes.

    Raises:
        ProtocolError: whatever :func:`firmware_protocol.encode` rejects.
    """
    arb_id, data = encode(msg, node_id)
    return encode_frame(arb_id, data)


def wire_size(dlc: int) -> int:
    """Bytes on the wire of a frame with ``dlc`` data bytes, COBS overhead and
    delimiter included: ``dlc + 7``.

    Raises:
        ProtocolError: ``dlc`` outside 0..8.
    """
    if not isinstance(dlc, int) or not 0 <= dlc <= MAX_DLC:
        raise ProtocolError(f"dlc {dlc!r} outside 0..{MAX_DLC}")
    return MIN_RAW_SIZE + dlc + 2


# Error kinds of a segment (the bytes between two delimiters).
_OVERSIZE: Final = "oversize"
_COBS: Final = "COBS"
_MALFORMED: Final = "malformed"
_CRC: Final = "CRC"


class _Bad(NamedTuple):
    """Why a segment was dropped: its error kind and a reason for the log."""

    kind: str
    reason: str


def _decode_segment(seg: bytes) -> tuple[int, bytes] | _Bad:
    """``(arb_id, data)`` of one delimiter-free segment, or why it is bad.

    Returned rather than raised: the Deframer's hot path must not pay for
    exceptions on line noise.
    """
    n = len(seg)
    if n > MAX_ENCODED_SIZE:
        return _Bad(_OVERSIZE, f"{n} bytes > {MAX_ENCODED_SIZE}")
    raw = _cobs_decode(seg)
    if raw is None:
        return _Bad(_COBS, "a code byte points past the end of the frame")
    size = len(raw)
    if size < MIN_RAW_SIZE:
        return _Bad(_MALFORMED, f"{size} bytes, shorter than header + CRC ({MIN_RAW_SIZE})")
    body = raw[:-_CRC_SIZE]
    crc = crc16_ccitt_false(body)
    got = raw[-2] | (raw[-1] << 8)
    if crc != got:
        return _Bad(_CRC, f"CRC 0x{got:04X}, computed 0x{crc:04X}")
    dlc = raw[2]
    if size != MIN_RAW_SIZE + dlc:
        return _Bad(_MALFORMED, f"dlc {dlc} but {size - MIN_RAW_SIZE} data bytes")
    arb_id = raw[0] | (raw[1] << 8)
    if arb_id > MAX_ARBITRATION_ID:
        return _Bad(_MALFORMED, f"arbitration id 0x{arb_id:04X} is not an 11-bit id")
    # dlc <= 8 follows from size <= MAX_RAW_SIZE, itself from n <= MAX_ENCODED_SIZE.
    return arb_id, body[_HEADER_SIZE:]


def decode_frame(frame: bytes | bytearray | memoryview) -> tuple[int, bytes]:
    """Strictly decode one encoded frame (with or without its trailing 0x00).

    Raises:
        ProtocolError: not bytes-like, empty, a 0x00 inside, longer than a
            frame can be, bad COBS, too short, CRC mismatch, DLC not matching
            the length, or an id above 0x7FF.
    """
    if not isinstance(frame, bytes | bytearray | memoryview):
        raise ProtocolError(f"frame must be bytes, got {type(frame).__name__}")
    seg = bytes(frame)
    if seg.endswith(_DELIM_BYTES):
        seg = seg[:-1]
    if not seg:
        raise ProtocolError("framing error: empty frame")
    if _DELIM_BYTES in seg:
        raise ProtocolError("framing error: 0x00 inside a frame (more than one frame?)")
    result = _decode_segment(seg)
    if isinstance(result, _Bad):
        raise ProtocolError(
            f"{result.kind} error in serial frame [{seg.hex(' ')}]: {result.reason}"
        )
    return result


@dataclass(frozen=True, slots=True)
class DeframerStats:
    """Counters of a :class:`Deframer` since it was created.

    Attributes:
        frames: valid frames returned.
        crc_errors: frames whose CRC did not match.
        cobs_errors: segments that are not valid COBS.
        oversize: segments longer than :data:`MAX_ENCODED_SIZE`, including a
            run without delimiter that outgrew the buffer (counted once).
        malformed: valid COBS and CRC but inconsistent: shorter than 5 bytes,
            DLC not matching the length, or an id above 0x7FF.
        bytes_dropped: bytes of every discarded segment (delimiters not counted).
    """

    frames: int = 0
    crc_errors: int = 0
    cobs_errors: int = 0
    oversize: int = 0
    malformed: int = 0
    bytes_dropped: int = 0

    @property
    def errors(self) -> int:
        """Frames/segments dropped for any reason."""
        return self.crc_errors + self.cobs_errors + self.oversize + self.malformed


class Deframer:
    """Streaming receiver: bytes in, complete valid frames out.

    Resynchronisation: a segment is whatever lies between two 0x00 bytes; a
    bad one (garbage, a truncated or corrupted frame) is dropped, counted in
    :attr:`stats` and logged, and decoding resumes with the next segment.
    Empty segments (consecutive delimiters) are idle fill and silently
    ignored. The internal buffer never holds more than
    :data:`MAX_ENCODED_SIZE` bytes: a longer run without a delimiter is
    counted once as oversize and discarded up to the next 0x00.

    Logging is rate limited: the first ``log_first`` errors at WARNING, then
    every ``log_every``-th one.

    Args:
        name: label for log messages (e.g. the port name).
        log_first: how many errors are logged individually.
        log_every: after those, log every n-th error (>= 1).

    Raises:
        ProtocolError: ``log_first`` < 0 or ``log_every`` < 1.
    """

    __slots__ = (
        "_buf",
        "_hunting",
        "_log_every",
        "_log_first",
        "_n_cobs",
        "_n_crc",
        "_n_dropped",
        "_n_errors",
        "_n_frames",
        "_n_malformed",
        "_n_oversize",
        "_name",
    )

    def __init__(self, name: str = "serial", *, log_first: int = 5, log_every: int = 100) -> None:
        if not isinstance(log_first, int) or log_first < 0:
            raise ProtocolError(f"log_first must be an int >= 0, not {log_first!r}")
        if not isinstance(log_every, int) or log_every < 1:
            raise ProtocolError(f"log_every must be an int >= 1, not {log_every!r}")
        self._name = name
        self._log_first = log_first
        self._log_every = log_every
        self._buf = b""
        # True while discarding an oversize run up to the next delimiter
        self._hunting = False
        self._n_frames = 0
        self._n_crc = 0
        self._n_cobs = 0
        self._n_oversize = 0
        self._n_malformed = 0
        self._n_dropped = 0
        self._n_errors = 0

    @property
    def stats(self) -> DeframerStats:
        """Snapshot of the counters."""
        return DeframerStats(
            frames=self._n_frames,
            crc_errors=self._n_crc,
            cobs_errors=self._n_cobs,
            oversize=self._n_oversize,
            malformed=self._n_malformed,
            bytes_dropped=self._n_dropped,
        )

    @property
    def errors(self) -> int:
        """Total dropped frames/segments (cheap; same as ``stats.errors``)."""
        return self._n_errors

    @property
    def buffered(self) -> int:
        """Bytes of an incomplete frame held, 0..:data:`MAX_ENCODED_SIZE`."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (e.g. after reopening the port); keeps the counters."""
        self._buf = b""
        self._hunting = False

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[tuple[int, bytes]]:
        """Consume ``chunk`` and return every frame it completes, in order.

        Never raises for the content of ``chunk``: bad frames are dropped,
        counted and logged.

        Raises:
            ProtocolError: ``chunk`` is not bytes, bytearray or memoryview.
        """
        if not isinstance(chunk, bytes | bytearray | memoryview):
            raise ProtocolError(f"Deframer.feed expects bytes, got {type(chunk).__name__}")
        if not chunk:
            return []
        segments = bytes(chunk).split(_DELIM_BYTES)
        tail = segments.pop()
        out: list[tuple[int, bytes]] = []
        if segments:
            first = segments[0]
            if self._hunting:
                # the end of an oversize run already counted: drop it
                self._hunting = False
                self._n_dropped += len(first)
                segments[0] = b""
            elif self._buf:
                segments[0] = self._buf + first
            self._buf = b""
            for seg in segments:
                if seg:
                    self._segment(seg, out)
        if self._hunting:
            self._n_dropped += len(tail)
        elif tail:
            buf = self._buf + tail if self._buf else tail
            if len(buf) > MAX_ENCODED_SIZE:
                self._n_dropped += len(buf)
                self._buf = b""
                self._hunting = True
                self._error(_OVERSIZE, f"more than {MAX_ENCODED_SIZE} bytes without delimiter")
            else:
                self._buf = buf
        return out

    def _segment(self, seg: bytes, out: list[tuple[int, bytes]]) -> None:
        result = _decode_segment(seg)
        if isinstance(result, _Bad):
            self._n_dropped += len(seg)
            self._error(result.kind, f"{result.reason} [{seg[:MAX_WIRE_SIZE].hex(' ')}]")
            return
        self._n_frames += 1
        out.append(result)

    def _error(self, kind: str, reason: str) -> None:
        if kind == _CRC:
            self._n_crc += 1
        elif kind == _COBS:
            self._n_cobs += 1
        elif kind == _OVERSIZE:
            self._n_oversize += 1
        else:
            self._n_malformed += 1
        self._n_errors += 1
        n = self._n_errors
        if n <= self._log_first or n % self._log_every == 0:
            log.warning(
                "%s: dropped %s frame (%s); errors so far: %d CRC, %d COBS, %d oversize, "
                "%d malformed%s",
                self._name,
                kind,
                reason,
                self._n_crc,
                self._n_cobs,
                self._n_oversize,
                self._n_malformed,
                f" (further errors logged every {self._log_every})" if n == self._log_first else "",
            )

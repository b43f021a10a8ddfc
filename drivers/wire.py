"""Wire-level helpers of the card protocol: limits, count and clock unwrapping,
Ack hints, and the hot-path codecs of the six frames of a control cycle.

The cycle's frames go through these instead of the generic
firmware_protocol.codec (which builds a dataclass per frame and checks each
field through a descriptor): about 2x less host time per cycle. Any frame they
do not accept falls back to codec.decode, so errors are reported exactly as
the codec does; :func:`check_fast_codecs` proves at import that the layouts
agree with the codec, and tests/drivers/test_fast_codec.py compares them on
random payloads.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Final

from firmware_protocol import encode
from firmware_protocol.messages import (
    AXIS_COUNT,
    AXIS_MASK_ALL,
    SETPOINT_SCALE,
    STATUS_RESERVED_MASK,
    AckResult,
    AxisFeedback,
    CardState,
    Command,
    CommandMode,
    FaultCode,
    FeedbackTime,
    MessageId,
    StatusFlags,
    Sync,
)

__all__ = [
    "ACK_HINTS",
    "AXES",
    "AXIS_FEEDBACK_KEYED",
    "AXIS_FEEDBACK_LAYOUT",
    "AXIS_FEEDBACK_SIZE",
    "COMMAND_LAYOUT",
    "COMMAND_MODES",
    "FAULT_BY_CODE",
    "FEEDBACK_TIME_LAYOUT",
    "FEEDBACK_TIME_SIZE",
    "SEQ_MASK",
    "SETPOINT_MAX",
    "SETPOINT_MIN",
    "STATE_BY_CODE",
    "STATUS_KEY_VALID",
    "SYNC_LAYOUT",
    "Unwrapper",
    "check_fast_codecs",
    "check_mask",
    "fast_axis_feedback",
    "fast_feedback_time",
]

_I32_HALF: Final = 1 << 31
if AXIS_COUNT != 4:  # pragma: no cover
    raise RuntimeError("Unwrapper.counts4 and FramedCard._assemble are written for 4 axes")
_U32_MASK: Final = 0xFFFF_FFFF
SEQ_MASK: Final = 0xFFFF
SETPOINT_MIN: Final = -_I32_HALF * SETPOINT_SCALE
"""Smallest setpoint the i32 wire field carries, m/s^2 or m/s."""
SETPOINT_MAX: Final = (_I32_HALF - 1) * SETPOINT_SCALE
"""Largest setpoint the i32 wire field carries, m/s^2 or m/s."""

ACK_HINTS: Final = {
    AckResult.REJECTED: "not allowed in the card's current state or cause still present",
    AckResult.BAD_ARGUMENT: "the card found the request malformed",
    AckResult.FAULT_ACTIVE: "an axis has a latched fault; clear_fault() first",
}
"""What a refusing Ack result means, for error messages."""


def check_mask(axis_mask: int) -> int:
    """Return ``axis_mask`` if it is an int in 1..0xF.

    Raises:
        ValueError: otherwise.
    """
    if not isinstance(axis_mask, int) or not 1 <= axis_mask <= AXIS_MASK_ALL:
        raise ValueError(f"axis_mask must be in 0x1..0x{AXIS_MASK_ALL:X}, not {axis_mask!r}")
    return axis_mask


class Unwrapper:
    """Unwraps the card's i32 encoder counts and u32 µs clock (PROTOCOL.md §7)
    across their wraps, from the first sample it is given on."""

    __slots__ = ("_prev_raw", "_prev_time_us", "_time_us", "_unwrapped")

    def __init__(self) -> None:
        self._prev_raw: tuple[int, int, int, int] | None = None
        self._unwrapped: tuple[int, int, int, int] = (0, 0, 0, 0)
        self._prev_time_us: int | None = None
        self._time_us = 0

    def counts(self, raw: Sequence[int]) -> tuple[int, ...]:
        """Unwrapped counts of all axes, given this set's raw i32 counts."""
        r0, r1, r2, r3 = raw
        return self.counts4(r0, r1, r2, r3)

    def counts4(
        self, r0: int, r1: int, r2: int, r3: int, raw: tuple[int, int, int, int] | None = None
    ) -> tuple[int, int, int, int]:
        """:meth:`counts` of a set's four raw counts (AXIS_COUNT), written out for the
        four axes: once a cycle, without a loop or a list. ``raw``: ``(r0, r1, r2, r3)``
        where the caller has that tuple already (kept as the previous set's)."""
        prev = self._prev_raw
        self._prev_raw = (r0, r1, r2, r3) if raw is None else raw
        if prev is None:
            self._unwrapped = (r0, r1, r2, r3)
            return self._unwrapped
        p0, p1, p2, p3 = prev
        u0, u1, u2, u3 = self._unwrapped
        half = _I32_HALF
        mask = _U32_MASK
        # signed 32-bit differences
        unwrapped = self._unwrapped = (
            u0 + ((r0 - p0 + half) & mask) - half,
            u1 + ((r1 - p1 + half) & mask) - half,
            u2 + ((r2 - p2 + half) & mask) - half,
            u3 + ((r3 - p3 + half) & mask) - half,
        )
        return unwrapped

    def time_us(self, t_us: int) -> int:
        """Unwrapped card time, µs, given this set's u32 ``card_time_us``."""
        if self._prev_time_us is None:
            self._time_us = t_us
        else:
            self._time_us += (t_us - self._prev_time_us) & _U32_MASK
        self._prev_time_us = t_us
        return self._time_us


# --- hot-path codecs (see the module docstring) ---

AXIS_FEEDBACK_LAYOUT: Final = struct.Struct("<iHBB")  # PROTOCOL.md §3.4
AXIS_FEEDBACK_SIZE: Final = AXIS_FEEDBACK_LAYOUT.size
FEEDBACK_TIME_LAYOUT: Final = struct.Struct("<HIBB")  # PROTOCOL.md §3.5
FEEDBACK_TIME_SIZE: Final = FEEDBACK_TIME_LAYOUT.size
SYNC_LAYOUT: Final = struct.Struct("<H")  # PROTOCOL.md §3.2
COMMAND_LAYOUT: Final = struct.Struct("<HBBi")  # PROTOCOL.md §3.6
FAULT_BY_CODE: Final[tuple[FaultCode | None, ...]] = tuple(
    FaultCode(v) if v in FaultCode._value2member_map_ else None for v in range(256)
)
STATE_BY_CODE: Final[tuple[CardState | None, ...]] = tuple(
    CardState(v) if v in CardState._value2member_map_ else None for v in range(256)
)
AXIS_FEEDBACK_KEYED: Final = struct.Struct("<iHH")
"""AXIS_FEEDBACK_LAYOUT with status and fault read as one u16 key, ``status | fault << 8``
(little-endian: the status byte first), for read_feedback's hot path."""
_STATUS_ROW: Final = bytes(0 if status & STATUS_RESERVED_MASK else 1 for status in range(256))
STATUS_KEY_VALID: Final = b"".join(
    _STATUS_ROW if FAULT_BY_CODE[fault] is not None else bytes(256) for fault in range(256)
)
"""1 for a status key (``status | fault << 8``) whose status has no reserved bit and whose
fault is a known code: the two checks of :func:`fast_axis_feedback` in one look-up."""
COMMAND_MODES: Final = frozenset(int(mode) for mode in CommandMode)
AXES: Final = frozenset(range(AXIS_COUNT))


def fast_axis_feedback(data: bytes | bytearray) -> tuple[int, int, int, int] | None:
    """``(count, seq, status, fault)`` of a valid AxisFeedback payload, else None."""
    if len(data) != AXIS_FEEDBACK_LAYOUT.size:
        return None
    fields: tuple[int, int, int, int] = AXIS_FEEDBACK_LAYOUT.unpack(data)
    if fields[2] & STATUS_RESERVED_MASK or FAULT_BY_CODE[fields[3]] is None:
        return None
    return fields


def fast_feedback_time(data: bytes | bytearray) -> tuple[int, int, int, CardState] | None:
    """``(seq, card_time_us, boot_counter, state)`` of a valid FeedbackTime payload, else None."""
    if len(data) != FEEDBACK_TIME_SIZE:
        return None
    seq, t_us, boot, code = FEEDBACK_TIME_LAYOUT.unpack(data)
    state = STATE_BY_CODE[code]
    if state is None:
        return None
    return seq, t_us, boot, state


def check_fast_codecs() -> None:
    """Fail at import if the hot-path layouts disagree with firmware_protocol.codec."""
    fb = AxisFeedback(2, -123_456, 0xBEEF, StatusFlags(0x21), FaultCode.DRIVE)
    arb_id, data = encode(fb, 3)
    ok = arb_id == (MessageId.AXIS_FEEDBACK_0 + 2) << 4 | 3 and AXIS_FEEDBACK_LAYOUT.unpack(
        data
    ) == (fb.count, fb.seq, int(fb.status), int(fb.fault))
    ok = ok and AXIS_FEEDBACK_KEYED.unpack(data) == (
        fb.count,
        fb.seq,
        int(fb.status) | int(fb.fault) << 8,
    )
    ft = FeedbackTime(0xCAFE, 0xDEAD_BEEF, 200, CardState.RUNNING)
    arb_id, data = encode(ft, 3)
    ok = ok and (arb_id, FEEDBACK_TIME_LAYOUT.unpack(data)) == (
        MessageId.FEEDBACK_TIME << 4 | 3,
        (ft.seq, ft.card_time_us, ft.boot_counter, int(ft.state)),
    )
    arb_id, data = encode(Sync(0xA55A), 3)
    ok = ok and (arb_id, data) == (MessageId.SYNC << 4 | 3, SYNC_LAYOUT.pack(0xA55A))
    cmd = Command(0x1234, 3, CommandMode.VELOCITY, -7_654_321)
    arb_id, data = encode(cmd, 3)
    ok = ok and (arb_id, data) == (
        MessageId.COMMAND << 4 | 3,
        COMMAND_LAYOUT.pack(cmd.seq, cmd.axis, int(cmd.mode), cmd.setpoint_micro),
    )
    if not ok:
        raise RuntimeError(
            "drivers.fastcodec hot-path layouts disagree with firmware_protocol.codec"
        )


check_fast_codecs()

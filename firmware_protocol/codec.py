"""Encode/decode protocol messages to/from classic CAN frames (PROTOCOL.md §2, §3).

``decode`` is on the hot path (about six frames per 5 ms cycle), so it does a
single dict lookup from the function code to a precompiled ``struct.Struct``
and a short list of the fields that need a range/enum check; every other
field's range is already guaranteed by its struct format.

Both directions raise :class:`firmware_protocol.errors.ProtocolError` and
nothing else for bad input.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Final

from firmware_protocol.errors import ProtocolError
from firmware_protocol.messages import (
    AXIS_COUNT,
    AXIS_MASK_ALL,
    NODE_ID_MAX,
    NODE_ID_MIN,
    STATUS_RESERVED_MASK,
    WATCHDOG_TIMEOUT_MAX_MS,
    WATCHDOG_TIMEOUT_MIN_MS,
    Ack,
    AckResult,
    AxisEnable,
    AxisFeedback,
    CardHeartbeat,
    CardState,
    ClearFault,
    Command,
    CommandMode,
    EStop,
    FaultCode,
    FaultEvent,
    FeedbackTime,
    Hello,
    HelloReply,
    Homing,
    HostHeartbeat,
    Message,
    MessageId,
    SetWatchdog,
    StatusFlags,
    Sync,
)

__all__ = [
    "FUNCTION_MAX",
    "MAX_ARBITRATION_ID",
    "MAX_DLC",
    "can_id",
    "decode",
    "encode",
    "function_of",
    "split_id",
]

FUNCTION_MAX: Final = 0x7F
"""Largest 7-bit function code."""
MAX_ARBITRATION_ID: Final = 0x7FF
"""Largest 11-bit standard CAN id."""
MAX_DLC: Final = 8
"""Classic CAN payload limit, bytes."""

_U8: Final = (0, 0xFF)
_U16: Final = (0, 0xFFFF)
_U32: Final = (0, 0xFFFF_FFFF)
_I32: Final = (-(1 << 31), (1 << 31) - 1)


@dataclass(frozen=True, slots=True)
class _Field:
    """One payload field: its dataclass attribute, valid range and, for enum
    fields, the lookup from raw value to enum member."""

    name: str
    lo: int
    hi: int
    table: Mapping[int, Any] | None = None
    #: True when the struct format alone does not guarantee validity on decode
    needs_decode_check: bool = False

    def check_decoded(self, value: int, owner: str) -> Any:
        """Return the field value as held by the dataclass, or raise."""
        if self.table is not None:
            member = self.table.get(value)
            if member is None:
                raise ProtocolError(f"{owner}.{self.name}: invalid value {value}")
            return member
        if not self.lo <= value <= self.hi:
            raise ProtocolError(f"{owner}.{self.name}: {value} outside {self.lo}..{self.hi}")
        return value

    def check_encoded(self, value: object, owner: str) -> int:
        """Validate a field about to be packed; returns it as an int."""
        if not isinstance(value, int):
            raise ProtocolError(f"{owner}.{self.name}: expected int, got {type(value).__name__}")
        if not self.lo <= value <= self.hi:
            raise ProtocolError(f"{owner}.{self.name}: {value} outside {self.lo}..{self.hi}")
        if self.table is not None and value not in self.table:
            raise ProtocolError(f"{owner}.{self.name}: invalid value {value}")
        return int(value)


def _plain(name: str, bounds: tuple[int, int]) -> _Field:
    return _Field(name, bounds[0], bounds[1])


def _ranged(name: str, lo: int, hi: int) -> _Field:
    return _Field(name, lo, hi, needs_decode_check=True)


def _enum(name: str, enum_type: type[IntEnum]) -> _Field:
    table = {int(m): m for m in enum_type}
    return _Field(name, 0, 0xFF, table, needs_decode_check=True)


def _status(name: str) -> _Field:
    # Every 6-bit combination is a valid flag set; bits 6, 7 are reserved.
    valid = [v for v in range(256) if not v & STATUS_RESERVED_MASK]
    table = {v: StatusFlags(v) for v in valid}
    return _Field(name, 0, max(valid), table, needs_decode_check=True)


@dataclass(frozen=True, slots=True)
class _Layout:
    """One message's payload: its class, function code, struct and fields (the fields
    whose decoded value needs a range or table check, by position, in ``checked``)."""

    # (a docstring of its own: without one, dataclass makes one from inspect.signature)
    cls: type[Any]
    function: int
    struct: struct.Struct
    fields: tuple[_Field, ...]
    checked: tuple[tuple[int, _Field], ...]


def _layout(cls: type[Any], fmt: str, *fields: _Field) -> _Layout:
    s = struct.Struct(fmt)
    # The DLC in the message class is the table of PROTOCOL.md §3; keep in step.
    if s.size != cls.DLC or s.size > MAX_DLC:
        raise AssertionError(f"{cls.__name__}: struct size {s.size} != DLC {cls.DLC}")
    checked = tuple((i, f) for i, f in enumerate(fields) if f.needs_decode_check)
    return _Layout(cls, int(cls.MESSAGE_ID), s, fields, checked)


_AXIS: Final = _ranged("axis", 0, AXIS_COUNT - 1)

# Payload layouts, all little-endian. AxisFeedback's axis is not in the payload
# (it is function - 0x10), so its field list starts at ``count``.
_LAYOUTS: Final[tuple[_Layout, ...]] = (
    # PROTOCOL.md §3.1 EStop: reason u8
    _layout(EStop, "<B", _plain("reason", _U8)),
    # PROTOCOL.md §3.2 Sync: seq u16
    _layout(Sync, "<H", _plain("seq", _U16)),
    # PROTOCOL.md §3.3 FaultEvent: axis u8, fault u8, card_time_us u32
    _layout(
        FaultEvent,
        "<BBI",
        _AXIS,
        _enum("fault", FaultCode),
        _plain("card_time_us", _U32),
    ),
    # PROTOCOL.md §3.4 AxisFeedback: count i32, seq u16, status u8, fault u8
    _layout(
        AxisFeedback,
        "<iHBB",
        _plain("count", _I32),
        _plain("seq", _U16),
        _status("status"),
        _enum("fault", FaultCode),
    ),
    # PROTOCOL.md §3.5 FeedbackTime: seq u16, card_time_us u32, boot_counter u8, state u8
    _layout(
        FeedbackTime,
        "<HIBB",
        _plain("seq", _U16),
        _plain("card_time_us", _U32),
        _plain("boot_counter", _U8),
        _enum("state", CardState),
    ),
    # PROTOCOL.md §3.6 Command: seq u16, axis u8, mode u8, setpoint_micro i32
    _layout(
        Command,
        "<HBBi",
        _plain("seq", _U16),
        _AXIS,
        _enum("mode", CommandMode),
        _plain("setpoint_micro", _I32),
    ),
    # PROTOCOL.md §3.7 Hello: proto_major u8, proto_minor u8
    _layout(Hello, "<BB", _plain("proto_major", _U8), _plain("proto_minor", _U8)),
    # PROTOCOL.md §3.8 HelloReply: 7 x u8
    _layout(
        HelloReply,
        "<BBBBBBB",
        _plain("proto_major", _U8),
        _plain("proto_minor", _U8),
        _plain("fw_major", _U8),
        _plain("fw_minor", _U8),
        _plain("fw_patch", _U8),
        _plain("axis_count", _U8),
        _plain("boot_counter", _U8),
    ),
    # PROTOCOL.md §3.9 AxisEnable: axis_mask u8 (bits 0..3), enable u8 (0/1)
    _layout(
        AxisEnable,
        "<BB",
        _ranged("axis_mask", 0, AXIS_MASK_ALL),
        _ranged("enable", 0, 1),
    ),
    # PROTOCOL.md §3.10 ClearFault: axis_mask u8 (bits 0..3)
    _layout(ClearFault, "<B", _ranged("axis_mask", 0, AXIS_MASK_ALL)),
    # PROTOCOL.md §3.11 SetWatchdog: timeout_ms u16 (10..60000)
    _layout(
        SetWatchdog,
        "<H",
        _ranged("timeout_ms", WATCHDOG_TIMEOUT_MIN_MS, WATCHDOG_TIMEOUT_MAX_MS),
    ),
    # PROTOCOL.md §3.12 Ack: function u8 (0..0x7F), result u8, detail u16
    _layout(
        Ack,
        "<BBH",
        _ranged("function", 0, FUNCTION_MAX),
        _enum("result", AckResult),
        _plain("detail", _U16),
    ),
    # PROTOCOL.md §3.13 Homing: axis_mask u8 (bits 0..3), on u8 (0/1)
    _layout(
        Homing,
        "<BB",
        _ranged("axis_mask", 0, AXIS_MASK_ALL),
        _ranged("on", 0, 1),
    ),
    # PROTOCOL.md §3.14 HostHeartbeat: counter u8
    _layout(HostHeartbeat, "<B", _plain("counter", _U8)),
    # PROTOCOL.md §3.15 CardHeartbeat: counter u8, state u8, fault_mask u8, boot_counter u8
    _layout(
        CardHeartbeat,
        "<BBBB",
        _plain("counter", _U8),
        _enum("state", CardState),
        _ranged("fault_mask", 0, AXIS_MASK_ALL),
        _plain("boot_counter", _U8),
    ),
)

_ENCODERS: Final[dict[type[Any], _Layout]] = {lay.cls: lay for lay in _LAYOUTS}


def _build_decoders() -> dict[int, tuple[_Layout, tuple[int, ...]]]:
    table: dict[int, tuple[_Layout, tuple[int, ...]]] = {}
    for lay in _LAYOUTS:
        if lay.cls is AxisFeedback:
            for axis in range(AXIS_COUNT):
                table[lay.function + axis] = (lay, (axis,))
        else:
            table[lay.function] = (lay, ())
    if set(table) != {int(m) for m in MessageId}:
        raise AssertionError("decoder table and MessageId disagree")
    return table


# function code -> (layout, leading constructor args taken from the id)
_DECODERS: Final = _build_decoders()


def can_id(function: MessageId | int, node_id: int) -> int:
    """11-bit CAN id ``(function << 4) | node_id`` (PROTOCOL.md §2).

    Raises:
        ProtocolError: ``function`` outside 0..0x7F or ``node_id`` outside 1..15.
    """
    if not isinstance(function, int) or not 0 <= function <= FUNCTION_MAX:
        raise ProtocolError(f"function code {function!r} outside 0..0x7F")
    if not isinstance(node_id, int) or not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        raise ProtocolError(f"node id {node_id!r} outside {NODE_ID_MIN}..{NODE_ID_MAX}")
    return (int(function) << 4) | int(node_id)


def split_id(arbitration_id: int) -> tuple[int, int]:
    """Split an 11-bit CAN id into ``(function, node_id)`` (PROTOCOL.md §2).

    Only the id range is checked here (node 0 and unknown functions are
    returned as is; :func:`decode` rejects them).

    Raises:
        ProtocolError: ``arbitration_id`` is not an int in 0..0x7FF.
    """
    if not isinstance(arbitration_id, int) or not 0 <= arbitration_id <= MAX_ARBITRATION_ID:
        raise ProtocolError(f"arbitration id {arbitration_id!r} is not an 11-bit id")
    return arbitration_id >> 4, arbitration_id & 0xF


def function_of(msg: Message) -> MessageId:
    """Function code a message is sent with (AxisFeedback: 0x10 + axis).

    Raises:
        ProtocolError: not a protocol message, or AxisFeedback axis outside 0..3.
    """
    if isinstance(msg, AxisFeedback):
        axis = _AXIS.check_encoded(msg.axis, "AxisFeedback")
        return MessageId(MessageId.AXIS_FEEDBACK_0 + axis)
    layout = _ENCODERS.get(type(msg))
    if layout is None:
        raise ProtocolError(f"not a protocol message: {type(msg).__name__}")
    return MessageId(layout.function)


def encode(msg: Message, node_id: int) -> tuple[int, bytes]:
    """Encode ``msg`` for card ``node_id`` into ``(arbitration_id, data)``.

    Enum fields may be given as the enum or a plain int.

    Raises:
        ProtocolError: not a protocol message, a field not an int or out of
            range (e.g. seq outside u16, setpoint outside i32, invalid enum,
            reserved status bits), or ``node_id`` outside 1..15.
    """
    layout = _ENCODERS.get(type(msg))
    if layout is None:
        raise ProtocolError(f"not a protocol message: {type(msg).__name__}")
    owner = layout.cls.__name__
    function = layout.function
    if layout.cls is AxisFeedback:
        function += _AXIS.check_encoded(msg.axis, owner)  # type: ignore[union-attr]
    values = [f.check_encoded(getattr(msg, f.name), owner) for f in layout.fields]
    return can_id(function, node_id), layout.struct.pack(*values)


def decode(arbitration_id: int, data: bytes | bytearray) -> tuple[int, Message]:
    """Decode one frame into ``(node_id, message)``; enum fields become enums.

    Raises:
        ProtocolError (and nothing else, whatever the input): id not an
            11-bit int, node id 0, unknown function code, payload length not
            the message's DLC, reserved status bits set, enum value unknown,
            or axis/mask/enable/timeout/function field out of range.
    """
    if not isinstance(arbitration_id, int) or not 0 <= arbitration_id <= MAX_ARBITRATION_ID:
        raise ProtocolError(f"arbitration id {arbitration_id!r} is not an 11-bit id")
    node_id = arbitration_id & 0xF
    if node_id == 0:
        raise ProtocolError(f"id 0x{arbitration_id:03X}: node id 0 is reserved")
    entry = _DECODERS.get(arbitration_id >> 4)
    if entry is None:
        raise ProtocolError(
            f"id 0x{arbitration_id:03X}: unknown function 0x{arbitration_id >> 4:02X}"
        )
    layout, prefix = entry
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"payload must be bytes, got {type(data).__name__}")
    if len(data) != layout.struct.size:
        raise ProtocolError(
            f"{layout.cls.__name__}: length {len(data)}, expected {layout.struct.size}"
        )
    try:
        values: list[Any] = list(layout.struct.unpack(data))
    except struct.error as err:  # e.g. a memoryview with a non-byte format
        raise ProtocolError(f"{layout.cls.__name__}: cannot unpack payload") from err
    for index, field in layout.checked:
        values[index] = field.check_decoded(values[index], layout.cls.__name__)
    msg: Message = layout.cls(*prefix, *values)
    return node_id, msg

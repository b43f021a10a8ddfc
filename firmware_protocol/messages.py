"""Message types, enums and constants of the motion card's CAN protocol (v1).

Every message is a frozen dataclass that knows its function code
(``MESSAGE_ID``), its direction (``DIRECTION``) and its payload length
(``DLC``). The byte layouts live in :mod:`firmware_protocol.codec`; the
normative description is ``firmware_protocol/PROTOCOL.md`` (section numbers
are cited as "PROTOCOL.md §n").

Enum-typed fields hold the enum after :func:`firmware_protocol.codec.decode`;
:func:`firmware_protocol.codec.encode` also accepts a plain ``int`` there.
Constructing a message never validates (so it stays cheap); range checks are
done by ``encode`` and ``decode``, which raise
:class:`firmware_protocol.errors.ProtocolError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntEnum, IntFlag, unique
from typing import ClassVar, TypeAlias

__all__ = [
    "AXIS_COUNT",
    "AXIS_MASK_ALL",
    "BITRATE",
    "HOMING_SPEED_MAX_MICRO",
    "MESSAGE_TYPES",
    "NODE_ID_MAX",
    "NODE_ID_MIN",
    "PROTOCOL_VERSION",
    "SEQ_MODULO",
    "SETPOINT_SCALE",
    "STATUS_RESERVED_MASK",
    "WATCHDOG_TIMEOUT_MAX_MS",
    "WATCHDOG_TIMEOUT_MIN_MS",
    "Ack",
    "AckResult",
    "AxisEnable",
    "AxisFeedback",
    "CardHeartbeat",
    "CardState",
    "ClearFault",
    "Command",
    "CommandMode",
    "Direction",
    "EStop",
    "FaultCode",
    "FaultEvent",
    "FeedbackTime",
    "Hello",
    "HelloReply",
    "Homing",
    "HostHeartbeat",
    "Message",
    "MessageId",
    "SetWatchdog",
    "StatusFlags",
    "Sync",
]

# --- constants (PROTOCOL.md §1, §2, §3, §7) ----------------------------------

PROTOCOL_VERSION: tuple[int, int] = (1, 1)
"""(major, minor) spoken by this implementation. A major mismatch is refused; 1.1 adds
the homing mode (PROTOCOL.md §6.9)."""

HOMING_SPEED_MAX_MICRO: int = 100_000
"""In homing mode the card clamps velocity setpoints to this, 1e-6 m/s (0.1 m/s, §6.9)."""

SETPOINT_SCALE: float = 1e-6
"""SI value of one unit of ``Command.setpoint_micro`` (m/s^2 or m/s)."""

AXIS_COUNT: int = 4
"""Axes per card (0..3)."""

AXIS_MASK_ALL: int = (1 << AXIS_COUNT) - 1
"""Mask with every axis bit set (0x0F); higher bits are invalid."""

SEQ_MODULO: int = 1 << 16
"""``seq`` fields are u16: the wire carries ``k % SEQ_MODULO``."""

BITRATE: int = 1_000_000
"""Nominal CAN bit rate, bit/s."""

NODE_ID_MIN: int = 1
NODE_ID_MAX: int = 15
"""Valid node ids are 1..15; 0 is reserved (PROTOCOL.md §2)."""

WATCHDOG_TIMEOUT_MIN_MS: int = 10
WATCHDOG_TIMEOUT_MAX_MS: int = 60_000
"""Accepted range of ``SetWatchdog.timeout_ms``, milliseconds."""

STATUS_RESERVED_MASK: int = 0xC0
"""Bits 6 and 7 of ``AxisFeedback.status`` are reserved and must be 0."""


# --- enums (PROTOCOL.md §4) --------------------------------------------------


@unique
class MessageId(IntEnum):
    """7-bit function codes; the CAN id is ``(function << 4) | node_id``.

    Lower codes win arbitration, so ``ESTOP`` is the most urgent frame.
    """

    ESTOP = 0x01
    SYNC = 0x02
    FAULT_EVENT = 0x03
    AXIS_FEEDBACK_0 = 0x10
    AXIS_FEEDBACK_1 = 0x11
    AXIS_FEEDBACK_2 = 0x12
    AXIS_FEEDBACK_3 = 0x13
    FEEDBACK_TIME = 0x14
    COMMAND = 0x18
    HELLO = 0x20
    HELLO_REPLY = 0x21
    AXIS_ENABLE = 0x22
    CLEAR_FAULT = 0x23
    SET_WATCHDOG = 0x24
    ACK = 0x25
    HOMING = 0x26
    HOST_HEARTBEAT = 0x30
    CARD_HEARTBEAT = 0x31


@unique
class Direction(Enum):
    """Who transmits a message."""

    H2C = "host->card"
    C2H = "card->host"


class StatusFlags(IntFlag):
    """Per-axis status bits in ``AxisFeedback.status``; bits 6, 7 reserved (0)."""

    ENABLED = 1
    LIMIT_MIN = 2
    LIMIT_MAX = 4
    WATCHDOG = 8
    ESTOP = 16
    FAULT = 32


@unique
class FaultCode(IntEnum):
    """Latched fault of an axis (``NONE`` when healthy)."""

    NONE = 0
    WATCHDOG = 1
    LIMIT_MIN = 2
    LIMIT_MAX = 3
    ESTOP = 4
    DRIVE = 5
    BUS = 6
    REBOOT = 7


@unique
class CardState(IntEnum):
    """Card-level state machine (PROTOCOL.md §6)."""

    BOOT = 0
    READY = 1
    RUNNING = 2
    FAULT = 3


@unique
class CommandMode(IntEnum):
    """Meaning of ``Command.setpoint_micro``: 1e-6 m/s^2 or 1e-6 m/s."""

    ACCELERATION = 0
    VELOCITY = 1


@unique
class AckResult(IntEnum):
    """Outcome reported by ``Ack`` for a host request."""

    OK = 0
    REJECTED = 1
    BAD_ARGUMENT = 2
    FAULT_ACTIVE = 3


# --- messages (PROTOCOL.md §3) -----------------------------------------------


@dataclass(frozen=True, slots=True)
class EStop:
    """Emergency stop (PROTOCOL.md §3.1): disables all axes, latches ESTOP.

    ``reason`` is a free u8 for logging (0 = unspecified).
    """

    MESSAGE_ID: ClassVar[MessageId] = MessageId.ESTOP
    DIRECTION: ClassVar[Direction] = Direction.H2C
    DLC: ClassVar[int] = 1

    reason: int = 0


@dataclass(frozen=True, slots=True)
class Sync:
    """Start of a control cycle (PROTOCOL.md §3.2): the card latches encoders.

    ``seq`` is the cycle number modulo ``SEQ_MODULO``.
    """

    MESSAGE_ID: ClassVar[MessageId] = MessageId.SYNC
    DIRECTION: ClassVar[Direction] = Direction.H2C
    DLC: ClassVar[int] = 2

    seq: int


@dataclass(frozen=True, slots=True)
class FaultEvent:
    """A fault was latched on ``axis`` at ``card_time_us`` (µs, u32, wraps)
    (PROTOCOL.md §3.3)."""

    MESSAGE_ID: ClassVar[MessageId] = MessageId.FAULT_EVENT
    DIRECTION: ClassVar[Direction] = Direction.C2H
    DLC: ClassVar[int] = 6

    axis: int
    fault: FaultCode
    card_time_us: int


@dataclass(frozen=True, slots=True)
class AxisFeedback:
    """Encoder count latched at the SYNC ``seq`` (PROTOCOL.md §3.4).

    The axis is not in the payload: it is the function code minus 0x10.
    ``count`` is a raw i32 encoder count that wraps (PROTOCOL.md §7).
    """

    MESSAGE_ID: ClassVar[MessageId] = MessageId.AXIS_FEEDBACK_0
    DIRECTION: ClassVar[Direction] = Direction.C2H
    DLC: ClassVar[int] = 8

    axis: int
    count: int
    seq: int
    status: StatusFlags
    fault: FaultCode


@dataclass(frozen=True, slots=True)
class FeedbackTime:
    """Closes the feedback set of ``seq`` (PROTOCOL.md §3.5).

    ``card_time_us`` is the card clock (µs, u32, wraps) at the latch instant.
    """

    MESSAGE_ID: ClassVar[MessageId] = MessageId.FEEDBACK_TIME
    DIRECTION: ClassVar[Direction] = Direction.C2H
    DLC: ClassVar[int] = 8

    seq: int
    card_time_us: int
    boot_counter: int
    state: CardState


@dataclass(frozen=True, slots=True)
class Command:
    """Setpoint for one axis answering the SYNC ``seq`` (PROTOCOL.md §3.6).

    ``setpoint_micro`` is an i32 in 1e-6 m/s^2 (``ACCELERATION``) or
    1e-6 m/s (``VELOCITY``); multiply by ``SETPOINT_SCALE`` for SI.
    """

    MESSAGE_ID: ClassVar[MessageId] = MessageId.COMMAND
    DIRECTION: ClassVar[Direction] = Direction.H2C
    DLC: ClassVar[int] = 8

    seq: int
    axis: int
    mode: CommandMode
    setpoint_micro: int


@dataclass(frozen=True, slots=True)
class Hello:
    """Handshake request carrying the host's protocol version (PROTOCOL.md §3.7)."""

    MESSAGE_ID: ClassVar[MessageId] = MessageId.HELLO
    DIRECTION: ClassVar[Direction] = Direction.H2C
    DLC: ClassVar[int] = 2

    proto_major: int = PROTOCOL_VERSION[0]
    proto_minor: int = PROTOCOL_VERSION[1]


@dataclass(frozen=True, slots=True)
class HelloReply:
    """Handshake answer: card protocol/firmware versions (PROTOCOL.md §3.8)."""

    MESSAGE_ID: ClassVar[MessageId] = MessageId.HELLO_REPLY
    DIRECTION: ClassVar[Direction] = Direction.C2H
    DLC: ClassVar[int] = 7

    proto_major: int
    proto_minor: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    axis_count: int
    boot_counter: int


@dataclass(frozen=True, slots=True)
class AxisEnable:
    """Enable (``enable=1``) or disable (0) the axes in ``axis_mask`` (bits 0..3)
    (PROTOCOL.md §3.9)."""

    MESSAGE_ID: ClassVar[MessageId] = MessageId.AXIS_ENABLE
    DIRECTION: ClassVar[Direction] = Direction.H2C
    DLC: ClassVar[int] = 2

    axis_mask: int
    enable: int


@dataclass(frozen=True, slots=True)
class ClearFault:
    """Clear latched faults of the axes in ``axis_mask`` (PROTOCOL.md §3.10)."""

    MESSAGE_ID: ClassVar[MessageId] = MessageId.CLEAR_FAULT
    DIRECTION: ClassVar[Direction] = Direction.H2C
    DLC: ClassVar[int] = 1

    axis_mask: int


@dataclass(frozen=True, slots=True)
class SetWatchdog:
    """Command watchdog timeout, ms, 10..60000 (PROTOCOL.md §3.11)."""

    MESSAGE_ID: ClassVar[MessageId] = MessageId.SET_WATCHDOG
    DIRECTION: ClassVar[Direction] = Direction.H2C
    DLC: ClassVar[int] = 2

    timeout_ms: int


@dataclass(frozen=True, slots=True)
class Ack:
    """Answer to a host request (PROTOCOL.md §3.12).

    ``function`` is the acked function code as a plain int (0..0x7F; it is
    not required to be a known ``MessageId`` so that the card can reject
    unknown requests). ``detail`` is a u16 with result-specific meaning.
    """

    MESSAGE_ID: ClassVar[MessageId] = MessageId.ACK
    DIRECTION: ClassVar[Direction] = Direction.C2H
    DLC: ClassVar[int] = 4

    function: int
    result: AckResult
    detail: int = 0


@dataclass(frozen=True, slots=True)
class Homing:
    """Homing mode on (``on=1``) or off (0) for the axes in ``axis_mask`` (bits 0..3)
    (PROTOCOL.md §3.13, §6.9; protocol 1.1)."""

    MESSAGE_ID: ClassVar[MessageId] = MessageId.HOMING
    DIRECTION: ClassVar[Direction] = Direction.H2C
    DLC: ClassVar[int] = 2

    axis_mask: int
    on: int


@dataclass(frozen=True, slots=True)
class HostHeartbeat:
    """Host liveness, 10 Hz, ``counter`` u8 wraps (PROTOCOL.md §3.14)."""

    MESSAGE_ID: ClassVar[MessageId] = MessageId.HOST_HEARTBEAT
    DIRECTION: ClassVar[Direction] = Direction.H2C
    DLC: ClassVar[int] = 1

    counter: int


@dataclass(frozen=True, slots=True)
class CardHeartbeat:
    """Card liveness, 10 Hz (PROTOCOL.md §3.15).

    ``fault_mask`` has one bit per axis with a latched fault (bits 0..3).
    """

    MESSAGE_ID: ClassVar[MessageId] = MessageId.CARD_HEARTBEAT
    DIRECTION: ClassVar[Direction] = Direction.C2H
    DLC: ClassVar[int] = 4

    counter: int
    state: CardState
    fault_mask: int
    boot_counter: int


Message: TypeAlias = (
    EStop
    | Sync
    | FaultEvent
    | AxisFeedback
    | FeedbackTime
    | Command
    | Hello
    | HelloReply
    | AxisEnable
    | ClearFault
    | SetWatchdog
    | Ack
    | Homing
    | HostHeartbeat
    | CardHeartbeat
)
"""Any protocol message."""

MESSAGE_TYPES: tuple[type[Message], ...] = (
    EStop,
    Sync,
    FaultEvent,
    AxisFeedback,
    FeedbackTime,
    Command,
    Hello,
    HelloReply,
    AxisEnable,
    ClearFault,
    SetWatchdog,
    Ack,
    Homing,
    HostHeartbeat,
    CardHeartbeat,
)
"""Every message class, in function-code order."""

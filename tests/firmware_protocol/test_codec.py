"""Example-based tests of the codec: hand-computed frames, edge values, malformed input.

Expected bytes are written out by hand from PROTOCOL.md §3 (little-endian,
two's complement), not produced by the code under test.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest

import firmware_protocol as fp
from firmware_protocol import messages as m
from firmware_protocol.errors import CardError, ProtocolError

# (message, node_id, expected arbitration id, expected payload): worked by hand.
HAND_FRAMES: list[tuple[m.Message, int, int, bytes]] = [
    (m.EStop(reason=7), 1, 0x011, b"\x07"),
    (m.Sync(seq=0xBEEF), 2, 0x022, b"\xef\xbe"),
    (
        m.FaultEvent(axis=2, fault=m.FaultCode.LIMIT_MAX, card_time_us=0x01020304),
        1,
        0x031,
        bytes([0x02, 0x03, 0x04, 0x03, 0x02, 0x01]),
    ),
    (
        m.AxisFeedback(
            axis=3,
            count=-2,
            seq=0x0102,
            status=m.StatusFlags.ENABLED | m.StatusFlags.FAULT,
            fault=m.FaultCode.DRIVE,
        ),
        15,
        0x13F,  # (0x13 << 4) | 15
        bytes([0xFE, 0xFF, 0xFF, 0xFF, 0x02, 0x01, 0x21, 0x05]),
    ),
    (
        m.FeedbackTime(seq=1, card_time_us=0xFFFF_FFFF, boot_counter=9, state=m.CardState.RUNNING),
        1,
        0x141,
        bytes([0x01, 0x00, 0xFF, 0xFF, 0xFF, 0xFF, 0x09, 0x02]),
    ),
    (
        # -1 m/s^2 = -1_000_000 micro = 0xFFF0BDC0 (1_000_000 = 0x000F4240)
        m.Command(seq=0xFFFF, axis=0, mode=m.CommandMode.ACCELERATION, setpoint_micro=-1_000_000),
        1,
        0x181,
        bytes([0xFF, 0xFF, 0x00, 0x00, 0xC0, 0xBD, 0xF0, 0xFF]),
    ),
    (m.Hello(proto_major=1, proto_minor=0), 1, 0x201, b"\x01\x00"),
    (m.HelloReply(1, 0, 2, 3, 4, 4, 17), 1, 0x211, bytes([1, 0, 2, 3, 4, 4, 0x11])),
    (m.AxisEnable(axis_mask=0b0101, enable=1), 1, 0x221, b"\x05\x01"),
    (m.ClearFault(axis_mask=0x0F), 1, 0x231, b"\x0f"),
    (m.SetWatchdog(timeout_ms=100), 1, 0x241, b"\x64\x00"),
    (
        m.Ack(function=0x22, result=m.AckResult.FAULT_ACTIVE, detail=3),
        1,
        0x251,
        b"\x22\x03\x03\x00",
    ),
    (m.Homing(axis_mask=0b0001, on=1), 1, 0x261, b"\x01\x01"),
    (m.HostHeartbeat(counter=255), 1, 0x301, b"\xff"),
    (
        m.CardHeartbeat(counter=1, state=m.CardState.FAULT, fault_mask=0x0F, boot_counter=200),
        1,
        0x311,
        b"\x01\x03\x0f\xc8",
    ),
]


@pytest.mark.parametrize(("msg", "node", "arb_id", "data"), HAND_FRAMES)
def test_hand_computed_frames(msg: m.Message, node: int, arb_id: int, data: bytes) -> None:
    assert fp.encode(msg, node) == (arb_id, data)
    assert fp.decode(arb_id, data) == (node, msg)
    assert fp.decode(arb_id, bytearray(data)) == (node, msg)


def test_hand_frames_cover_every_message_type() -> None:
    assert {type(msg) for msg, *_ in HAND_FRAMES} == set(m.MESSAGE_TYPES)


# Min and max of every field, per message type.
EDGE_MESSAGES: list[m.Message] = [
    m.EStop(0),
    m.EStop(255),
    m.Sync(0),
    m.Sync(0xFFFF),
    m.FaultEvent(0, m.FaultCode.NONE, 0),
    m.FaultEvent(3, m.FaultCode.REBOOT, 0xFFFF_FFFF),
    *(m.AxisFeedback(axis, -(2**31), 0, m.StatusFlags(0), m.FaultCode.NONE) for axis in range(4)),
    *(
        m.AxisFeedback(axis, 2**31 - 1, 0xFFFF, m.StatusFlags(0x3F), m.FaultCode.REBOOT)
        for axis in range(4)
    ),
    m.FeedbackTime(0, 0, 0, m.CardState.BOOT),
    m.FeedbackTime(0xFFFF, 0xFFFF_FFFF, 255, m.CardState.FAULT),
    m.Command(0, 0, m.CommandMode.ACCELERATION, -(2**31)),
    m.Command(0xFFFF, 3, m.CommandMode.VELOCITY, 2**31 - 1),
    m.Command(7, 1, m.CommandMode.ACCELERATION, 0),
    m.Hello(0, 0),
    m.Hello(255, 255),
    m.HelloReply(0, 0, 0, 0, 0, 0, 0),
    m.HelloReply(255, 255, 255, 255, 255, 255, 255),
    m.AxisEnable(0, 0),
    m.AxisEnable(0x0F, 1),
    m.ClearFault(0),
    m.ClearFault(0x0F),
    m.SetWatchdog(10),
    m.SetWatchdog(60_000),
    m.Ack(0, m.AckResult.OK, 0),
    m.Ack(0x7F, m.AckResult.FAULT_ACTIVE, 0xFFFF),
    m.Homing(0, 0),
    m.Homing(0x0F, 1),
    m.HostHeartbeat(0),
    m.HostHeartbeat(255),
    m.CardHeartbeat(0, m.CardState.BOOT, 0, 0),
    m.CardHeartbeat(255, m.CardState.FAULT, 0x0F, 255),
]


@pytest.mark.parametrize("msg", EDGE_MESSAGES, ids=lambda msg: repr(msg))
@pytest.mark.parametrize("node", [1, 2, 15])
def test_round_trip_edge_values(msg: m.Message, node: int) -> None:
    arb_id, data = fp.encode(msg, node)
    assert len(data) == type(msg).DLC
    assert fp.split_id(arb_id) == (int(fp.function_of(msg)), node)
    assert fp.decode(arb_id, data) == (node, msg)


def test_decode_yields_enum_members_for_enum_fields() -> None:
    # Encode with plain ints: accepted, and decode converts to the enum types.
    arb_id, data = fp.encode(m.AxisFeedback(1, 5, 6, 0x21, 5), 1)  # type: ignore[arg-type]
    _, fb = fp.decode(arb_id, data)
    assert isinstance(fb, m.AxisFeedback)
    assert type(fb.status) is m.StatusFlags
    assert fb.status == m.StatusFlags.ENABLED | m.StatusFlags.FAULT
    assert type(fb.fault) is m.FaultCode and fb.fault is m.FaultCode.DRIVE
    _, cmd = fp.decode(*fp.encode(m.Command(1, 0, 1, 5), 1))  # type: ignore[arg-type]
    assert isinstance(cmd, m.Command) and cmd.mode is m.CommandMode.VELOCITY
    _, ack = fp.decode(*fp.encode(m.Ack(0x24, 2, 0), 1))  # type: ignore[arg-type]
    assert isinstance(ack, m.Ack) and ack.result is m.AckResult.BAD_ARGUMENT
    _, hb = fp.decode(*fp.encode(m.CardHeartbeat(0, 2, 0, 0), 1))  # type: ignore[arg-type]
    assert isinstance(hb, m.CardHeartbeat) and hb.state is m.CardState.RUNNING


def test_messages_are_frozen() -> None:
    msg = m.Sync(seq=1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.seq = 2  # type: ignore[misc]


# --- metadata --------------------------------------------------------------

TABLE: dict[type[m.Message], tuple[int, str, int, tuple[str, ...]]] = {
    # class: (function, direction, dlc, field names) -- the table of PROTOCOL.md §3
    m.EStop: (0x01, "H2C", 1, ("reason",)),
    m.Sync: (0x02, "H2C", 2, ("seq",)),
    m.FaultEvent: (0x03, "C2H", 6, ("axis", "fault", "card_time_us")),
    m.AxisFeedback: (0x10, "C2H", 8, ("axis", "count", "seq", "status", "fault")),
    m.FeedbackTime: (0x14, "C2H", 8, ("seq", "card_time_us", "boot_counter", "state")),
    m.Command: (0x18, "H2C", 8, ("seq", "axis", "mode", "setpoint_micro")),
    m.Hello: (0x20, "H2C", 2, ("proto_major", "proto_minor")),
    m.HelloReply: (
        0x21,
        "C2H",
        7,
        (
            "proto_major",
            "proto_minor",
            "fw_major",
            "fw_minor",
            "fw_patch",
            "axis_count",
            "boot_counter",
        ),
    ),
    m.AxisEnable: (0x22, "H2C", 2, ("axis_mask", "enable")),
    m.ClearFault: (0x23, "H2C", 1, ("axis_mask",)),
    m.SetWatchdog: (0x24, "H2C", 2, ("timeout_ms",)),
    m.Ack: (0x25, "C2H", 4, ("function", "result", "detail")),
    m.Homing: (0x26, "H2C", 2, ("axis_mask", "on")),
    m.HostHeartbeat: (0x30, "H2C", 1, ("counter",)),
    m.CardHeartbeat: (0x31, "C2H", 4, ("counter", "state", "fault_mask", "boot_counter")),
}


def test_message_metadata_matches_protocol_table() -> None:
    assert set(TABLE) == set(m.MESSAGE_TYPES)
    for cls, (fn, direction, dlc, names) in TABLE.items():
        assert int(cls.MESSAGE_ID) == fn, cls
        assert cls.DIRECTION is m.Direction[direction], cls
        assert cls.DLC == dlc, cls
        assert tuple(f.name for f in dataclasses.fields(cls)) == names, cls


def test_message_ids_enum() -> None:
    expected = {
        "ESTOP": 0x01,
        "SYNC": 0x02,
        "FAULT_EVENT": 0x03,
        "AXIS_FEEDBACK_0": 0x10,
        "AXIS_FEEDBACK_1": 0x11,
        "AXIS_FEEDBACK_2": 0x12,
        "AXIS_FEEDBACK_3": 0x13,
        "FEEDBACK_TIME": 0x14,
        "COMMAND": 0x18,
        "HELLO": 0x20,
        "HELLO_REPLY": 0x21,
        "AXIS_ENABLE": 0x22,
        "CLEAR_FAULT": 0x23,
        "SET_WATCHDOG": 0x24,
        "ACK": 0x25,
        "HOMING": 0x26,
        "HOST_HEARTBEAT": 0x30,
        "CARD_HEARTBEAT": 0x31,
    }
    assert {e.name: int(e) for e in m.MessageId} == expected
    # E-stop wins arbitration against every other frame of any node.
    estop_ids = [fp.can_id(m.MessageId.ESTOP, n) for n in range(1, 16)]
    others = [fp.can_id(f, n) for f in m.MessageId if f != m.MessageId.ESTOP for n in range(1, 16)]
    assert max(estop_ids) < min(others)


def test_enum_values() -> None:
    assert {e.name: int(e) for e in m.StatusFlags} == {
        "ENABLED": 1,
        "LIMIT_MIN": 2,
        "LIMIT_MAX": 4,
        "WATCHDOG": 8,
        "ESTOP": 16,
        "FAULT": 32,
    }
    assert [(e.name, int(e)) for e in m.FaultCode] == [
        ("NONE", 0),
        ("WATCHDOG", 1),
        ("LIMIT_MIN", 2),
        ("LIMIT_MAX", 3),
        ("ESTOP", 4),
        ("DRIVE", 5),
        ("BUS", 6),
        ("REBOOT", 7),
    ]
    assert [(e.name, int(e)) for e in m.CardState] == [
        ("BOOT", 0),
        ("READY", 1),
        ("RUNNING", 2),
        ("FAULT", 3),
    ]
    assert [(e.name, int(e)) for e in m.CommandMode] == [("ACCELERATION", 0), ("VELOCITY", 1)]
    assert [(e.name, int(e)) for e in m.AckResult] == [
        ("OK", 0),
        ("REJECTED", 1),
        ("BAD_ARGUMENT", 2),
        ("FAULT_ACTIVE", 3),
    ]


def test_constants() -> None:
    assert fp.PROTOCOL_VERSION == (1, 1)
    assert fp.SETPOINT_SCALE == 1e-6
    assert fp.AXIS_COUNT == 4
    assert fp.SEQ_MODULO == 65536
    assert fp.BITRATE == 1_000_000


def test_protocol_error_is_a_card_error() -> None:
    assert issubclass(ProtocolError, CardError)
    assert fp.ProtocolError is ProtocolError


# --- ids ---------------------------------------------------------------------


def test_can_id_and_split_id() -> None:
    assert fp.can_id(m.MessageId.COMMAND, 2) == 0x182
    assert fp.can_id(0x7F, 15) == 0x7FF
    assert fp.split_id(0x182) == (0x18, 2)
    assert fp.split_id(0x7FF) == (0x7F, 15)
    assert fp.split_id(0x010) == (0x01, 0)  # split_id only splits; decode rejects node 0
    for fn in range(0x80):
        for node in range(1, 16):
            assert fp.split_id(fp.can_id(fn, node)) == (fn, node)


@pytest.mark.parametrize(("function", "node"), [(0x80, 1), (-1, 1), (1, 0), (1, 16), (1, -1)])
def test_can_id_rejects_out_of_range(function: int, node: int) -> None:
    with pytest.raises(ProtocolError):
        fp.can_id(function, node)


@pytest.mark.parametrize("arb_id", [-1, 0x800, 1 << 29, "0x11", None, 1.0])
def test_split_id_rejects_non_11_bit(arb_id: Any) -> None:
    with pytest.raises(ProtocolError):
        fp.split_id(arb_id)


def test_two_cards_share_a_bus_without_collisions() -> None:
    ids_1 = {fp.can_id(f, 1) for f in m.MessageId}
    ids_2 = {fp.can_id(f, 2) for f in m.MessageId}
    assert not ids_1 & ids_2
    assert fp.decode(*fp.encode(m.Sync(3), 2)) == (2, m.Sync(3))


# --- malformed frames: decode --------------------------------------------------


def _valid_frame(cls: type[Any]) -> tuple[int, bytes]:
    msg = next(msg for msg, *_ in HAND_FRAMES if type(msg) is cls)
    return fp.encode(msg, 1)


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_decode_rejects_every_wrong_length(cls: type[Any]) -> None:
    arb_id, data = _valid_frame(cls)
    padded = data + bytes(16)
    for length in range(17):
        if length == cls.DLC:
            continue
        with pytest.raises(ProtocolError):
            fp.decode(arb_id, padded[:length])


def test_decode_rejects_every_unknown_function() -> None:
    known = {int(f) for f in m.MessageId}
    for fn in range(0x80):
        if fn in known:
            continue
        for length in (0, 1, 2, 8):
            with pytest.raises(ProtocolError):
                fp.decode((fn << 4) | 1, bytes(length))


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_decode_rejects_node_zero(cls: type[Any]) -> None:
    arb_id, data = _valid_frame(cls)
    with pytest.raises(ProtocolError):
        fp.decode(arb_id & ~0xF, data)


@pytest.mark.parametrize("arb_id", [-1, 0x800, 0x1811, 1 << 29, None, "0x021", 33.0])
def test_decode_rejects_bad_ids(arb_id: Any) -> None:
    with pytest.raises(ProtocolError):
        fp.decode(arb_id, b"\x00\x00")


@pytest.mark.parametrize("data", ["ab", [0, 0], None, 0, memoryview(bytes(8)).cast("i")])
def test_decode_rejects_non_bytes_payload(data: Any) -> None:
    with pytest.raises(ProtocolError):
        fp.decode(0x021, data)


def test_decode_accepts_memoryview_of_bytes() -> None:
    assert fp.decode(0x021, memoryview(b"\x05\x00")) == (1, m.Sync(5))  # type: ignore[arg-type]


# (arbitration id, payload) of node 1 with one field out of range.
BAD_FIELD_FRAMES = {
    "status bit 6": (0x101, bytes([0, 0, 0, 0, 0, 0, 0x40, 0])),
    "status bit 7": (0x111, bytes([0, 0, 0, 0, 0, 0, 0x81, 0])),
    "feedback fault 8": (0x121, bytes([0, 0, 0, 0, 0, 0, 0, 8])),
    "feedback fault 255": (0x131, bytes([0, 0, 0, 0, 0, 0, 0, 255])),
    "fault event axis 4": (0x031, bytes([4, 0, 0, 0, 0, 0])),
    "fault event fault 8": (0x031, bytes([0, 8, 0, 0, 0, 0])),
    "feedback time state 4": (0x141, bytes([0, 0, 0, 0, 0, 0, 0, 4])),
    "command axis 4": (0x181, bytes([0, 0, 4, 0, 0, 0, 0, 0])),
    "command axis 255": (0x181, bytes([0, 0, 255, 0, 0, 0, 0, 0])),
    "command mode 2": (0x181, bytes([0, 0, 0, 2, 0, 0, 0, 0])),
    "axis enable mask 0x10": (0x221, bytes([0x10, 1])),
    "axis enable mask 0xFF": (0x221, bytes([0xFF, 0])),
    "axis enable enable 2": (0x221, bytes([0x01, 2])),
    "clear fault mask 0x80": (0x231, bytes([0x80])),
    "watchdog 0 ms": (0x241, (0).to_bytes(2, "little")),
    "watchdog 9 ms": (0x241, (9).to_bytes(2, "little")),
    "watchdog 60001 ms": (0x241, (60_001).to_bytes(2, "little")),
    "watchdog 65535 ms": (0x241, (65_535).to_bytes(2, "little")),
    "ack function 0x80": (0x251, bytes([0x80, 0, 0, 0])),
    "ack result 4": (0x251, bytes([0x22, 4, 0, 0])),
    "card heartbeat state 4": (0x311, bytes([0, 4, 0, 0])),
    "card heartbeat fault mask 0x10": (0x311, bytes([0, 0, 0x10, 0])),
}


@pytest.mark.parametrize(("arb_id", "data"), BAD_FIELD_FRAMES.values(), ids=BAD_FIELD_FRAMES)
def test_decode_rejects_out_of_range_fields(arb_id: int, data: bytes) -> None:
    with pytest.raises(ProtocolError):
        fp.decode(arb_id, data)


def test_decode_accepts_boundary_of_each_checked_field() -> None:
    # The in-range neighbour of each rejected value decodes, so the checks are tight.
    assert fp.decode(0x241, (10).to_bytes(2, "little"))[1] == m.SetWatchdog(10)
    assert fp.decode(0x241, (60_000).to_bytes(2, "little"))[1] == m.SetWatchdog(60_000)
    assert fp.decode(0x221, bytes([0x0F, 1]))[1] == m.AxisEnable(0x0F, 1)
    assert fp.decode(0x251, bytes([0x7F, 3, 0, 0]))[1] == m.Ack(0x7F, m.AckResult.FAULT_ACTIVE)
    status = fp.decode(0x101, bytes([0, 0, 0, 0, 0, 0, 0x3F, 7]))[1]
    assert isinstance(status, m.AxisFeedback) and status.status == m.StatusFlags(0x3F)


# --- encode errors ---------------------------------------------------------------

BAD_MESSAGES: dict[str, Any] = {
    "setpoint above i32": m.Command(0, 0, m.CommandMode.ACCELERATION, 2**31),
    "setpoint below i32": m.Command(0, 0, m.CommandMode.ACCELERATION, -(2**31) - 1),
    "setpoint float": m.Command(0, 0, m.CommandMode.ACCELERATION, 1.5),  # type: ignore[arg-type]
    "seq above u16": m.Sync(0x10000),
    "seq negative": m.Sync(-1),
    "command seq above u16": m.Command(0x10000, 0, m.CommandMode.VELOCITY, 0),
    "command axis 4": m.Command(0, 4, m.CommandMode.VELOCITY, 0),
    "command mode 2": m.Command(0, 0, 2, 0),  # type: ignore[arg-type]
    "feedback axis 4": m.AxisFeedback(4, 0, 0, m.StatusFlags(0), m.FaultCode.NONE),
    "feedback axis -1": m.AxisFeedback(-1, 0, 0, m.StatusFlags(0), m.FaultCode.NONE),
    "feedback count above i32": m.AxisFeedback(0, 2**31, 0, m.StatusFlags(0), m.FaultCode.NONE),
    "feedback reserved status": m.AxisFeedback(0, 0, 0, 0x40, m.FaultCode.NONE),  # type: ignore[arg-type]
    "feedback fault 8": m.AxisFeedback(0, 0, 0, m.StatusFlags(0), 8),  # type: ignore[arg-type]
    "time above u32": m.FeedbackTime(0, 2**32, 0, m.CardState.BOOT),
    "boot counter 256": m.FeedbackTime(0, 0, 256, m.CardState.BOOT),
    "state 4": m.CardHeartbeat(0, 4, 0, 0),  # type: ignore[arg-type]
    "mask 0x10": m.AxisEnable(0x10, 1),
    "enable 2": m.AxisEnable(1, 2),
    "clear mask 0x10": m.ClearFault(0x10),
    "watchdog 9": m.SetWatchdog(9),
    "watchdog 60001": m.SetWatchdog(60_001),
    "ack function 0x80": m.Ack(0x80, m.AckResult.OK),
    "ack result 4": m.Ack(0x22, 4),  # type: ignore[arg-type]
    "detail above u16": m.Ack(0x22, m.AckResult.OK, 0x10000),
    "heartbeat 256": m.HostHeartbeat(256),
    "hello none": m.Hello(None, 0),  # type: ignore[arg-type]
    "reply axis count 256": m.HelloReply(1, 0, 0, 0, 0, 256, 0),
    "not a message": object(),
    "not a message (tuple)": (1, 2),
}


@pytest.mark.parametrize("msg", BAD_MESSAGES.values(), ids=BAD_MESSAGES)
def test_encode_rejects_out_of_range_fields(msg: Any) -> None:
    with pytest.raises(ProtocolError):
        fp.encode(msg, 1)


@pytest.mark.parametrize("node", [0, 16, -1, None, 1.0])
def test_encode_rejects_bad_node_id(node: Any) -> None:
    with pytest.raises(ProtocolError):
        fp.encode(m.Sync(1), node)


def test_function_of() -> None:
    assert fp.function_of(m.Sync(0)) is m.MessageId.SYNC
    for axis in range(4):
        msg = m.AxisFeedback(axis, 0, 0, m.StatusFlags(0), m.FaultCode.NONE)
        assert int(fp.function_of(msg)) == 0x10 + axis
    with pytest.raises(ProtocolError):
        fp.function_of(object())  # type: ignore[arg-type]

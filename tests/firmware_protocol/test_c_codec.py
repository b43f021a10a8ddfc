"""The C codec (firmware_protocol/c/hil_protocol.c) agrees with the Python reference.

Built with the system C compiler into a temporary directory and loaded with ctypes:
messages packed by C are unpacked by :mod:`firmware_protocol` and the other way round,
C rejects exactly the frames and field values that Python rejects, every frame is the
DBC's, and COBS, CRC-16 and the streaming deframer agree with
:mod:`firmware_protocol.serial_framing`. Skipped (with the reason) only where no C
compiler exists.
"""

from __future__ import annotations

import ctypes
import dataclasses
import random
from pathlib import Path
from typing import Any

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol import c_build
from firmware_protocol import messages as m
from firmware_protocol import serial_framing as sf
from tests.firmware_protocol.test_dbc import DBC_PATH, dbc_name, from_signals, to_signals
from tests.firmware_protocol.test_properties import STRATEGIES, message_strategy

u8, u16, u32, i32 = ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint32, ctypes.c_int32

HIL_OK = 0
ERR_ID, ERR_NODE, ERR_FUNCTION, ERR_LENGTH, ERR_RANGE = -1, -2, -3, -4, -5
SERIAL_OVERSIZE, SERIAL_COBS, SERIAL_MALFORMED, SERIAL_CRC = -10, -11, -12, -13


class CFrame(ctypes.Structure):
    _fields_ = [("id", u16), ("dlc", u8), ("data", u8 * 8)]


def _struct(name: str, fields: list[tuple[str, Any]]) -> type[ctypes.Structure]:
    return type(name, (ctypes.Structure,), {"_fields_": fields})


# Mirrors of the C message structs: the field names and order are the dataclasses'.
_C_TYPES: dict[type[Any], tuple[str, Any]] = {
    m.EStop: ("estop", [("reason", u8)]),
    m.Sync: ("sync", [("seq", u16)]),
    m.FaultEvent: ("fault_event", [("axis", u8), ("fault", u8), ("card_time_us", u32)]),
    m.AxisFeedback: (
        "axis_feedback",
        [("axis", u8), ("count", i32), ("seq", u16), ("status", u8), ("fault", u8)],
    ),
    m.FeedbackTime: (
        "feedback_time",
        [("seq", u16), ("card_time_us", u32), ("boot_counter", u8), ("state", u8)],
    ),
    m.Command: ("command", [("seq", u16), ("axis", u8), ("mode", u8), ("setpoint_micro", i32)]),
    m.Hello: ("hello", [("proto_major", u8), ("proto_minor", u8)]),
    m.HelloReply: (
        "hello_reply",
        [
            (n, u8)
            for n in (
                "proto_major",
                "proto_minor",
                "fw_major",
                "fw_minor",
                "fw_patch",
                "axis_count",
                "boot_counter",
            )
        ],
    ),
    m.AxisEnable: ("axis_enable", [("axis_mask", u8), ("enable", u8)]),
    m.ClearFault: ("clear_fault", [("axis_mask", u8)]),
    m.SetWatchdog: ("set_watchdog", [("timeout_ms", u16)]),
    m.Ack: ("ack", [("function", u8), ("result", u8), ("detail", u16)]),
    m.Homing: ("homing", [("axis_mask", u8), ("on", u8)]),
    m.HostHeartbeat: ("host_heartbeat", [("counter", u8)]),
    m.CardHeartbeat: (
        "card_heartbeat",
        [("counter", u8), ("state", u8), ("fault_mask", u8), ("boot_counter", u8)],
    ),
}
_STRUCTS = {cls: _struct(f"C{cls.__name__}", fields) for cls, (_, fields) in _C_TYPES.items()}


class CUnion(ctypes.Union):
    _fields_ = [(member, _STRUCTS[cls]) for cls, (member, _) in _C_TYPES.items()]


class CMsg(ctypes.Structure):
    _fields_ = [("function", u8), ("node_id", u8), ("u", CUnion)]


_CLASS_OF_FUNCTION = {
    int(cls.MESSAGE_ID): cls for cls in m.MESSAGE_TYPES if cls is not m.AxisFeedback
} | {0x10 + a: m.AxisFeedback for a in range(4)}


class CCodec:
    """The C codec behind a Python face."""

    def __init__(self, lib: ctypes.CDLL) -> None:
        self.lib = lib
        lib.hil_encode.argtypes = [ctypes.POINTER(CMsg), ctypes.POINTER(CFrame)]
        lib.hil_encode.restype = ctypes.c_int
        lib.hil_decode.argtypes = [ctypes.POINTER(CFrame), ctypes.POINTER(CMsg)]
        lib.hil_decode.restype = ctypes.c_int
        lib.hil_dlc_of.argtypes = [u8]
        lib.hil_dlc_of.restype = ctypes.c_int
        lib.hil_crc16.argtypes = [ctypes.c_char_p, ctypes.c_size_t, u16]
        lib.hil_crc16.restype = u16
        lib.hil_serial_encode.argtypes = [ctypes.POINTER(CFrame), ctypes.POINTER(u8)]
        lib.hil_serial_encode.restype = ctypes.c_size_t
        lib.hil_serial_decode.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.POINTER(CFrame)]
        lib.hil_serial_decode.restype = ctypes.c_int

    def encode_fields(self, cls: type[Any], values: dict[str, int], node: int) -> Any:
        """``(rc, (arb_id, data))`` of C's hil_encode for raw field values."""
        member, _ = _C_TYPES[cls]
        msg = CMsg()
        msg.function = int(cls.MESSAGE_ID)
        msg.node_id = node
        payload = getattr(msg.u, member)
        for name, value in values.items():
            setattr(payload, name, value)
        frame = CFrame()
        rc = self.lib.hil_encode(ctypes.byref(msg), ctypes.byref(frame))
        return rc, (frame.id, bytes(frame.data[: frame.dlc]))

    def encode(self, msg: m.Message, node: int) -> tuple[int, bytes]:
        values = {f.name: int(getattr(msg, f.name)) for f in dataclasses.fields(msg)}
        rc, frame = self.encode_fields(type(msg), values, node)
        assert rc == HIL_OK, (msg, rc)
        return frame

    def decode(self, arb_id: int, data: bytes) -> tuple[int, tuple[int, m.Message] | None]:
        frame = CFrame(arb_id, len(data), (u8 * 8)(*data[:8]))
        out = CMsg()
        rc = self.lib.hil_decode(ctypes.byref(frame), ctypes.byref(out))
        if rc != HIL_OK:
            return rc, None
        cls = _CLASS_OF_FUNCTION[out.function]
        member, fields = _C_TYPES[cls]
        payload = getattr(out.u, member)
        raw = {name: getattr(payload, name) for name, _ in fields}
        # Decoded messages hold enums (as firmware_protocol.decode makes them).
        py = fp.decode(*fp.encode(cls(**raw), out.node_id))[1]
        return rc, (out.node_id, py)

    def crc16(self, data: bytes, crc: int = 0xFFFF) -> int:
        return int(self.lib.hil_crc16(data, len(data), crc))

    def serial_encode(self, arb_id: int, data: bytes) -> bytes:
        frame = CFrame(arb_id, len(data), (u8 * 8)(*data[:8]))
        out = (u8 * 15)()
        n = self.lib.hil_serial_encode(ctypes.byref(frame), out)
        return bytes(out[:n])

    def serial_decode(self, segment: bytes) -> tuple[int, tuple[int, bytes] | None]:
        frame = CFrame()
        rc = self.lib.hil_serial_decode(segment, len(segment), ctypes.byref(frame))
        if rc != HIL_OK:
            return rc, None
        return rc, (frame.id, bytes(frame.data[: frame.dlc]))


@pytest.fixture(scope="module")
def codec(tmp_path_factory: pytest.TempPathFactory) -> CCodec:
    if c_build.find_compiler() is None:
        pytest.skip("no C compiler ($CC, cc, gcc or clang) on this machine")
    path = c_build.build_shared(
        tmp_path_factory.mktemp("c_codec"), sources=("hil_protocol.c",), werror=True
    )
    return CCodec(ctypes.CDLL(str(path)))


@pytest.fixture(scope="module")
def db() -> Any:
    return cantools.database.load_file(str(DBC_PATH))


# --- the codec ------------------------------------------------------------------------


def test_dlc_of_every_function(codec: CCodec) -> None:
    for function in range(0x80):
        cls = _CLASS_OF_FUNCTION.get(function)
        assert codec.lib.hil_dlc_of(function) == (cls.DLC if cls else -1), hex(function)


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msg=message_strategy, node=st.integers(1, 15))
def test_c_encode_equals_python_encode_and_round_trips(
    codec: CCodec, msg: m.Message, node: int
) -> None:
    frame = codec.encode(msg, node)
    assert frame == fp.encode(msg, node)
    assert fp.decode(*frame) == (node, fp.decode(*fp.encode(msg, node))[1])
    rc, got = codec.decode(*fp.encode(msg, node))
    assert rc == HIL_OK
    assert got == fp.decode(*fp.encode(msg, node))


KNOWN_FUNCTIONS = [int(f) for f in m.MessageId]
ARB_IDS = st.one_of(
    st.builds(lambda f, n: (f << 4) | n, st.sampled_from(KNOWN_FUNCTIONS), st.integers(0, 15)),
    st.integers(0, 0xFFFF),
)


def _python_decode(arb_id: int, data: bytes) -> tuple[int, m.Message] | None:
    try:
        return fp.decode(arb_id, data)
    except fp.ProtocolError:
        return None


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arb_id=ARB_IDS, data=st.binary(min_size=0, max_size=8))
def test_c_decode_accepts_and_rejects_what_python_does(
    codec: CCodec, arb_id: int, data: bytes
) -> None:
    rc, got = codec.decode(arb_id, data)
    assert got == _python_decode(arb_id, data)
    if got is None:
        # The first failing check, in the order firmware_protocol.decode applies them.
        function = (arb_id >> 4) & 0x7F
        expected = (
            ERR_ID
            if arb_id > 0x7FF
            else ERR_NODE
            if arb_id & 0xF == 0
            else ERR_FUNCTION
            if function not in _CLASS_OF_FUNCTION
            else ERR_LENGTH
            if len(data) != _CLASS_OF_FUNCTION[function].DLC
            else ERR_RANGE
        )
        assert rc == expected


def test_c_decode_rejects_a_dlc_beyond_8(codec: CCodec) -> None:
    frame = CFrame(fp.can_id(m.MessageId.COMMAND, 1), 9, (u8 * 8)())
    assert codec.lib.hil_decode(ctypes.byref(frame), ctypes.byref(CMsg())) == ERR_LENGTH


def _field_values(cls: type[Any]) -> st.SearchStrategy[dict[str, int]]:
    """Any value each field's C type can hold (so also the out-of-range ones)."""
    bounds = {u8: (0, 0xFF), u16: (0, 0xFFFF), u32: (0, 0xFFFF_FFFF), i32: (-(2**31), 2**31 - 1)}
    _, fields = _C_TYPES[cls]
    parts = {}
    for name, ctype in fields:
        lo, hi = bounds[ctype]
        # Mostly small values, where the interesting limits are.
        parts[name] = st.one_of(st.integers(lo, min(hi, 70_000)), st.integers(lo, hi))
    return st.fixed_dictionaries(parts)


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=st.data(),
    cls=st.sampled_from(list(_C_TYPES)),
    node=st.one_of(st.integers(0, 16), st.integers(0, 255)),
)
def test_c_encode_refuses_what_python_refuses(
    codec: CCodec, data: st.DataObject, cls: type[Any], node: int
) -> None:
    values = data.draw(_field_values(cls))
    rc, frame = codec.encode_fields(cls, values, node)
    try:
        expected = fp.encode(cls(**values), node)
    except fp.ProtocolError:
        expected = None
    if expected is None:
        assert rc in (ERR_NODE, ERR_RANGE)
        assert rc == (ERR_NODE if not 1 <= node <= 15 else ERR_RANGE)
    else:
        assert rc == HIL_OK and frame == expected


def test_c_encode_of_an_unknown_function_is_refused(codec: CCodec) -> None:
    for function in (0x00, 0x04, 0x15, 0x7F, 0xFF):
        msg = CMsg()
        msg.function = function
        msg.node_id = 1
        rc = codec.lib.hil_encode(ctypes.byref(msg), ctypes.byref(CFrame()))
        assert rc == ERR_FUNCTION, hex(function)


# --- the DBC --------------------------------------------------------------------------


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msg=message_strategy)
def test_every_c_frame_is_the_dbc_frame(codec: CCodec, db: Any, msg: m.Message) -> None:
    arb_id, data = codec.encode(msg, 1)
    dbc_msg = db.get_message_by_frame_id(arb_id)
    assert dbc_msg.name == dbc_name(msg)
    assert dbc_msg.length == len(data)
    raw = db.decode_message(arb_id, data, decode_choices=False, scaling=False)
    assert raw == to_signals(msg)
    # and what the DBC packs, C unpacks to the same message
    packed = dbc_msg.encode(to_signals(msg), scaling=False)
    rc, got = codec.decode(dbc_msg.frame_id, packed)
    assert rc == HIL_OK and got is not None
    assert got[1] == from_signals(dbc_msg.name, raw)


def test_every_message_type_is_mirrored() -> None:
    assert set(_C_TYPES) == set(m.MESSAGE_TYPES) == set(STRATEGIES)
    for cls, (_, fields) in _C_TYPES.items():
        assert [name for name, _ in fields] == [f.name for f in dataclasses.fields(cls)]


# --- CRC-16 and COBS ------------------------------------------------------------------


def test_crc_check_value_and_worked_example(codec: CCodec) -> None:
    assert codec.crc16(b"123456789") == sf.CRC16_CHECK == 0x29B1
    # PROTOCOL.md §9.2: Sync(seq=5) to node 1
    assert codec.serial_encode(0x021, b"\x05\x00") == bytes.fromhex("02 21 03 02 05 03 7C 22 00")


@settings(max_examples=500, deadline=None)
@given(data=st.binary(max_size=64), init=st.integers(0, 0xFFFF))
def test_crc_agrees_with_serial_framing(codec: CCodec, data: bytes, init: int) -> None:
    assert codec.crc16(data, init) == sf.crc16_ccitt_false(data, init)


FRAMES = st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8))


@settings(max_examples=800, deadline=None)
@given(frame=FRAMES)
def test_serial_encode_agrees_and_decodes_back(codec: CCodec, frame: tuple[int, bytes]) -> None:
    arb_id, data = frame
    wire = codec.serial_encode(arb_id, data)
    assert wire == sf.encode_frame(arb_id, data)
    assert len(wire) == sf.wire_size(len(data))
    assert codec.serial_decode(wire[:-1]) == (HIL_OK, (arb_id, data))


def test_serial_encode_refuses_bad_frames(codec: CCodec) -> None:
    assert codec.serial_encode(0x800, b"") == b""
    frame = CFrame(0x123, 9, (u8 * 8)())
    out = (u8 * 15)()
    assert codec.lib.hil_serial_encode(ctypes.byref(frame), out) == 0


_KIND_OF_RC = {
    SERIAL_OVERSIZE: "oversize",
    SERIAL_COBS: "COBS",
    SERIAL_MALFORMED: "malformed",
    SERIAL_CRC: "CRC",
}


def _mutated_segments() -> st.SearchStrategy[bytes]:
    """Valid encoded frames with bytes flipped, cut or glued on, and raw noise."""

    def mutate(wire: bytes, flips: list[tuple[int, int]], cut: int) -> bytes:
        seg = bytearray(wire[:-1])
        for pos, xor in flips:
            seg[pos % len(seg)] ^= xor
        return bytes(seg[: max(1, len(seg) - cut)])

    valid = FRAMES.map(lambda f: sf.encode_frame(*f))
    mutated = st.builds(
        mutate,
        valid,
        st.lists(st.tuples(st.integers(0, 20), st.integers(1, 255)), max_size=3),
        st.integers(0, 3),
    )
    return st.one_of(valid.map(lambda w: w[:-1]), mutated, st.binary(min_size=1, max_size=20))


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(segment=_mutated_segments())
def test_serial_decode_classifies_segments_as_serial_framing(codec: CCodec, segment: bytes) -> None:
    rc, got = codec.serial_decode(segment)
    if 0 in segment:
        # serial_framing never hands such a segment on: the deframer splits there.
        assert rc == (SERIAL_OVERSIZE if len(segment) > 14 else SERIAL_COBS)
        with pytest.raises(fp.ProtocolError):
            sf.decode_frame(segment + b"\x00")
        return
    expected = sf._decode_segment(segment)
    if isinstance(expected, sf._Bad):
        assert _KIND_OF_RC.get(rc) == expected.kind, (segment.hex(" "), rc, expected)
    else:
        assert (rc, got) == (HIL_OK, expected)


class CDeframer:
    """hil_deframer_t through ctypes, fed one byte at a time."""

    class _State(ctypes.Structure):
        _fields_ = [
            ("buf", u8 * 14),
            ("len", u8),
            ("hunting", u8),
            ("frames", u32),
            ("crc_errors", u32),
            ("cobs_errors", u32),
            ("oversize", u32),
            ("malformed", u32),
            ("bytes_dropped", u32),
        ]

    def __init__(self, lib: ctypes.CDLL) -> None:
        self.lib = lib
        self.state = self._State()
        lib.hil_deframer_init(ctypes.byref(self.state))
        lib.hil_deframer_push.argtypes = [ctypes.POINTER(self._State), u8, ctypes.POINTER(CFrame)]
        lib.hil_deframer_push.restype = ctypes.c_int

    def feed(self, chunk: bytes) -> list[tuple[int, bytes]]:
        out = []
        frame = CFrame()
        for byte in chunk:
            if self.lib.hil_deframer_push(ctypes.byref(self.state), byte, ctypes.byref(frame)):
                out.append((frame.id, bytes(frame.data[: frame.dlc])))
        return out

    def stats(self) -> sf.DeframerStats:
        s = self.state
        return sf.DeframerStats(
            frames=s.frames,
            crc_errors=s.crc_errors,
            cobs_errors=s.cobs_errors,
            oversize=s.oversize,
            malformed=s.malformed,
            bytes_dropped=s.bytes_dropped,
        )


STREAM_PARTS = st.one_of(
    FRAMES.map(lambda f: sf.encode_frame(*f)),
    _mutated_segments().map(lambda s: s + b"\x00"),
    st.binary(min_size=1, max_size=40),  # garbage, maybe without a delimiter
    st.just(b"\x00"),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(parts=st.lists(STREAM_PARTS, max_size=12), seed=st.integers(0, 2**32 - 1))
def test_deframer_agrees_with_serial_framing(codec: CCodec, parts: list[bytes], seed: int) -> None:
    stream = b"".join(parts) + b"\x00"  # end on a delimiter: both have judged everything
    deframer = CDeframer(codec.lib)
    got = deframer.feed(stream)
    reference = sf.Deframer(log_first=0, log_every=1_000_000)
    # The Python one in random chunks: its result must not depend on how bytes arrive.
    rng = random.Random(seed)
    expected: list[tuple[int, bytes]] = []
    pos = 0
    while pos < len(stream):
        n = rng.randint(1, 20)
        expected += reference.feed(stream[pos : pos + n])
        pos += n
    assert got == expected
    assert deframer.stats() == reference.stats
    assert deframer.state.len == 0


def test_deframer_buffer_is_bounded(codec: CCodec) -> None:
    deframer = CDeframer(codec.lib)
    assert deframer.feed(b"\x01" * 1000) == []
    assert deframer.state.len == 0 and deframer.state.hunting == 1
    good = sf.encode_frame(0x021, b"\x05\x00")
    assert deframer.feed(b"\x00" + good) == [(0x021, b"\x05\x00")]
    stats = deframer.stats()
    assert stats.oversize == 1 and stats.bytes_dropped == 1000 and stats.frames == 1


def test_sources_are_in_the_package() -> None:
    src = c_build.source_dir()
    assert (src / "hil_protocol.h").is_file() and (src / "hil_protocol.c").is_file()
    assert Path(fp.__file__).parent / "c" == src


def test_whole_firmware_builds_warning_free(tmp_path: Path) -> None:
    if c_build.find_compiler() is None:
        pytest.skip("no C compiler ($CC, cc, gcc or clang) on this machine")
    # codec and state machine, -Wall -Wextra -pedantic -Wconversion ... -Werror
    lib = ctypes.CDLL(str(c_build.build_shared(tmp_path, werror=True)))
    lib.hil_card_sizeof.restype = ctypes.c_size_t
    assert lib.hil_card_sizeof() > 0

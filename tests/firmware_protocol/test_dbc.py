"""Agreement between firmware_protocol/motion_card.dbc (node 1) and the codec.

Mapping conventions of the DBC:
* one DBC message per function code, so AxisFeedback is ``AxisFeedback0..3``
  and its ``axis`` comes from the message, not a signal;
* ``AxisFeedback.status`` is split into 1-bit signals (see STATUS_SIGNALS)
  plus a 2-bit ``status_reserved`` that must be 0;
* ``Command.setpoint_micro`` is multiplexed by ``mode``: ``accel_setpoint`` (m/s^2, mode 0)
  or ``velocity_setpoint`` (m/s, mode 1), both with factor 1e-6 (SI).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol import messages as m
from tests.firmware_protocol.test_properties import STRATEGIES, message_strategy

DBC_PATH = Path(fp.__file__).with_name("motion_card.dbc")
NODE = 1

STATUS_SIGNALS = {
    "enabled": m.StatusFlags.ENABLED,
    "limit_min": m.StatusFlags.LIMIT_MIN,
    "limit_max": m.StatusFlags.LIMIT_MAX,
    "watchdog": m.StatusFlags.WATCHDOG,
    "estop": m.StatusFlags.ESTOP,
    "fault_flag": m.StatusFlags.FAULT,
}

#: The Command's setpoint signal in each mode, with its unit.
SETPOINT_SIGNAL = {
    m.CommandMode.ACCELERATION: "accel_setpoint",
    m.CommandMode.VELOCITY: "velocity_setpoint",
}
SETPOINT_UNIT = {"accel_setpoint": "m/s^2", "velocity_setpoint": "m/s"}

ENUM_OF_SIGNAL: dict[tuple[type[Any], str], Any] = {
    (m.FaultEvent, "fault"): m.FaultCode,
    (m.AxisFeedback, "fault"): m.FaultCode,
    (m.FeedbackTime, "state"): m.CardState,
    (m.Command, "mode"): m.CommandMode,
    (m.Ack, "result"): m.AckResult,
    (m.Ack, "function"): m.MessageId,
    (m.CardHeartbeat, "state"): m.CardState,
}


@pytest.fixture(scope="module")
def db() -> Any:
    return cantools.database.load_file(str(DBC_PATH))


def dbc_name(msg: m.Message) -> str:
    if isinstance(msg, m.AxisFeedback):
        return f"AxisFeedback{msg.axis}"
    return type(msg).__name__


def to_signals(msg: m.Message) -> dict[str, int]:
    """Raw (unscaled) DBC signal values that represent ``msg``."""
    sig = {f.name: int(getattr(msg, f.name)) for f in dataclasses.fields(msg)}
    if isinstance(msg, m.AxisFeedback):
        del sig["axis"]
        status = sig.pop("status")
        for name, flag in STATUS_SIGNALS.items():
            sig[name] = int(bool(status & flag))
        sig["status_reserved"] = 0
    if isinstance(msg, m.Command):
        sig[SETPOINT_SIGNAL[m.CommandMode(msg.mode)]] = sig.pop("setpoint_micro")
    return sig


def from_signals(name: str, raw: dict[str, Any]) -> m.Message:
    """Build the message a DBC decode describes (the inverse of to_signals)."""
    sig: dict[str, Any] = {k: int(v) for k, v in raw.items()}
    if name.startswith("AxisFeedback"):
        assert sig.pop("status_reserved") == 0
        status = m.StatusFlags(0)
        for sname, flag in STATUS_SIGNALS.items():
            if sig.pop(sname):
                status |= flag
        return m.AxisFeedback(axis=int(name[-1]), status=status, **sig)
    cls = {c.__name__: c for c in m.MESSAGE_TYPES}[name]
    if cls is m.Command:
        sig["setpoint_micro"] = sig.pop(SETPOINT_SIGNAL[m.CommandMode(sig["mode"])])
    msg: m.Message = cls(**sig)
    return msg


def _codec_frames() -> list[tuple[str, int, type[Any]]]:
    frames: list[tuple[str, int, type[Any]]] = []
    for cls in m.MESSAGE_TYPES:
        if cls is m.AxisFeedback:
            frames += [(f"AxisFeedback{a}", 0x10 + a, cls) for a in range(4)]
        else:
            frames.append((cls.__name__, int(cls.MESSAGE_ID), cls))
    return frames


def test_dbc_has_exactly_the_codec_messages(db: Any) -> None:
    frames = _codec_frames()
    assert sorted(msg.name for msg in db.messages) == sorted(name for name, *_ in frames)
    assert len(frames) == len(m.MessageId)
    assert {node.name for node in db.nodes} == {"HOST", "CARD"}
    for name, function, cls in frames:
        dbc_msg = db.get_message_by_name(name)
        assert dbc_msg.frame_id == (function << 4) | NODE, name
        assert dbc_msg.frame_id == fp.can_id(function, NODE)
        assert not dbc_msg.is_extended_frame
        assert dbc_msg.length == cls.DLC, name
        sender, receiver = (
            ("HOST", "CARD") if cls.DIRECTION is m.Direction.H2C else ("CARD", "HOST")
        )
        assert dbc_msg.senders == [sender], name
        for signal in dbc_msg.signals:
            assert signal.byte_order == "little_endian", (name, signal.name)
            assert signal.receivers == [receiver], (name, signal.name)


def test_dbc_signals_cover_every_field(db: Any) -> None:
    for name, _function, cls in _codec_frames():
        names = {f.name for f in dataclasses.fields(cls)}
        if cls is m.AxisFeedback:
            names = (names - {"axis", "status"}) | set(STATUS_SIGNALS) | {"status_reserved"}
        if cls is m.Command:
            names = (names - {"setpoint_micro"}) | set(SETPOINT_SIGNAL.values())
        assert {s.name for s in db.get_message_by_name(name).signals} == names, name
        # No gaps or overlaps: the signals of each multiplexed layout tile the payload exactly.
        if cls is m.Command:
            layouts = [["seq", "axis", "mode", sig] for sig in SETPOINT_SIGNAL.values()]
        else:
            layouts = [[s.name for s in db.get_message_by_name(name).signals]]
        for layout in layouts:
            signals = [db.get_message_by_name(name).get_signal_by_name(n) for n in layout]
            bits = sorted(b for s in signals for b in range(s.start, s.start + s.length))
            assert bits == list(range(8 * cls.DLC)), (name, layout)


def test_dbc_signedness_and_scale(db: Any) -> None:
    signed = {("AxisFeedback", "count")} | {("Command", n) for n in SETPOINT_SIGNAL.values()}
    for dbc_msg in db.messages:
        base = "AxisFeedback" if dbc_msg.name.startswith("AxisFeedback") else dbc_msg.name
        for s in dbc_msg.signals:
            assert s.is_signed == ((base, s.name) in signed), (dbc_msg.name, s.name)
            setpoint = s.name in SETPOINT_SIGNAL.values()
            expected_scale = fp.SETPOINT_SCALE if setpoint else 1
            assert s.scale == pytest.approx(expected_scale), (dbc_msg.name, s.name)
            assert s.offset == 0


def test_dbc_value_tables_match_enums(db: Any) -> None:
    for name, _function, cls in _codec_frames():
        dbc_msg = db.get_message_by_name(name)
        for s in dbc_msg.signals:
            enum_type = ENUM_OF_SIGNAL.get((cls, s.name))
            if enum_type is None:
                assert not s.choices, (name, s.name)
                continue
            choices = {int(k): str(v) for k, v in s.choices.items()}
            assert choices == {int(e): e.name for e in enum_type}, (name, s.name)


@settings(max_examples=250, deadline=None)
@given(msg=message_strategy)
def test_codec_encode_agrees_with_dbc_decode(db: Any, msg: m.Message) -> None:
    arb_id, data = fp.encode(msg, NODE)
    dbc_msg = db.get_message_by_frame_id(arb_id)
    assert dbc_msg.name == dbc_name(msg)
    raw = db.decode_message(arb_id, data, decode_choices=False, scaling=False)
    assert raw == to_signals(msg)
    if isinstance(msg, m.Command):
        scaled = db.decode_message(arb_id, data, decode_choices=False)
        signal = SETPOINT_SIGNAL[m.CommandMode(msg.mode)]
        assert scaled[signal] == pytest.approx(msg.setpoint_micro * 1e-6, abs=1e-9)


@settings(max_examples=250, deadline=None)
@given(msg=message_strategy)
def test_dbc_encode_agrees_with_codec_decode(db: Any, msg: m.Message) -> None:
    name = dbc_name(msg)
    dbc_msg = db.get_message_by_name(name)
    data = dbc_msg.encode(to_signals(msg), scaling=False)
    node, got = fp.decode(dbc_msg.frame_id, data)
    assert node == NODE
    assert got == msg
    raw = db.decode_message(dbc_msg.frame_id, data, decode_choices=False, scaling=False)
    assert from_signals(name, raw) == msg


@settings(max_examples=100, deadline=None)
@given(setpoint_micro=st.integers(-(2**31), 2**31 - 1), mode=st.sampled_from(m.CommandMode))
def test_dbc_physical_setpoint_encodes_to_codec_micro_units(
    db: Any, setpoint_micro: int, mode: m.CommandMode
) -> None:
    # A tool working in SI (m/s^2 or m/s) through the DBC produces the codec's micro-units.
    dbc_msg = db.get_message_by_name("Command")
    signal = SETPOINT_SIGNAL[mode]
    data = dbc_msg.encode(
        {"seq": 1, "axis": 0, "mode": int(mode), signal: setpoint_micro * 1e-6}, strict=False
    )
    _, got = fp.decode(dbc_msg.frame_id, data)
    assert isinstance(got, m.Command)
    assert got.setpoint_micro == setpoint_micro
    assert got.mode == mode


def test_strategies_cover_every_dbc_message() -> None:
    assert set(STRATEGIES) == set(m.MESSAGE_TYPES)


#: The cyclic frames of PROTOCOL.md §6 and their period in ms: the SYNC set at 200 Hz (5 ms),
#: the heartbeats at 10 Hz (§6.7). Every other frame is sent on an event.
CYCLIC_MS = {
    "Sync": 5,
    "AxisFeedback0": 5,
    "AxisFeedback1": 5,
    "AxisFeedback2": 5,
    "AxisFeedback3": 5,
    "FeedbackTime": 5,
    "Command": 5,
    "HostHeartbeat": 100,
    "CardHeartbeat": 100,
}


def test_cantools_reads_cycle_times_and_send_types(db: Any) -> None:
    for dbc_msg in db.messages:
        if dbc_msg.name in CYCLIC_MS:
            assert dbc_msg.cycle_time == CYCLIC_MS[dbc_msg.name], dbc_msg.name
            assert dbc_msg.send_type == "Cyclic", dbc_msg.name
        else:
            assert dbc_msg.cycle_time is None, dbc_msg.name
            assert dbc_msg.send_type == "Event", dbc_msg.name


def test_cantools_reads_bus_type_and_baud_rate(db: Any) -> None:
    assert db.dbc.attributes["BusType"].value == "CAN"
    assert db.dbc.attributes["Baudrate"].value == fp.BITRATE


def test_command_setpoint_is_multiplexed_by_mode_with_a_unit_each(db: Any) -> None:
    cmd = db.get_message_by_name("Command")
    assert cmd.is_multiplexed()
    assert cmd.signal_tree == [
        "seq",
        "axis",
        {"mode": {0: ["accel_setpoint"], 1: ["velocity_setpoint"]}},
    ]
    for name, unit in SETPOINT_UNIT.items():
        assert cmd.get_signal_by_name(name).unit == unit


def test_canmatrix_reads_the_same_cycle_times() -> None:
    import canmatrix.formats

    matrices = canmatrix.formats.loadp_flat(str(DBC_PATH))
    got = {f.name: f.cycle_time for f in matrices.frames}
    assert {n: c for n, c in got.items() if c} == CYCLIC_MS
    assert matrices.frame_by_name("Command").is_complex_multiplexed is False
    assert matrices.frame_by_name("Command").is_multiplexed

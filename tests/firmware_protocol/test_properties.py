"""Property tests: decode never raises anything but ProtocolError, and round trips.

``message_strategy`` is also used by test_dbc.py.
"""

from __future__ import annotations

from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol import messages as m

U8 = st.integers(0, 0xFF)
U16 = st.integers(0, 0xFFFF)
U32 = st.integers(0, 0xFFFF_FFFF)
I32 = st.integers(-(2**31), 2**31 - 1)
AXIS = st.integers(0, 3)
MASK = st.integers(0, 0x0F)


def _enum_or_int(enum_type: Any) -> st.SearchStrategy[Any]:
    # encode accepts the enum or a plain int for enum fields
    members = st.sampled_from(list(enum_type))
    return st.one_of(members, members.map(int))


STATUS = st.integers(0, 0x3F).map(m.StatusFlags)
FAULT = _enum_or_int(m.FaultCode)
STATE = _enum_or_int(m.CardState)

STRATEGIES: dict[type[Any], st.SearchStrategy[Any]] = {
    m.EStop: st.builds(m.EStop, reason=U8),
    m.Sync: st.builds(m.Sync, seq=U16),
    m.FaultEvent: st.builds(m.FaultEvent, axis=AXIS, fault=FAULT, card_time_us=U32),
    m.AxisFeedback: st.builds(
        m.AxisFeedback, axis=AXIS, count=I32, seq=U16, status=STATUS, fault=FAULT
    ),
    m.FeedbackTime: st.builds(
        m.FeedbackTime, seq=U16, card_time_us=U32, boot_counter=U8, state=STATE
    ),
    m.Command: st.builds(
        m.Command,
        seq=U16,
        axis=AXIS,
        mode=_enum_or_int(m.CommandMode),
        setpoint_micro=I32,
    ),
    m.Hello: st.builds(m.Hello, proto_major=U8, proto_minor=U8),
    m.HelloReply: st.builds(
        m.HelloReply,
        proto_major=U8,
        proto_minor=U8,
        fw_major=U8,
        fw_minor=U8,
        fw_patch=U8,
        axis_count=U8,
        boot_counter=U8,
    ),
    m.AxisEnable: st.builds(m.AxisEnable, axis_mask=MASK, enable=st.integers(0, 1)),
    m.ClearFault: st.builds(m.ClearFault, axis_mask=MASK),
    m.SetWatchdog: st.builds(m.SetWatchdog, timeout_ms=st.integers(10, 60_000)),
    m.Ack: st.builds(
        m.Ack, function=st.integers(0, 0x7F), result=_enum_or_int(m.AckResult), detail=U16
    ),
    m.Homing: st.builds(m.Homing, axis_mask=MASK, on=st.integers(0, 1)),
    m.HostHeartbeat: st.builds(m.HostHeartbeat, counter=U8),
    m.CardHeartbeat: st.builds(
        m.CardHeartbeat, counter=U8, state=STATE, fault_mask=MASK, boot_counter=U8
    ),
}

message_strategy: st.SearchStrategy[Any] = st.one_of(*STRATEGIES.values())
NODE = st.integers(1, 15)

KNOWN_FUNCTIONS = [int(f) for f in m.MessageId]
# Ids biased towards known functions (all nodes including 0) so that the
# fuzzing reaches the field checks, plus arbitrary and out-of-range ints.
ARB_IDS = st.one_of(
    st.builds(lambda f, n: (f << 4) | n, st.sampled_from(KNOWN_FUNCTIONS), st.integers(0, 15)),
    st.integers(0, 0x7FF),
    st.integers(-(2**31), 2**31),
)
PAYLOADS = st.one_of(st.binary(min_size=0, max_size=8), st.binary(min_size=0, max_size=16))


def test_every_message_type_has_a_strategy() -> None:
    assert set(STRATEGIES) == set(m.MESSAGE_TYPES)


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arb_id=ARB_IDS, data=PAYLOADS, as_bytearray=st.booleans())
def test_decode_fuzz_only_raises_protocol_error(
    arb_id: int, data: bytes, as_bytearray: bool
) -> None:
    payload: bytes | bytearray = bytearray(data) if as_bytearray else data
    try:
        node, msg = fp.decode(arb_id, payload)
    except fp.ProtocolError:
        return
    assert 1 <= node <= 15
    assert type(msg) in m.MESSAGE_TYPES
    # Whatever decodes must re-encode to exactly the same frame.
    assert fp.encode(msg, node) == (arb_id, bytes(data))


@settings(max_examples=400, deadline=None)
@given(msg=message_strategy, node=NODE)
def test_round_trip_of_valid_messages(msg: m.Message, node: int) -> None:
    arb_id, data = fp.encode(msg, node)
    assert 0 <= arb_id <= 0x7FF
    assert len(data) == type(msg).DLC <= 8
    got_node, got = fp.decode(arb_id, data)
    assert got_node == node
    assert got == msg
    assert type(got) is type(msg)

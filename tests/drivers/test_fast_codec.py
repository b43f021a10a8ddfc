"""The driver's hot-path codecs must agree with firmware_protocol.codec exactly."""

from __future__ import annotations

from collections.abc import Iterator

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import wire
from drivers.can_card import CanCard
from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from firmware_protocol.errors import ProtocolError
from tests.drivers.conftest import AXES, new_channel

payloads = st.one_of(
    st.binary(min_size=8, max_size=8),
    st.binary(min_size=0, max_size=9),
    # valid-looking frames with every status/fault/state byte value
    st.builds(
        lambda head, a, b: head + bytes([a, b]),
        st.binary(min_size=6, max_size=6),
        st.integers(0, 255),
        st.integers(0, 255),
    ),
)


@settings(max_examples=300, deadline=None)
@given(payloads)
def test_axis_feedback_fast_path_matches_codec(data: bytes) -> None:
    fast = wire.fast_axis_feedback(data)
    try:
        _, msg = decode(0x121, data)
    except ProtocolError:
        assert fast is None
        return
    assert isinstance(msg, m.AxisFeedback)
    assert fast == (msg.count, msg.seq, int(msg.status), int(msg.fault))


@settings(max_examples=300, deadline=None)
@given(payloads)
def test_feedback_time_fast_path_matches_codec(data: bytes) -> None:
    fast = wire.fast_feedback_time(data)
    try:
        _, msg = decode(0x141, data)
    except ProtocolError:
        assert fast is None
        return
    assert isinstance(msg, m.FeedbackTime)
    assert fast == (msg.seq, msg.card_time_us, msg.boot_counter, msg.state)


@pytest.fixture(scope="module")
def tx_card() -> Iterator[tuple[CanCard, list[tuple[int, bytes]]]]:
    # Nobody listens on this channel: sends go nowhere, the tap sees them.
    frames: list[tuple[int, bytes]] = []
    card = CanCard(
        can.Bus(interface="virtual", channel=new_channel()),
        AXES,
        node_id=5,
        tap=lambda d, t, arb_id, data: frames.append((arb_id, data)),
        ack_timeout_s=0.001,
    )
    yield card, frames
    card.close()


@settings(max_examples=200, deadline=None)
@given(
    k=st.integers(0, 2**40),
    micro=st.integers(-(2**31), 2**31 - 1),
    axis=st.integers(0, 3),
    mode=st.sampled_from(list(m.CommandMode)),
)
def test_sync_and_command_fast_encode_match_codec(
    tx_card: tuple[CanCard, list[tuple[int, bytes]]],
    k: int,
    micro: int,
    axis: int,
    mode: m.CommandMode,
) -> None:
    card, frames = tx_card
    frames.clear()
    card.sync(k)
    card.command(k, micro * m.SETPOINT_SCALE, axis=axis, mode=mode)
    assert frames == [
        encode(m.Sync(k % m.SEQ_MODULO), 5),
        encode(m.Command(k % m.SEQ_MODULO, axis, mode, micro), 5),
    ]


def test_the_status_key_table_accepts_what_fast_axis_feedback_accepts() -> None:
    # every (status, fault) pair: one look-up of the u16 key read_feedback unpacks
    for key in range(1 << 16):
        data = wire.AXIS_FEEDBACK_LAYOUT.pack(-5, 9, key & 0xFF, key >> 8)
        assert wire.AXIS_FEEDBACK_KEYED.unpack(data) == (-5, 9, key)
        assert bool(wire.STATUS_KEY_VALID[key]) == (wire.fast_axis_feedback(data) is not None)


def test_the_feedback_a_cycle_builds_is_the_constructors() -> None:
    # FramedCard._assemble builds a cycle's Feedback as a plain slotted object turned into
    # one (drivers.framed._FeedbackSlots): the same type, fields, equality, hash and
    # frozenness as Feedback(...) makes.
    import dataclasses

    from drivers import framed
    from drivers.types import Feedback

    assert framed._CLASS_SWAP  # CPython: the layouts agree
    values = (9, 9, 0.045, (1, 2, 3, 4), (1, 2, 3, 4), (0.1, 0.2), (), 1, m.CardState.RUNNING, 2.0)
    made: object = framed._FeedbackSlots(*values)
    made.__class__ = Feedback
    ref = Feedback(*values)
    assert type(made) is Feedback and made == ref and hash(made) == hash(ref)
    assert dataclasses.astuple(made) == dataclasses.astuple(ref)
    with pytest.raises(dataclasses.FrozenInstanceError):
        made.k = 10  # type: ignore[attr-defined]

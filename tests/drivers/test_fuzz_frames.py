"""Fuzz: random CAN frames on a CanCard's bus while it reads feedback.

Whatever arrives (any id, standard or extended, remote, error and CAN FD frames, any
length and payload, well-formed frames of the wrong seq, heartbeats, fault events), the
driver raises nothing but its own errors (in practice: CardTimeout when the set is not
complete), never hangs, and still finds a complete, valid feedback set among the noise.
"""

from __future__ import annotations

import random
import struct
import time
from collections import deque
from collections.abc import Iterable
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.can_card import CanCard
from drivers.errors import CardTimeout, HilError
from drivers.types import Feedback
from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from firmware_protocol.errors import ProtocolError
from tests.drivers.conftest import AXES

NODE = 1
# read_feedback takes at most 64 frames past its deadline; a call is given at most this
# many frames, so a valid set among them is always reached.
MAX_FRAMES_PER_CALL = 48
# Not a timing assertion: a generous bound that only a hang (or a livelock) exceeds.
HANG_BOUND_S = 2.0


class ScriptBus(can.BusABC):
    """A bus whose receive side is a queue the test fills; what the card sends is kept."""

    def __init__(self) -> None:
        super().__init__(channel="fuzz")
        self.rx: deque[can.Message] = deque()
        self.sent: list[can.Message] = []
        self.channel_info = "fuzz"

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.rx:
            return self.rx.popleft(), False
        if timeout:
            time.sleep(min(timeout, 0.0005))  # BusABC.recv loops until the timeout
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)


def _message(
    arb_id: int,
    data: bytes,
    *,
    extended: bool = False,
    remote: bool = False,
    error: bool = False,
    fd: bool = False,
) -> can.Message:
    return can.Message(
        arbitration_id=arb_id,
        data=data,
        is_extended_id=extended,
        is_remote_frame=remote,
        is_error_frame=error,
        is_fd=fd,
        dlc=len(data),
        check=False,
    )


def _is_feedback_of(arb_id: int, data: bytes, seq: int) -> bool:
    """True if this frame is a well-formed feedback frame of our node with ``seq``."""
    try:
        node, msg = decode(arb_id, data)
    except ProtocolError:
        return False
    return node == NODE and isinstance(msg, m.AxisFeedback | m.FeedbackTime) and msg.seq == seq


def _valid_set(seq: int, counts: tuple[int, ...]) -> list[can.Message]:
    frames = [
        encode(
            m.AxisFeedback(axis, counts[axis], seq, m.StatusFlags.ENABLED, m.FaultCode.NONE), NODE
        )
        for axis in range(m.AXIS_COUNT)
    ]
    frames.append(encode(m.FeedbackTime(seq, 123_456, 7, m.CardState.RUNNING), NODE))
    return [_message(arb_id, data) for arb_id, data in frames]


_OWN_FUNCTIONS = [int(f) for f in m.MessageId]


def _random_frame(rng: random.Random, avoid_seq: int) -> can.Message:
    """Noise, weighted towards frames that reach deep into the decoder."""
    while True:
        roll = rng.random()
        n = rng.randrange(0, 9)
        data = bytes(rng.randrange(256) for _ in range(n))
        if roll < 0.05:
            return _message(rng.randrange(1 << 29), data, extended=True)
        if roll < 0.08:
            return _message(rng.randrange(0x800), b"", remote=True)
        if roll < 0.11:
            return _message(0, b"", error=True)
        if roll < 0.13:
            fd_data = bytes(rng.randrange(256) for _ in range(rng.choice((12, 16, 32, 64))))
            return _message(rng.randrange(0x800), fd_data, fd=True)
        if roll < 0.40:
            arb_id = rng.randrange(0x800)
        else:
            # our node's (or a neighbour's) function codes, with random or near-valid data
            node = NODE if rng.random() < 0.8 else rng.randrange(16)
            arb_id = rng.choice(_OWN_FUNCTIONS) << 4 | node
            if roll < 0.7:
                data = bytes(rng.randrange(256) for _ in range(8))
                if rng.random() < 0.5:
                    # a plausible AxisFeedback / FeedbackTime shape: small status/fault values
                    data = data[:6] + bytes([rng.randrange(64), rng.randrange(8)])
        if not _is_feedback_of(arb_id, data, avoid_seq):
            return _message(arb_id, data)


@pytest.fixture
def card() -> Any:
    bus = ScriptBus()
    card = CanCard(bus, AXES, node_id=NODE, ack_timeout_s=0.001)
    try:
        yield card
    finally:
        bus.rx.clear()
        card.close()


def _read(card: CanCard, k: int, timeout_s: float) -> Feedback | None:
    """read_feedback, allowing only the driver's own errors; a timeout gives None."""
    t0 = time.monotonic()
    try:
        fb = card.read_feedback(k, timeout_s)
    except CardTimeout:
        fb = None
    except HilError as err:  # the protocol's / card's own errors are allowed
        pytest.fail(f"read_feedback raised {type(err).__name__} (only CardTimeout expected): {err}")
    assert time.monotonic() - t0 < timeout_s + HANG_BOUND_S, "read_feedback hung"
    return fb


def _run_calls(card: CanCard, rng: random.Random, n_frames: int) -> tuple[int, int, int]:
    """Feed ``n_frames`` of noise over many read_feedback calls; return (sets, found,
    frames the card took off the bus)."""
    bus = card.bus
    assert isinstance(bus, ScriptBus)
    sent = 0
    k = 0
    sets = found = taken = 0
    while sent < n_frames:
        seq = k & 0xFFFF
        noise = [_random_frame(rng, seq) for _ in range(rng.randrange(0, MAX_FRAMES_PER_CALL - 5))]
        sent += len(noise)
        frames = list(noise)
        counts: tuple[int, ...] | None = None
        if rng.random() < 0.3:
            counts = tuple(rng.randrange(-(2**31), 2**31) for _ in range(m.AXIS_COUNT))
            at = rng.randrange(len(frames) + 1)
            frames[at:at] = _valid_set(seq, counts)
            sets += 1
        bus.rx.clear()
        bus.rx.extend(frames)
        fb = _read(card, k, rng.choice((0.0, 0.0, 0.0, 0.001)))
        taken += len(frames) - len(bus.rx)
        if counts is not None:
            assert fb is not None, f"valid set of k={k} lost among {len(noise)} noise frames"
            assert fb.raw_counts == counts and fb.seq == seq and fb.k == k
            assert fb.boot_counter == 7 and fb.state is m.CardState.RUNNING
            found += 1
        else:
            assert fb is None, "a feedback set was assembled from noise"
        k += rng.randrange(1, 3)
    return sets, found, taken


def test_seeded_noise_10k_frames(card: CanCard) -> None:
    sets, found, taken = _run_calls(card, random.Random(20240501), 10_000)
    assert sets > 50 and found == sets
    stats = card.stats
    # every frame taken was counted, and the noise hit each of the drop paths
    assert stats.frames_rx == taken > 9_000
    assert stats.malformed > 0 and stats.foreign > 0 and stats.stale > 0
    assert stats.timeouts > 0


def test_noise_does_not_break_drain_and_requests(card: CanCard) -> None:
    rng = random.Random(7)
    bus = card.bus
    assert isinstance(bus, ScriptBus)
    for _ in range(200):
        bus.rx.extend(_random_frame(rng, avoid_seq=-1) for _ in range(rng.randrange(20)))
        card.drain()
        assert not bus.rx
    # a request answered by noise only: the driver's own timeout or refusal, nothing else
    for _ in range(50):
        bus.rx.extend(_random_frame(rng, avoid_seq=-1) for _ in range(rng.randrange(20)))
        t0 = time.monotonic()
        try:
            card.set_watchdog(0.05)
        except HilError:
            pass
        assert time.monotonic() - t0 < HANG_BOUND_S


_frames = st.builds(
    lambda arb_id, data, kind: (arb_id, data, kind),
    st.one_of(
        st.integers(0, 0x7FF),
        st.sampled_from(_OWN_FUNCTIONS).map(lambda f: f << 4 | NODE),
    ),
    st.binary(min_size=0, max_size=8),
    st.sampled_from(["std", "std", "std", "std", "ext", "remote", "error", "fd"]),
)


def _build(items: Iterable[tuple[int, bytes, str]], seq: int) -> list[can.Message]:
    out = []
    for arb_id, data, kind in items:
        if kind == "std" and _is_feedback_of(arb_id, data, seq):
            continue
        out.append(
            _message(
                arb_id,
                data if kind != "remote" else b"",
                extended=kind == "ext",
                remote=kind == "remote",
                error=kind == "error",
                fd=kind == "fd",
            )
        )
    return out


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    noise=st.lists(_frames, max_size=MAX_FRAMES_PER_CALL - 5),
    k=st.integers(0, 2**20),
    with_set=st.booleans(),
    at=st.integers(0, MAX_FRAMES_PER_CALL),
    counts=st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * m.AXIS_COUNT),
)
def test_hypothesis_frames(
    card: CanCard,
    noise: list[tuple[int, bytes, str]],
    k: int,
    with_set: bool,
    at: int,
    counts: tuple[int, ...],
) -> None:
    seq = k & 0xFFFF
    frames = _build(noise, seq)
    if with_set:
        at = min(at, len(frames))
        frames[at:at] = _valid_set(seq, counts)
    bus = card.bus
    assert isinstance(bus, ScriptBus)
    bus.rx.clear()
    bus.rx.extend(frames)
    # each example is a fresh session: unwrapping starts from its first set
    card._reset_unwrap()
    fb = _read(card, k, 0.0)
    if with_set:
        assert fb is not None and fb.raw_counts == counts and fb.counts == counts
    else:
        assert fb is None


def test_struct_sanity() -> None:
    # the valid set used above is what the protocol encodes (guards the harness itself)
    frames = _valid_set(5, (1, -2, 3, -4))
    assert [f.arbitration_id >> 4 for f in frames] == [0x10, 0x11, 0x12, 0x13, 0x14]
    assert struct.unpack("<iHBB", bytes(frames[1].data)) == (-2, 5, 1, 0)

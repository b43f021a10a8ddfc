"""StreamNode: the simulated card on a byte stream (PROTOCOL.md §9 framing).

The host is the real one, :class:`drivers.serial_card.SerialCard` opened through
pyserial on the pty's slave path. The card's firmware runs in lockstep, so a Sync
always yields the same sample whatever the timing: every expected value comes from a
reference firmware fed the same messages directly (no stream in between). Waits are
bounded only so that a broken build fails instead of hanging.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest

from drivers.errors import CardTimeout
from drivers.serial_card import SerialCard, open_serial_card
from drivers.types import AxisConfig
from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from firmware_protocol.serial_framing import Deframer, encode_frame, encode_message
from sim_backend.firmware import CardFirmware
from sim_backend.stream_node import CobsCodec, StreamNode
from tests.sim_backend.sim_fixtures import CART_CPM, PERIOD_S, POLE_CPR, make_params

WAIT_S = 5.0  # generous: only a failing test waits this long
LOST_S = 0.3  # how long to wait for an answer that must never come
AXES = (AxisConfig("x", "m", CART_CPM), AxisConfig("theta", "rad", POLE_CPR))
THETA0_RAD = 0.05
WATCHDOG_MS = 5000  # long: a slow machine must not trip it between cycles


@dataclass
class Link:
    node: StreamNode
    card: SerialCard
    taps: list[tuple[str, float, int, bytes]]


@pytest.fixture
def link() -> Iterator[Link]:
    taps: list[tuple[str, float, int, bytes]] = []

    def tap(direction: str, t_s: float, arb_id: int, data: bytes) -> None:
        taps.append((direction, t_s, arb_id, data))

    fw = CardFirmware(make_params(), lockstep=True, initial_state=THETA0_RAD)
    node = StreamNode.open_pty(fw, tap=tap)
    card: SerialCard | None = None
    try:
        node.start()
        assert node.path is not None and node.path.startswith("/dev/")
        card = open_serial_card(node.path, 1_000_000, AXES, ack_timeout_s=WAIT_S)
        yield Link(node, card, taps)
    finally:
        if card is not None:
            card.close()
        node.close()
    assert node.error is None
    assert not node.running


def wait_until(pred: Callable[[], bool]) -> bool:
    """Bounded wait for the node's thread to have done something (no timing asserted)."""
    deadline = time.monotonic() + WAIT_S
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


class Reference:
    """The same firmware fed the same messages without any stream."""

    def __init__(self) -> None:
        self.fw = CardFirmware(make_params(), lockstep=True, initial_state=THETA0_RAD)

    def send(self, msg: m.Message) -> list[m.Message]:
        return [decode(a, d)[1] for a, d in self.fw.handle(*encode(msg, 1))]

    def counts(self, k: int) -> tuple[int, ...]:
        out = self.send(m.Sync(k))
        return tuple(f.count for f in out if isinstance(f, m.AxisFeedback))


def _start(link: Link, ref: Reference) -> None:
    info = link.card.handshake(timeout_s=WAIT_S)
    assert (info.proto_major, info.axis_count, info.boot_counter) == (1, m.AXIS_COUNT, 1)
    link.card.set_watchdog(WATCHDOG_MS / 1000)
    link.card.enable(0x1)
    ref.send(m.Hello(1, 0))
    ref.send(m.SetWatchdog(WATCHDOG_MS))
    ref.send(m.AxisEnable(0x1, 1))


def _cycle(link: Link, ref: Reference, k: int, u_mps2: float) -> None:
    """One control cycle over the pty, checked against the reference."""
    link.card.sync(k)
    fb = link.card.read_feedback(k, WAIT_S)
    assert fb.seq == k
    assert fb.raw_counts == ref.counts(k)
    link.card.command(k, u_mps2)
    ref.send(m.Command(k, 0, m.CommandMode.ACCELERATION, round(u_mps2 / m.SETPOINT_SCALE)))


def test_handshake_and_feedback_cycles_over_a_pty(link: Link) -> None:
    ref = Reference()
    _start(link, ref)
    for k in range(6):
        _cycle(link, ref, k, 0.5)
    # the true state the node latched is the reference's, bit for bit
    for k in range(6):
        truth = link.node.truth_for(k)
        assert truth is not None and truth == ref.fw.truth_for(k)
        # lockstep (PROTOCOL.md §5): the sample of the k-th Sync is the plant at k * period
        assert truth.t_s == pytest.approx(k * PERIOD_S, abs=1e-12)
    # the last Command and the last taps may still be on their way through the node
    assert wait_until(lambda: link.node.stats.commands == 6)
    assert wait_until(lambda: sum(1 for t in link.taps if t[0] == "tx" and t[2] == 0x141) == 6)
    stats = link.node.stats
    assert (stats.syncs, stats.commands, stats.malformed) == (6, 6, 0)
    assert link.node.rx_errors == 0 and link.card.framing_stats.errors == 0
    # the tap saw each Sync after the firmware latched it, and the card's answers
    syncs = [t for t in link.taps if t[0] == "rx" and t[2] == 0x021]
    assert [t[3] for t in syncs] == [bytes((k, 0)) for k in range(6)]


def test_feedback_decodes_to_the_true_state(link: Link) -> None:
    ref = Reference()
    _start(link, ref)
    link.card.sync(0)
    fb = link.card.read_feedback(0, WAIT_S)
    truth = link.node.truth_for(0)
    assert truth is not None
    # one count of quantisation at most (noise-free encoders)
    assert fb.y[0] == pytest.approx(truth.x_m, abs=1.0 / CART_CPM)
    assert fb.y[1] == pytest.approx(THETA0_RAD, abs=1.0 / POLE_CPR)


def test_garbage_towards_the_card_is_survived(link: Link) -> None:
    ref = Reference()
    _start(link, ref)
    _cycle(link, ref, 0, 0.0)
    # Delimited garbage: a bad segment, dropped and counted, nothing else lost.
    link.card.port.write(b"\x07\x13\x11garbage\xff\x00\x00")
    _cycle(link, ref, 1, 0.2)
    assert link.node.rx_errors >= 1  # read before the Sync it preceded: already counted
    # Garbage glued to the front of a frame costs exactly that frame (§9.5): the Sync
    # of cycle 2 never reaches the card, the next one does.
    errors = link.node.rx_errors
    link.card.port.write(b"\x05\x06\x07")
    link.card.sync(2)
    with pytest.raises(CardTimeout):
        link.card.read_feedback(2, LOST_S)
    assert link.node.rx_errors == errors + 1
    assert link.node.truth_for(2) is None
    _cycle(link, ref, 3, -0.2)  # the reference never saw Sync 2 either
    assert link.node.stats.syncs == 3
    assert wait_until(lambda: link.node.stats.commands == 3)


def test_garbage_towards_the_host_is_survived(link: Link) -> None:
    ref = Reference()
    _start(link, ref)
    link_pty = link.node.link
    assert link_pty is not None
    _cycle(link, ref, 0, 0.0)
    os.write(link_pty.master_fd, b"\x00junk\xfe\xfe\x00")
    _cycle(link, ref, 1, 0.1)
    assert link.card.framing_stats.errors >= 1
    # glued to the card's next burst: its first frame (axis 0) is lost, so is the set
    os.write(link_pty.master_fd, b"\x03\x04")
    link.card.sync(2)
    with pytest.raises(CardTimeout):
        link.card.read_feedback(2, LOST_S)
    ref.counts(2)  # the card did latch Sync 2
    link.card.command(2, 0.0)
    ref.send(m.Command(2, 0, m.CommandMode.ACCELERATION, 0))
    _cycle(link, ref, 3, 0.0)


class MemoryPort:
    """A pyserial-shaped port without a file descriptor, backed by two buffers."""

    def __init__(self) -> None:
        self.rx = bytearray()  # what the card will read
        self.tx = bytearray()  # what the card wrote
        self.timeout: float | None = None
        self.closed = False

    @property
    def in_waiting(self) -> int:
        return len(self.rx)

    def read(self, size: int = 1) -> bytes:
        out = bytes(self.rx[:size])
        del self.rx[:size]
        return out

    def write(self, data: bytes, /) -> int | None:
        self.tx += data
        return None

    def close(self) -> None:
        self.closed = True


def test_a_port_without_fd_works_cooperatively() -> None:
    port = MemoryPort()
    node = StreamNode(port, CardFirmware(make_params(), lockstep=True), owns_stream=True)
    node.poll()  # nothing to read: writes nothing
    assert port.tx == b""
    port.rx += encode_message(m.Hello(1, 0), 1) + encode_message(m.Sync(9), 1)
    node.poll(0.01)
    # the first write starts with a lone delimiter (PROTOCOL.md §9.5), then the frames
    assert port.tx.startswith(b"\x00")
    got = [decode(a, d)[1] for a, d in Deframer("test").feed(bytes(port.tx))]
    assert isinstance(got[0], m.HelloReply)
    assert [type(g) for g in got[1:]] == [m.AxisFeedback] * 4 + [m.FeedbackTime]
    assert all(g.seq == 9 for g in got[1:])  # type: ignore[union-attr]
    node.close()
    assert port.closed


def test_answers_are_dropped_whole_when_the_host_does_not_read() -> None:
    fw = CardFirmware(make_params(), lockstep=True)
    node = StreamNode.open_pty(fw, max_backlog_bytes=100)
    assert node.path is not None
    host_fd = os.open(node.path, os.O_RDWR | os.O_NOCTTY)
    try:
        n_syncs = 5
        for k in range(n_syncs):
            os.write(host_fd, encode_frame(*encode(m.Sync(k), 1)))
            node.poll(WAIT_S)
        assert node.stats.syncs == n_syncs
        # 75 bytes per answer (§9.6): the first two fit under 100 bytes of backlog
        assert node.tx_dropped > 0
        assert node.link is not None and node.link.backlog_bytes() <= 100 + 76
        data = os.read(host_fd, 4096)
        deframer = Deframer("host")
        frames = deframer.feed(data)
        assert deframer.errors == 0  # never a partial frame on the line
        seqs = sorted({decode(a, d)[1].seq for a, d in frames})  # type: ignore[union-attr]
        assert seqs == [0, 1]
    finally:
        os.close(host_fd)
        node.close()


def test_cobs_codec_round_trip() -> None:
    codec = CobsCodec()
    wire = codec.encode(0x021, b"\x05\x00")
    # PROTOCOL.md §9.2 worked example: Sync(seq=5) to node 1
    assert wire == bytes.fromhex("02 21 03 02 05 03 7C 22 00")
    assert codec.decode(b"\x01\x02\x00" + wire) == [((0x021, b"\x05\x00"), b"")]
    assert codec.errors == 1 and codec.resync() == b"\x00"


def test_poll_refuses_while_the_thread_runs() -> None:
    node = StreamNode.open_pty(CardFirmware(make_params(), lockstep=False))
    try:
        node.start()
        with pytest.raises(RuntimeError):
            node.poll()
        with pytest.raises(RuntimeError):
            node.start()
    finally:
        node.close()
    node.close()  # idempotent
    assert node.link is not None and node.link.closed

"""SerialCard against a scripted responder thread on a pseudo-terminal pair.

The host opens the pty's slave end through pyserial (a real POSIX serial
port); the responder speaks PROTOCOL.md §9 framing on the master end with
plain os.read/os.write. No timing is asserted: waits are bounded only so that
a broken build fails instead of hanging.
"""

from __future__ import annotations

import logging
import math
import os
import select
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import serial

from drivers.errors import BackendUnavailable, CardError, CardTimeout
from drivers.serial_card import (
    SerialCard,
    _latency_timer_ms,
    open_serial_card,
    parse_serial_uri,
)
from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from firmware_protocol.serial_framing import Deframer, encode_frame, encode_message
from tests.drivers.conftest import AXES, COUNTS_PER_M, COUNTS_PER_RAD, X_ZERO_COUNT
from tests.drivers.fake_card import ack_detail

# Generous: the CI box is a noisy 2-core machine. Only failing tests wait this long.
WAIT_S = 2.0


class Responder(threading.Thread):
    """A scripted card on the master end of a pty, in its own thread."""

    def __init__(self, fd: int, node_id: int = 1) -> None:
        super().__init__(name="serial-responder", daemon=True)
        self.fd = fd
        self.node_id = node_id
        self.hello = m.HelloReply(1, 0, 2, 3, 4, m.AXIS_COUNT, 7)
        self.silent = False
        self.counts = [0] * m.AXIS_COUNT
        self.card_time_us = 1_000
        #: raw bytes written once, just before the next feedback set
        self.inject = b""
        self.received: list[m.Message] = []
        self.raw_rx = bytearray()
        self._cond = threading.Condition()
        self._stop_event = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        deframer = Deframer("responder")
        try:
            while not self._stop_event.is_set():
                readable, _, _ = select.select([self.fd], [], [], 0.01)
                if not readable:
                    continue
                try:
                    chunk = os.read(self.fd, 4096)
                except OSError:  # EIO: the host closed its end
                    return
                self.raw_rx += chunk
                for arb_id, data in deframer.feed(chunk):
                    node, msg = decode(arb_id, data)
                    # recorded before answering: the host may check as soon as it has the answer
                    with self._cond:
                        self.received.append(msg)
                        self._cond.notify_all()
                    if node == self.node_id:
                        self._handle(msg)
        except BaseException as err:  # surfaced by the fixture
            self.error = err

    def stop(self) -> None:
        self._stop_event.set()
        self.join(WAIT_S)

    def wait_for(self, pred: Callable[[list[m.Message]], bool]) -> bool:
        """Wait (bounded) until ``pred(received)`` holds."""
        with self._cond:
            return self._cond.wait_for(lambda: pred(self.received), WAIT_S)

    def received_of(self, cls: type[Any]) -> list[Any]:
        with self._cond:
            return [r for r in self.received if isinstance(r, cls)]

    def send(self, msg: m.Message) -> None:
        os.write(self.fd, encode_message(msg, self.node_id))

    def _handle(self, msg: m.Message) -> None:
        if self.silent:
            return
        if isinstance(msg, m.Hello):
            self.send(self.hello)
        elif isinstance(msg, m.Sync):
            if self.inject:
                os.write(self.fd, self.inject)
                self.inject = b""
            # one write for the whole set, as a card's UART DMA would send it
            burst = b"".join(
                encode_message(
                    m.AxisFeedback(a, self.counts[a], msg.seq, m.StatusFlags(0), m.FaultCode.NONE),
                    self.node_id,
                )
                for a in range(m.AXIS_COUNT)
            )
            ft = m.FeedbackTime(msg.seq, self.card_time_us, 7, m.CardState.READY)
            os.write(self.fd, burst + encode_message(ft, self.node_id))
            self.card_time_us += 5_000
        elif isinstance(msg, m.AxisEnable | m.ClearFault | m.SetWatchdog | m.EStop):
            self.send(m.Ack(int(msg.MESSAGE_ID), m.AckResult.OK, ack_detail(msg)))


class NoFilenoPort:
    """A pyserial port seen without its file descriptor, like pyserial's URL
    handlers: SerialCard must fall back to setting ``timeout`` per read."""

    def __init__(self, port: serial.SerialBase) -> None:
        self._port = port
        self.timeouts_set = 0

    @property
    def in_waiting(self) -> int:
        return int(self._port.in_waiting)

    @property
    def timeout(self) -> float | None:
        return self._port.timeout

    @timeout.setter
    def timeout(self, value: float | None) -> None:
        self.timeouts_set += 1
        self._port.timeout = value

    def read(self, size: int = 1) -> bytes:
        return bytes(self._port.read(size))

    def write(self, data: bytes, /) -> int | None:
        return self._port.write(data)

    @property
    def is_open(self) -> bool:
        return bool(self._port.is_open)

    def close(self) -> None:
        self._port.close()


@dataclass
class PtyRig:
    card: SerialCard
    responder: Responder
    port: Any
    frames: list[tuple[str, float, int, bytes]] = field(default_factory=list)


@pytest.fixture
def pty_pair() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    name = os.ttyname(slave)
    try:
        yield master, name
    finally:
        os.close(slave)
        os.close(master)


@contextmanager
def _make_rig(pty_pair: tuple[int, str], wrap: bool) -> Iterator[PtyRig]:
    master, name = pty_pair
    frames: list[tuple[str, float, int, bytes]] = []

    def tap(direction: str, t_s: float, arb_id: int, data: bytes) -> None:
        frames.append((direction, t_s, arb_id, data))

    if wrap:
        port: Any = NoFilenoPort(serial.Serial(name, 1_000_000, timeout=0))
        card = SerialCard(port, AXES, tap=tap, ack_timeout_s=WAIT_S)
    else:
        card = open_serial_card(name, 1_000_000, AXES, tap=tap, ack_timeout_s=WAIT_S)
        port = card.port
    responder = Responder(master)
    responder.start()
    try:
        yield PtyRig(card=card, responder=responder, port=port, frames=frames)
    finally:
        card.close()
        responder.stop()
        assert not responder.is_alive()
        assert responder.error is None, responder.error


@pytest.fixture(params=["fd", "no-fd"])
def rig(request: pytest.FixtureRequest, pty_pair: tuple[int, str]) -> Iterator[PtyRig]:
    """A card over a pty: via open_serial_card (select on the fd), or via a
    port wrapper without fileno (timeout per read)."""
    with _make_rig(pty_pair, wrap=request.param == "no-fd") as made:
        yield made


# --- over a pty ------------------------------------------------------------------------


def test_handshake(rig: PtyRig) -> None:
    info = rig.card.handshake(timeout_s=WAIT_S)
    assert info.fw_version == (2, 3, 4)
    assert (info.proto_major, info.proto_minor, info.axis_count) == (1, 0, 4)
    assert info.boot_counter == 7
    assert rig.responder.received_of(m.Hello) == [m.Hello(1, 1)]
    # the very first byte on the line is the resync delimiter (PROTOCOL.md §9)
    assert rig.responder.raw_rx[:1] == b"\x00"
    assert rig.responder.raw_rx[1:] == encode_message(m.Hello(1, 1), 1)
    tx = [f for f in rig.frames if f[0] == "tx"]
    rx = [f for f in rig.frames if f[0] == "rx"]
    assert [(a, d) for _, _, a, d in tx] == [encode(m.Hello(1, 1), 1)]
    assert [(a, d) for _, _, a, d in rx] == [encode(rig.responder.hello, 1)]


def test_feedback_round_trip(rig: PtyRig) -> None:
    rig.card.handshake(timeout_s=WAIT_S)
    # x: 1234 counts past zero at 10 000 counts/m = 0.1234 m; theta: a quarter
    # turn of a 4096-count encoder = pi/2.
    rig.responder.counts = [X_ZERO_COUNT + 1234, 1024, 0, -1]
    for k in range(3, 13):
        rig.card.sync(k)
        fb = rig.card.read_feedback(k, timeout_s=WAIT_S)
        assert fb.k == k and fb.seq == k
        assert fb.raw_counts == (X_ZERO_COUNT + 1234, 1024, 0, -1)
        assert fb.y[0] == pytest.approx(1234 / COUNTS_PER_M) == pytest.approx(0.1234)
        assert fb.y[1] == pytest.approx(1024 / COUNTS_PER_RAD) == pytest.approx(math.pi / 2)
        rig.card.command(k, 1.5)
    # responder clock: 1000 µs at the first set, +5000 µs per set
    assert fb.card_time_s == pytest.approx((1_000 + 9 * 5_000) * 1e-6)
    assert rig.responder.wait_for(lambda r: sum(isinstance(x, m.Command) for x in r) == 10)
    commands = rig.responder.received_of(m.Command)
    assert commands[0] == m.Command(3, 0, m.CommandMode.ACCELERATION, 1_500_000)
    assert [c.seq for c in commands] == list(range(3, 13))
    stats = rig.card.stats
    assert stats.frames_rx == 1 + 10 * 5  # HelloReply + 10 feedback sets
    assert stats.frames_tx == 1 + 10 * 2  # Hello + (Sync, Command) per cycle
    assert stats.malformed == stats.stale == stats.foreign == 0
    assert rig.card.framing_stats.frames == 51


def test_garbage_and_corruption_on_the_line_are_survived(rig: PtyRig) -> None:
    rig.card.handshake(timeout_s=WAIT_S)
    corrupted = bytearray(encode_message(m.CardHeartbeat(1, m.CardState.READY, 0, 7), 1))
    # byte 3 is the dlc (06 | 11 03 04 01 01 | 04 | 07 crc crc): COBS stays valid, CRC fails
    corrupted[3] ^= 0x40
    assert 0 not in corrupted[:-1]
    # "13 37" is bad COBS, then a CRC error; the feedback set after it must arrive.
    rig.responder.inject = b"\x13\x37\x00" + bytes(corrupted)
    rig.card.sync(1)
    fb = rig.card.read_feedback(1, timeout_s=WAIT_S)
    assert fb.seq == 1
    fs = rig.card.framing_stats
    assert (fs.cobs_errors, fs.crc_errors, fs.errors) == (1, 1, 2)
    assert rig.card.stats.malformed == 2
    assert rig.card.last_card_heartbeat is None  # the corrupted one was dropped


def test_close_is_idempotent_and_disables(rig: PtyRig) -> None:
    rig.card.handshake(timeout_s=WAIT_S)
    rig.card.enable(0x1)
    rig.card.close()  # an enabled card: the disable waits for its Ack
    rig.card.close()
    assert rig.card.closed
    assert rig.responder.received_of(m.AxisEnable) == [
        m.AxisEnable(0x1, 1),
        m.AxisEnable(m.AXIS_MASK_ALL, 0),
    ]
    assert (
        not rig.port._port.is_open if isinstance(rig.port, NoFilenoPort) else not rig.port.is_open
    )
    with pytest.raises(CardError, match="closed"):
        rig.card.sync(1)


def test_no_fd_port_sets_its_timeout(pty_pair: tuple[int, str]) -> None:
    with _make_rig(pty_pair, wrap=True) as rig:
        assert isinstance(rig.port, NoFilenoPort)
        rig.responder.silent = True
        with pytest.raises(CardTimeout):
            rig.card.read_feedback(0, timeout_s=0.02)
        # nothing arrived, so the card waited, and did so through the port's timeout
        assert rig.port.timeouts_set >= 1
        rig.responder.silent = False


def test_silent_card_times_out_and_close_still_returns(
    pty_pair: tuple[int, str], caplog: pytest.LogCaptureFixture
) -> None:
    master, name = pty_pair
    card = open_serial_card(name, 1_000_000, AXES, ack_timeout_s=0.02)
    responder = Responder(master)
    responder.silent = True
    responder.start()
    try:
        with pytest.raises(CardTimeout, match="HelloReply"):
            card.handshake(timeout_s=0.02)
        assert card.stats.timeouts == 1
        with caplog.at_level(logging.DEBUG):
            card.close()  # never enabled: one disable, not waited for, nothing warned
        assert card.closed
        assert card.stats.timeouts == 1
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert responder.wait_for(lambda got: m.AxisEnable(0xF, 0) in got)
    finally:
        card.close()
        responder.stop()


def test_not_owning_the_port_leaves_it_open(pty_pair: tuple[int, str]) -> None:
    _master, name = pty_pair
    port = serial.Serial(name, 1_000_000, timeout=0)
    try:
        card = SerialCard(port, AXES, owns_port=False, ack_timeout_s=0.01)
        card.close()  # nobody answers the disable; logged
        assert port.is_open
    finally:
        port.close()


def test_write_failure_is_a_card_error(pty_pair: tuple[int, str]) -> None:
    _master, name = pty_pair
    port = serial.Serial(name, 1_000_000, timeout=0)
    card = SerialCard(port, AXES, owns_port=False, ack_timeout_s=0.01)
    try:
        port.close()
        with pytest.raises(CardError, match="serial write"):
            card.sync(1)
    finally:
        card.close()


# --- the factory and the URI ------------------------------------------------------------


def test_factory_on_a_loopback_url_sees_its_own_frames_as_foreign() -> None:
    # loop:// echoes what is written: the host's own Sync comes back, which is a
    # host-direction frame, so it is counted foreign, never mistaken for feedback.
    card = open_serial_card("loop://", 1_000_000, AXES, ack_timeout_s=0.01)
    try:
        assert isinstance(card, SerialCard)
        card.sync(7)
        with pytest.raises(CardTimeout):
            card.read_feedback(7, timeout_s=0.02)
        stats = card.stats
        assert (stats.frames_rx, stats.foreign, stats.malformed) == (1, 1, 0)
        # the leading 0x00 came back too: an empty segment, not an error
        assert card.framing_stats.errors == 0
    finally:
        card.close()


def test_factory_failure_is_one_clear_line(tmp_path: Path) -> None:
    missing = tmp_path / "ttyNOPE0"
    with pytest.raises(BackendUnavailable) as exc:
        open_serial_card(str(missing), 1_000_000, AXES)
    text = str(exc.value)
    assert "\n" not in text
    assert str(missing) in text and "1000000 baud" in text


def test_factory_opens_the_port_exclusively(pty_pair: tuple[int, str]) -> None:
    _master, name = pty_pair
    card = open_serial_card(name, 1_000_000, AXES, ack_timeout_s=0.01)
    try:
        with pytest.raises(BackendUnavailable, match="cannot open serial port"):
            open_serial_card(name, 1_000_000, AXES)
    finally:
        card.close()


def test_factory_rejects_bad_axes_and_closes_the_port(monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[Any] = []
    real = serial.serial_for_url

    def spy(*args: Any, **kwargs: Any) -> Any:
        opened.append(real(*args, **kwargs))
        return opened[-1]

    monkeypatch.setattr(serial, "serial_for_url", spy)
    with pytest.raises(ValueError, match="AxisConfig"):
        open_serial_card("loop://", 1_000_000, [])
    assert len(opened) == 1 and not opened[0].is_open


@pytest.mark.parametrize(
    ("uri", "expected"),
    [
        ("serial:/dev/ttyUSB0@1000000", ("/dev/ttyUSB0", 1_000_000)),
        ("serial:/dev/ttyACM0@115200", ("/dev/ttyACM0", 115_200)),
        ("serial:/dev/ttyACM0", ("/dev/ttyACM0", 1_000_000)),
        ("serial:loop://", ("loop://", 1_000_000)),
        ("/dev/ttyS1@2000000", ("/dev/ttyS1", 2_000_000)),
    ],
)
def test_parse_serial_uri(uri: str, expected: tuple[str, int]) -> None:
    assert parse_serial_uri(uri) == expected


@pytest.mark.parametrize(
    "uri", ["serial:", "serial:@1000000", "serial:/dev/x@fast", "serial:/dev/x@0"]
)
def test_parse_serial_uri_rejects(uri: str) -> None:
    with pytest.raises(BackendUnavailable):
        parse_serial_uri(uri)


def test_latency_timer_lookup(tmp_path: Path) -> None:
    (tmp_path / "ttyUSB9").mkdir()
    (tmp_path / "ttyUSB9" / "latency_timer").write_text("16\n")
    assert _latency_timer_ms("/dev/ttyUSB9", tmp_path) == 16
    assert _latency_timer_ms("/dev/ttyACM0", tmp_path) is None


def test_serial_frame_of_an_unknown_node_is_foreign(pty_pair: tuple[int, str]) -> None:
    master, name = pty_pair
    card = open_serial_card(name, 1_000_000, AXES, ack_timeout_s=0.01)
    try:
        os.write(master, encode_frame(*encode(m.CardHeartbeat(1, m.CardState.READY, 0, 7), 2)))
        with pytest.raises(CardTimeout):
            card.read_feedback(0, timeout_s=0.05)
        assert card.stats.foreign == 1 and card.last_card_heartbeat is None
    finally:
        card.close()


def test_a_write_timeout_is_a_card_timeout(pty_pair: tuple[int, str]) -> None:
    """A card that does not read its port: once the line's buffer is full a write blocks for
    pyserial's write timeout, a card timeout (exit 4), not a generic failure (issue 19: a
    suspended host resumed to "serial write timeout", exit 1)."""
    _master, name = pty_pair  # nobody reads the master
    port = serial.Serial(name, 1_000_000, timeout=0, write_timeout=0.02)
    card = SerialCard(port, AXES, owns_port=False, ack_timeout_s=0.01)
    try:
        with pytest.raises(CardTimeout, match="timed out: the card does not read its port"):
            for k in range(1_000_000):
                card.sync(k)
    finally:
        card.close()
        port.close()

"""SlcanNode: the simulated card behind an emulated LAWICEL/slcan USB-CAN adapter.

Three levels: the command parser on its own (the replies LAWICEL specifies), python-can's
own ``slcan`` interface against a node on a pty, and the full loop, ``hil run --backend
slcan:PATH`` (:func:`hil.run.runner.run_once`) against a ``hil sim --transport slcan-pty``
subprocess. Waits are bounded only so that a broken build fails instead of hanging.
"""

from __future__ import annotations

import math
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest
from can.interfaces.slcan import slcanBus

from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from hil.control.loop import TOLERATED_EVENTS
from hil.errors import ExitCode
from hil.rig.config import load_rig, parse_assignment
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run
from sim_backend.firmware import CardFirmware
from sim_backend.slcan_node import BEL, OK, SlcanCodec, SlcanNode
from tests.hil.sim.test_sim_process import RELAXED_SAFETY, start_sim, stop_sim
from tests.sim_backend.sim_fixtures import POLE_CPR, make_params

WAIT_S = 5.0  # generous: only a failing test waits this long
LOST_S = 0.3  # how long to wait for an answer that must never come


def replies(codec: SlcanCodec, text: str) -> list[bytes]:
    return [reply for _frame, reply in codec.decode(text.encode("ascii"))]


# --- the command parser ---------------------------------------------------------------


def test_python_can_init_sequence_opens_at_1_mbit() -> None:
    codec = SlcanCodec()
    # what slcanBus.__init__(bitrate=1000000) writes: close, S8, empty data rate, open, open
    assert replies(codec, "C\rS8\r\rO\rO\r") == [OK, OK, OK, OK, BEL]
    assert codec.channel_open and codec.bitrate == 1_000_000
    assert replies(codec, "S6\r") == [BEL]  # bit rate only while closed
    assert replies(codec, "C\rC\r") == [OK, OK]
    assert not codec.channel_open


@pytest.mark.parametrize(
    ("command", "bitrate"),
    [("S0", 10_000), ("S4", 125_000), ("S6", 500_000), ("S8", 1_000_000)],
)
def test_bitrate_codes(command: str, bitrate: int) -> None:
    codec = SlcanCodec()
    assert replies(codec, command + "\r") == [OK]
    assert codec.bitrate == bitrate


def test_btr_registers_at_8_mhz() -> None:
    # SJA1000 at an 8 MHz CAN clock: BTR0 = 0x00 -> BRP 1; BTR1 = 0x14 -> TSEG1 = 5 tq,
    # TSEG2 = 2 tq; 1 + 5 + 2 = 8 tq per bit, 8 MHz / 8 = 1 Mbit/s.
    codec = SlcanCodec(card_bitrate=500_000)
    assert replies(codec, "s0014\r") == [OK]
    assert codec.bitrate == 1_000_000
    # BTR0 = 0x01 -> BRP 2: 500 kbit/s
    assert replies(codec, "s0114\r") == [OK]
    assert codec.bitrate == 500_000
    assert replies(codec, "s00\rsZZ14\r") == [BEL, BEL]


def test_standard_frames_both_ways() -> None:
    codec = SlcanCodec()
    assert codec.encode(0x211, b"\x01") == b""  # channel closed: dropped
    codec.decode(b"O\r")
    items = codec.decode(b"t0212AB00\rt1230\r")
    assert items == [((0x021, b"\xab\x00"), OK), ((0x123, b""), OK)]
    assert codec.encode(0x141, bytes(range(8))) == b"t14180001020304050607\r"
    assert codec.dropped_frames == 1


@pytest.mark.parametrize(
    "line",
    [
        "T000000211",  # extended id: the card's bus has 11-bit ids only
        "r0210",  # remote frame
        "R000000210",
        "d0212AB00",  # CAN FD
        "t8001AB",  # id above 0x7FF
        "t0213AB00",  # length 3, two bytes of data
        "t0219" + "00" * 9,  # length 9
        "t02",  # truncated
        "t0212ABZZ",  # not hex
        "X1",  # unsupported (auto-poll)
        "Q",
    ],
)
def test_rejected_lines_are_answered_bel(line: str) -> None:
    codec = SlcanCodec()
    codec.decode(b"O\r")
    assert codec.decode(line.encode("ascii") + b"\r") == [(None, BEL)]
    assert codec.errors == 1


def test_version_serial_status_timestamps() -> None:
    times = iter([12.345, 61.0])
    codec = SlcanCodec(clock=lambda: next(times))
    assert replies(codec, "V\rN\r") == [b"V1013\r", b"NSIM1\r"]
    assert replies(codec, "F\r") == [BEL]  # status needs an open channel
    assert replies(codec, "Z1\rO\r") == [OK, OK]
    codec.overrun()
    assert replies(codec, "F\rF\r") == [b"F08\r", b"F00\r"]  # read clears the flags
    # 12.345 s -> 12345 ms = 0x3039; 61 s -> 61000 mod 60000 = 1000 = 0x03E8
    assert codec.encode(0x301, b"\x07") == b"t301107" + b"3039\r"
    assert codec.encode(0x301, b"\x07") == b"t301107" + b"03E8\r"


def test_lines_split_across_chunks_and_overlong_lines() -> None:
    codec = SlcanCodec()
    assert codec.decode(b"O") == []
    assert codec.decode(b"\rt02") == [(None, OK)]
    assert codec.decode(b"12AB00\r") == [((0x021, b"\xab\x00"), OK)]
    assert codec.decode(b"x" * 500) == []
    assert codec.decode(b"yyy\rV\r") == [(None, BEL), (None, b"V1013\r")]


def test_listen_only_and_bitrate_mismatch() -> None:
    codec = SlcanCodec()
    assert replies(codec, "L\rt0210\r") == [OK, BEL]  # listen only: cannot transmit
    assert codec.encode(0x211, b"") == b"t2110\r"  # but receives
    codec.decode(b"C\rS6\rO\r")  # 500 kbit/s on a 1 Mbit/s bus: nothing gets through
    assert replies(codec, "t0210\r") == [BEL]
    assert codec.encode(0x211, b"") == b""


# --- python-can's slcan interface against the node ------------------------------------


@pytest.fixture
def node() -> Iterator[SlcanNode]:
    fw = CardFirmware(make_params(), lockstep=True, initial_state=0.05)
    node = SlcanNode.open_pty(fw)
    node.start()
    try:
        yield node
    finally:
        node.close()
    assert node.error is None


def _bus(node: SlcanNode, bitrate: int = 1_000_000) -> slcanBus:
    assert node.path is not None
    bus = can.Bus(interface="slcan", channel=node.path, bitrate=bitrate, sleep_after_open=0)
    assert isinstance(bus, slcanBus)
    return bus


def _send(bus: can.BusABC, msg: m.Message) -> None:
    arb_id, data = encode(msg, 1)
    bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))


def _receive(bus: can.BusABC, n: int, timeout_s: float = WAIT_S) -> list[m.Message]:
    out: list[m.Message] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        raw = bus.recv(0.05)
        if raw is not None:
            assert not raw.is_extended_id
            out.append(decode(raw.arbitration_id, bytes(raw.data))[1])
    return out


def _wait_until(pred: Callable[[], bool]) -> bool:
    """Bounded wait for the node's thread to have done something (no timing asserted)."""
    deadline = time.monotonic() + WAIT_S
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


def test_python_can_slcan_frames_both_ways(node: SlcanNode) -> None:
    bus = _bus(node)
    try:
        # python-can does not wait for the adapter's replies to C, S8, O
        assert _wait_until(lambda: node.channel_open)
        assert node.bitrate == 1_000_000
        assert bus.get_version(WAIT_S) == (10, 13)
        assert bus.get_serial_number(WAIT_S) == "SIM1"
        _send(bus, m.Hello(1, 0))
        (reply,) = _receive(bus, 1)
        assert reply == m.HelloReply(1, 1, 1, 1, 0, m.AXIS_COUNT, 1)
        _send(bus, m.Sync(42))
        got = _receive(bus, 5)
        assert [type(g) for g in got] == [m.AxisFeedback] * 4 + [m.FeedbackTime]
        assert all(g.seq == 42 for g in got)  # type: ignore[union-attr]
        # counts are the true state at the latch: 0.05 rad, quantised
        truth = node.truth_for(42)
        assert truth is not None and truth.theta_rad == (0.05,)
        pole = got[1]
        assert isinstance(pole, m.AxisFeedback)
        assert pole.count == math.floor(0.05 * POLE_CPR)  # quantised with floor
        # an extended-id frame is refused by the adapter and never reaches the card
        frames_before = node.frames_rx
        bus.send(can.Message(arbitration_id=0x021, data=b"\x01\x00", is_extended_id=True))
        assert _receive(bus, 1, LOST_S) == []
        assert node.frames_rx == frames_before
        assert node.adapter.rejected_frames == 1
    finally:
        bus.shutdown()
    assert _wait_until(lambda: not node.channel_open)  # shutdown() sent C


def test_python_can_at_the_wrong_bitrate_gets_nothing(node: SlcanNode) -> None:
    bus = _bus(node, bitrate=500_000)
    try:
        assert _wait_until(lambda: node.channel_open and node.bitrate == 500_000)
        _send(bus, m.Hello(1, 0))
        assert _receive(bus, 1, LOST_S) == []
        assert node.frames_rx == 0
    finally:
        bus.shutdown()


# --- the full loop: hil run over slcan against hil sim --------------------------------


def test_full_loop_balances_over_slcan(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # pyserial's write() raises "Write timeout" once its timeout has passed even when every
    # byte was written, so a pause of the host process inside write() (a GC pass of this
    # big pytest process, a VM scheduling hiccup) longer than CanCard's 50 ms send timeout
    # ends the run. Not what this test is about: here the host writes without a timeout.
    send = slcanBus.send

    def send_without_timeout(
        self: slcanBus, msg: can.Message, timeout: float | None = None
    ) -> None:
        send(self, msg, None)

    monkeypatch.setattr(slcanBus, "send", send_without_timeout)
    sim_log = tmp_path / "sim.mcap"
    host_log = tmp_path / "host.mcap"
    sets = [arg for a in RELAXED_SAFETY for arg in ("--set", a)]
    proc, path = start_sim("--transport", "slcan-pty", "--log", str(sim_log), *sets)
    try:
        result = run_once(
            RunOptions(
                backend=f"slcan:{path}",
                duration_s=3.0,
                controller="lqr",
                log_path=host_log,
                assignments=tuple(parse_assignment(a) for a in RELAXED_SAFETY),
            )
        )
        assert result.error is None, result.error
        assert result.summary.stop_kind is None
        # --duration is card time: 3 s of it (600 cycles less the slots a loaded machine
        # made the host skip)
        assert result.summary.duration_s == pytest.approx(3.0, abs=0.0051)
        n = result.summary.cycles
        assert n + result.summary.missed_deadlines == pytest.approx(600, abs=2)
        rc, out = stop_sim(proc, signal.SIGTERM)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == ExitCode.INTERRUPTED, out
    rig = load_rig("single")
    host = read_run(host_log)
    # no trip of any kind (a tolerated missed feedback on a stalled VM is not one)
    kinds = [e["kind"] for e in host.topic("/events") if e["kind"] not in TOLERATED_EVENTS]
    assert kinds == ["handshake", "enabled", "disabled"]
    fb = host.topic("/feedback")
    assert len(fb) == n - result.summary.missed_feedback
    last_second = [abs(f["y"][1]) for f in fb[-200:]]
    # rad: balanced, a seventh of theta_max (0.35); the 0.05 rad start settles to ~0.01
    assert max(last_second) < 0.05
    assert max(abs(f["y"][0]) for f in fb) < rig.rail.soft_limit_m
    sim = read_run(sim_log)
    assert not sim.truncated
    assert [e["kind"] for e in sim.topic("/sim/events")] == ["enable", "disable"]
    truth = sim.topic("/sim/truth")
    assert [t["k"] for t in truth] == list(range(n))
    # the true angle agrees: the pendulum is up at the end, not just measured so
    assert abs(truth[-1]["theta_rad"][0]) < 0.05
    # held until the enable: the first latch is at the initial angle
    assert truth[0]["theta_rad"][0] == pytest.approx(0.05, abs=1e-3)

"""Tests of hil.runlog.bus_replay, hil.runlog.drive_stop and ``hil replay --to``.

The end of a replay (drives stopped) is tested three ways: against a scripted bus
(which Acks come back), against a bare python-can virtual bus (nothing answers), and
against the simulated card (:class:`sim_backend.firmware.CardFirmware`, real time, on a
python-can virtual bus) replaying a real lockstep run whose watchdog is 5 s.
"""

from __future__ import annotations

import collections
import logging
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from click.testing import CliRunner

from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from hil.cli.logs import replay as replay_cmd
from hil.errors import ConfigError
from hil.rig.backends import sim_params
from hil.rig.config import load_rig
from hil.runlog.bus_replay import parse_target, replay_to_bus, send_frames
from hil.runlog.contents import logged_frames
from hil.runlog.drive_stop import stop_drives
from hil.runlog.mcap_read import RunLog, read_run
from sim_backend.can_node import SimCanNode
from sim_backend.firmware import CardFirmware
from tests.hil.runlog.synthetic import rewrite_run, write_synthetic_run

WAIT_S = 5.0  # generous: only a failing test waits this long
LONG_WATCHDOG_MS = 5000
DISABLE = encode(m.AxisEnable(axis_mask=0xF, enable=0), node_id=1)
ESTOP = encode(m.EStop(reason=0), node_id=1)


def test_parse_target_refuses_hardware_by_default() -> None:
    assert not parse_target("vcan", channel="x").hardware
    assert parse_target("vcan", channel="x").channel == "x"
    assert not parse_target("virtual:abc").hardware
    assert not parse_target("vcan0").hardware
    for uri in ("can0", "slcan:/dev/ttyACM0@500000", "pcan:PCAN_USBBUS1", "can:kvaser:0"):
        assert parse_target(uri).hardware, uri


def test_replay_to_hardware_needs_force(tmp_path: Path) -> None:
    src = write_synthetic_run(tmp_path / "run.mcap", n_cycles=3)
    with pytest.raises(ConfigError, match="--force"):
        replay_to_bus(read_run(src), parse_target("can0"))


class FakeTime:
    """A clock that only moves when slept on."""

    def __init__(self) -> None:
        self.now_s = 100.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now_s

    def sleep(self, dt_s: float) -> None:
        self.sleeps.append(dt_s)
        self.now_s += dt_s


class ListBus:
    """Collects sent messages (with the fake time they were sent at)."""

    def __init__(self, ft: FakeTime) -> None:
        self.ft = ft
        self.sent: list[tuple[float, can.Message]] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((self.ft.now_s, msg))


@pytest.mark.parametrize(("speed", "gaps"), [(1.0, [0.01, 0.02]), (2.0, [0.005, 0.01])])
def test_send_frames_keeps_relative_timing(speed: float, gaps: list[float]) -> None:
    ft = FakeTime()
    bus = ListBus(ft)
    frames = [
        can.Message(timestamp=t, arbitration_id=i, data=b"\x01", is_extended_id=False)
        for i, t in ((1, 5.00), (2, 5.01), (3, 5.03))
    ]
    n = send_frames(bus, frames, speed=speed, clock=ft.clock, sleep=ft.sleep)  # type: ignore[arg-type]
    assert n == 3
    assert [m.arbitration_id for _t, m in bus.sent] == [1, 2, 3]
    assert ft.sleeps == pytest.approx(gaps)
    assert [t - 100.0 for t, _m in bus.sent] == pytest.approx([0.0, *np.cumsum(gaps)])


def test_cycle_timing_uses_the_cycle_grid(tmp_path: Path) -> None:
    # Synthetic tx frames of cycle k sit at t = k T + 10 µs j; log time is k T exactly.
    src = write_synthetic_run(tmp_path / "run.mcap", n_cycles=3)
    runlog = read_run(src)
    host = [f.timestamp for f in logged_frames(runlog)]
    grid = [f.timestamp for f in logged_frames(runlog, cycle_timing=True)]
    assert grid == pytest.approx([0.0, 1e-5, 0.005, 0.005 + 1e-5, 0.010, 0.010 + 1e-5])
    assert host == pytest.approx(grid)  # the synthetic host clock is the grid itself


def test_send_frames_speed_zero_does_not_wait() -> None:
    ft = FakeTime()
    bus = ListBus(ft)
    frames = [can.Message(timestamp=float(i), arbitration_id=i) for i in range(4)]
    assert send_frames(bus, frames, speed=0.0, clock=ft.clock, sleep=ft.sleep) == 4  # type: ignore[arg-type]
    assert ft.sleeps == []
    with pytest.raises(ConfigError):
        send_frames(bus, frames, speed=-1.0)  # type: ignore[arg-type]


@pytest.fixture
def receiver() -> Iterator[tuple[str, can.BusABC]]:
    channel = f"hil-replay-test-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        yield channel, bus
    finally:
        bus.shutdown()


def _drain(bus: can.BusABC, n: int) -> list[can.Message]:
    got: list[can.Message] = []
    while len(got) < n:
        msg = bus.recv(timeout=2.0)
        if msg is None:
            break
        got.append(msg)
    assert bus.recv(timeout=0.0) is None  # nothing extra
    return got


def _pairs(msgs: list[can.Message]) -> list[tuple[int, bytes]]:
    return [(g.arbitration_id, bytes(g.data)) for g in msgs]


# -- the end of a replay: stop_drives on a scripted bus ------------------------------------


class ScriptedBus:
    """Records what is sent; answers each request with the next scripted Ack (None: none).

    ``pending`` holds frames already received before the end (e.g. a stale Ack).
    """

    def __init__(self, answers: dict[int, list[m.AckResult | None]]) -> None:
        self.answers = {fn: collections.deque(a) for fn, a in answers.items()}
        self.sent: list[tuple[int, bytes]] = []
        self.pending: collections.deque[can.Message] = collections.deque()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((msg.arbitration_id, bytes(msg.data)))
        _node, req = decode(msg.arbitration_id, bytes(msg.data))
        fn = int(req.MESSAGE_ID)
        queue = self.answers.get(fn)
        result = queue.popleft() if queue else None
        if result is not None:
            mask = 0xF if result is m.AckResult.OK else 0x0
            arb, data = encode(m.Ack(function=fn, result=result, detail=mask), node_id=1)
            self.pending.append(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.pending.popleft() if self.pending else None


def _stale_ack() -> can.Message:
    """The Ack of the replayed enable (axis 0)."""
    arb, data = encode(m.Ack(function=0x22, result=m.AckResult.OK, detail=0x1), node_id=1)
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False)


def test_stop_drives_disable_acknowledged_at_once() -> None:
    bus = ScriptedBus({0x22: [m.AckResult.OK]})
    (node,) = stop_drives(bus, [1], ack_timeout_s=0.001)  # type: ignore[arg-type]
    assert bus.sent == [DISABLE]
    assert node.disabled and not node.estop_sent
    assert node.describe() == (
        "node 1: AxisEnable(axis_mask=0xF, enable=0): Ack OK (axes 0xF) -> drive disabled"
    )


def test_stop_drives_retries_a_lost_ack() -> None:
    bus = ScriptedBus({0x22: [None, m.AckResult.OK]})
    (node,) = stop_drives(bus, [1], ack_timeout_s=0.001)  # type: ignore[arg-type]
    assert bus.sent == [DISABLE, DISABLE]
    assert node.disabled and not node.estop_sent
    assert [s.outcome for s in node.steps] == ["no Ack within 1 ms", "Ack OK (axes 0xF)"]


def test_stop_drives_escalates_to_estop_when_refused() -> None:
    bus = ScriptedBus({0x22: [m.AckResult.REJECTED], 0x01: [m.AckResult.OK]})
    (node,) = stop_drives(bus, [1], ack_timeout_s=0.001)  # type: ignore[arg-type]
    assert bus.sent == [DISABLE, ESTOP]  # a refusal is not asked again
    assert node.disabled and node.estop_sent
    assert "drive stopped by EStop" in node.describe()


def test_stop_drives_does_not_take_an_ok_for_fewer_axes_for_the_disable() -> None:
    """Issue 19: an OK Ack must name the mask asked for; a disable of every axis Acked for
    axis 0 alone is answered, not done: the EStop follows."""

    class FewerAxes(ScriptedBus):
        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            self.sent.append((msg.arbitration_id, bytes(msg.data)))
            _node, req = decode(msg.arbitration_id, bytes(msg.data))
            detail = 0x1 if isinstance(req, m.AxisEnable) else 0xF
            ack = m.Ack(function=int(req.MESSAGE_ID), result=m.AckResult.OK, detail=detail)
            arb, data = encode(ack, node_id=1)
            self.pending.append(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    bus = FewerAxes({})
    (node,) = stop_drives(bus, [1], ack_timeout_s=0.001)  # type: ignore[arg-type]
    assert bus.sent == [DISABLE, ESTOP]
    assert node.estop_sent and node.steps[0].outcome == "Ack OK (axes 0x1)"
    assert "drive stopped by EStop" in node.describe()


def test_stop_drives_escalates_to_estop_without_acks() -> None:
    bus = ScriptedBus({0x01: [None, m.AckResult.OK]})
    (node,) = stop_drives(bus, [1], ack_timeout_s=0.001)  # type: ignore[arg-type]
    assert bus.sent == [DISABLE] * 3 + [ESTOP] * 2
    assert node.disabled and node.estop_sent


@pytest.mark.parametrize("late", [False, True])
def test_stop_drives_does_not_take_the_replayed_enables_ack_for_its_own(late: bool) -> None:
    # The replay sent one AxisEnable; its Ack is queued before the end begins, or (a card
    # still working through a backlog) arrives after the end's first disable. Then
    # nothing answers: the disable is not confirmed.
    class LateBus(ScriptedBus):
        def recv(self, timeout: float | None = None) -> can.Message | None:
            if late and not self.sent:
                return None
            return super().recv(timeout)

    bus = LateBus({})
    bus.pending.append(_stale_ack())
    (node,) = stop_drives(
        bus,  # type: ignore[arg-type]
        [1],
        ack_timeout_s=0.001,
        earlier_requests={(1, 0x22): 1},
        watchdog_ms={1: 5000},
    )
    assert bus.sent == [DISABLE] * 3 + [ESTOP] * 3
    assert not node.disabled
    text = node.describe()
    assert "NOT CONFIRMED" in text and "after 5000 ms" in text


def test_stop_drives_takes_the_ack_after_the_replayed_ones() -> None:
    bus = ScriptedBus({0x22: [m.AckResult.OK]})
    bus.pending.append(_stale_ack())
    (node,) = stop_drives(
        bus,  # type: ignore[arg-type]
        [1],
        ack_timeout_s=0.001,
        earlier_requests={(1, 0x22): 1},
    )
    assert bus.sent == [DISABLE]
    assert [s.outcome for s in node.steps] == ["Ack OK (axes 0xF)"]


def test_stop_drives_second_interrupt_still_sends_the_estop() -> None:
    class InterruptedBus(ScriptedBus):
        def recv(self, timeout: float | None = None) -> can.Message | None:
            if self.sent:  # Ctrl-C while waiting for the first Ack
                raise KeyboardInterrupt
            return None

    bus = InterruptedBus({})
    with pytest.raises(KeyboardInterrupt):
        stop_drives(bus, [1, 2], ack_timeout_s=1.0)  # type: ignore[arg-type]
    estop_2 = encode(m.EStop(reason=0), node_id=2)
    assert bus.sent == [DISABLE, ESTOP, estop_2]


# -- replays onto a bare virtual bus: nothing answers --------------------------------------


def test_replay_to_virtual_bus_receives_same_frames(
    tmp_path: Path, receiver: tuple[str, can.BusABC]
) -> None:
    channel, rx_bus = receiver
    src = write_synthetic_run(tmp_path / "run.mcap", n_cycles=30)
    runlog = read_run(src)
    expected = logged_frames(runlog, "/can/tx")
    assert len(expected) == 60  # SYNC + command per cycle
    res = replay_to_bus(
        runlog, parse_target("vcan", channel=channel), speed=0.0, ack_timeout_s=0.001
    )
    assert res.frames_sent == 60
    got = _drain(rx_bus, 60 + 6)
    assert _pairs(got[:60]) == _pairs(expected)
    # No card acknowledges on this bus: three disables, then three EStops.
    assert _pairs(got[60:]) == [DISABLE] * 3 + [ESTOP] * 3
    (node,) = res.shutdown
    assert node.node_id == 1 and not node.disabled and node.estop_sent


def test_cli_replay_to_virtual(tmp_path: Path, receiver: tuple[str, can.BusABC]) -> None:
    channel, rx_bus = receiver
    src = write_synthetic_run(tmp_path / "run.mcap", n_cycles=5)
    r = CliRunner().invoke(replay_cmd, [str(src), "--to", f"virtual:{channel}", "--speed", "0"])
    assert r.exit_code == 0, r.output
    assert r.stdout.splitlines() == [
        f"sent 10 logged host-to-card frames on virtual channel '{channel}'",
        "end, node 1: NOT CONFIRMED: no card acknowledged (is one on the bus?); if one is "
        "there, its command watchdog stops the drive after its timeout",
        "  sent AxisEnable(axis_mask=0xF, enable=0) x3: no Ack within 5 ms",
        "  sent EStop(reason=0) x3: no Ack within 5 ms",
    ]
    got = _drain(rx_bus, 16)
    first = encode(m.Sync(seq=0), node_id=1)
    assert (got[0].arbitration_id, bytes(got[0].data)) == first
    assert _pairs(got[10:]) == [DISABLE] * 3 + [ESTOP] * 3
    r = CliRunner().invoke(replay_cmd, [str(src), "--to", "can0"])
    assert r.exit_code == 2 and "--force" in r.stderr


def _frames_in_order(runlog: RunLog) -> list[tuple[int, bytes]]:
    return [(f.arbitration_id, bytes(f.data)) for f in logged_frames(runlog, "/can/tx")]


def test_e2e_replay_frames_to_virtual_bus(
    real_runs: dict[str, Path], receiver: tuple[str, can.BusABC]
) -> None:
    channel, rx_bus = receiver
    runlog = read_run(real_runs["lqr"])
    expected = _frames_in_order(runlog)
    res = replay_to_bus(
        runlog, parse_target("vcan", channel=channel), speed=0.0, ack_timeout_s=0.001
    )
    assert res.frames_sent == len(expected) > 400
    got = _drain(rx_bus, len(expected) + 6)
    assert _pairs(got[: len(expected)]) == expected
    assert _pairs(got[len(expected) :]) == [DISABLE] * 3 + [ESTOP] * 3


# -- replays onto the simulated card ---------------------------------------------------------


@pytest.fixture(scope="module")
def long_watchdog_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2 s lockstep LQR run of the whole stack whose logged SetWatchdog asks for 5 s.

    No rig file may set a watchdog that long (docs/rig-file.md: the rail's physics bounds
    it), so the run's SetWatchdog frame is rewritten: a log from elsewhere may hold
    anything, and the replay onto a real-time card must outlast this test's waits."""
    from hil.run.runner import RunOptions, run_once

    tmp = tmp_path_factory.mktemp("wd")
    res = run_once(
        RunOptions(
            backend="vcan",
            lockstep=True,
            duration_s=2.0,
            log_path=tmp / "lqr.mcap",
            controller="lqr",
        )
    )
    assert res.error is None, res.error
    set_watchdog_id, long_data = encode(m.SetWatchdog(timeout_ms=LONG_WATCHDOG_MS), node_id=1)

    def long_watchdog(topic: str, payload: dict[str, Any]) -> None:
        if topic == "/can/tx":
            for fr in payload["frames"]:
                if fr["id"] == set_watchdog_id:
                    fr["data"] = long_data.hex()

    return rewrite_run(tmp / "lqr.mcap", tmp / "lqr-wd5s.mcap", long_watchdog)


@pytest.fixture
def sim_card() -> Iterator[tuple[str, SimCanNode]]:
    """The simulated card in real time on its own python-can virtual bus (started)."""
    rig = load_rig("single")
    fw = CardFirmware(
        sim_params(rig),
        node_id=rig.node_id,
        lockstep=False,
        initial_angle_rad=0.05,
        watchdog_timeout_ms=LONG_WATCHDOG_MS,  # the logged SetWatchdog sets it again
    )
    channel = f"hil-replay-card-{uuid.uuid4().hex[:8]}"
    node = SimCanNode(can.Bus(interface="virtual", channel=channel), fw, owns_bus=True)
    node.start()
    try:
        yield channel, node
    finally:
        node.close()


def _drive_events(node: SimCanNode) -> list[str]:
    return [e.kind for e in node.events if e.kind != "clear_fault"]


def _no_disable(topic: str, payload: dict[str, Any]) -> None:
    """Drop the frames that stop a drive (AxisEnable with enable=0, EStop) from /can/tx."""
    if topic == "/can/tx":
        payload["frames"] = [
            fr
            for fr in payload["frames"]
            if not (fr["id"] >> 4 == 0x22 and fr["data"].endswith("00")) and fr["id"] >> 4 != 0x01
        ]


def test_replay_onto_the_card_ends_with_the_drive_disabled(
    long_watchdog_run: Path, sim_card: tuple[str, SimCanNode], tmp_path: Path
) -> None:
    channel, node = sim_card
    # Whether or not the run logged its own disable at the end, the replayed frames
    # leave the drive enabled: the replay's end has to disable it.
    runlog = read_run(rewrite_run(long_watchdog_run, tmp_path / "no-disable.mcap", _no_disable))
    frames = logged_frames(runlog)
    decoded = [decode(f.arbitration_id, bytes(f.data))[1] for f in frames]
    enables = [msg for msg in decoded if isinstance(msg, m.AxisEnable)]
    assert enables == [m.AxisEnable(axis_mask=0x1, enable=1)]
    res = replay_to_bus(runlog, parse_target(f"virtual:{channel}"), speed=0.0, ack_timeout_s=WAIT_S)
    assert not node.firmware.drive_enabled  # right after the replay returned
    assert res.frames_sent == len(frames)
    (end,) = res.shutdown
    assert [(s.request, s.outcome) for s in end.steps] == [
        ("AxisEnable(axis_mask=0xF, enable=0)", "Ack OK (axes 0xF)")
    ]
    assert end.watchdog_ms == LONG_WATCHDOG_MS
    # Enabled by the replayed frames, disabled by the replay's end: no watchdog, no limit.
    assert _drive_events(node) == ["enable", "disable"]
    assert node.stats.commands == 400


def test_interrupted_replay_onto_the_card_ends_with_the_drive_disabled(
    long_watchdog_run: Path, sim_card: tuple[str, SimCanNode], caplog: pytest.LogCaptureFixture
) -> None:
    channel, node = sim_card
    runlog = read_run(long_watchdog_run)
    n_frames = len(logged_frames(runlog))
    sleeps = 0

    def sleep_then_ctrl_c(dt_s: float) -> None:
        # Ctrl-C half a second into the replay, once the card has the drive enabled.
        nonlocal sleeps
        sleeps += 1
        time.sleep(dt_s)
        if sleeps == 100:
            deadline = time.monotonic() + WAIT_S
            while not node.firmware.drive_enabled and time.monotonic() < deadline:
                time.sleep(0.001)
            assert node.firmware.drive_enabled
            raise KeyboardInterrupt

    caplog.set_level(logging.INFO, logger="hil.runlog")
    with pytest.raises(KeyboardInterrupt):
        replay_to_bus(
            runlog,
            parse_target(f"virtual:{channel}"),
            cycle_timing=True,
            ack_timeout_s=WAIT_S,
            sleep=sleep_then_ctrl_c,
        )
    assert not node.firmware.drive_enabled  # right after the replay returned
    assert _drive_events(node) == ["enable", "disable"]
    assert 0 < node.stats.commands < 400
    warning = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warning) == 1
    assert warning[0].startswith("replay stopped after ")
    assert f"of {n_frames} frames (interrupted); node 1: AxisEnable" in warning[0]
    assert warning[0].endswith("Ack OK (axes 0xF) -> drive disabled")
    sent = [r.getMessage() for r in caplog.records if r.getMessage().startswith("end of replay")]
    assert sent == [
        "end of replay, node 1: sent AxisEnable(axis_mask=0xF, enable=0): Ack OK (axes 0xF)"
    ]

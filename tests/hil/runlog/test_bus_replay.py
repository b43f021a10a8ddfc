"""Tests of hil.runlog.bus_replay and ``hil replay --to``."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from click.testing import CliRunner

from firmware_protocol import encode
from firmware_protocol import messages as m
from hil.cli.logs import replay as replay_cmd
from hil.errors import ConfigError
from hil.runlog.bus_replay import parse_target, replay_to_bus, send_frames
from hil.runlog.contents import logged_frames
from hil.runlog.mcap_read import RunLog, read_run
from tests.hil.runlog.synthetic import write_synthetic_run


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


def test_replay_to_virtual_bus_receives_same_frames(
    tmp_path: Path, receiver: tuple[str, can.BusABC]
) -> None:
    channel, rx_bus = receiver
    src = write_synthetic_run(tmp_path / "run.mcap", n_cycles=30)
    runlog = read_run(src)
    expected = logged_frames(runlog, "/can/tx")
    assert len(expected) == 60  # SYNC + command per cycle
    n = replay_to_bus(runlog, parse_target("vcan", channel=channel), speed=0.0)
    assert n == 60
    got = _drain(rx_bus, n)
    assert [(g.arbitration_id, bytes(g.data)) for g in got] == [
        (e.arbitration_id, bytes(e.data)) for e in expected
    ]


def test_cli_replay_to_virtual(tmp_path: Path, receiver: tuple[str, can.BusABC]) -> None:
    channel, rx_bus = receiver
    src = write_synthetic_run(tmp_path / "run.mcap", n_cycles=5)
    r = CliRunner().invoke(replay_cmd, [str(src), "--to", f"virtual:{channel}", "--speed", "0"])
    assert r.exit_code == 0, r.output
    assert "sent 10" in r.stdout
    got = _drain(rx_bus, 10)
    first = encode(m.Sync(seq=0), node_id=1)
    assert (got[0].arbitration_id, bytes(got[0].data)) == first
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
    n = replay_to_bus(runlog, parse_target("vcan", channel=channel), speed=0.0)
    assert n == len(expected) > 400
    got = _drain(rx_bus, n)
    assert [(g.arbitration_id, bytes(g.data)) for g in got] == expected

"""End-to-end runs in lockstep against the simulated card on a python-can virtual bus.

These go through the real path: rig file → controller → CanCard → python-can
``virtual`` bus → simulated card firmware → physics, and back, logged to MCAP.
"""

from __future__ import annotations

import logging
import math
import uuid
from pathlib import Path
from typing import Any

import can
import pytest
from click.testing import CliRunner

from firmware_protocol import decode
from firmware_protocol.messages import Ack, AckResult, AxisEnable, CommandMode, Message, MessageId
from hil.control.controllers.base import ControlOutput, Measurement
from hil.control.design import build_controller
from hil.control.loop import ControlLoop, FrameCollector
from hil.errors import CardFault, CardTimeout, ExitCode, NoCard, ProtocolMismatch, SafetyStop
from hil.rig.backends import open_backend
from hil.rig.config import load_rig, with_table_overrides
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run
from hil.runlog.recording import McapRecorder


def _run(tmp_path: Path, name: str = "run.mcap", backend_override: str = "vcan", **kw: Any) -> Any:
    kw.setdefault("lockstep", True)
    opts = RunOptions(backend=backend_override, log_path=tmp_path / name, **kw)
    return run_once(opts)


@pytest.mark.parametrize("controller", ["lqr", "pidnnc"])
def test_lockstep_run_balances(tmp_path: Path, controller: str) -> None:
    res = _run(tmp_path, duration_s=30.0, initial_angle_rad=0.05, controller=controller)
    assert res.error is None
    log = read_run(tmp_path / "run.mcap")
    assert not log.truncated
    rig = load_rig("single")
    fb = log.topic("/feedback")
    assert len(fb) == 6000
    assert all(abs(m["y"][0]) < rig.rail.soft_limit_m for m in fb)
    late = [m for m in fb if m["t"] >= 3.0]
    assert max(abs(m["y"][1]) for m in late) < 0.01
    kinds = {e["kind"] for e in log.topic("/events")}
    assert kinds <= {"handshake", "enabled", "disabled"}, kinds
    # the ground truth is logged apart from the encoders, and agrees with them
    truth = log.topic("/sim/truth")
    assert len(truth) == 6000
    assert abs(truth[-1]["theta_rad"][0] - fb[-1]["y"][1]) < 2 * math.pi / 10000 * 2
    meta = log.run_config()
    assert meta["controller"]["type"] == controller
    assert meta["rig"]["kind"] == "single"


def test_same_seed_gives_identical_commands(tmp_path: Path) -> None:
    a = _run(tmp_path, "a.mcap", duration_s=3.0, seed=7)
    b = _run(tmp_path, "b.mcap", duration_s=3.0, seed=7)
    assert a.error is None and b.error is None
    from mcap.reader import make_reader

    def commands(p: Path) -> list[bytes]:
        with open(p, "rb") as f:
            return [m.data for _s, c, m in make_reader(f).iter_messages() if c.topic == "/command"]

    ca, cb = commands(tmp_path / "a.mcap"), commands(tmp_path / "b.mcap")
    assert len(ca) == 600 and ca == cb


def _frames(log: Any, topic: str, after_cycles: int = 0) -> list[Message]:
    """The frames of ``topic``, decoded; with ``after_cycles`` = the run's cycles, those
    logged after every cycle's own message (one a cycle): the shutdown's, stamped at the
    cycle in which the card saw them (the last Sync's), and a cycle cut short."""
    return [
        decode(f["id"], bytes.fromhex(f["data"]))[1]
        for m in log.topic(topic)[after_cycles:]
        for f in m["frames"]
    ]


def test_handshake_mismatch_is_refused(tmp_path: Path) -> None:
    res = _run(tmp_path, duration_s=1.0, sim_options={"protocol_version": (2, 0)})
    assert isinstance(res.error, ProtocolMismatch)
    assert "2.0" in str(res.error)
    log = read_run(tmp_path / "run.mcap")
    kinds = [e["kind"] for e in log.topic("/events")]
    assert kinds == ["ProtocolMismatch"]  # nothing enabled: no disable, no disable_failed
    assert res.summary.drive_at_end == "not_enabled"
    assert not any(isinstance(m, AxisEnable) for m in _frames(log, "/can/tx"))


def test_the_disable_at_the_end_is_in_the_log(tmp_path: Path) -> None:
    # Issue #9 item 2: the frames after the last cycle reach /can/tx and /can/rx.
    res = _run(tmp_path, duration_s=1.0, controller="lqr")
    assert res.error is None and res.summary.drive_at_end == "disabled"
    log = read_run(tmp_path / "run.mcap")
    end = res.summary.cycles
    tx, rx = _frames(log, "/can/tx", end), _frames(log, "/can/rx", end)
    assert tx[0] == AxisEnable(0xF, 0)
    assert rx[0] == Ack(int(MessageId.AXIS_ENABLE), AckResult.OK, 0xF)
    # the same message shape as every cycle's, after every cycle's
    last_tx = log.topic("/can/tx")[-1]
    assert set(last_tx) == set(log.topic("/can/tx")[0])
    # at the cycle in which the card saw it: the last Sync's (a lockstep card's clock
    # moves only on Sync), after that cycle's own frames
    assert last_tx["k"] == end - 1 and last_tx["log_time_ns"] == round((end - 1) * 0.005e9)
    assert log.topic("/events")[-1]["kind"] == "disabled"


def test_no_card_is_one_line_and_nothing_is_disabled(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Issue #9 item 8: a bus with no card on it.
    bus = f"virtual:nobody-{uuid.uuid4().hex[:8]}"
    with caplog.at_level(logging.WARNING), pytest.raises(NoCard) as info:
        _run(tmp_path, duration_s=1.0, backend_override=bus, lockstep=False)
    text = str(info.value)
    assert text == f"no card (node 1) answered the handshake on {bus} within 500 ms"
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    log = read_run(tmp_path / "run.mcap")
    assert not log.truncated
    assert [(e["kind"], e["message"]) for e in log.topic("/events")] == [("no_card", text)]
    tx = _frames(log, "/can/tx")
    # the Hello, and at most the one quiet disable of closing the card
    assert tx[0].__class__.__name__ == "Hello" and tx[1:] in ([], [AxisEnable(0xF, 0)])


def test_hil_run_with_no_card_says_so_in_one_line(tmp_path: Path) -> None:
    from hil.cli.app import cli

    bus = f"virtual:nobody-{uuid.uuid4().hex[:8]}"
    res = CliRunner().invoke(
        cli, ["run", "--backend", bus, "--duration", "1", "--log", str(tmp_path / "x.mcap")]
    )
    assert res.exit_code == ExitCode.CARD_TIMEOUT, res.output
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert lines == [f"hil: error: no card (node 1) answered the handshake on {bus} within 500 ms"]


def _loop(tmp_path: Path, rig: Any, controller: Any = None, **backend_kw: Any) -> Any:
    frames = FrameCollector()
    backend = open_backend("vcan", rig, lockstep=True, tap=frames.tap, **backend_kw)
    rec = McapRecorder(tmp_path / "trip.mcap")
    ctl = controller or build_controller("lqr", rig)
    loop = ControlLoop(
        backend.card,
        ctl,
        rig,
        recorder=rec,
        lockstep=True,
        frames=frames,
        truth=backend.truth_record,
    )
    return loop, backend, rec


def _trip(
    tmp_path: Path,
    rig: Any,
    exc: type[BaseException],
    controller: Any = None,
    before: Any = None,
    **backend_kw: Any,
) -> tuple[BaseException, Any]:
    loop, backend, rec = _loop(tmp_path, rig, controller, **backend_kw)
    if before is not None:
        before(loop, backend)
    try:
        with pytest.raises(exc) as info:
            loop.run(5.0)
        sim = backend.sim
        assert sim is not None
        drive_enabled = sim.firmware.drive_enabled
    finally:
        backend.close()
        rec.close()
    assert not drive_enabled, "every fault path ends with the drive disabled"
    log = read_run(tmp_path / "trip.mcap")
    kinds = [e["kind"] for e in log.topic("/events")]
    assert kinds[-1] == "disabled"
    # and the disable is in the log, with its Ack, after every cycle's frames
    end = loop.summary.cycles
    assert AxisEnable(0xF, 0) in _frames(log, "/can/tx", end)
    assert Ack(int(MessageId.AXIS_ENABLE), AckResult.OK, 0xF) in _frames(log, "/can/rx", end)
    return info.value, kinds


def test_trip_soft_limit(tmp_path: Path) -> None:
    # An offset x encoder makes the host see the cart beyond its soft limit at once.
    rig = load_rig("single")
    cpm = rig.encoders[0].counts_per_unit
    rig = with_table_overrides(rig, {"sim": {"encoder_offset_counts": [int(0.31 * cpm), 0]}})
    err, kinds = _trip(tmp_path, rig, SafetyStop)
    assert err.kind == "soft_limit" and "soft_limit" in kinds  # type: ignore[attr-defined]
    # the controlled stop's braking commands are logged too, each as its own cycle
    log = read_run(tmp_path / "trip.mcap")
    braking = [
        m["k"]
        for m in log.topic("/can/tx")
        for f in m["frames"]
        if f["id"] >> 4 == MessageId.COMMAND
        and decode(f["id"], bytes.fromhex(f["data"]))[1].mode is CommandMode.VELOCITY  # type: ignore[attr-defined]
    ]
    assert braking and braking == sorted(set(braking))


def test_trip_fallen(tmp_path: Path) -> None:
    rig = load_rig("single")
    err, kinds = _trip(tmp_path, rig, SafetyStop, initial_angle_rad=rig.safety.theta_max_rad + 0.05)
    assert err.kind == "fallen" and "fallen" in kinds  # type: ignore[attr-defined]


def test_trip_saturation(tmp_path: Path) -> None:
    rig = load_rig("single")
    rig = with_table_overrides(rig, {"safety": {"u_max_mps2": 0.01, "saturation_trip_s": 0.02}})
    err, kinds = _trip(tmp_path, rig, SafetyStop, initial_angle_rad=0.1)
    assert err.kind in ("saturation", "fallen")  # type: ignore[attr-defined]
    assert err.kind == "saturation", kinds  # type: ignore[attr-defined]


class _NanController:
    name = "nan"

    def __init__(self, after: int) -> None:
        self.after = after

    def reset(self) -> None:
        pass

    def step(self, meas: Measurement) -> ControlOutput:
        return ControlOutput(u=math.nan if meas.k >= self.after else 0.0)

    def describe(self) -> dict[str, Any]:
        return {"type": "nan"}


def test_trip_non_finite(tmp_path: Path) -> None:
    err, kinds = _trip(tmp_path, load_rig("single"), SafetyStop, controller=_NanController(10))
    assert err.kind == "non_finite" and "non_finite" in kinds  # type: ignore[attr-defined]
    # The trip's cycle: its feedback and the controller's record logged on the way out
    # (the loop's writers one by one), its command not (none was sent).
    log = read_run(tmp_path / "trip.mcap")
    last = {t: log.topic(t)[-1]["k"] for t in ("/feedback", "/controller", "/command", "/timing")}
    assert last == {"/feedback": 10, "/controller": 10, "/command": 9, "/timing": 9}


def test_trip_feedback_timeout(tmp_path: Path) -> None:
    # The card stops answering SYNCs (feedback lost) after 200 cycles; it still
    # handles everything else, so the host's disable is acknowledged.
    def drop_syncs_after(loop: Any, backend: Any) -> None:
        fw = backend.sim.firmware
        real_handle = fw.handle
        seen = {"syncs": 0}

        def handle(arb_id: int, data: bytes, now_s: float = 0.0) -> list[tuple[int, bytes]]:
            if arb_id >> 4 == 0x02:
                seen["syncs"] += 1
                if seen["syncs"] > 200:
                    return []
            return real_handle(arb_id, data, now_s)

        fw.handle = handle

    _err, kinds = _trip(tmp_path, load_rig("single"), CardTimeout, before=drop_syncs_after)
    assert "feedback_timeout" in kinds


def test_trip_card_fault_limit_switch(tmp_path: Path) -> None:
    # Drive the cart into the rail: soft limit and safety as wide as the rig file allows,
    # so the card's own limit switch is what stops it. A soft limit 1 mm from the switch
    # needs the shortest blind interval (docs/rig-file.md: 1/2 u_max t^2 <= 1 mm): the
    # shortest watchdog and feedback timeout (lockstep: neither trips).
    rig = load_rig("single")
    rig = with_table_overrides(
        rig,
        {
            "rail": {"soft_limit_m": rig.rail.limit_switch_m - 1e-3},
            "safety": {
                "theta_max_rad": math.pi / 2,
                "saturation_trip_s": 60.0,
                "watchdog_ms": 10,
                "feedback_timeout_periods": 1,
            },
        },
    )

    class Push:
        name = "push"

        def reset(self) -> None:
            pass

        def step(self, meas: Measurement) -> ControlOutput:
            return ControlOutput(u=3.0)

        def describe(self) -> dict[str, Any]:
            return {"type": "push"}

    _err, kinds = _trip(tmp_path, rig, (CardFault, SafetyStop), controller=Push())
    # Either the card's limit switch (CardFault) or the host's soft limit may
    # see it first; both must end disabled with the reason logged.
    host = [k for k in kinds if k != "card_fault_event"]
    assert host[-2] in ("CardFault", "soft_limit"), kinds


def test_vcan_bus_selectors(tmp_path: Path) -> None:
    """vcan:virtual runs over python-can's own virtual interface, vcan:local over the
    private in-process bus; the same seed gives the same deterministic log on both."""
    from tests.hil.run.test_reference_run import digest

    real = can.Bus
    interfaces: list[str] = []

    def spy(*args: Any, **kw: Any) -> Any:
        bus = real(*args, **kw)
        interfaces.append(type(bus).__name__)
        return bus

    args: dict[str, Any] = {"duration_s": 1.0, "seed": 5, "initial_angle_rad": 0.1}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(can, "Bus", spy)
        virtual = _run(tmp_path, "v.mcap", backend_override="vcan:virtual", **args)
    assert virtual.error is None and "python-can virtual bus" in virtual.backend
    assert interfaces == ["VirtualBus", "VirtualBus"]
    local = _run(tmp_path, "l.mcap", backend_override="vcan:local", **args)
    assert local.error is None and "in-process bus" in local.backend
    a, b = digest(tmp_path / "v.mcap"), digest(tmp_path / "l.mcap")
    assert a == b and a["/feedback"]["count"] == 200


def test_vcan_unknown_bus_is_refused(tmp_path: Path) -> None:
    from hil.errors import BackendUnavailable

    with pytest.raises(BackendUnavailable, match="vcan:virtual"):
        _run(tmp_path, "x.mcap", duration_s=0.5, backend_override="vcan:bogus")


def test_adaptive_eta_run_from_the_preset(tmp_path: Path) -> None:
    """--eta-mode adaptive works with the preset's eta_max and logs eta within its cap."""
    res = _run(tmp_path, "ad.mcap", duration_s=10.0, controller="pidnnc", eta_mode="adaptive")
    assert res.error is None
    ctl = read_run(tmp_path / "ad.mcap").topic("/controller")
    eta_max = load_rig("single").table("pidnnc")["eta_max"]
    assert all(abs(m["eta"]) <= eta_max for m in ctl)
    assert any(m["eta"] != 0.0 for m in ctl)  # it did adapt

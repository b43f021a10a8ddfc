"""Every lab fault injected into the simulated card (sim_backend.faults), and how the host
handles it (docs/fault-policy.md).

Lockstep runs against the simulated card on a python-can virtual bus, except where said.
In lockstep the simulation clock is ``k * T`` at the k-th Sync, so a fault at ``t = 2``
(k = 400 with T = 5 ms) is seen by the host's cycle 400 or 401; the numbers below are
counted by hand from the frames of a cycle (PROTOCOL.md §5: the host's Sync, the card's
four AxisFeedback frames and FeedbackTime, the host's Command).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from drivers.registry import open_card
from firmware_protocol import decode, encode
from firmware_protocol.messages import Ack, AckResult, AxisEnable, EStop, Message, MessageId, Sync
from hil.control.design import build_controller
from hil.control.loop import NON_TRIP_EVENTS, ControlLoop, FrameCollector
from hil.errors import ConfigError, DisableFailed, ExitCode, exit_code_for
from hil.rig.backends import axis_configs, sim_params
from hil.rig.config import load_rig, parse_assignment, with_assignments
from hil.run import runner
from hil.run.runner import RunOptions, RunResult, run_once
from hil.runlog.mcap_read import RunLog, read_run
from hil.runlog.recording import McapRecorder
from sim_backend.can_node import SimCanNode
from sim_backend.faults import (
    ERROR_FRAME,
    EVENT_KIND,
    Burst,
    Corrupt,
    Drop,
    FaultInjector,
    FaultPlan,
    Glitch,
    Latency,
    Limit,
    Mute,
    fault_from_table,
    fault_plan,
    parse_fault,
    spec_of,
)
from sim_backend.firmware import CardFirmware
from sim_backend.link_node import SimLinkNode
from sim_backend.stream_node import StreamNode
from tests.hil.rig_fixtures import LOOP_HEALTH_OFF, RELAXED_ASSIGNMENTS

RIG = load_rig("single")
T = RIG.period_s  # 5 ms
ERROR_FRAME_ID = ERROR_FRAME[0]
#: /events kinds of the end of a run (how the drive was left)
SHUTDOWN_KINDS = frozenset({"disabled", "disable_failed", "estop", "estop_failed"})
#: /sim/events kinds after which the cart's drive is off
DRIVE_OFF = frozenset(
    {"disable", "watchdog", "limit_min", "limit_max", "estop", "drive", "bus", "reboot"}
)


# --- helpers ------------------------------------------------------------------------------


class Run:
    """A finished run: the result, its log and the simulated card (closed, inspectable)."""

    def __init__(self, result: RunResult, log: RunLog, node: SimLinkNode) -> None:
        self.result = result
        self.log = log
        self.node = node
        self.events = log.topic("/events")
        self.sim_events = log.topic("/sim/events")

    @property
    def exit_code(self) -> ExitCode:
        err = self.result.error
        return ExitCode.OK if err is None else exit_code_for(err)

    @property
    def cause_code(self) -> ExitCode:
        """The exit code of what stopped the run (under a DisableFailed, its cause)."""
        err = self.result.error
        if isinstance(err, DisableFailed) and err.__cause__ is not None:
            err = err.__cause__
        return ExitCode.OK if err is None else exit_code_for(err)

    def shutdown_frames(self) -> tuple[list[Message], list[Message]]:
        """The frames sent and received after the last control cycle (decoded)."""
        end = self.result.summary.cycles
        out: list[list[Message]] = []
        for topic in ("/can/tx", "/can/rx"):
            msgs = self.log.topic(topic)[end:]  # after every cycle's own message
            out.append(
                [
                    decode(f["id"], bytes.fromhex(f["data"]))[1]
                    for m in msgs
                    for f in m["frames"]
                    if f["id"] != ERROR_FRAME_ID
                ]
            )
        return out[0], out[1]

    def kinds(self) -> list[str]:
        return [e["kind"] for e in self.events]

    def host_kinds(self) -> list[str]:
        """The host's own event kinds (not the card's FaultEvents it relays)."""
        return [k for k in self.kinds() if k != "card_fault_event"]

    def trip(self) -> dict[str, Any]:
        """The host's stop event (its detection of the fault)."""
        kind = self.result.summary.stop_kind
        assert kind is not None, "the run was not stopped"
        return next(e for e in self.events if e["kind"] == kind)

    def drive_off_t(self) -> float:
        """When the simulated drive went off for good (sim time, s)."""
        assert not self.node.firmware.drive_enabled, "the simulated drive is still enabled"
        last_off = None
        for ev in self.sim_events:
            if ev["kind"] == "enable":
                last_off = None
            elif ev["kind"] in DRIVE_OFF and last_off is None:
                last_off = ev["t"]
        assert last_off is not None, [e["kind"] for e in self.sim_events]
        return float(last_off)

    def injected(self) -> list[str]:
        return [e["message"] for e in self.sim_events if e["kind"] == EVENT_KIND]


def _run(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    *faults: str,
    duration_s: float = 3.0,
    sets: Sequence[tuple[str, Any]] = (),
    lockstep: bool = True,
    tamper: Callable[[CardFirmware], None] | None = None,
    **kw: Any,
) -> Run:
    nodes: list[SimLinkNode] = []
    real_open = runner.open_backend

    def spy(*args: Any, **kwargs: Any) -> Any:
        backend = real_open(*args, **kwargs)
        assert isinstance(backend.sim, SimLinkNode)  # vcan: the in-process link
        nodes.append(backend.sim)
        if tamper is not None:
            tamper(backend.sim.firmware)
        return backend

    monkeypatch.setattr(runner, "open_backend", spy)
    path = tmp_path / "run.mcap"
    opts = RunOptions(
        backend="vcan",
        lockstep=lockstep,
        controller="lqr",
        duration_s=duration_s,
        log_path=path,
        faults=faults,
        assignments=tuple(sets),
        **kw,
    )
    result = run_once(opts)
    log = read_run(path)
    assert not log.truncated, "the log must be finalised whatever happened"
    return Run(result, log, nodes[0])


def _assert_stopped_and_disabled(
    run: Run, code: ExitCode, kind: str, *, drive_at_end: str = "disabled"
) -> float:
    """The run stopped with ``code``/``kind`` (under exit 8 when the disable failed) and
    the simulated drive was off within two periods of the host's detection; returns the
    detection time."""
    summary = run.result.summary
    assert summary.drive_at_end == drive_at_end, run.kinds()
    if drive_at_end == "disabled":
        assert run.exit_code is code, run.result.error
    else:
        assert run.exit_code is ExitCode.DISABLE_FAILED, run.result.error
        assert run.cause_code is code, run.result.error
    assert summary.stop_kind == kind
    trip_t = float(run.trip()["t"])
    assert run.drive_off_t() <= trip_t + 2 * T + 1e-9
    return trip_t


def _assert_balanced(run: Run) -> None:
    assert run.result.error is None, run.result.error
    fb = run.log.topic("/feedback")
    late = [m for m in fb if m["t"] >= run.result.options.duration_s - 1.0]
    assert late and max(abs(m["y"][1]) for m in late) < 0.02
    assert run.kinds()[-1] == "disabled"
    assert not run.node.firmware.drive_enabled


def _assert_missed_events(run: Run) -> None:
    missed = run.result.summary.missed_feedback
    events = [e for e in run.events if e["kind"] == "feedback_missed"]
    # rate-limited: the first miss, then every 100th
    assert len(events) == 1 + missed // 100
    assert events[0]["message"].startswith("no valid feedback")


# --- parsing ------------------------------------------------------------------------------


def test_parse_every_kind_and_round_trip() -> None:
    cases = {
        "drop:p=0.05": Drop(p=0.05),
        "burst:t=2.0,n=20": Burst(t_s=2.0, n=20),
        "latency:ms=2,jitter_ms=1": Latency(latency_ms=2.0, jitter_ms=1.0),
        "corrupt:p=0.001": Corrupt(p=0.001),
        "mute:t=3": Mute(t_s=3.0),
        "reboot:t=3": parse_fault("reboot:t=3.0"),
        "glitch:t=2,axis=1,counts=500": Glitch(t_s=2.0, axis=1, counts=500),
        "limit:t=2,side=max": Limit(t_s=2.0, side="max"),
        "busoff:t=2": parse_fault("busoff : t = 2"),
        "mute:t=1,until=1.5": Mute(t_s=1.0, until_s=1.5),
    }
    for text, expected in cases.items():
        fault = parse_fault(text)
        assert fault == expected
        assert parse_fault(spec_of(fault)) == fault
    table = fault_from_table({"kind": "glitch", "t": 2, "counts": -300})
    assert table == Glitch(t_s=2.0, axis=1, counts=-300)
    plan = fault_plan(["drop:p=0.1"], tables=[{"kind": "reboot", "t": 1.0}])
    assert plan.specs() == ["reboot:t=1", "drop:p=0.1"]


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("explode:t=1", "unknown fault kind 'explode'"),
        ("drop", "missing key(s) p"),
        ("drop:p=1.5", "probability"),
        ("drop:q=0.1", "unknown key(s) q"),
        ("drop:p0.1", "expected key=value"),
        ("drop:p=0.1,p=0.2", "given twice"),
        ("burst:t=1,n=2.5", "integer"),
        ("burst:t=-1,n=3", ">= 0"),
        ("mute:t=2,until=1", "must be after t"),
        ("glitch:t=1,counts=0", "must not be 0"),
        ("glitch:t=1,axis=4", "0..3"),
        ("limit:t=1,side=left", "'min' or 'max'"),
        ("latency:ms=nan", "finite"),
        ("latency:ms=1e308", "<= 10000 ms"),
        ("latency:ms=1,jitter_ms=20000", "<= 10000 ms"),
        ("reboot:t=x", "must be a number"),
    ],
)
def test_parse_errors_are_clear(text: str, needle: str) -> None:
    with pytest.raises(ValueError, match="--fault") as info:
        parse_fault(text)
    assert needle in str(info.value)


def test_table_errors_name_the_table() -> None:
    with pytest.raises(ValueError, match=r"\[\[fault\]\] #3: needs kind"):
        fault_from_table({"t": 1.0}, "[[fault]] #3")
    with pytest.raises(ValueError, match="n must be an integer"):
        fault_from_table({"kind": "burst", "t": 1.0, "n": True})


def test_bad_fault_is_a_config_error_exit_2(tmp_path: Path) -> None:
    opts = RunOptions(backend="vcan", lockstep=True, log_path=tmp_path / "x.mcap")
    for faults in (("drop:p=2",), ("corrupt:p=0.01",)):  # corrupt: CAN carries whole frames
        with pytest.raises(ConfigError) as info:
            run_once(dataclasses.replace(opts, faults=faults))
        assert exit_code_for(info.value) is ExitCode.USAGE
    assert not (tmp_path / "x.mcap").exists()


def test_busoff_and_corrupt_need_their_transport() -> None:
    with pytest.raises(ValueError, match="needs the card on a CAN bus"):
        FaultPlan((parse_fault("busoff:t=1"),)).check_transport("serial")
    with pytest.raises(ValueError, match="serial link"):
        FaultPlan((parse_fault("corrupt:p=0.1"),)).check_transport("slcan")
    fw = CardFirmware(sim_params(RIG), faults=("busoff:t=1",))
    with pytest.raises(ValueError, match="needs the card on a CAN bus"):
        StreamNode.open_pty(fw)


# --- frame faults -------------------------------------------------------------------------


def test_drop_small_is_tolerated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # p = 1 %, from t = 0.1 s (after the handshake); up to 4 misses in a row tolerated
    p = 0.01
    run = _run(
        tmp_path,
        monkeypatch,
        f"drop:p={p},t=0.1",
        duration_s=5.0,
        sets=[("safety.feedback_timeout_periods", 5)],
    )
    _assert_balanced(run)
    missed = run.result.summary.missed_feedback
    # A cycle misses if its Sync or one of its five feedback frames is lost:
    # q = 1 - (1 - p)^6 = 5.85 %, over the 980 cycles after t = 0.1 s: 57 +- 7.4 (1 sigma).
    n = round((5.0 - 0.1) / T)
    q = 1.0 - (1.0 - p) ** 6
    mean, sigma = n * q, math.sqrt(n * q * (1.0 - q))
    assert mean - 4 * sigma < missed < mean + 4 * sigma
    _assert_missed_events(run)
    stats = run.node.firmware.fault_injector.stats  # type: ignore[union-attr]
    assert stats.rx_lost + stats.tx_lost > missed  # lost Commands cost no feedback
    assert any(m.startswith("drop:p=0.01,t=0.1: active") for m in run.injected())


def test_drop_beyond_tolerance_stops(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # 5 %: a cycle misses with q = 26 %; two in a row (the preset's limit) end the run
    run = _run(tmp_path, monkeypatch, "drop:p=0.05,t=0.1", duration_s=10.0)
    # (seed 0: the link also lost the disable or its Ack; the EStop after it got through)
    _assert_stopped_and_disabled(
        run, ExitCode.CARD_TIMEOUT, "feedback_timeout", drive_at_end="estop"
    )
    assert "2 consecutive cycles" in run.trip()["message"]
    assert run.result.summary.missed_feedback >= 2
    assert run.result.summary.cycles < 2000
    _assert_missed_events(run)


def test_short_burst_costs_one_cycle(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # From t = 2.05 s (k = 410; not a heartbeat instant of either side): the 5 frames
    # lost are the feedback set of k = 410 (its Sync arrived at t = 2.045 s and brought
    # the clock to 2.05 s): exactly one missed cycle, then the loop goes on.
    run = _run(tmp_path, monkeypatch, "burst:t=2.05,n=5", duration_s=3.0)
    _assert_balanced(run)
    assert run.result.summary.missed_feedback == 1
    missed = next(e for e in run.events if e["kind"] == "feedback_missed")
    assert missed["t"] == pytest.approx(410 * T)
    ks = {m["k"] for m in run.log.topic("/feedback")}
    assert 410 not in ks and {409, 411} <= ks
    assert any("5 frames lost" in m for m in run.injected())
    # Offline replay over the gap reproduces every command bit for bit.
    from hil.runlog.verify import verify

    assert verify(run.log).ok


def test_long_burst_stops(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # 8 frames: feedback of k = 410 (5), Command 410, Sync 411 (its feedback is never
    # sent), and the host's disable. Cycle 411 is the second miss in a row: stop; the
    # disable is lost, so an EStop follows at once, and gets through.
    run = _run(tmp_path, monkeypatch, "burst:t=2.05,n=8", duration_s=3.0)
    trip_t = _assert_stopped_and_disabled(
        run, ExitCode.CARD_TIMEOUT, "feedback_timeout", drive_at_end="estop"
    )
    assert trip_t == pytest.approx(411 * T)
    assert run.result.summary.missed_feedback == 2
    assert run.host_kinds()[-2:] == ["disable_failed", "estop"]
    assert run.events[-1]["message"] == "EStop acknowledged: drive off, ESTOP latched"
    stats = run.node.firmware.fault_injector.stats  # type: ignore[union-attr]
    assert (stats.rx_lost, stats.tx_lost) == (3, 5)
    assert any(e["kind"] == "estop" for e in run.sim_events)


def test_small_latency_is_tolerated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # 2..3 ms is within the host's 0.8 T = 4 ms feedback wait: nothing missed
    run = _run(tmp_path, monkeypatch, "latency:ms=2,jitter_ms=1", duration_s=3.0)
    _assert_balanced(run)
    assert run.result.summary.missed_feedback == 0
    stats = run.node.firmware.fault_injector.stats  # type: ignore[union-attr]
    assert stats.tx_delayed > 600 * 5 and stats.tx_late == 0


def test_latency_beyond_the_wait_stops(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # From t = 1 s every reply is 10 ms late: k = 200 and 201 miss, stop. The card still
    # receives the host's disable (the drive goes off) but its Ack misses the one-period
    # wait: an EStop follows at once, and the disable's Ack, when it comes (two periods
    # late), proves the drive off: the run ends as stopped by its trip, not exit 8.
    run = _run(tmp_path, monkeypatch, "latency:ms=10,t=1", duration_s=3.0)
    summary = run.result.summary
    trip_t = _assert_stopped_and_disabled(
        run, ExitCode.CARD_TIMEOUT, "feedback_timeout", drive_at_end="disabled"
    )
    assert trip_t == pytest.approx(201 * T)
    assert summary.missed_feedback == 2
    assert run.host_kinds()[-2:] == ["disable_failed", "disabled"]
    assert run.events[-1]["message"] == "drive disabled (its Ack came late, after the EStop)"
    _, rx = run.shutdown_frames()
    assert any(isinstance(m, Ack) and m.function == MessageId.AXIS_ENABLE for m in rx)
    assert any(e["kind"] == "disable" and "host" in e["message"] for e in run.sim_events)


def test_latency_in_real_time_delays_frames_on_the_clock() -> None:
    # A real-time card polled by hand with a fake clock: the replies leave 2 ms late.
    import can

    now = [0.0]
    fw = CardFirmware(sim_params(RIG), lockstep=False, faults=("latency:ms=2",))
    channel = f"faults-{id(fw)}"
    host = can.Bus(interface="virtual", channel=channel)
    node = SimCanNode(
        can.Bus(interface="virtual", channel=channel), fw, owns_bus=True, clock=lambda: now[0]
    )
    try:
        host.send(can.Message(arbitration_id=0x021, data=b"\x05\x00", is_extended_id=False))
        now[0] = 0.0101
        node.poll()
        assert host.recv(0.0) is None
        now[0] = 0.0115
        node.poll()
        assert host.recv(0.0) is None  # 1.4 ms after the Sync: still held
        now[0] = 0.0122
        node.poll()
        got = []
        while (msg := host.recv(0.0)) is not None:
            got.append(msg.arbitration_id)
        assert got == [0x101, 0x111, 0x121, 0x131, 0x141]
    finally:
        node.close()
        host.shutdown()


def test_mute_stops_and_the_host_disable_still_acts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run = _run(tmp_path, monkeypatch, "mute:t=2", duration_s=3.0)
    trip_t = _assert_stopped_and_disabled(
        run, ExitCode.CARD_TIMEOUT, "feedback_timeout", drive_at_end="unconfirmed"
    )
    assert trip_t == pytest.approx(401 * T)
    # the card heard the host's disable though it could not answer it
    off = [e for e in run.sim_events if e["kind"] == "disable"]
    assert off and off[-1]["t"] == pytest.approx(401 * T)
    # nothing confirmed it, so the host escalated: EStops (heard too), then said so
    assert run.host_kinds()[-2:] == ["disable_failed", "estop_failed"]
    assert any(e["kind"] == "estop" for e in run.sim_events)
    assert any(m.startswith("mute:t=2: the card stops transmitting") for m in run.injected())


def test_short_mute_is_tolerated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # mute from t = 2.000 to 2.004 s: only the feedback of k = 400 (t = 2.000 s) is lost
    run = _run(tmp_path, monkeypatch, "mute:t=2,until=2.004", duration_s=3.0)
    _assert_balanced(run)
    assert run.result.summary.missed_feedback == 1


# --- timed card faults --------------------------------------------------------------------


def test_reboot_is_a_card_fault(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = _run(tmp_path, monkeypatch, "reboot:t=2", duration_s=3.0)
    trip_t = _assert_stopped_and_disabled(run, ExitCode.CARD_FAULT, "CardFault")
    assert "rebooted" in run.trip()["message"]
    # the reboot fires after the latch of k = 400; k = 401 shows the new boot counter
    assert trip_t == pytest.approx(401 * T)
    reboot = next(e for e in run.sim_events if e["kind"] == "reboot")
    assert reboot["t"] == pytest.approx(400 * T)
    assert run.node.firmware.boot_counter == 2
    assert any(m.startswith("reboot:t=2: card reset") for m in run.injected())


def test_encoder_glitch_is_a_safety_stop(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # 500 counts at 1591.5 counts/rad is 0.314 rad in one period, beyond max_step_rad 0.2
    run = _run(tmp_path, monkeypatch, "glitch:t=2,axis=1,counts=500", duration_s=3.0)
    trip_t = _assert_stopped_and_disabled(run, ExitCode.SAFETY_STOP, "encoder_glitch")
    assert trip_t == pytest.approx(400 * T)
    fb = {m["k"]: m for m in run.log.topic("/feedback")}
    assert fb[400]["counts"][1] - fb[399]["counts"][1] > 400
    assert "theta jumped" in run.trip()["message"]


def test_limit_switch_is_a_card_fault(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = _run(tmp_path, monkeypatch, "limit:t=2,side=max", duration_s=3.0)
    trip_t = _assert_stopped_and_disabled(run, ExitCode.CARD_FAULT, "CardFault")
    assert "LIMIT_MAX" in run.trip()["message"]
    assert trip_t == pytest.approx(401 * T)
    lim = next(e for e in run.sim_events if e["kind"] == "limit_max")
    assert lim["t"] == pytest.approx(400 * T)


def test_busoff_error_frames_and_timeout(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = _run(tmp_path, monkeypatch, "busoff:t=2", duration_s=3.0)
    # the card's Acks are error frames now: the disable is not confirmed
    _assert_stopped_and_disabled(
        run, ExitCode.CARD_TIMEOUT, "feedback_timeout", drive_at_end="unconfirmed"
    )
    summary = run.result.summary
    stats = run.node.firmware.fault_injector.stats  # type: ignore[union-attr]
    # the host counted every error frame the card sent while it was still listening
    assert 0 < summary.bus_errors <= stats.error_frames
    bus_events = [e for e in run.events if e["kind"] == "bus_errors"]
    assert bus_events and "error frame" in bus_events[0]["message"]
    # the card latched BUS (PROTOCOL.md §6.8), which disabled its drive at t = 2 s
    bus = next(e for e in run.sim_events if e["kind"] == "bus")
    assert bus["t"] == pytest.approx(400 * T)


def test_rig_file_fault_table(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    preset = Path(__file__).resolve().parents[3] / "hil" / "rig" / "rigs" / "single.toml"
    rig_file = tmp_path / "faulty.toml"
    rig_file.write_text(preset.read_text() + '\n[[fault]]\nkind = "limit"\nt = 1.0\nside = "min"\n')
    run = _run(tmp_path, monkeypatch, rig=str(rig_file), duration_s=2.0)
    _assert_stopped_and_disabled(run, ExitCode.CARD_FAULT, "CardFault")
    assert "LIMIT_MIN" in run.trip()["message"]
    assert run.log.run_config()["faults"] == ["limit:t=1,side=min"]
    # a bad table is refused when the rig is read, before any card is built
    with pytest.raises(ConfigError, match=r"\[\[fault\]\] #0: limit: t must be >= 0"):
        with_assignments(load_rig("single"), [("fault", [{"kind": "limit", "t": -1}])])


# --- the end of a run: the disable, and what follows when it fails ------------------------


def test_a_lost_disable_escalates_to_estop_and_exit_8(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Issue #9 item 4: the burst starts with the last cycle's feedback and swallows the
    # end: the disable, and every EStop after it. The run itself was fine.
    run = _run(tmp_path, monkeypatch, "burst:t=2.995,n=40", duration_s=3.0)
    summary = run.result.summary
    assert run.exit_code is ExitCode.DISABLE_FAILED, run.result.error
    assert isinstance(run.result.error, DisableFailed) and not run.result.error.estop_acked
    assert run.result.error.__cause__ is None and summary.stop_kind is None
    assert summary.drive_at_end == "unconfirmed"
    assert run.host_kinds()[-2:] == ["disable_failed", "estop_failed"]
    failed = run.events[-2]["message"]
    assert "within 5 ms" in failed and "sending EStop" in failed  # one period, not 100 ms
    assert "12 tries one period apart" in run.events[-1]["message"]
    tx, rx = run.shutdown_frames()
    assert tx[0] == AxisEnable(0xF, 0) and rx == []
    # an EStop at once, then one every period (in lockstep a period is one Sync)
    after = tx[1:]
    estops = [i for i, m in enumerate(after) if isinstance(m, EStop)]
    assert len(estops) == 12 and estops[0] == 0
    assert all(isinstance(after[i + 1], Sync) for i in estops[:-1])
    assert [m for m in after if not isinstance(m, EStop | Sync)] == [AxisEnable(0xF, 0)]
    # the card's watchdog ran while the host retried, as it would on a rig
    assert run.drive_off_t() <= 3.0 + RIG.safety.watchdog_ms / 1000 + T + 1e-9
    assert next(e for e in reversed(run.sim_events) if e["kind"] == "watchdog")


def _reject_disable(fw: CardFirmware) -> None:
    """The card answers every disable REJECTED (and handles everything else)."""
    real_handle = fw.handle
    enable_fn = int(MessageId.AXIS_ENABLE)

    def handle(arb_id: int, data: bytes, now_s: float = 0.0) -> list[tuple[int, bytes]]:
        if arb_id >> 4 == enable_fn and len(data) == 2 and data[1] == 0:
            return [encode(Ack(enable_fn, AckResult.REJECTED, data[0]), fw.node_id)]
        return real_handle(arb_id, data, now_s)

    fw.handle = handle  # type: ignore[method-assign]


def test_a_rejected_disable_is_followed_by_estop_at_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run = _run(tmp_path, monkeypatch, duration_s=1.0, tamper=_reject_disable)
    err = run.result.error
    assert run.exit_code is ExitCode.DISABLE_FAILED, err
    assert isinstance(err, DisableFailed) and err.estop_acked
    assert run.result.summary.drive_at_end == "estop"
    assert run.host_kinds()[-2:] == ["disable_failed", "estop"]
    failed = next(e for e in run.events if e["kind"] == "disable_failed")
    assert "REJECTED" in failed["message"]
    tx, rx = run.shutdown_frames()
    assert tx[:2] == [AxisEnable(0xF, 0), EStop(1)]  # nothing in between
    acks = [m for m in rx if isinstance(m, Ack)]
    assert acks[:2] == [
        Ack(int(MessageId.AXIS_ENABLE), AckResult.REJECTED, 0xF),
        Ack(int(MessageId.ESTOP), AckResult.OK, 0xF),
    ]
    assert not run.node.firmware.drive_enabled
    assert run.sim_events[-1]["kind"] == "estop"  # ESTOP latched on every axis
    # and the card's FaultEvents of it are relayed in /events, before the end event
    relayed = [e["message"] for e in run.events if e["kind"] == "card_fault_event"]
    assert relayed == [f"axis {a}: ESTOP" for a in range(4)]


def test_disable_failed_has_its_own_exit_code() -> None:
    err = DisableFailed("x", estop_acked=True)
    # whatever stopped the run before (here a ConfigError, exit 2) is second to it
    err.__cause__ = ConfigError("whatever stopped the run")
    assert exit_code_for(err) is ExitCode.DISABLE_FAILED
    assert int(ExitCode.DISABLE_FAILED) == 8
    assert len({int(c) for c in ExitCode}) == len(ExitCode)


@dataclass
class _Outcome:
    """What a fault run left: its log, the simulated card and the card's events."""

    log: RunLog
    firmware: CardFirmware
    sim_events: list[dict[str, Any]]
    cycles: int


def _serial_corrupt_outcome(tmp_path: Path) -> _Outcome:
    """``corrupt`` needs a byte stream: the card on a pty, the host's SerialCard on it."""
    rig = with_assignments(
        RIG, [("safety.feedback_timeout_periods", 10), ("safety.watchdog_ms", 109)]
    )
    fw = CardFirmware(
        sim_params(rig), lockstep=True, initial_angle_rad=0.05, faults=("corrupt:p=0.001,t=0.1",)
    )
    node = StreamNode.open_pty(fw)
    node.start()
    frames = FrameCollector()
    rec = McapRecorder(tmp_path / "serial.mcap")
    try:
        assert node.path is not None
        card = open_card(f"serial:{node.path}", axis_configs(rig), tap=frames.tap)
        loop = ControlLoop(
            card, build_controller("lqr", rig), rig, recorder=rec, lockstep=True, frames=frames
        )
        try:
            loop.run(1.0)
        finally:
            card.close()
            loop.flush_frames()
    finally:
        node.close()
        rec.close()
    events = [{"t": e.t_s, "kind": e.kind, "message": e.message} for e in fw.events]
    return _Outcome(read_run(tmp_path / "serial.mcap"), fw, events, loop.summary.cycles)


#: One fault of every kind of the fault policy (`hil run --help`, docs/fault-policy.md).
EVERY_FAULT_KIND = [
    "drop:p=0.05,t=0.1",
    "burst:t=2.05,n=8",
    "latency:ms=10,t=1",
    "corrupt:p=0.001,t=0.1",
    "mute:t=2",
    "reboot:t=2",
    "glitch:t=2,axis=1,counts=500",
    "limit:t=2,side=max",
    "busoff:t=2",
]


def test_every_fault_kind_is_covered() -> None:
    from sim_backend.faults import FAULT_KINDS

    assert [parse_fault(spec).KIND for spec in EVERY_FAULT_KIND] == list(FAULT_KINDS)


@pytest.mark.parametrize("spec", EVERY_FAULT_KIND, ids=lambda s: s.split(":")[0])
def test_every_fault_ends_with_the_drive_disabled_logged(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, spec: str
) -> None:
    """Issue #9's done criterion: whatever the fault, the simulated card's drive is off at
    the end, the log has the host's disable frames after the last cycle, and the reason
    is logged on both sides (/events: why the run stopped and how the drive was left;
    /sim/events: what turned the drive off)."""
    if spec.startswith("corrupt"):
        out = _serial_corrupt_outcome(tmp_path)
    else:
        run = _run(tmp_path, monkeypatch, spec, duration_s=3.0)
        out = _Outcome(run.log, run.node.firmware, run.sim_events, run.result.summary.cycles)
    assert not out.firmware.drive_enabled, spec
    events = out.log.topic("/events")
    kinds = [e["kind"] for e in events]
    # how the drive was left, last
    assert kinds[-1] in ("disabled", "estop", "estop_failed"), kinds
    # why the run stopped, if it did: a trip event before the shutdown ones
    stops = [k for k in kinds if k not in NON_TRIP_EVENTS and k not in SHUTDOWN_KINDS]
    assert stops or "disabled" == kinds[-1], kinds
    # the host's disable (and its EStops) are in /can/tx after the last cycle
    tx = [
        decode(f["id"], bytes.fromhex(f["data"]))[1]
        for m in out.log.topic("/can/tx")[out.cycles :]
        for f in m["frames"]
    ]
    assert AxisEnable(0xF, 0) in tx, tx
    if kinds[-1] == "disabled":  # an acknowledged disable: its Ack is in /can/rx
        rx = [
            decode(f["id"], bytes.fromhex(f["data"]))[1]
            for m in out.log.topic("/can/rx")[out.cycles :]
            for f in m["frames"]
            if f["id"] != ERROR_FRAME_ID
        ]
        assert Ack(int(MessageId.AXIS_ENABLE), AckResult.OK, 0xF) in rx, rx
    # the card side: what turned the drive off last is in its events
    off = None
    for ev in out.sim_events:
        if ev["kind"] == "enable":
            off = None
        elif ev["kind"] in DRIVE_OFF and off is None:
            off = ev
    assert off is not None, [e["kind"] for e in out.sim_events]


# --- serial: corrupted bytes over a pty ---------------------------------------------------


def test_corrupt_bytes_on_serial_are_missed_and_tolerated(tmp_path: Path) -> None:
    # The card (lockstep) on a pty in its own thread, the host's SerialCard on the slave.
    rig = with_assignments(
        RIG, [("safety.feedback_timeout_periods", 10), ("safety.watchdog_ms", 109)]
    )
    fw = CardFirmware(
        sim_params(rig), lockstep=True, initial_angle_rad=0.05, faults=("corrupt:p=0.001,t=0.1",)
    )
    node = StreamNode.open_pty(fw)
    node.start()
    frames = FrameCollector()
    rec = McapRecorder(tmp_path / "serial.mcap")
    try:
        assert node.path is not None
        card = open_card(f"serial:{node.path}", axis_configs(rig), tap=frames.tap)
        try:
            loop = ControlLoop(
                card, build_controller("lqr", rig), rig, recorder=rec, lockstep=True, frames=frames
            )
            loop.run(3.0)
            stats = card.stats
        finally:
            card.close()
    finally:
        node.close()
        rec.close()
    summary = loop.summary
    injected = fw.fault_injector.stats  # type: ignore[union-attr]
    assert injected.bytes_corrupted > 0
    assert stats.malformed > 0  # the deframer dropped the damaged frames (CRC, COBS)
    assert summary.missed_feedback > 0
    assert summary.cycles == 600 and not fw.drive_enabled
    log = read_run(tmp_path / "serial.mcap")
    assert [e["kind"] for e in log.topic("/events")][-1] == "disabled"
    assert any(e.kind == EVENT_KIND and e.message.startswith("corrupt") for e in fw.events)


# --- real time: a burst that swallows the host's disable ----------------------------------


def test_real_time_card_watchdog_when_the_host_cannot_reach_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # From t = 0.5 s nothing gets through: the host stops (feedback timeout), its disable
    # is lost too, and the card's own command watchdog disables the drive. Relaxed limits
    # (60 periods, 320 ms: tests/hil/rig_fixtures.py) so that a stall of this shared
    # machine does not stop it first.
    run = _run(
        tmp_path,
        monkeypatch,
        "burst:t=0.5,n=1000000",
        duration_s=3.0,
        lockstep=False,
        sets=[*RELAXED_ASSIGNMENTS, *(parse_assignment(a) for a in LOOP_HEALTH_OFF)],
    )
    assert run.exit_code is ExitCode.DISABLE_FAILED, run.result.error
    assert run.cause_code is ExitCode.CARD_TIMEOUT
    assert run.host_kinds()[-2:] == ["disable_failed", "estop_failed"]
    assert run.result.summary.drive_at_end == "unconfirmed"
    assert not run.node.firmware.drive_enabled
    watchdog = [e for e in run.sim_events if e["kind"] == "watchdog"]
    assert watchdog and watchdog[0]["t"] > 0.5
    assert not any(e["kind"] == "disable" for e in run.sim_events)


# --- hil sim --fault ----------------------------------------------------------------------


def test_hil_sim_fault_option(tmp_path: Path) -> None:
    from hil.cli.sim import sim

    log = tmp_path / "sim.mcap"
    res = CliRunner().invoke(
        sim, ["--fault", "reboot:t=0.05", "--duration", "0.3", "--no-hold", "--log", str(log)]
    )
    assert res.exit_code == 0, res.output
    events = read_run(log).topic("/sim/events")
    kinds = [e["kind"] for e in events]
    assert EVENT_KIND in kinds and "reboot" in kinds
    assert kinds.index(EVENT_KIND) < kinds.index("reboot")
    for args in (
        ["--fault", "corrupt:p=0.1", "--transport", "slcan-pty"],
        ["--fault", "busoff:t=1"],
        ["--fault", "nonsense"],
    ):
        bad = CliRunner().invoke(sim, [*args, "--duration", "0.1", "--log", str(log)])
        assert bad.exit_code == ExitCode.USAGE, bad.output


def test_injector_is_deterministic_per_seed() -> None:
    def lost(seed: int) -> list[bool]:
        fw = CardFirmware(sim_params(RIG), seed=seed)
        inj = FaultInjector(("drop:p=0.3",), seed=seed, node_id=1, period_s=T)
        return [inj.tx(fw, [(0x101, b"\0" * 8)], 0.0) == [] for _ in range(200)]

    a, b, c = lost(1), lost(1), lost(2)
    assert a == b and a != c
    assert 20 < sum(a) < 100  # 30 % of 200 = 60 +- 6.5


def test_glitch_limit_scales_with_the_periods_since_the_last_sample() -> None:
    # After missed feedback the previous sample is n periods old: a cart moving at its
    # top speed covers n times the per-period step, which is no glitch.
    from hil.control.safety import SafetyMonitor
    from hil.errors import SafetyStop

    step_m = RIG.safety.max_step_m
    mon = SafetyMonitor(RIG)
    mon.check_outputs((0.0, 0.0))
    mon.check_outputs((1.5 * step_m, 0.0), periods=2)  # 0.75 step a period
    with pytest.raises(SafetyStop, match=r"x jumped .* in 3 periods") as info:
        mon.check_outputs((1.5 * step_m + 3.5 * step_m, 0.0), periods=3)
    assert info.value.kind == "encoder_glitch"

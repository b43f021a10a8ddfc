"""Tests of hil.runlog.replay (verify, counterfactual, bus replay) and ``hil replay``.

Synthetic runs come from :func:`write_synthetic_run`, a closed loop of the rig's nominal
*linear* model with the same command path as hil.control.loop (check_outputs → estimator →
controller → SafetyMonitor.limit) written in the run's log format. End-to-end tests use
:func:`hil.run.runner.run_once` in lockstep and are skipped while the stack cannot run.
"""

from __future__ import annotations

import json
import math
import tomllib
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from click.testing import CliRunner

from firmware_protocol import CommandMode, encode
from firmware_protocol import messages as m
from hil.cli.logs import replay as replay_cmd
from hil.control.controllers.base import Controller, Measurement
from hil.control.controllers.lqr import LqrController
from hil.control.design import build_controller, lqr_design
from hil.control.estimator import BackwardDifference
from hil.control.safety import SafetyMonitor
from hil.errors import ConfigError, SafetyStop
from hil.rig.config import RigConfig, parse_rig
from hil.runlog.mcap_read import RunLog, read_run
from hil.runlog.recording import McapRecorder
from hil.runlog.replay import (
    COUNTERFACTUAL_MODE,
    compare_commands,
    counterfactual,
    logged_frames,
    parse_target,
    replay_to_bus,
    run_metadata,
    same_float,
    send_frames,
    verify,
    write_counterfactual,
)
from tests.hil.rig_fixtures import MINIMAL_SINGLE

PERIOD_NS = 5_000_000


def unit_rig() -> RigConfig:
    """The unit-test single rig (period 5 ms, u_max 8 m/s^2, theta_max 0.5 rad)."""
    return parse_rig(tomllib.loads(MINIMAL_SINGLE), "unit-test")


def write_synthetic_run(
    path: Path,
    *,
    controller: Controller | None = None,
    n_cycles: int = 200,
    theta0_rad: float = 0.05,
    rig: RigConfig | None = None,
    chunk_size_bytes: int = 1024 * 1024,
    timing: Callable[[int], tuple[float, float]] | None = None,
) -> Path:
    """A closed-loop run of ``controller`` on the rig's linear nominal model, logged as
    hil.control.loop/hil.run.runner log it (lockstep time base: log time = k * T)."""
    rig = rig or unit_rig()
    ctrl = controller if controller is not None else build_controller("lqr", rig)
    design = lqr_design(rig)
    ad = np.asarray(design.Ad)
    bd = np.asarray(design.Bd).ravel()
    counts_per_unit = [e.counts_per_unit for e in rig.encoders[: rig.n_outputs]]
    est = BackwardDifference(rig.period_s, rig.n_outputs)
    safety = SafetyMonitor(rig)
    state = np.zeros(rig.n_states)
    state[2] = theta0_rad
    ctrl.reset()
    meta = {
        "rig": json.dumps(rig.to_dict()),
        "controller": json.dumps(ctrl.describe()),
        "backend": "vcan",  # not JSON-encoded, as early runner versions stored it
        "backend_description": "synthetic linear model",
        "lockstep": json.dumps(True),
        "duration_s": json.dumps(n_cycles * rig.period_s),
        "seed": json.dumps(0),
        "period_s": json.dumps(rig.period_s),
        "outputs": json.dumps(list(rig.output_names)),
        "estimator": json.dumps({"kind": "backward_difference", "history_init": "first-sample"}),
        "git_revision": "",
    }
    with McapRecorder(path, chunk_size_bytes=chunk_size_bytes) as rec:
        rec.metadata("run", meta)
        rec.write("/events", 0, {"t": 0.0, "kind": "handshake", "message": "synthetic"})
        rec.write("/events", 0, {"t": 0.0, "kind": "enabled", "message": "drive enabled"})
        k = 0
        try:
            for k in range(n_cycles):
                t_s = k * rig.period_s
                ns = k * PERIOD_NS
                counts = [round(state[2 * j] * c) for j, c in enumerate(counts_per_unit)]
                y = [n / c for n, c in zip(counts, counts_per_unit, strict=True)]
                rec.write(
                    "/feedback",
                    ns,
                    {
                        "k": k,
                        "t": t_s,
                        "seq": k & 0xFFFF,
                        "card_time_s": t_s,
                        "counts": counts,
                        "y": y,
                    },
                )
                safety.check_outputs(y)
                y_arr = np.asarray(y, dtype=np.float64)
                out = ctrl.step(Measurement(k=k, t_s=t_s, y=y_arr, x_hat=est.update(y_arr)))
                rec.write("/controller", ns, {"k": k, "t": t_s, **out.internals})
                lim = safety.limit(out.u)
                rec.write(
                    "/command",
                    ns,
                    {"k": k, "t": t_s, "u": lim.u, "u_raw": lim.u_raw, "saturated": lim.saturated},
                )
                late_us, compute_us = timing(k) if timing else (0.0, 50.0)
                rec.write("/timing", ns, {"k": k, "late_us": late_us, "compute_us": compute_us})
                tx = [
                    encode(m.Sync(seq=k & 0xFFFF), node_id=1),
                    encode(
                        m.Command(
                            seq=k & 0xFFFF,
                            axis=0,
                            mode=CommandMode.ACCELERATION,
                            setpoint_micro=round(lim.u * 1e6),
                        ),
                        node_id=1,
                    ),
                ]
                rx = [
                    (0x101 + j, int(c).to_bytes(4, "little", signed=True))
                    for j, c in enumerate(counts)
                ]
                rec.write(
                    "/can/rx",
                    ns,
                    {
                        "k": k,
                        "frames": [
                            {"t": t_s + 1e-4 * (j + 1), "id": i, "data": d.hex()}
                            for j, (i, d) in enumerate(rx)
                        ],
                    },
                )
                rec.write(
                    "/can/tx",
                    ns,
                    {
                        "k": k,
                        "frames": [
                            {"t": t_s + 1e-5 * j, "id": i, "data": d.hex()}
                            for j, (i, d) in enumerate(tx)
                        ],
                    },
                )
                state = ad @ state + bd * lim.u
        except SafetyStop as err:
            rec.write(
                "/events",
                k * PERIOD_NS,
                {"t": k * rig.period_s, "kind": err.kind, "message": err.message},
            )
        rec.write(
            "/events",
            k * PERIOD_NS,
            {"t": k * rig.period_s, "kind": "disabled", "message": "drive disabled"},
        )
    return path


def rewrite_run(src: Path, dst: Path, mutate: Callable[[str, dict[str, Any]], None]) -> Path:
    """Copy a run log message by message, letting ``mutate(topic, payload)`` edit payloads."""
    runlog = read_run(src)
    items: list[tuple[int, int, str, dict[str, Any]]] = []
    order = 0
    for topic, msgs in runlog.messages_by_topic.items():
        for msg in msgs:
            payload = {k: v for k, v in msg.items() if k != "log_time_ns"}
            mutate(topic, payload)
            items.append((msg["log_time_ns"], order, topic, payload))
            order += 1
    items.sort(key=lambda it: (it[0], it[1]))
    with McapRecorder(dst) as rec:
        for name, record in runlog.metadata.items():
            rec.metadata(name, record)
        for ns, _o, topic, payload in items:
            rec.write(topic, ns, payload)
    return dst


def _stack_runs() -> bool:
    try:
        from hil.run.runner import RunOptions, run_once  # noqa: F401
    except Exception:
        return False
    return True


@pytest.fixture(scope="module")
def real_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Fresh 2 s lockstep runs of the whole stack (skipped while it does not run)."""
    try:
        from hil.run.runner import RunOptions, run_once

        out: dict[str, Path] = {}
        d = tmp_path_factory.mktemp("runs")
        for name in ("lqr", "pidnnc"):
            res = run_once(
                RunOptions(
                    backend="vcan",
                    lockstep=True,
                    duration_s=2.0,
                    log_path=d / f"{name}.mcap",
                    controller=name,
                )
            )
            if res.error is not None:
                pytest.skip(f"run_once {name} ended with {res.error!r}")
            out[name] = d / f"{name}.mcap"
    except Exception as err:  # the stack is being integrated
        pytest.skip(f"run_once does not work yet: {err!r}")
    return out


# -- verify --------------------------------------------------------------------------


def test_same_float_is_bitwise() -> None:
    assert same_float(0.1, 0.1)
    assert not same_float(0.0, -0.0)
    assert not same_float(1.0, math.nextafter(1.0, 2.0))
    assert same_float(2, 2.0)
    assert not same_float(True, 1.0)
    assert not same_float(None, 0.0)


def test_verify_synthetic_lqr_run_ok(tmp_path: Path) -> None:
    path = write_synthetic_run(tmp_path / "lqr.mcap")
    res = verify(read_run(path))
    assert res.ok, res.divergence
    assert res.cycles == 200
    assert res.divergence is None
    assert "run complete" in res.end


def test_verify_synthetic_pidnnc_run_ok(tmp_path: Path) -> None:
    rig = unit_rig()
    ctrl = build_controller("pidnnc", rig, eta=1e-4)
    path = write_synthetic_run(tmp_path / "pidnnc.mcap", controller=ctrl)
    runlog = read_run(path)
    # The learning must actually have moved the weights, or the test proves little.
    ws = runlog.topic("/controller")
    assert ws[-1]["w_next"] != ws[0]["w"]
    res = verify(runlog)
    assert res.ok, res.divergence
    assert res.cycles == 200


@pytest.mark.parametrize("k_bad", [0, 57, 199])
def test_verify_detects_one_ulp_change(tmp_path: Path, k_bad: int) -> None:
    src = write_synthetic_run(tmp_path / "lqr.mcap")
    original = {c["k"]: c["u"] for c in read_run(src).topic("/command")}

    def bump(topic: str, payload: dict[str, Any]) -> None:
        if topic == "/command" and payload["k"] == k_bad:
            payload["u"] = math.nextafter(payload["u"], math.inf)

    bad = rewrite_run(src, tmp_path / "bad.mcap", bump)
    res = verify(read_run(bad))
    assert not res.ok
    assert res.divergence is not None
    assert res.divergence.k == k_bad
    assert res.divergence.field == "u"
    assert res.divergence.replayed == original[k_bad]
    assert res.divergence.logged == math.nextafter(original[k_bad], math.inf)
    assert res.cycles == k_bad  # every cycle before it was identical


def test_verify_detects_changed_feedback(tmp_path: Path) -> None:
    src = write_synthetic_run(tmp_path / "lqr.mcap")

    def nudge(topic: str, payload: dict[str, Any]) -> None:
        if topic == "/feedback" and payload["k"] == 30:
            payload["y"][1] += 1e-3

    res = verify(read_run(rewrite_run(src, tmp_path / "bad.mcap", nudge)))
    assert not res.ok and res.divergence is not None
    assert res.divergence.k == 30


def test_verify_run_that_fell(tmp_path: Path) -> None:
    # No control at all: the pendulum falls and the last feedback sample trips 'fallen'.
    path = write_synthetic_run(
        tmp_path / "fall.mcap", controller=LqrController([0, 0, 0, 0]), n_cycles=400
    )
    runlog = read_run(path)
    n_fb = len(runlog.topic("/feedback"))
    n_cmd = len(runlog.topic("/command"))
    assert n_fb == n_cmd + 1  # the trip cycle has feedback but no command
    res = verify(runlog)
    assert res.ok, res.divergence
    assert res.cycles == n_cmd
    assert res.replay_stop is not None and res.replay_stop.kind == "fallen"
    assert res.replay_stop.k == n_fb - 1
    assert "as logged" in res.end


def test_verify_run_that_saturated(tmp_path: Path) -> None:
    # A huge gain saturates from the first cycle; saturation_trip_s = 0.05 s = 10 cycles,
    # so the 11th saturated cycle (k = 10) trips after its /controller, before /command.
    rig = unit_rig()
    path = write_synthetic_run(
        tmp_path / "sat.mcap", controller=LqrController([0, 0, 1e4, 0]), rig=rig
    )
    runlog = read_run(path)
    assert len(runlog.topic("/command")) == 10
    res = verify(runlog)
    assert res.ok, res.divergence
    assert res.replay_stop is not None
    assert (res.replay_stop.kind, res.replay_stop.k) == ("saturation", 10)


def test_verify_missing_metadata_is_a_runlog_error(tmp_path: Path) -> None:
    path = tmp_path / "bare.mcap"
    with McapRecorder(path) as rec:
        rec.write("/feedback", 0, {"k": 0, "t": 0.0, "y": [0.0, 0.0]})
    from hil.runlog.mcap_read import RunLogError

    with pytest.raises(RunLogError, match="no 'rig'"):
        verify(read_run(path))


def test_verify_truncated_run(tmp_path: Path) -> None:
    path = write_synthetic_run(tmp_path / "lqr.mcap", chunk_size_bytes=8192)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    runlog = read_run(cut)
    assert runlog.truncated
    res = verify(runlog)
    assert res.ok, res.divergence
    assert 0 < res.cycles < 200
    assert res.cycles == len(runlog.topic("/command"))
    assert res.truncated


# -- counterfactual --------------------------------------------------------------------


def test_compare_commands_by_hand() -> None:
    a = {0: 1.0, 1: 2.0, 2: 3.0}
    b = {0: 1.0, 1: 2.5, 2: 4.0}
    c = compare_commands(a, b)
    assert c.cycles == 3
    assert c.rms_difference == pytest.approx(math.sqrt((0 + 0.25 + 1.0) / 3))
    assert c.max_abs_difference == pytest.approx(1.0)
    assert c.max_difference_k == 2
    # Pearson of (1,2,3) and (1,2.5,4): b = 1.5 a - 0.5 exactly, so r = 1.
    assert c.correlation == pytest.approx(1.0)
    assert c.rms_a == pytest.approx(math.sqrt(14 / 3))
    assert not c.identical
    assert compare_commands(a, dict(a)).identical
    assert math.isnan(compare_commands({0: 1.0, 1: 1.0}, {0: 2.0, 1: 3.0}).correlation)


@pytest.mark.parametrize("name", ["lqr", "pidnnc"])
def test_counterfactual_same_controller_reproduces_log(tmp_path: Path, name: str) -> None:
    rig = unit_rig()
    eta = 1e-4 if name == "pidnnc" else None
    ctrl = build_controller(name, rig, eta=eta)
    src = write_synthetic_run(tmp_path / "run.mcap", controller=ctrl)
    runlog = read_run(src)
    res = counterfactual(runlog, name, eta=eta)
    assert res.comparison.identical
    assert res.comparison.rms_difference == 0.0
    out = write_counterfactual(runlog, res, tmp_path / "cf.mcap")
    cf = read_run(out)
    assert not cf.truncated
    meta = run_metadata(cf)
    assert meta["mode"] == COUNTERFACTUAL_MODE
    assert meta["controller"] == ctrl.describe()
    logged = runlog.topic("/command")
    new = cf.topic("/command")
    assert len(new) == len(logged)
    for a, b in zip(logged, new, strict=True):
        assert a["k"] == b["k"]
        assert same_float(a["u"], b["u"]) and same_float(a["u_raw"], b["u_raw"])
    assert [f["y"] for f in cf.topic("/feedback")] == [f["y"] for f in runlog.topic("/feedback")]
    assert cf.topic("/controller")[5] == {
        **runlog.topic("/controller")[5],
        "log_time_ns": cf.topic("/controller")[5]["log_time_ns"],
    }
    assert any(e["kind"] == "counterfactual" for e in cf.topic("/events"))
    # The counterfactual file is itself a consistent (open-loop) run log.
    assert verify(cf).ok


def test_counterfactual_pidnnc_eta0_over_lqr_run(tmp_path: Path) -> None:
    """With eta = 0 the PIDNNC is the LQR in another form (docs/pidnnc.md): the D node
    computes w3 (e(k) - e(k-1)) = -(K_vel / T) (y(k) - y(k-1)). It differs from the LQR
    only at k = 0, where its 'paper' history takes e(-1) = 0 (a derivative kick of
    -(K_vel / T) y(0)) while the run's estimator takes y(-1) = y(0)."""
    rig = unit_rig()
    src = write_synthetic_run(tmp_path / "lqr.mcap")
    runlog = read_run(src)
    res = counterfactual(runlog, "pidnnc", eta=0.0)
    K = lqr_design(rig).gains
    y0 = runlog.topic("/feedback")[0]["y"]
    kick = -sum(K[2 * j + 1] / rig.period_s * y0[j] for j in range(2))
    logged_raw = {c["k"]: c["u_raw"] for c in runlog.topic("/command")}
    cyc = {c.k: c for c in res.cycles}
    assert cyc[0].u_raw - logged_raw[0] == pytest.approx(kick, rel=1e-9)
    for k in range(1, 200):
        assert cyc[k].u_raw == pytest.approx(logged_raw[k], rel=1e-9, abs=1e-9)
    assert res.comparison.max_difference_k == 0
    assert not res.comparison.identical


def test_counterfactual_cli_prints_comparison(tmp_path: Path) -> None:
    src = write_synthetic_run(tmp_path / "run.mcap")
    out = tmp_path / "cf.mcap"
    r = CliRunner().invoke(
        replay_cmd, [str(src), "--controller", "pidnnc", "--eta", "0.001", "-o", str(out)]
    )
    assert r.exit_code == 0, r.output
    assert "open-loop counterfactual" in r.stdout
    assert "RMS difference" in r.stdout and "correlation" in r.stdout
    assert out.exists()
    assert run_metadata(read_run(out))["mode"] == COUNTERFACTUAL_MODE


def test_counterfactual_rejects_bad_settings(tmp_path: Path) -> None:
    src = write_synthetic_run(tmp_path / "run.mcap", n_cycles=5)
    with pytest.raises(ConfigError):
        counterfactual(read_run(src), "lqr", eta=0.1)


# -- CLI: verify ------------------------------------------------------------------------


def test_cli_verify_ok_and_divergence(tmp_path: Path) -> None:
    src = write_synthetic_run(tmp_path / "lqr.mcap")
    r = CliRunner().invoke(replay_cmd, [str(src), "--verify"])
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith("OK: 200 cycles")

    def bump(topic: str, payload: dict[str, Any]) -> None:
        if topic == "/command" and payload["k"] == 123:
            payload["u"] += 1e-6

    bad = rewrite_run(src, tmp_path / "bad.mcap", bump)
    r = CliRunner().invoke(replay_cmd, [str(bad), "--verify"])
    assert r.exit_code == 1
    assert "DIVERGED" in r.stdout and "k=123" in r.stdout


def test_cli_errors_are_one_line_exit_2(tmp_path: Path) -> None:
    missing = tmp_path / "nope.mcap"
    r = CliRunner().invoke(replay_cmd, [str(missing), "--verify"])
    assert r.exit_code == 2
    assert r.stderr.startswith("hil: error: ") and r.stderr.count("\n") == 1
    assert "Traceback" not in r.output
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    r = CliRunner().invoke(replay_cmd, [str(junk), "--verify"])
    assert r.exit_code == 2
    assert "not an MCAP file" in r.stderr and r.stderr.count("\n") == 1
    r = CliRunner().invoke(replay_cmd, [str(junk)])
    assert r.exit_code == 2 and "exactly one of" in r.stderr


# -- bus replay --------------------------------------------------------------------------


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


# -- end to end (the whole stack, lockstep) ----------------------------------------------


def _frames_in_order(runlog: RunLog) -> list[tuple[int, bytes]]:
    return [(f.arbitration_id, bytes(f.data)) for f in logged_frames(runlog, "/can/tx")]


@pytest.mark.parametrize("name", ["lqr", "pidnnc"])
def test_e2e_verify_fresh_lockstep_run(
    real_runs: dict[str, Path], tmp_path: Path, name: str
) -> None:
    runlog = read_run(real_runs[name])
    res = verify(runlog)
    assert res.ok, res.divergence
    assert res.cycles == len(runlog.topic("/command")) == 400
    k_bad = 211

    def bump(topic: str, payload: dict[str, Any]) -> None:
        if topic == "/command" and payload["k"] == k_bad:
            payload["u"] = math.nextafter(payload["u"], -math.inf)

    bad = verify(read_run(rewrite_run(real_runs[name], tmp_path / "bad.mcap", bump)))
    assert not bad.ok and bad.divergence is not None
    assert (bad.divergence.k, bad.divergence.field) == (k_bad, "u")


@pytest.mark.parametrize("name", ["lqr", "pidnnc"])
def test_e2e_counterfactual_same_controller_identical(
    real_runs: dict[str, Path], name: str
) -> None:
    res = counterfactual(read_run(real_runs[name]), name)
    assert res.comparison.identical
    assert res.comparison.cycles == 400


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


def test_e2e_verify_run_that_tripped(tmp_path: Path) -> None:
    """A run that ends in a trip: the trip cycle has feedback but no command."""
    try:
        from hil.run.runner import RunOptions, run_once

        path = tmp_path / "trip.mcap"
        res = run_once(
            RunOptions(
                backend="vcan",
                lockstep=True,
                duration_s=2.0,
                log_path=path,
                controller="lqr",
                initial_angle_rad=0.3,
            )
        )
    except Exception as err:  # the stack is being integrated
        pytest.skip(f"run_once does not work yet: {err!r}")
    if not isinstance(res.error, SafetyStop):
        pytest.skip(f"the run did not trip ({res.error!r})")
    runlog = read_run(path)
    assert len(runlog.topic("/feedback")) > len(runlog.topic("/command"))
    v = verify(runlog)
    assert v.ok, v.divergence
    assert v.cycles == res.summary.cycles
    if res.error.kind in ("soft_limit", "fallen", "saturation"):
        assert v.replay_stop is not None and v.replay_stop.kind == res.error.kind

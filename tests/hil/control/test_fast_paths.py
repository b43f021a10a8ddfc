"""The loop's per-cycle shortcuts build the same objects as the ordinary way."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from hil.control.controllers.base import (
    ControlOutput,
    Measurement,
    builds_like_init,
    control_output,
    measurement,
)
from hil.control.frames import LoopWriters
from hil.control.loop import FrameCollector


def test_measurement_and_control_output_equal_the_constructors() -> None:
    y, x_hat = np.array([0.1, 0.2]), np.array([0.1, 0.0, 0.2, 0.0])
    meas = measurement(3, 0.015, y, x_hat)
    ref = Measurement(k=3, t_s=0.015, y=y, x_hat=x_hat)
    assert type(meas) is Measurement and vars(meas) == vars(ref)
    assert list(vars(meas)) == ["k", "t_s", "y", "x_hat", "periods"]
    assert meas.periods == 1
    late = measurement(4, 0.02, y, x_hat, 1.8)
    assert vars(late) == vars(Measurement(k=4, t_s=0.02, y=y, x_hat=x_hat, periods=1.8))
    internals = {"x_hat": [0.1]}
    out = control_output(-1.5, internals)
    assert out == ControlOutput(u=-1.5, internals=internals) and out.internals is internals


def test_builds_like_init_refuses_what_the_shortcut_would_get_wrong() -> None:
    @dataclass(frozen=True)
    class Plain:
        a: int
        b: int

    @dataclass(frozen=True)
    class Checked:
        a: int

        def __post_init__(self) -> None:
            if self.a < 0:
                raise ValueError("a < 0")

    @dataclass(frozen=True, slots=True)
    class Slotted:
        a: int

    assert builds_like_init(Plain, ("a", "b"))
    assert not builds_like_init(Plain, ("b", "a"))  # another field order
    assert not builds_like_init(Checked, ("a",))
    assert not builds_like_init(Slotted, ("a",))


def test_the_frame_collector_gives_the_frames_of_the_cycle_as_items() -> None:
    frames = FrameCollector()
    t0 = frames._t0
    buf = bytearray(b"\x01\x02")
    frames.tap("rx", t0 + 0.5, 0x181, buf)
    buf[0] = 0xFF  # the caller's buffer changes after the tap: the frame does not
    frames.tap("tx", t0 + 0.25, 0x201, b"\xab")
    rx, tx = frames.take()
    assert rx == [{"t": pytest.approx(0.5), "id": 0x181, "data": "0102"}]
    assert tx == [{"t": pytest.approx(0.25), "id": 0x201, "data": "ab"}]
    assert frames.take() == ([], [])


def test_frames_read_together_share_one_rounded_time() -> None:
    # take() rounds a time once for the frames in a row that have it: each item's t is
    # still its own frame's, to the ns, in the frames' order.
    frames = FrameCollector()
    t0 = frames._t0
    times = [t0 + 0.1234567891, t0 + 0.1234567891, t0 + 0.2, t0 + 0.1234567891, t0 + 0.3]
    for i, t in enumerate(times):
        frames.tap("rx", t, 0x100 + i, bytes([i]))
    rx, tx = frames.take()
    assert tx == []
    assert rx == [
        {"t": round((t - t0) * 1e9) / 1e9, "id": 0x100 + i, "data": f"{i:02x}"}
        for i, t in enumerate(times)
    ]


def test_the_loop_writes_only_the_topics_a_recorder_keeps() -> None:
    # hil sweep's recorder keeps /feedback and /controller (its topics set): the loop
    # builds no other payload for it; a recorder without one gets every topic, through
    # write_shaped where it has one (but /controller: write, whose shaper it is).
    written: list[tuple[str, str]] = []

    class Keeps:
        topics = frozenset({"/feedback", "/controller"})

        def write(self, topic: str, log_time_ns: int, payload: dict[str, object]) -> None:
            written.append(("write", topic))

    class Shapes:
        def write(self, topic: str, log_time_ns: int, payload: dict[str, object]) -> None:
            written.append(("write", topic))

        def write_shaped(self, topic: str, log_time_ns: int, payload: dict[str, object]) -> None:
            written.append(("write_shaped", topic))

    keeps = LoopWriters.of(Keeps(), truth=True, frames=True)
    assert keeps.fb is not None and keeps.ctl is not None
    assert keeps.cmd is keeps.timing is keeps.truth is keeps.rx is keeps.tx is None
    assert keeps.flush is None and LoopWriters.of(None, truth=True, frames=True) == LoopWriters()
    every = LoopWriters.of(Shapes(), truth=True, frames=False)
    assert every.rx is None and every.tx is None
    for put in (every.fb, every.ctl, every.cmd, every.timing, every.truth):
        assert put is not None
        put(0, {"k": 0})
    assert written == [
        ("write_shaped", "/feedback"),
        ("write", "/controller"),
        ("write_shaped", "/command"),
        ("write_shaped", "/timing"),
        ("write_shaped", "/sim/truth"),
    ]


@pytest.mark.parametrize("eta_mode", ["fixed", "adaptive"])
def test_a_run_whose_log_keeps_no_controller_topic_runs_the_same(eta_mode: str) -> None:
    # without /controller in the log the PIDNNC builds only the internals the loop reads
    # (base.Controller.log_internals): the same commands and the same run summary
    import struct

    from hil.control.design import build_controller
    from hil.control.loop import ControlLoop
    from hil.rig.backends import open_backend
    from hil.rig.config import load_rig

    class Keeps:
        def __init__(self, topics: frozenset[str]) -> None:
            self.topics = topics
            self.got: list[tuple[str, dict[str, object]]] = []

        def write(self, topic: str, log_time_ns: int, payload: dict[str, object]) -> None:
            self.got.append((topic, dict(payload)))

    rig = load_rig("single")
    runs = []
    for topics in ({"/command"}, {"/command", "/controller"}):
        ctl = build_controller("pidnnc", rig, eta_mode=eta_mode)
        rec = Keeps(frozenset(topics))
        backend = open_backend("vcan", rig, lockstep=True, initial_angle_rad=0.05)
        try:
            loop = ControlLoop(backend.card, ctl, rig, recorder=rec, lockstep=True)
            summary = loop.run(1.0)
        finally:
            backend.close()
        assert ctl.log_internals is ("/controller" in topics)
        u = [struct.pack("<d", p["u"]) for t, p in rec.got if t == "/command"]
        controller = [p for t, p in rec.got if t == "/controller"]
        counts = (summary.cycles, summary.eta_bound_cycles, summary.eta_capped_cycles)
        runs.append((u, counts, summary.final_x_m, summary.rms_theta_rad, len(controller)))
        if controller:
            assert {"e", "w", "w_next", "dV_pred", "sgn"} <= set(controller[-1])
    assert runs[0][:4] == runs[1][:4] and runs[0][1][1] > 0
    assert runs[0][4] == 0 and runs[1][4] == runs[1][1][0]


@pytest.mark.parametrize("name", ["pidnnc", "lqr"])
def test_the_internals_are_controller_s_record_and_written_as_they_are(name: str) -> None:
    # The PIDNNC's and the LQR's internals begin with the measurement's k and t
    # (internals_logged): the loop hands them to /controller's writer as they are, where
    # it would otherwise copy them behind its own k and t; the same keys in the same
    # order, the same values.
    from hil.control.design import build_controller
    from hil.rig.config import load_rig

    rig = load_rig("single")
    ctl = build_controller(name, rig)
    assert ctl.internals_logged is True
    for k in range(3):
        meas = Measurement(k=k, t_s=k * 0.005, y=[0.01, -0.02], x_hat=[0.01, 0.0, -0.02, 0.0])
        internals = ctl.step(meas).internals
        assert list(internals)[:2] == ["k", "t"] and (internals["k"], internals["t"]) == (
            k,
            k * 0.005,
        )
        copied = {"k": k, "t": k * 0.005, **internals}  # what the loop writes otherwise
        assert list(copied) == list(internals) and copied == internals


def test_the_lqrs_command_is_the_same_without_its_internals() -> None:
    from hil.control.design import build_controller
    from hil.rig.config import load_rig

    rig = load_rig("single")
    logged, unlogged = build_controller("lqr", rig), build_controller("lqr", rig)
    unlogged.log_internals = False
    meas = Measurement(k=4, t_s=0.02, y=[0.01, -0.02], x_hat=[0.01, 0.3, -0.02, -0.1])
    full, bare = logged.step(meas), unlogged.step(meas)
    assert bare.u == full.u and bare.internals == {}
    assert full.internals == {"k": 4, "t": 0.02, "x_hat": [0.01, 0.3, -0.02, -0.1]}


def test_the_frame_collectors_set_tap_makes_the_items_the_frame_tap_would() -> None:
    one, by_set = FrameCollector(), FrameCollector()
    t0, t1 = one._t0, by_set._t0
    frames = [(0x181, b"\x01\x02"), (0x182, bytearray(b"\x03")), (0x183, memoryview(b"\x04"))]
    for arb_id, data in frames:
        one.tap("rx", t0 + 0.1234567891, arb_id, data)
    one.tap("tx", t0 + 0.2, 0x201, b"\xab")
    by_set.tap.frames("rx", t1 + 0.1234567891, frames)  # type: ignore[attr-defined]
    by_set.tap.frames("tx", t1 + 0.2, [(0x201, b"\xab")])  # type: ignore[attr-defined]
    assert by_set.take() == one.take()
    assert by_set.take() == ([], [])

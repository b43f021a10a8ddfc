"""The compiled sim (:class:`sim_backend.c_sim.CSim`) on its own: its build, the pieces
the conformance suite does not see (the noise drawn in blocks, the truth's dict, the plant's
copy, the Commands that wait for the next frame, real time in chunks), and the scenarios it
leaves to the Python sim. tests/sim_backend/test_conformance.py runs every card test and
the differential tests on it; tests/hil/run/test_compiled_sim.py holds whole runs' logs."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_protocol import c_build, decode, encode
from firmware_protocol import messages as m
from sim_backend.c_bindings import SIM_FLAGS, build_sim_library
from sim_backend.c_sim import MAX_PULSES, NOISE_BLOCK, CSim, unsupported
from sim_backend.card_types import PulseDisturbance
from sim_backend.firmware import CardFirmware
from sim_backend.operator import PoleRaise, PoleSwing, ScriptedOperator, SwitchPushOff
from sim_backend.params import SimParams
from tests.sim_backend.sim_fixtures import make_params, rig_doc

ACC = m.CommandMode.ACCELERATION


def _pair(c_sim_library: Path, **kw: Any) -> tuple[CardFirmware, CSim]:
    params = make_params(noise_counts=kw.pop("noise_counts", 0.0))
    return CardFirmware(params, **kw), CSim(params, library=c_sim_library, **kw)


def _cycle(fw: Any, k: int, u: float = 0.0) -> list[Any]:
    out = list(fw.handle(*encode(m.Sync(k & 0xFFFF), 1)))
    out += fw.handle(*encode(m.Command(k & 0xFFFF, 0, ACC, round(u * 1e6)), 1))
    return out


def test_the_library_is_built_with_the_float_flags(c_sim_library: Path, tmp_path: Path) -> None:
    again = build_sim_library(c_sim_library.parent, werror=True)
    assert again == c_sim_library  # cached by the sources' and flags' hash
    assert c_sim_library.name.startswith("libhilsim-")
    assert "-ffp-contract=off" in SIM_FLAGS and "-fno-fast-math" in SIM_FLAGS


def test_no_compiler_is_one_clear_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(c_build.CCompilerUnavailable, match=r"compiled sim \(--sim c\) needs"):
        build_sim_library(tmp_path)


def test_noise_drawn_in_blocks_is_the_generators_stream(c_sim_library: Path) -> None:
    """More Syncs than one block of noise holds: the counts stay the Python card's."""
    py, c = _pair(c_sim_library, noise_counts=2.5, seed=9, initial_state=0.1)
    cycles = NOISE_BLOCK // 2 + 50  # two noisy axes a Sync: past the first refill
    for k in range(cycles):
        assert _cycle(py, k) == _cycle(c, k), k
    # and numpy's block draw is its one-at-a-time draw
    a, b = np.random.default_rng(4), np.random.default_rng(4)
    block = np.empty(100)
    b.standard_normal(out=block)
    assert [float(a.standard_normal()) for _ in range(100)] == list(block)


def test_the_lazy_generator_is_the_seeded_generator() -> None:
    """card_setup's generator, made at its first draw (issue #24: no numpy without
    noise), draws what ``default_rng(seed)`` draws, one at a time and in blocks."""
    from sim_backend.card_setup import LazyGenerator

    lazy, eager = LazyGenerator(9), np.random.default_rng(9)
    assert lazy._gen is None  # nothing made before the first draw
    assert [float(lazy.standard_normal()) for _ in range(5)] == [
        float(eager.standard_normal()) for _ in range(5)
    ]
    block, want = np.empty(64), np.empty(64)
    lazy.standard_normal(out=block)
    eager.standard_normal(out=want)
    assert block.tolist() == want.tolist()
    assert lazy.random() == eager.random()  # the Generator's other methods too


def test_truth_dict_is_truth_to_dict(c_sim_library: Path) -> None:
    params = make_params()
    for links in (1, 2):
        if links == 2:
            params = SimParams.from_dict(rig_doc("double"))
        c = CSim(params, library=c_sim_library, initial_state=0.2)
        c.handle(*encode(m.AxisEnable(1, 1), 1))
        for k in range(70):
            _cycle(c, k, 3.0)
            got = c.truth_dict_for(k)
            truth = c.truth_for(k)
            assert truth is not None and got == truth.to_dict()
            assert list(got) == list(truth.to_dict())  # key order too
        # an older seq from the history, and one never latched
        old = c.truth_for(30)
        assert old is not None and c.truth_dict_for(30) == old.to_dict()
        assert c.truth_dict_for(2) is None and c.truth_for(2) is None  # evicted (64 kept)


def test_physics_is_a_copy_whose_set_state_places_the_plant(c_sim_library: Path) -> None:
    py, c = _pair(c_sim_library, initial_state=math.pi)
    for fw in (py, c):
        fw.handle(*encode(m.AxisEnable(1, 1), 1))
        for k in range(20):
            _cycle(fw, k, 1.0)
    assert c.physics.state() == py.physics.state()
    assert c.physics.truth() == py.physics.truth() == c.truth()
    assert c.physics.energy_j() == py.physics.energy_j()
    for fw in (py, c):
        fw.physics.set_state(0.1, 0.0, [math.pi - 0.2], [0.5])
        for k in range(20, 40):
            _cycle(fw, k, -1.0)
    assert c.truth() == py.truth()
    with pytest.raises(ValueError, match="beyond the end stops"):
        c.physics.set_state(5.0, 0.0, [0.0], [0.0])


def test_a_waiting_command_is_applied_before_what_reads_it(c_sim_library: Path) -> None:
    """The Command handed over with the next frame: the counters, a reboot and an injected
    fault see it applied first, as on the Python card."""
    py, c = _pair(c_sim_library, initial_state=0.0)
    for fw in (py, c):
        fw.handle(*encode(m.AxisEnable(1, 1), 1))
        fw.handle(*encode(m.Sync(0), 1))
        assert fw.handle(*encode(m.Command(0, 0, ACC, 2_000_000), 1)) == []
    assert c.stats == py.stats and c.stats.commands == 1
    for fw in (py, c):
        fw.handle(*encode(m.Command(1, 0, ACC, 1_000_000), 1))
    assert py.inject_fault(0, m.FaultCode.DRIVE) == c.inject_fault(0, m.FaultCode.DRIVE)
    for fw in (py, c):
        fw.handle(*encode(m.Command(2, 0, ACC, 1_000_000), 1))  # ignored: not enabled
        fw.reboot()
    assert c.stats == py.stats and c.stats.ignored_commands == 1
    assert c.boot_counter == py.boot_counter == 2
    # more Commands than the input buffer holds, then a Sync
    for fw in (py, c):
        fw.handle(*encode(m.AxisEnable(1, 1), 1))
        for i in range(200):
            fw.handle(*encode(m.Command(i, 0, ACC, 10_000 * i), 1))
    assert py.handle(*encode(m.Sync(1), 1)) == c.handle(*encode(m.Sync(1), 1))
    assert c.stats == py.stats and c.truth() == py.truth()


def test_a_cycle_at_the_input_buffers_edge_and_short_answers(c_sim_library: Path) -> None:
    """The lockstep call takes the waiting Commands and the frame up to an end mark: as
    many Commands as fit before a flush (and one more), then the Sync; answers shorter
    than 8 bytes (a HelloReply, an Ack) take the general unpack. All as the Python card."""
    py, c = _pair(c_sim_library, initial_state=0.0)
    short = 0
    for fw in (py, c):
        fw.handle(*encode(m.AxisEnable(1, 1), 1))
    for k, waiting in enumerate((0, 1, 61, 62, 63, 64, 125)):
        outs = []
        for fw in (py, c):
            for i in range(waiting):
                assert fw.handle(*encode(m.Command(i, 0, ACC, 1_000 * i), 1)) == []
            out = fw.handle(*encode(m.Sync(k), 1))
            out += fw.handle(*encode(m.Hello(), 1))
            out += fw.handle(*encode(m.AxisEnable(1, 1), 1))
            outs.append(out)
        assert outs[0] == outs[1] and len(outs[1]) >= 7
        short += sum(len(data) < 8 for _, data in outs[1])
        assert c.stats == py.stats and c.truth() == py.truth()
    assert short > 0


def test_real_time_advances_a_long_gap_in_chunks(c_sim_library: Path) -> None:
    """A 25 s gap in real time: 250 heartbeats, in calls of at most 10 s each."""
    py, c = _pair(c_sim_library, lockstep=False, initial_state=math.pi)
    a, b = py.advance_to(25.0), c.advance_to(25.0)
    assert a == b and len(b) == 250
    assert {decode(*f)[1].__class__ for f in b} == {m.CardHeartbeat}
    assert py.handle(*encode(m.Sync(3), 1), 25.0004) == c.handle(*encode(m.Sync(3), 1), 25.0004)
    assert c.truth() == py.truth() and c.time_s == py.time_s == 25.0


def _host_script(fw: Any, enable_at: int | None, cycles: int, u: float) -> list[Any]:
    out: list[Any] = []
    out += fw.handle(*encode(m.SetWatchdog(1000), 1))
    for k in range(cycles):
        if k == enable_at:
            out += fw.handle(*encode(m.AxisEnable(1, 1), 1))
        out += _cycle(fw, k, u if enable_at is not None and k >= enable_at else 0.0)
        out.append(fw.truth_for(k))
    return out


@pytest.mark.parametrize(
    ("rig", "operator", "state", "enable_at", "u"),
    [
        # raised by hand, let go as the drive comes on (release_s) or after the hold
        ("single", ScriptedOperator(pole_raise=PoleRaise(0.2, 1.0, 0.3, 0.02)), math.pi, 280, 0.5),
        ("double", ScriptedOperator(pole_raise=PoleRaise(0.2, 1.0, 0.3, 0.02)), math.pi, None, 0.0),
        (
            "single",
            ScriptedOperator(pole_raise=PoleRaise(0.1, 0.5, 0.2, -0.03, release_s=None)),
            math.pi + 6.0,
            200,
            0.0,
        ),
        # pushed off a switch: at rest on it, and after the card tripped on it
        (
            "single",
            ScriptedOperator(switch_push_off=SwitchPushOff(0.3, 0.6, 0.02)),
            (0.38, 0.0, [math.pi], [0.0]),
            None,
            0.0,
        ),
        (
            "single",
            ScriptedOperator(switch_push_off=SwitchPushOff(0.2)),
            (0.34, 0.0, [math.pi], [0.0]),
            5,
            2.0,
        ),
        # swung by hand (the upper link its own amplitude) and let go
        (
            "double",
            ScriptedOperator(pole_swing=PoleSwing(0.1, 0.1, -0.05, 0.3, 0.2)),
            math.pi,
            None,
            0.0,
        ),
    ],
)
def test_the_operators_hands_are_the_python_sims(
    c_sim_library: Path, rig: str, operator: ScriptedOperator, state: Any, enable_at: Any, u: float
) -> None:
    params = SimParams.from_dict(rig_doc(rig))
    kw: dict[str, Any] = {"initial_state": state, "operator": operator, "seed": 1}
    py = CardFirmware(params, **kw)
    c = CSim(params, library=c_sim_library, **kw)
    cycles = 500
    assert _host_script(py, enable_at, cycles, u) == _host_script(c, enable_at, cycles, u)
    assert [(e.t_s, e.kind, e.message) for e in py.events] == [
        (e.t_s, e.kind, e.message) for e in c.events
    ]
    assert any(e.kind == "operator" for e in c.events)
    assert c.stats == py.stats and c.truth() == py.truth()


def test_what_the_compiled_sim_leaves_to_the_python_sim(c_sim_library: Path) -> None:
    assert unsupported((), ScriptedOperator(pole_raise=PoleRaise())) is None
    pulses = [PulseDisturbance(0.1 * i, 0.05, 1.0) for i in range(MAX_PULSES + 1)]
    assert "pulses" in str(unsupported(pulses))
    assert unsupported(pulses[:MAX_PULSES]) is None
    with pytest.raises(ValueError, match="compiled sim cannot run this"):
        CSim(make_params(), library=c_sim_library, disturbances=pulses)


def test_the_library_is_looked_up_once_per_process_until_its_inputs_change(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """build_sim_library hashes the C sources once per set of inputs (issue #24: a
    campaign builds a CSim every run) and does not look at them again in the process; a
    changed compiler setting is a new look-up."""
    from sim_backend import c_bindings

    calls: list[str | None] = []
    lib = tmp_path / "libhilsim-test.so"
    lib.write_bytes(b"")

    def build_shared(*args: Any, **kwargs: Any) -> Path:
        calls.append(os.environ.get("CC"))
        return lib

    monkeypatch.setattr(c_bindings.c_build, "build_shared", build_shared)
    monkeypatch.setattr(c_bindings, "_BUILT", {})
    monkeypatch.delenv("CC", raising=False)
    assert c_bindings.build_sim_library(tmp_path) == lib

    def no_sources(*args: Any) -> Path:
        raise AssertionError("the C sources were looked at again")

    with monkeypatch.context() as m:
        m.setattr(c_bindings, "_sim_source", no_sources)
        m.setattr(c_bindings.c_build, "source_dir", no_sources)
        assert c_bindings.build_sim_library(tmp_path) == lib
    assert calls == [None]
    monkeypatch.setenv("CC", "cc")
    assert c_bindings.build_sim_library(tmp_path) == lib
    assert calls == [None, "cc"]
    lib.unlink()  # a library removed since is built again
    c_bindings.build_sim_library(tmp_path)
    assert calls == [None, "cc", "cc"]

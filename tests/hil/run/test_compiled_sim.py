"""The compiled sim (``--sim c``, :class:`sim_backend.c_sim.CSim`) against the Python sim
(``--sim python``, the reference): every topic of a lockstep run's log equal bit for bit,
over the scenarios of a lockstep run, every fault kind a CAN card can carry and the
scripted operator's actions; the default's choice (``auto``) and its fall-back to the
Python sim."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import pytest

from hil.errors import BackendUnavailable, ConfigError
from hil.rig import backends
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run
from sim_backend.fault_plan import FAULT_KINDS

#: Each fault kind a CAN card carries (corrupt is serial only), as a --fault string.
FAULTS = {
    "drop": "drop:p=0.03",
    "burst": "burst:t=0.5,n=7",
    "latency": "latency:ms=3,jitter_ms=2,t=0.2",
    "mute": "mute:t=0.5,until=0.6",
    "reboot": "reboot:t=0.5",
    "glitch": "glitch:t=0.3",
    "limit": "limit:t=0.5",
    "busoff": "busoff:t=0.5",
}

NOISE = (("sim.encoder_noise_counts", 0.7),)

#: (name, RunOptions keywords): the lockstep scenarios.
SCENARIOS: dict[str, dict[str, Any]] = {
    "single": {"seed": 3, "assignments": NOISE, "duration_s": 2.0},
    "single-pulses": {
        "seed": 5,
        "pulses": (
            {"t_start_s": 0.4, "width_s": 0.05, "force_N": 3.0, "target": "cart"},
            {"t_start_s": 0.9, "width_s": 0.1, "force_N": 1.5, "target": "pole"},
        ),
        "duration_s": 1.5,
    },
    "double": {"rig": "double", "seed": 2, "assignments": NOISE, "duration_s": 2.0},
    "double-pulse": {
        "rig": "double",
        "pulses": ({"t_start_s": 0.5, "width_s": 0.05, "force_N": 2.0, "target": "cart"},),
        "duration_s": 1.5,
    },
    "swing-up": {"start": "swing-up", "duration_s": 4.0, "controller": "lqr"},
    "fall": {"initial_angle_rad": 0.3, "gains": "paper", "duration_s": 2.0},
    "lqr-rail": {"controller": "lqr", "initial_angle_rad": 0.25, "duration_s": 3.0},
    **{f"fault-{k}": {"faults": (spec,), "duration_s": 1.5} for k, spec in FAULTS.items()},
    # the scripted operator: it raises the hanging pole into the capture window, the
    # controller catches it (the hand lets go as the drive takes over)
    "catch": {"start": "catch", "duration_s": 6.0},
    "catch-double": {"rig": "double", "start": "catch", "duration_s": 6.0},
    # it swings the hanging double pendulum and lets go (the drive stays off)
    "swing": {
        "rig": "double",
        "start": "catch",
        "sim_options": {"operator": ["swing=0.3:0.1:-0.05"]},
        "duration_s": 2.0,
    },
}


@pytest.fixture
def c_sim_env(monkeypatch: pytest.MonkeyPatch, c_sim_library: Path) -> None:
    """Point the runs at the session's compiled sim (built warning-free in a tmp dir)."""
    monkeypatch.setenv("HIL_CSIM_LIB", str(c_sim_library))
    backends.compiled_sim.cache_clear()


def _topics(path: Path) -> dict[str, list[Any]]:
    """Every topic of the log, the wall-clock fields left out (the loop's compute time,
    each CAN frame's host time)."""
    log = read_run(path)
    topics: dict[str, list[Any]] = {}
    for topic in log.messages_by_topic:
        messages = log.topic(topic)
        for m in messages:
            m.pop("compute_us", None)
            for f in m.get("frames", ()):
                f.pop("t", None)
        topics[topic] = messages
    return topics


def _run(tmp_path: Path, name: str, sim: str, **kw: Any) -> Any:
    options = {**kw.pop("sim_options", {}), "sim": sim}
    opts = RunOptions(
        backend="vcan", lockstep=True, log_path=tmp_path / name, sim_options=options, **kw
    )
    return run_once(opts)


def _description(path: Path) -> str:
    return str(read_run(path).metadata["run"]["backend_description"])


def test_every_can_fault_kind_is_covered() -> None:
    assert set(FAULTS) == set(FAULT_KINDS) - {"corrupt"}


@pytest.mark.usefixtures("c_sim_env")
@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_every_topic_equals_the_python_sims(tmp_path: Path, scenario: str) -> None:
    kw = SCENARIOS[scenario]
    c = _run(tmp_path, "c.mcap", "c", **kw)
    py = _run(tmp_path, "py.mcap", "python", **kw)
    assert (c.error is None) == (py.error is None)
    assert "compiled sim" in _description(tmp_path / "c.mcap")
    assert "compiled sim" not in _description(tmp_path / "py.mcap")
    got, want = _topics(tmp_path / "c.mcap"), _topics(tmp_path / "py.mcap")
    assert list(got) == list(want)
    for topic, messages in want.items():
        assert len(got[topic]) == len(messages), topic
        assert got[topic] == messages, topic
    assert len(want["/sim/truth"]) >= 10


@pytest.mark.usefixtures("c_sim_env")
def test_the_default_is_the_compiled_sim_in_lockstep_only(tmp_path: Path) -> None:
    c = backends.sim_class("auto", "python", lockstep=True)
    assert getattr(c, "COMPILED", False)
    assert not getattr(backends.sim_class("auto", "python", lockstep=False), "COMPILED", False)
    assert not getattr(backends.sim_class("auto", "c", lockstep=True), "COMPILED", False)
    assert not getattr(backends.sim_class("python", "python", lockstep=True), "COMPILED", False)
    run_once(RunOptions(backend="vcan", lockstep=True, duration_s=0.1, log_path=tmp_path / "a"))
    assert "compiled sim" in _description(tmp_path / "a")


@pytest.mark.usefixtures("c_sim_env")
def test_what_it_does_not_cover_runs_in_the_python_sim(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """More force pulses than the compiled sim takes: auto keeps the Python sim (one log
    line), --sim c refuses them."""
    pulses = tuple(
        {"t_start_s": 0.01 * i, "width_s": 0.005, "force_N": 0.1, "target": "cart"}
        for i in range(17)
    )
    with caplog.at_level(logging.INFO, logger="hil.rig.backends"):
        run_once(
            RunOptions(
                backend="vcan",
                lockstep=True,
                log_path=tmp_path / "a.mcap",
                pulses=pulses,
                duration_s=0.3,
            )
        )
    assert "compiled sim" not in _description(tmp_path / "a.mcap")
    lines = [r.getMessage() for r in caplog.records if "Python sim runs this" in r.getMessage()]
    assert len(lines) == 1 and "pulses" in lines[0]
    with pytest.raises(ConfigError, match="--sim c: more than 16 force pulses"):
        backends.sim_class("c", "python", lockstep=True, disturbances=[object()] * 17)


def test_without_a_compiler_auto_falls_back_in_one_line(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.delenv("HIL_CSIM_LIB", raising=False)
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path / "cache"))
    backends.compiled_sim.cache_clear()
    backends._say_fallback.cache_clear()
    try:
        with caplog.at_level(logging.INFO, logger="hil.rig.backends"):
            first = backends.sim_class("auto", "python", lockstep=True)
            second = backends.sim_class("auto", "python", lockstep=True)
        assert not getattr(first, "COMPILED", False) and first is second
        lines = [r for r in caplog.records if r.name == "hil.rig.backends"]
        assert len(lines) == 1 and "needs a C compiler" in lines[0].getMessage()
        with pytest.raises(BackendUnavailable, match=r"compiled sim \(--sim c\) needs a C comp"):
            backends.sim_class("c", "python", lockstep=True)
        run_once(RunOptions(backend="vcan", lockstep=True, duration_s=0.1, log_path=tmp_path / "a"))
        assert "compiled sim" not in _description(tmp_path / "a")
    finally:
        backends.compiled_sim.cache_clear()

"""The procedure of ``hil identify`` on the simulated rig: its bounds, the stop key, no
swing, and the scripted operator's ``swing=`` action."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from hil.errors import ConfigError
from hil.identify.excitation import Chirp
from hil.identify.experiment import NoSwing, Stopped, run_experiments
from hil.identify.setup import sim_operator
from hil.rig.config import load_rig
from hil.runlog.mcap_read import read_run
from sim_backend.operator import PoleSwing, parse_operator, parse_swing

pytestmark = pytest.mark.timeout(300)


def test_the_excitation_is_bounded_by_the_rail_and_u_max() -> None:
    rig = load_rig("single")
    with pytest.raises(ConfigError, match="soft limit"):
        run_experiments("vcan", rig, chirp=Chirp(travel_m=0.29), lockstep=True)
    with pytest.raises(ConfigError, match="u_max_mps2"):
        run_experiments("vcan", rig, chirp=Chirp(u_limit_mps2=12.0), lockstep=True)


def test_no_swing_ends_with_the_drive_never_enabled(tmp_path: Path) -> None:
    log = tmp_path / "noswing.mcap"
    rig = load_rig("single")
    with pytest.raises(NoSwing, match="no free swing within 2 s"):
        run_experiments("vcan", rig, chirp=Chirp(), wait_s=2.0, lockstep=True, log_path=log)
    kinds = [e["kind"] for e in read_run(log).topic("/events")]
    assert "enabled" not in kinds and kinds[-1] == "stopped"


def test_the_stop_key_during_the_excitation_disables_the_drive(tmp_path: Path) -> None:
    log = tmp_path / "stopped.mcap"
    rig = load_rig("single")
    asked = [0]

    def should_stop() -> str | None:
        asked[0] += 1
        return "key 'q' pressed" if asked[0] > 2800 else None  # in the excitation

    with pytest.raises(Stopped, match="key 'q' pressed"):
        run_experiments(
            "vcan",
            rig,
            chirp=Chirp(),
            swing_s=5.0,
            lockstep=True,
            log_path=log,
            sim_options={"operator": sim_operator(("swing=1.5",))},
            should_stop=should_stop,
        )
    run = read_run(log)
    kinds = [e["kind"] for e in run.topic("/events")]
    assert "enabled" in kinds and kinds[-2:] == ["stopped", "disabled"]
    assert run.topic("/feedback")[-1]["counts"] is not None
    sim_kinds = [e["kind"] for e in run.topic("/sim/events")]
    assert sim_kinds.count("operator") == 2  # took the pendulum, let go


def test_the_swing_action() -> None:
    assert parse_swing("1.5") == PoleSwing(t_start_s=1.5)
    assert parse_swing("2:0.2:-0.1") == PoleSwing(t_start_s=2.0, amplitude_rad=0.2, upper_rad=-0.1)
    op = parse_operator(["swing=1"])
    assert op is not None and op.pole_swing == PoleSwing(t_start_s=1.0)
    assert parse_operator([]) is None
    for bad in ("swing=a", "swing=1:0.9", "swing=-1", "raise=1", "swing"):
        with pytest.raises(ValueError):
            parse_operator([bad])
    with pytest.raises(ConfigError, match="unknown action"):
        sim_operator(("dance=1",))
    hand = PoleSwing(t_start_s=0.0, amplitude_rad=0.1, move_s=1.0)
    # at the end of the move, the hand pulls the link towards grip + amplitude
    (tau,) = hand.torques(1.0, [math.pi], [math.pi], [0.0])
    assert tau == pytest.approx(hand.stiffness_Nm_per_rad * 0.1)

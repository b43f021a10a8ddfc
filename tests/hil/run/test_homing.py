"""``hil home`` and ``hil jog`` on the simulated rig (lockstep): the limit switches, the
travel, the centre, and the drive disabled at every way out."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.lab import home as home_cli
from hil.cli.lab import jog as jog_cli
from hil.errors import SafetyStop
from hil.rig.config import load_rig, with_assignments
from hil.run.homing import HomeResult, home, jog
from hil.runlog.mcap_read import read_run

PRESETS = Path(__file__).resolve().parents[3] / "hil" / "rig" / "rigs"


@pytest.mark.parametrize(("name", "cart_offset"), [("single", 12345), ("double", -5000)])
def test_home_finds_both_limits_and_the_travel_within_one_count(
    tmp_path: Path, name: str, cart_offset: int
) -> None:
    # The cart encoder counts from wherever it was at power-up (an offset the host does
    # not know); the switches are at +-limit_switch_m of the true centre.
    offsets = [cart_offset] + [0] * (2 if name == "double" else 1)
    rig = with_assignments(load_rig(name), [("sim.encoder_offset_counts", offsets)])
    cpm = rig.encoders[0].counts_per_unit
    lim = rig.rail.limit_switch_m
    log = tmp_path / "home.mcap"
    result = home("vcan", rig, lockstep=True, log_path=log)
    assert abs(result.min_count - (cart_offset - lim * cpm)) <= 1.0
    assert abs(result.max_count - (cart_offset + lim * cpm)) <= 1.0
    assert abs(result.travel_counts - 2 * lim * cpm) <= 1.0
    assert abs(result.travel_m - 2 * lim) <= 1.0 / cpm
    assert result.ok
    assert result.zero_count == cart_offset
    assert abs(result.final_x_m) < 0.001
    run = read_run(log)
    kinds = [e["kind"] for e in run.topic("/events")]
    assert kinds.count("enabled") == 3 and kinds[-1] == "disabled"
    sim = [(e["kind"], e["message"]) for e in run.topic("/sim/events")]
    assert [k for k, _m in sim if k.startswith("limit")] == ["limit_min", "limit_max"]
    assert sum("pushes the cart off" in m for _k, m in sim) == 2
    assert sim[-1][0] == "disable"  # the card's own record: the host disabled the drive


def test_a_fault_while_homing_ends_with_the_drive_disabled_and_the_reason_logged(
    tmp_path: Path,
) -> None:
    log = tmp_path / "home.mcap"
    with pytest.raises(SafetyStop, match="encoder_glitch"):
        home(
            "vcan",
            load_rig("single"),
            lockstep=True,
            log_path=log,
            sim_options={"faults": ["glitch:t=3,axis=0,counts=5000"]},
        )
    run = read_run(log)
    events = run.topic("/events")
    assert events[-2]["kind"] == "stopped" and "encoder_glitch" in events[-2]["message"]
    assert events[-1]["kind"] == "disabled"
    assert run.topic("/sim/events")[-1]["kind"] == "disable"


def test_home_result_checks_the_travel_against_the_rail() -> None:
    r = HomeResult(40000.0, -14400.0, 14600.0, 0.72, 0.005, 0, 0.0)
    assert r.travel_m == pytest.approx(0.725) and not r.ok
    assert r.zero_count == 100
    assert "zero_count = 100" in r.toml_lines()


def test_jog_moves_by_the_distance_and_refuses_the_soft_limit() -> None:
    rig = load_rig("single")
    result = jog("vcan", rig, -0.15, speed_mps=0.1, lockstep=True)
    assert result.start_x_m == pytest.approx(0.0, abs=1e-4)
    assert result.final_x_m == pytest.approx(-0.15, abs=0.001)
    assert [e["kind"] for e in result.events][-1] == "disabled"
    runner = CliRunner()
    out = runner.invoke(jog_cli, ["0.31", "--lockstep"])
    assert out.exit_code == 2
    assert out.output.startswith("hil: error: jog to x = +0.3100 m is beyond the soft limit")
    out = runner.invoke(jog_cli, ["0.05", "--lockstep", "--speed", "0.5"])
    assert out.exit_code == 2 and "--speed must be in [0.001, 0.2] m/s" in out.output


def test_cli_home_writes_the_cart_zero(tmp_path: Path) -> None:
    rig_file = tmp_path / "myrig.toml"
    text = (PRESETS / "single.toml").read_text(encoding="utf-8")
    rig_file.write_text(
        text.replace("encoder_offset_counts = [0, 0]", "encoder_offset_counts = [-321, 0]")
    )
    out = CliRunner().invoke(home_cli, ["--rig", str(rig_file), "--lockstep", "--write"])
    assert out.exit_code == 0, out.output
    assert "travel            28799.6 counts = 0.71999 m" in out.output
    assert "zero_count = -321" in out.output
    assert load_rig(str(rig_file)).encoders[0].zero_count == -321
    assert "# assumed: cart homed at the track centre" in rig_file.read_text(encoding="utf-8")

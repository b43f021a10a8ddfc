"""``hil home`` and ``hil jog`` on the simulated rig (lockstep): the limit switches, the
travel, the centre, and the drive disabled at every way out."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.lab import home as home_cli
from hil.cli.lab import jog as jog_cli
from hil.errors import ConfigError, SafetyStop
from hil.rig.config import load_rig, with_assignments
from hil.run.homing import HomeResult, HomingFailed, home, jog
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
    # nobody pushed: the card's homing mode let the host drive the cart off each switch
    assert not any(k == "operator" for k, _m in sim)
    assert [k for k, _m in sim if k in ("homing", "release")] == [
        "homing",
        "release",
        "release",
        "homing",
    ]
    assert sim[-1][0] == "disable"  # the card's own record: the host disabled the drive


@pytest.mark.parametrize("firmware", ["python", "c"])
def test_home_with_a_protocol_1_0_card_needs_a_person(tmp_path: Path, firmware: str) -> None:
    """A 1.0 card has no homing mode: one line says a person must push the cart off, and
    the scripted person the sim's side was given does; the C card homes the same way."""
    from sim_backend.operator import ScriptedOperator, SwitchPushOff

    lines: list[str] = []
    rig = load_rig("single")
    options = {
        "protocol_version": (1, 0),
        "operator": ScriptedOperator(switch_push_off=SwitchPushOff()),
    }
    if firmware == "c":
        options["firmware"] = "c"
    result = home("vcan", rig, lockstep=True, sim_options=options, prompt=lines.append)
    assert result.ok and abs(result.final_x_m) < 0.001
    assert lines[0] == (
        "the card speaks protocol 1.0, without a homing mode: a person must push the cart off "
        "each limit switch, by hand"
    )
    assert sum("by hand" in line for line in lines) == 3


def test_home_with_the_c_card_in_homing_mode() -> None:
    result = home("vcan", load_rig("single"), lockstep=True, sim_options={"firmware": "c"})
    assert result.ok and abs(result.final_x_m) < 0.001
    assert any("homing mode on" in e["message"] for e in result.events)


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
    assert out.exit_code == 2 and "--speed must be in [0.005, 0.2]" in out.output


def test_cli_home_writes_the_cart_zero(tmp_path: Path) -> None:
    rig_file = tmp_path / "myrig.toml"
    text = (PRESETS / "single.toml").read_text(encoding="utf-8")
    rig_file.write_text(
        text.replace("encoder_offset_counts = [0, 0]", "encoder_offset_counts = [-321, 0]")
    )
    out = CliRunner().invoke(home_cli, ["--rig", str(rig_file), "--lockstep", "--write"])
    assert out.exit_code == 0, out.output
    assert "travel            28799.8 counts = 0.72000 m" in out.output
    assert "zero_count = -321" in out.output
    assert load_rig(str(rig_file)).encoders[0].zero_count == -321
    # the calibration is recorded: when, and what it found (issue #26)
    cal = load_rig(str(rig_file)).table("calibration")
    assert set(cal) == {"homed_utc", "travel_m", "travel_error_m"}
    assert cal["homed_utc"].endswith("Z") and cal["travel_m"] == pytest.approx(0.72, abs=1e-4)
    from hil.rig.rig_edit import calibration_warnings

    assert calibration_warnings(load_rig(str(rig_file))) == [
        f"{rig_file} was never zeroed: run hil zero --write"
    ]
    assert "# assumed: cart homed at the track centre" in rig_file.read_text(encoding="utf-8")


def _sim_switches_at(monkeypatch: pytest.MonkeyPatch, limit_switch_m: float) -> None:
    """The simulated rig's switches at ``limit_switch_m`` whatever the rig file says
    (10 m: switches that never trip)."""
    import dataclasses

    import hil.rig.backends as backends

    real = backends.sim_params

    def moved(rig: object) -> object:
        params = real(rig)  # type: ignore[arg-type]
        rail = dataclasses.replace(params.rail, limit_switch_m=limit_switch_m)
        return dataclasses.replace(params, rail=rail)

    monkeypatch.setattr(backends, "sim_params", moved)


def test_home_trips_on_a_stall_against_the_hard_stop(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Switches that never trip (issue #19): the cart reaches the hard stop at -0.40 m and
    the seek ends there, within a second, with the drive disabled and the reason logged."""
    _sim_switches_at(monkeypatch, 10.0)
    log = tmp_path / "home.mcap"
    with pytest.raises(HomingFailed, match="stall while seeking the min switch"):
        home("vcan", load_rig("single"), lockstep=True, log_path=log)
    run = read_run(log)
    events = run.topic("/events")
    assert events[-2]["kind"] == "stopped" and "against a hard stop" in events[-2]["message"]
    assert events[-1]["kind"] == "disabled"
    fb = run.topic("/feedback")
    at_stop = [m for m in fb if m["y"][0] <= -0.399]
    assert at_stop, "the cart never reached the hard stop"
    # the trip comes at most a second after the cart reached the stop
    assert fb[-1]["t"] - at_stop[0]["t"] < 1.0


def test_home_trips_past_where_the_rail_puts_the_max_switch(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The rig file says the switches are at +-0.30 m, the rig's are at +-0.36 m: the seek
    of the max switch ends 0.05 m past where [rail] puts it, before the hard stop."""
    _sim_switches_at(monkeypatch, 0.36)
    rig = with_assignments(
        load_rig("single"), [("rail.limit_switch_m", 0.30), ("rail.soft_limit_m", 0.25)]
    )
    with pytest.raises(HomingFailed, match="past where \\[rail\\] puts the max switch"):
        home("vcan", rig, lockstep=True)


def test_home_and_jog_bound_the_speed_from_below() -> None:
    rig = load_rig("single")
    for bad in (1e-9, 5e-324, 0.0, -0.01, math.nan, math.inf):
        with pytest.raises(ConfigError, match="--speed must be in"):
            home("vcan", rig, speed_mps=bad, lockstep=True)
        with pytest.raises(ConfigError, match="--speed must be in"):
            jog("vcan", rig, 0.01, speed_mps=bad, lockstep=True)


@pytest.mark.parametrize("firmware", ["python", "c"])
def test_home_starts_with_the_cart_on_a_switch(
    monkeypatch: pytest.MonkeyPatch, firmware: str
) -> None:
    """A cart left on the min switch (a session that ended there): the homing mode takes it
    off first, nobody pushes, then homing goes on as usual."""
    import math

    import hil.run.procedure as procedure

    real = procedure.open_backend

    def on_the_switch(uri: str, rig: object, **kw: object) -> object:
        kw["initial_angle_rad"] = None
        options = dict(kw.pop("sim_options") or {})  # type: ignore[call-overload]
        options["initial_state"] = (-0.37, 0.0, [math.pi], [0.0])
        return real(uri, rig, sim_options=options, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(procedure, "open_backend", on_the_switch)
    options = {"firmware": firmware} if firmware == "c" else {}
    result = home("vcan", load_rig("single"), lockstep=True, sim_options=options)
    assert result.ok and abs(result.final_x_m) < 0.001
    messages = [e["message"] for e in result.events]
    assert sum("driving the cart off the min" in m for m in messages) == 2
    assert sum("released its fault" in m for m in messages) == 3

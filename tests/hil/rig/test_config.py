"""Rig files: presets load, bad values give one-line ConfigErrors."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from hil.errors import ConfigError
from hil.rig.config import load_rig, parse_rig, with_table_overrides
from tests.hil.rig_fixtures import MINIMAL_SINGLE


def test_minimal_rig_parses() -> None:
    rig = parse_rig(tomllib.loads(MINIMAL_SINGLE), "unit.toml")
    assert rig.kind == "single"
    assert rig.n_outputs == 2 and rig.n_states == 4
    assert rig.output_names == ("x", "theta")
    assert rig.rail.soft_limit_m == 0.35
    assert rig.lqr.q_diag == (10.0, 1.0, 100.0, 1.0)
    assert rig.design_table()["cart_mass_kg"] == 1.0  # no [model]: falls back to [plant]


@pytest.mark.parametrize("name", ["single", "double"])
def test_presets_load(name: str) -> None:
    rig = load_rig(name)
    assert rig.kind == name
    assert rig.period_s == 0.005  # the paper's T (section V)
    assert len(rig.encoders) >= rig.n_outputs


def test_file_path(tmp_path: Path) -> None:
    p = tmp_path / "my.toml"
    p.write_text(MINIMAL_SINGLE)
    assert load_rig(str(p)).name == "unit"


# --- a rig file parsed and validated once per process per text (issue #24) ------------


@pytest.mark.parametrize("name", ["single", "double"])
def test_a_kept_rig_is_the_one_parsed_afresh(name: str) -> None:
    """What load_rig keeps is parse_rig's answer for the same text and source."""
    from hil.rig import config

    text = config._package_text("hil.rig", f"rigs/{name}.toml")
    fresh = parse_rig(tomllib.loads(text), f"preset:{name}")
    assert load_rig(name) == fresh and load_rig(name).to_dict() == fresh.to_dict()
    assert load_rig(name) is load_rig(name)  # the text parsed and checked once


def test_an_edited_rig_file_is_read_again(tmp_path: Path) -> None:
    p = tmp_path / "my.toml"
    p.write_text(MINIMAL_SINGLE)
    assert load_rig(str(p)).period_s == 0.005
    p.write_text(MINIMAL_SINGLE.replace("period_s = 0.005", "period_s = 0.01"))
    assert load_rig(str(p)).period_s == 0.01
    p.write_text(MINIMAL_SINGLE.replace("period_s = 0.005", "period_s = -1.0"))
    for _ in range(2):  # an error is not kept: reported every time
        with pytest.raises(ConfigError, match="period_s"):
            load_rig(str(p))


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        ('kind = "single"', 'kind = "triple"', "kind"),
        ("period_s = 0.005", "period_s = -1.0", "period_s"),
        ("soft_limit_m = 0.35", "soft_limit_m = 0.44", "soft_limit_m"),
        ("q_diag = [10.0, 1.0, 100.0, 1.0]", "q_diag = [1.0]", "q_diag"),
        ('unit = "rad"', 'unit = "deg"', "unit"),
        ("watchdog_ms = 50", "watchdog_ms = 1", "watchdog_ms"),
    ],
)
def test_bad_values_raise_one_line(old: str, new: str, needle: str) -> None:
    text = MINIMAL_SINGLE.replace(old, new)
    assert text != MINIMAL_SINGLE
    with pytest.raises(ConfigError) as info:
        parse_rig(tomllib.loads(text), "bad.toml")
    msg = str(info.value)
    assert needle in msg and "\n" not in msg


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="neither a preset"):
        load_rig(str(tmp_path / "nope.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("[rig\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_rig(str(bad))


def test_table_overrides() -> None:
    rig = parse_rig(tomllib.loads(MINIMAL_SINGLE), "unit.toml")
    rig2 = with_table_overrides(rig, {"plant": {"cart_mass_kg": 2.0}, "sim": {"rk4_hz": 2000}})
    assert rig2.table("plant")["cart_mass_kg"] == 2.0
    assert rig2.table("sim")["rk4_hz"] == 2000
    assert rig.table("plant")["cart_mass_kg"] == 1.0  # the original is untouched


def test_a_value_derived_from_a_rig_is_made_once_and_not_after_a_failure() -> None:
    from dataclasses import replace

    rig = parse_rig(tomllib.loads(MINIMAL_SINGLE), "unit.toml")
    made: list[str] = []

    def make(r: object) -> tuple[float, ...]:
        assert r is rig
        made.append("x")
        return (1.0, 2.0)

    assert rig.derived("k", make) == (1.0, 2.0)
    assert rig.derived("k", make) is rig.derived("k", make) and made == ["x"]

    def broken(_r: object) -> int:
        raise ValueError("no")

    for _ in range(2):  # not kept: made (and raised) again
        with pytest.raises(ValueError, match="no"):
            rig.derived("broken", broken)
    other = replace(rig, period_s=0.01)
    assert other.derived("k", lambda r: (r.period_s,)) == (0.01,)  # a copy starts afresh
    assert rig == parse_rig(tomllib.loads(MINIMAL_SINGLE), "unit.toml")  # not a field
    assert "derived" not in repr(rig)


def test_the_sim_parameters_and_designed_gains_are_kept_with_the_rig() -> None:
    """What the backend and the design take from a loaded rig is what they make afresh."""
    from hil.control import design
    from hil.rig import backends
    from sim_backend.params import SimParams

    for name in ("single", "double"):
        rig = load_rig(name)
        fresh = parse_rig(tomllib.loads(config_text(name)), f"preset:{name}")
        assert backends.sim_params(rig) is backends.sim_params(rig)
        assert backends.sim_params(rig) == SimParams.from_dict(fresh.to_dict()["tables"])
        assert design.designed_gains(rig) == design.designed_gains(fresh)
        assert design.designed_gains(rig) == design.lqr_design(fresh).gains


def config_text(name: str) -> str:
    from hil.rig import config

    return config._package_text("hil.rig", f"rigs/{name}.toml")

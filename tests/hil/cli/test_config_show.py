"""``hil config show``: the effective configuration after every override, and what differs
from the preset."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.lab import config, flatten
from hil.rig.config import load_rig, parse_rig

PRESETS = Path(__file__).resolve().parents[3] / "hil" / "rig" / "rigs"


def test_config_show_marks_what_differs_from_the_preset() -> None:
    out = CliRunner().invoke(
        config, ["show", "--set", "safety.u_max_mps2=8", "--set", "encoders.1.zero_count=17"]
    )
    assert out.exit_code == 0, out.output
    rows = [line for line in out.output.splitlines() if "│ * │" in line]
    assert len(rows) == 2
    assert any("safety.u_max_mps2" in r and "10.0" in r for r in rows)
    assert any("encoders.1.zero_count" in r and "17" in r for r in rows)
    total = len(flatten(load_rig("single").to_dict()["tables"]))
    assert f"2 of {total} values differ from preset:single" in out.output


def test_config_show_of_a_rig_file_compares_with_the_preset_of_its_kind(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The table's title holds the rig file's path: a relative one, so that the length of
    # the temp directory's path cannot wrap it (tests/conftest.py fixes the width).
    monkeypatch.chdir(tmp_path)
    rig_file = Path("lab.toml")
    text = (PRESETS / "double.toml").read_text(encoding="utf-8")
    rig_file.write_text(text.replace("stop_m = 0.40 ", "stop_m = 0.42 "), encoding="utf-8")
    out = CliRunner().invoke(config, ["show", "--rig", str(rig_file), "--all"])
    assert out.exit_code == 0, out.output
    assert "compared with preset:double" in out.output
    assert "1 of" in out.output and "rail.stop_m" in out.output


def test_config_show_toml_is_the_effective_rig_file() -> None:
    out = CliRunner().invoke(config, ["show", "--toml", "--set", "safety.u_max_mps2=7.5"])
    assert out.exit_code == 0, out.output
    rig = parse_rig(tomllib.loads(out.output), "<shown>")
    assert rig.safety.u_max_mps2 == 7.5
    assert rig.encoders == load_rig("single").encoders


def test_config_show_bad_override_is_one_line_exit_2() -> None:
    out = CliRunner().invoke(config, ["show", "--set", "rail.stop_m.x=1"])
    assert out.exit_code == 2
    assert out.output.startswith("hil: error: --set rail.stop_m.x")


def test_config_show_an_override_of_the_plant_keeps_the_design_model() -> None:
    # --set plant.* is a model mismatch: the design keeps the preset's plant as [model].
    out = CliRunner().invoke(config, ["show", "--set", "plant.cart_mass_kg=1.3"])
    assert out.exit_code == 0, out.output
    assert "plant.cart_mass_kg" in out.output and "model.cart_mass_kg" in out.output

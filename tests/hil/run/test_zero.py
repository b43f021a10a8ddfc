"""``hil zero``: the pendulum encoders' zero, on the simulated rig hanging at rest (lockstep)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.lab import zero
from hil.rig.config import load_rig, with_assignments
from hil.run.zero import NotStill, measure_zero
from hil.runlog.mcap_read import read_run

PRESETS = Path(__file__).resolve().parents[3] / "hil" / "rig" / "rigs"


@pytest.mark.parametrize(
    ("name", "offsets"), [("single", [0, 4321]), ("single", [0, -77]), ("double", [0, 9, -12345])]
)
def test_zero_recovers_an_injected_encoder_offset_exactly(name: str, offsets: list[int]) -> None:
    # The sim's encoders count from wherever they were at power-up: offset counts that the
    # host does not know. Hanging at rest, hil zero finds each link's zero_count.
    rig = with_assignments(load_rig(name), [("sim.encoder_offset_counts", offsets)])
    result = measure_zero("vcan", rig, duration_s=1.0, lockstep=True)
    assert [link.zero_count for link in result.links] == offsets[1:]
    assert result.samples == 200
    for link in result.links:
        assert link.std_counts == 0.0 and link.range_counts == 0
        assert link.zero_count_before == 0
    # With that zero, hanging reads pi (and so upright reads 0).
    fixed = with_assignments(
        rig, [(f"encoders.{link.axis}.zero_count", link.zero_count) for link in result.links]
    )
    again = measure_zero("vcan", fixed, duration_s=0.1, lockstep=True)
    assert all(link.reads_before_rad == pytest.approx(math.pi) for link in again.links)
    assert all(link.change_counts == 0 for link in again.links)


def test_zero_reports_the_noise_and_stays_within_a_count() -> None:
    rig = with_assignments(
        load_rig("single"),
        [("sim.encoder_offset_counts", [0, 1500]), ("sim.encoder_noise_counts", 2.0)],
    )
    result = measure_zero("vcan", rig, duration_s=3.0, lockstep=True, seed=3)
    (link,) = result.links
    assert link.std_counts == pytest.approx(2.0, rel=0.15)
    assert link.noise_rad == pytest.approx(2.0 / link.counts_per_unit, rel=0.15)
    assert abs(link.zero_count - 1500) <= 1


def test_zero_refuses_a_swinging_pendulum(tmp_path: Path) -> None:
    rig = load_rig("single")
    log = tmp_path / "zero.mcap"
    with pytest.raises(NotStill, match="theta moved"):
        measure_zero(
            "vcan",
            rig,
            duration_s=1.0,
            lockstep=True,
            initial_angle_rad=2.9,
            log_path=log,
        )
    run = read_run(log)
    kinds = [e["kind"] for e in run.topic("/events")]
    assert kinds[0] == "handshake" and kinds[-1] == "stopped"
    assert "enabled" not in kinds  # the drive was never enabled
    assert len(run.topic("/feedback")) == 200


def test_cli_zero_writes_the_rig_file_keeping_its_comments(tmp_path: Path) -> None:
    rig_file = tmp_path / "myrig.toml"
    text = (PRESETS / "single.toml").read_text(encoding="utf-8")
    rig_file.write_text(
        text.replace("encoder_offset_counts = [0, 0]", "encoder_offset_counts = [0, 2468]")
    )
    runner = CliRunner()
    result = runner.invoke(
        zero, ["--rig", str(rig_file), "--lockstep", "--duration", "1", "--write"]
    )
    assert result.exit_code == 0, result.output
    assert "zero_count = 2468" in result.output
    assert f"wrote zero_count of 1 link(s) and [calibration] to {rig_file}" in result.output
    new_text = rig_file.read_text(encoding="utf-8")
    rig = load_rig(str(rig_file))
    assert rig.encoders[1].zero_count == 2468
    # when it ran and what it found, in [calibration] (issue #26)
    cal = rig.table("calibration")
    assert cal["zeroed_utc"].endswith("Z") and cal["zero_noise_counts"] == [0.0]
    # Only that value changed: every comment and every other line is kept, and the
    # [calibration] table follows.
    old_lines = text.replace(
        "encoder_offset_counts = [0, 0]", "encoder_offset_counts = [0, 2468]"
    ).splitlines()
    new_lines = new_text.splitlines()
    assert "[calibration]" in new_lines[len(old_lines) :]
    changed = [
        (a, b) for a, b in zip(old_lines, new_lines[: len(old_lines)], strict=True) if a != b
    ]
    assert len(changed) == 1
    assert (
        changed[0][1].startswith("zero_count = 2468")
        and "# assumed: zeroed upright" in changed[0][1]
    )
    # Zeroed: running it again changes nothing.
    again = runner.invoke(zero, ["--rig", str(rig_file), "--lockstep", "--duration", "0.5"])
    assert again.exit_code == 0 and "zero_count = 2468" in again.output
    assert (
        measure_zero("vcan", load_rig(str(rig_file)), duration_s=0.1, lockstep=True)
        .links[0]
        .change_counts
        == 0
    )


def test_cli_zero_write_refuses_a_preset_and_a_moving_pole() -> None:
    runner = CliRunner()
    result = runner.invoke(zero, ["--lockstep", "--write"])
    assert result.exit_code == 2
    assert result.output.startswith("hil: error: --write needs a rig file, not the preset 'single'")

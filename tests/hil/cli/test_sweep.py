"""hil.cli.sweep: the command runs, summarises and plots a campaign; a campaign that asks
for too much, or for nonsense, ends in one line and exit code 2 before anything is
allocated (issue #9 item 10)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.hil.campaigns.sweep.common import CAMPAIGN_20, REPO


def test_cli_runs_summarises_and_plots(tmp_path: Path) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    from click.testing import CliRunner

    from hil.cli.sweep import register, sweep

    text = CAMPAIGN_20.replace("runs = 5", "runs = 1").replace(
        "duration_s = 1.5", "duration_s = 0.5"
    )
    (tmp_path / "c.toml").write_text(text, encoding="utf-8")
    runner = CliRunner()
    args = [str(tmp_path / "c.toml"), "--out", str(tmp_path / "o.parquet"), "--workers", "1"]
    res = runner.invoke(sweep, [*args, "--plot", str(tmp_path / "map.png")])
    assert res.exit_code == 0, res.output
    assert "stable fraction per parameter bin" in res.output
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert pq.read_metadata(tmp_path / "o.parquet").num_rows == 4
    again = runner.invoke(sweep, args)
    assert again.exit_code == 2 and "hil: error:" in again.output
    bad = runner.invoke(sweep, [str(tmp_path / "missing.toml")])
    assert bad.exit_code == 2 and "cannot read campaign file" in bad.output

    import click

    group = click.Group()
    register(group)
    assert "sweep" in group.commands


HEAD = """
[campaign]
seed = 1
{campaign}
[base]
rig = "single"
duration_s = 0.2
"""
GRID = '[[parameter]]\nname = "{name}"\nlow = 1.0\nhigh = 2.0\nnum = {num}\n'
RANDOM = '[[parameter]]\nname = "{name}"\ndistribution = "{dist}"\n{keys}\n'
MASS = "plant.cart_mass_kg"
OFFSET = "sim.encoder_offset_counts.1"

# (campaign text, a fragment of the one line on stderr). Before the checks these ended
# in a MemoryError, an OverflowError or a TypeError traceback (exit 1), ran forever,
# ran nonsense to the end (exit 0), or gave a less helpful line.
BAD_CAMPAIGNS = {
    "runs_1e12": (
        HEAD.format(campaign="runs = 1000000000000"),
        "[campaign].runs: expected an integer from 1 to 100,000, got 1000000000000",
    ),
    "grid_points_times_runs": (
        HEAD.format(campaign="runs = 1000")
        + GRID.format(name=MASS, num=1000)
        + GRID.format(name="controller.eta", num=1000),
        "[campaign].runs: 1,000 x 1,000 grid points x 1,000 runs = 1,000,000,000 runs, "
        "more than the 100,000",
    ),
    "grid_num_1e11": (
        HEAD.format(campaign="") + GRID.format(name=MASS, num=100000000000),
        f"[[parameter]] #0 ({MASS}).num: expected an integer from 1 to 10,000",
    ),
    "duration_1e9_s": (
        HEAD.format(campaign="runs = 1").replace("duration_s = 0.2", "duration_s = 1e9"),
        "[base].duration_s: 1e+09 s is 200,000,000,000 control cycles of 0.005 s, more than "
        "the 60,000",
    ),
    "integer_range_1e30": (
        HEAD.format(campaign="runs = 2")
        + RANDOM.format(name=OFFSET, dist="uniform", keys="low = -1e30\nhigh = 1e30"),
        f"({OFFSET}).low: -1e+30 is beyond +-2**53",
    ),
    "integer_grid_value_1e30": (
        HEAD.format(campaign="") + f'[[parameter]]\nname = "{OFFSET}"\nvalues = [0, 1e30]\n',
        f"({OFFSET}).values: 1e+30 is beyond +-2**53",
    ),
    "integer_normal_std_1e30": (
        HEAD.format(campaign="runs = 2")
        + RANDOM.format(name=OFFSET, dist="normal", keys="mean = 0\nstd = 1e30"),
        f"({OFFSET}): normal(mean=0, std=1e+30) puts 7.2e-15 of its probability",
    ),
    "uniform_range_overflows": (
        HEAD.format(campaign="runs = 2")
        + RANDOM.format(name=MASS, dist="uniform", keys="low = -1.7e308\nhigh = 1.7e308"),
        f"({MASS}): high - low overflows a float",
    ),
    "unsatisfiable_truncated_normal": (
        HEAD.format(campaign="runs = 2")
        + RANDOM.format(
            name=MASS, dist="normal", keys="mean = 1.0\nstd = 0.01\nlow = 5.0\nhigh = 6.0"
        ),
        f"({MASS}): normal(mean=1, std=0.01) puts 0 of its probability in [5, 6], less than "
        "the 0.001 needed",
    ),
    "set_integer_beyond_64_bits": (
        HEAD.format(campaign="runs = 1") + f'[set]\n"{OFFSET}" = 100000000000000000000000\n',
        f"[set].{OFFSET}: integer out of the 64-bit range",
    ),
    "seed_beyond_64_bits": (
        HEAD.format(campaign="runs = 1").replace("seed = 1", "seed = 100000000000000000000000"),
        "[campaign].seed: integer out of the 64-bit range",
    ),
    "set_nan": (
        HEAD.format(campaign="runs = 1") + f'[set]\n"{MASS}" = nan\n',
        f"[set].{MASS}: expected a finite number, got nan",
    ),
    "integer_of_5000_digits": (
        HEAD.format(campaign="runs = " + "9" * 5000),
        "invalid TOML: Exceeds the limit (4300 digits) for integer string conversion",
    ),
    "unknown_table": (
        HEAD.format(campaign="runs = 1") + "[parameters]\n",
        "unknown key 'parameters' (did you mean 'parameter'?)",
    ),
    "unknown_parameter_key": (
        HEAD.format(campaign="runs = 2")
        + f'[[parameter]]\nname = "{MASS}"\ndistribtion = "uniform"\nlow = 1.0\nhigh = 2.0\n',
        "[[parameter]] #0: unknown key 'distribtion' (did you mean 'distribution'?)",
    ),
    "unknown_rig_path": (
        HEAD.format(campaign="runs = 1") + '[set]\n"plant.cart_mas_kg" = 1.0\n',
        "the rig has no plant.cart_mas_kg (did you mean plant.cart_mass_kg?)",
    ),
    "parameter_not_a_table": (
        "parameter = [1]\n" + HEAD.format(campaign="runs = 1"),
        "[[parameter]] #0: expected a table ([[parameter]]), got 1",
    ),
}

# The command runs in a child limited to 2 GiB of address space: if a check regresses,
# the child fails with a MemoryError instead of taking the machine down with it.
_LIMITED_MAIN = (
    "import resource, runpy; resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30)); "
    "runpy.run_module('hil.cli.sweep', run_name='__main__')"
)


@pytest.mark.parametrize("case", sorted(BAD_CAMPAIGNS))
def test_bad_campaign_is_one_line_and_exit_2(case: str, tmp_path: Path) -> None:
    text, fragment = BAD_CAMPAIGNS[case]
    (tmp_path / "c.toml").write_text(text, encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": str(REPO), "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", _LIMITED_MAIN, "c.toml", "--out", "o.parquet", "--workers", "1"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(lines) == 1, proc.stderr[-2000:]
    assert lines[0].startswith("hil: error: c.toml"), lines[0]
    assert fragment in lines[0], lines[0]
    assert proc.stdout == ""
    assert not (tmp_path / "o.parquet").exists()

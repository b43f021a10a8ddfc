"""hil.cli.sweep: the command runs, summarises and plots a campaign."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.hil.campaigns.sweep.common import CAMPAIGN_20

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")


def test_cli_runs_summarises_and_plots(tmp_path: Path) -> None:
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

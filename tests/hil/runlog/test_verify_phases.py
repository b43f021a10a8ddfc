"""``hil replay --verify`` of runs with phases (``--start catch`` and ``swing-up``): the
replay runs the start sequence as the loop did, angle limit off until the handover.

Real lockstep runs of the whole stack; before the fix every such log diverged at k = 0
("safety trip fallen: theta = +3.1416 rad").
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from hil.cli.app import cli
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run
from hil.runlog.verify import verify
from tests.hil.runlog.synthetic import rewrite_run


@pytest.fixture(scope="module")
def phase_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 5 s catch run and a 7 s swing-up run, lockstep, each balanced at the end."""
    d = tmp_path_factory.mktemp("phases")
    out = {}
    for start, duration_s in (("catch", 5.0), ("swing-up", 7.0)):
        path = d / f"{start}.mcap"
        res = run_once(
            RunOptions(
                backend="vcan", lockstep=True, duration_s=duration_s, log_path=path, start=start
            )
        )
        assert res.error is None, res.error
        out[start] = path
    return out


def _phases(path: Path) -> list[str]:
    return [
        e["message"].split(":")[0] for e in read_run(path).topic("/events") if e["kind"] == "phase"
    ]


@pytest.mark.parametrize("start", ["catch", "swing-up"])
def test_verify_reproduces_the_phases(phase_runs: dict[str, Path], start: str) -> None:
    path = phase_runs[start]
    assert _phases(path) == [{"catch": "waiting", "swing-up": "swing-up"}[start], "balance"]
    runlog = read_run(path)
    res = verify(runlog)
    assert res.ok, res.divergence
    assert res.cycles == len(runlog.topic("/command"))
    result = CliRunner().invoke(cli, ["replay", str(path), "--verify"])
    assert result.exit_code == 0, result.output
    assert result.output.startswith("OK: ")


@pytest.mark.parametrize("start", ["catch", "swing-up"])
def test_verify_still_finds_a_change_before_the_handover(
    phase_runs: dict[str, Path], tmp_path: Path, start: str
) -> None:
    """The phases are replayed, not skipped: one ulp in a command of the first phase
    (k = 50, long before any catch) is a divergence there."""
    k_bad = 50

    def bump(topic: str, payload: dict[str, Any]) -> None:
        if topic == "/command" and payload["k"] == k_bad:
            payload["u"] = math.nextafter(payload["u"], math.inf)

    bad = verify(read_run(rewrite_run(phase_runs[start], tmp_path / "bad.mcap", bump)))
    assert not bad.ok and bad.divergence is not None
    assert (bad.divergence.k, bad.divergence.field) == (k_bad, "u")


@pytest.mark.parametrize("start", ["catch", "swing-up"])
def test_counterfactual_of_a_phased_run_takes_over_at_the_handover(
    phase_runs: dict[str, Path], tmp_path: Path, start: str
) -> None:
    """``--controller lqr`` over a catch/swing-up log: the same phases, the other
    controller from the handover on (before, it stopped at k = 0: fallen); its file
    verifies."""
    out = tmp_path / "cf.mcap"
    result = CliRunner().invoke(
        cli, ["replay", str(phase_runs[start]), "--controller", "lqr", "-o", str(out)]
    )
    assert result.exit_code == 0, result.output
    runlog = read_run(phase_runs[start])
    assert f"cycles compared: {len(runlog.topic('/command'))}" in result.output
    assert "stopped at" not in result.output
    res = verify(read_run(out))
    assert res.ok, res.divergence
    assert res.cycles == len(runlog.topic("/command"))

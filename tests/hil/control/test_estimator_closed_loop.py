"""Each ``[estimator]`` balances the simulated rig through the whole stack, is logged, and
is rebuilt from the log by the replay (``hil replay --verify``) bit for bit."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run
from hil.runlog.verify import verify

ESTIMATORS: dict[str, tuple[tuple[str, Any], ...]] = {
    "backward_difference": (),
    "filtered_derivative": (
        ("estimator.kind", "filtered_derivative"),
        ("estimator.cutoff_hz", 20.0),
    ),
    "observer": (("estimator.kind", "observer"),),
}


@pytest.mark.parametrize("kind", list(ESTIMATORS))
@pytest.mark.parametrize("controller", ["lqr", "pidnnc"])
def test_each_estimator_balances_and_is_in_the_metadata(
    tmp_path: Path, kind: str, controller: str
) -> None:
    assignments = ESTIMATORS[kind]
    opts = RunOptions(
        backend="vcan",
        lockstep=True,
        controller=controller,
        duration_s=4.0,
        initial_angle_rad=0.03,
        log_path=tmp_path / "run.mcap",
        assignments=assignments,
    )
    res = run_once(opts)
    assert res.error is None, res.error
    log = read_run(tmp_path / "run.mcap")
    meta = json.loads(log.metadata["run"]["estimator"])
    assert meta["kind"] == kind
    if controller == "pidnnc":
        # d_input = "auto": eq (3) on the errors with the backward difference, else the estimate
        d_input = json.loads(log.metadata["run"]["controller"])["d_input"]
        assert d_input == (
            "error_difference" if kind == "backward_difference" else "velocity_estimate"
        )
    theta = np.array([m["y"][1] for m in log.messages_by_topic["/feedback"]])
    assert np.max(np.abs(theta[-200:])) < 0.01  # balanced for the last second
    u = np.array([m["u"] for m in log.messages_by_topic["/command"]])
    assert np.all(np.isfinite(u))
    # the offline replay rebuilds the estimator from the metadata, bit for bit
    result = verify(log)
    assert result.ok and result.cycles == len(u), result.end

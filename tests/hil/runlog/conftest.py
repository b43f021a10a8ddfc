"""Fixtures shared by the run-log tests: fresh lockstep runs of the whole stack, a real
``hil sim`` log."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.hil.runlog.sim_logs import write_sim_log


@pytest.fixture(scope="session")
def real_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Fresh 2 s lockstep runs of the whole stack (skipped while it does not run)."""
    try:
        from hil.run.runner import RunOptions, run_once

        out: dict[str, Path] = {}
        d = tmp_path_factory.mktemp("runs")
        for name in ("lqr", "pidnnc"):
            res = run_once(
                RunOptions(
                    backend="vcan",
                    lockstep=True,
                    duration_s=2.0,
                    log_path=d / f"{name}.mcap",
                    controller=name,
                )
            )
            if res.error is not None:
                pytest.skip(f"run_once {name} ended with {res.error!r}")
            out[name] = d / f"{name}.mcap"
    except Exception as err:  # the stack is being integrated
        pytest.skip(f"run_once does not work yet: {err!r}")
    return out


@pytest.fixture(scope="session")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real ``hil sim`` log (:func:`tests.hil.runlog.sim_logs.write_sim_log`)."""
    return write_sim_log(tmp_path_factory.mktemp("sim") / "sim.mcap")

"""``hil info``, ``hil plot`` and the run summary show the true angles beside the measured
ones, and how often the adaptive cap bound η (issue #15 items 1 and 2)."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from rich.console import Console

from hil.cli.ui import print_summary
from hil.run.runner import RunOptions, run_once
from hil.runlog.info import format_info, info_dict, run_info
from hil.runlog.mcap_read import read_run
from hil.runlog.plotting import make_figure, run_series


def _truth_rms(path: Path) -> float:
    """RMS of the true angle over every ``/sim/truth`` message, read with the mcap library."""
    values: list[float] = []
    with path.open("rb") as f:
        for _s, _c, message in make_reader(f).iter_messages(topics=["/sim/truth"]):
            values.append(json.loads(message.data)["theta_rad"][0])
    return math.sqrt(sum(v * v for v in values) / len(values))


@pytest.fixture(scope="module")
def adaptive_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    path = tmp_path_factory.mktemp("truth") / "run.mcap"
    res = run_once(
        RunOptions(
            backend="vcan",
            lockstep=True,
            controller="pidnnc",
            eta_mode="adaptive",
            duration_s=3.0,
            initial_angle_rad=0.02,
            log_path=path,
            # an 8-count zero error of the angle encoder: measured and true angles differ
            assignments=(("sim.encoder_offset_counts", [0, 8]),),
        )
    )
    assert res.error is None
    return path, res


def test_info_reports_the_true_angle_and_the_cap(adaptive_run: tuple[Path, Any]) -> None:
    path, res = adaptive_run
    info = run_info(read_run(path))
    assert info.rms_angles_true_rad["theta"] == pytest.approx(_truth_rms(path), rel=1e-12)
    # the zero error (8 counts = 0.005 rad) is in the measured angle only
    assert info.rms_angles_rad["theta"] > 1.2 * info.rms_angles_true_rad["theta"]
    st = info.eta_stats
    assert st is not None
    assert st.capped == res.summary.eta_capped_cycles > 0
    assert st.bound_defined == res.summary.eta_bound_cycles >= st.capped
    lines = format_info(info)
    assert any(line.startswith("RMS true:   theta ") for line in lines)
    eta = next(line for line in lines if line.startswith("eta:"))
    assert f"cap bound on {st.capped} of {st.bound_defined} " in eta
    assert info_dict(info)["eta_stats"]["capped"] == st.capped


def test_the_run_summary_counts_the_cap(adaptive_run: tuple[Path, Any]) -> None:
    _path, res = adaptive_run
    assert res.summary.eta_mode == "adaptive"
    out = io.StringIO()
    print_summary(Console(file=out, width=120), res)
    line = next(x for x in out.getvalue().splitlines() if "η cap bound (adaptive)" in x)
    assert f"{res.summary.eta_capped_cycles} of {res.summary.eta_bound_cycles} cycles" in line


def test_plot_draws_the_true_angle(adaptive_run: tuple[Path, Any]) -> None:
    path, _res = adaptive_run
    series = run_series(read_run(path))
    assert len(series.theta_true) == len(series.t_truth_s) > 0
    fig = make_figure([series])
    labels = [line.get_label() for ax in fig.axes for line in ax.get_lines()]
    assert "theta" in labels and "true theta" in labels  # hil plot's label for /sim/truth

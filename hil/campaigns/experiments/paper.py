"""The entry point of the paper reproduction: :func:`run_paper_experiments` runs every
scenario, draws the figures and writes ``paper-reproduction.md`` and ``paper-gains.md``
(used by ``hil experiment paper`` and ``tools/reproduce_paper.py``).
"""

from __future__ import annotations

import datetime as _dt
import logging
import time
from collections.abc import Callable
from pathlib import Path

from hil.campaigns.experiments.figures import write_figures
from hil.campaigns.experiments.report import render_gains_report, render_reproduction
from hil.campaigns.experiments.scenarios import Runner, run_all
from hil.campaigns.experiments.settings import ExperimentSettings, Kind
from hil.errors import ConfigError
from hil.rig.config import load_rig

log = logging.getLogger(__name__)


def run_paper_experiments(
    out_dir: Path,
    quick: bool = False,
    *,
    runs_dir: Path | None = None,
    progress: Callable[[str], None] | None = None,
    date: str | None = None,
) -> Path:
    """Run every scenario and write the reports and figures.

    Writes ``out_dir/paper-reproduction.md``, ``out_dir/paper-gains.md`` and
    ``out_dir/figures/*.png``; each run's MCAP and the scenario rig files go to
    ``runs_dir`` (default ``out_dir / "runs"``).

    Args:
        out_dir: where the documents go (``docs/`` for the committed ones).
        quick: short runs for tests (:meth:`ExperimentSettings.quick_settings`).
        runs_dir: where the MCAP files go.
        progress: called with one line per finished run.
        date: date for the header line (default today, ISO format).

    Returns:
        The path of ``paper-reproduction.md``.

    Raises:
        ConfigError: a rig is invalid or a file cannot be written.
        BackendUnavailable, HilError: a run could not start.
    """
    t0 = time.monotonic()
    settings = ExperimentSettings.quick_settings() if quick else ExperimentSettings.full()
    out_dir = Path(out_dir)
    runs = Path(runs_dir) if runs_dir is not None else out_dir / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    day = date or _dt.date.today().isoformat()
    runner = Runner(runs, settings, progress)
    kinds: tuple[Kind, ...] = ("single", "double")
    for kind in kinds:
        runner.prepare(kind)
    res = run_all(runner, settings)
    write_figures(res, out_dir / "figures")
    gains_md = render_gains_report(
        {"single": load_rig("single"), "double": load_rig("double")},
        day,
        res.paper_k_runs,
        settings.settle_s,
    )
    report = render_reproduction(res, day, time.monotonic() - t0)
    try:
        (out_dir / "paper-gains.md").write_text(gains_md, encoding="utf-8")
        path = out_dir / "paper-reproduction.md"
        path.write_text(report, encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"cannot write the reports in {out_dir}: {err.strerror}") from err
    log.info("paper experiments: %d runs in %.1f s", len(runner.cache), time.monotonic() - t0)
    return path

"""The paper's experiments (Cong & Liang, Fig. 3 and Fig. 6) reproduced in simulation.

Everything here runs through :func:`hil.run.runner.run_once` against the lockstep simulated
card (``--backend vcan --lockstep``), so every run uses the whole stack (wire protocol,
CanCard, loop, safety, MCAP) and leaves an MCAP file; the metrics are computed from
those files (:func:`hil.runlog.mcap_read.read_run`), never from the loop's objects.

The modules, none importing a module listed after it:

* :mod:`~hil.campaigns.experiments.settings`: the paper's figures, :class:`Pulse`,
  :class:`ExperimentSettings`;
* :mod:`~hil.campaigns.experiments.metrics`: the metric functions
  :func:`steady_state_offset`, :func:`recovery_time`, :func:`rms` and
  :func:`metrics_from_log`;
* :mod:`~hil.campaigns.experiments.formatting`: number formatting for the reports and
  figures;
* :mod:`~hil.campaigns.experiments.progress`: :class:`RunProgress`, what the progress
  display shows after each run;
* :mod:`~hil.campaigns.experiments.scenarios`: the scenario rigs, :func:`run_scenario`
  and the set of runs behind the figures;
* :mod:`~hil.campaigns.experiments.studies`: the adaptive-η runs with the cap derived
  from the weights' margin, and the velocity-estimate comparison (issue #15);
* :mod:`~hil.campaigns.experiments.gains`: :func:`paper_gain_analysis`, the closed-loop
  eigenvalues of the paper's K and of its sign/unit variants on a rig;
* :mod:`~hil.campaigns.experiments.figures`: the PNG figures;
* :mod:`~hil.campaigns.experiments.discussion`: the facts the report's discussion states;
* :mod:`~hil.campaigns.experiments.report`: renders ``paper-reproduction.md`` and
  ``paper-gains.md`` from the Jinja templates in ``templates/`` (all of their words);
* :mod:`~hil.campaigns.experiments.paper`: :func:`run_paper_experiments`, which runs every
  scenario and writes ``paper-reproduction.md``, ``paper-gains.md`` and
  ``figures/*.png`` (used by ``tools/reproduce_paper.py`` and ``hil experiment paper``).

The scenario rigs are the presets with a documented bias (see :func:`scenario_rig_tables`):
the true plant's links are heavier than the design model, and the top link's angle
encoder has a zero offset sized so that the designed LQR's linear steady-state cart
offset matches the paper's LQR figure. That bias is *fitted* to the paper's LQR number;
the PIDNNC figures are then predictions of this simulation.

This package re-exports the public names of its modules.
"""

from __future__ import annotations

from hil.campaigns.experiments.gains import (
    GainCheck,
    GainVariant,
    gain_eigenvalues,
    paper_gain_analysis,
    paper_gain_variants,
)
from hil.campaigns.experiments.metrics import (
    RunMetrics,
    metrics_from_log,
    recovery_time,
    rms,
    steady_state_offset,
)
from hil.campaigns.experiments.paper import PAGES, compare_pages, run_paper_experiments
from hil.campaigns.experiments.progress import RunProgress
from hil.campaigns.experiments.report import render_gains_report
from hil.campaigns.experiments.scenarios import (
    RigBias,
    Scenario,
    ScenarioRun,
    calibrate_bias,
    fine_encoder_tables,
    rig_toml,
    run_scenario,
    scenario_rig_tables,
    write_rig_file,
)
from hil.campaigns.experiments.settings import (
    PAPER_ETA,
    PAPER_FIGURES,
    RECOVERY_BAND_M,
    ExperimentSettings,
    Pulse,
)

__all__ = [
    "PAGES",
    "PAPER_ETA",
    "PAPER_FIGURES",
    "RECOVERY_BAND_M",
    "ExperimentSettings",
    "GainCheck",
    "GainVariant",
    "Pulse",
    "RigBias",
    "RunMetrics",
    "RunProgress",
    "Scenario",
    "ScenarioRun",
    "calibrate_bias",
    "compare_pages",
    "fine_encoder_tables",
    "gain_eigenvalues",
    "metrics_from_log",
    "paper_gain_analysis",
    "paper_gain_variants",
    "recovery_time",
    "render_gains_report",
    "rig_toml",
    "rms",
    "run_paper_experiments",
    "run_scenario",
    "scenario_rig_tables",
    "steady_state_offset",
    "write_rig_file",
]

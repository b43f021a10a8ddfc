"""``hil sweep``: Monte-Carlo robustness campaigns, many lockstep runs of the full stack, one
Parquet file.

A campaign file (TOML, schema in ``docs/campaigns.md``) names a base rig and controller
and the parameters to vary, on a grid or drawn from distributions. Every run is an
ordinary lockstep simulation through :func:`hil.run.runner.run_once` (the wire protocol,
the card firmware, the loop, the safety monitor and the MCAP recorder), so a campaign
tests exactly what ``hil run`` runs. The metrics are computed from the run's summary and
its MCAP log, which is deleted afterwards unless ``keep_mcap`` names a directory.

Determinism: run ``i`` draws its parameters and its simulator seed from
``SeedSequence(campaign seed, spawn_key=(i, ...))`` only, never from a shared stream, so
what a run does does not depend on which worker ran it, in which order, or whether the
campaign was resumed. Rows are sorted by ``run_id`` and the file carries no timestamps or
host names: the same campaign and seed give byte-identical Parquet files whether run in
this process, on a local process pool or on a Dask cluster.

Incremental results: the Parquet file is rewritten (temporary file, then
:func:`os.replace`) after every completed batch, so a killed campaign loses at most the
batches in flight, and ``resume=True`` runs only the ``run_id`` s missing from it or whose
rows fail the check against the campaign (:mod:`~hil.campaigns.sweep.resume`).

``pyarrow`` (results), ``dask[distributed]`` (``scheduler=``) and ``matplotlib``
(stability map) are optional: ``pip install 'hil[sweep]'``.

Modules, each importing only the ones above it:

* :mod:`~hil.campaigns.sweep.sampling`: the varied parameters and the per-run seeding;
* :mod:`~hil.campaigns.sweep.checks`: the bounds of a campaign and the value checks;
* :mod:`~hil.campaigns.sweep.campaign`: the parsed campaign and what one run is;
* :mod:`~hil.campaigns.sweep.parsing`: reading and checking the campaign file;
* :mod:`~hil.campaigns.sweep.runs`: one run and its metrics (the unit of work);
* :mod:`~hil.campaigns.sweep.results`: the Parquet results file;
* :mod:`~hil.campaigns.sweep.resume`: which rows of a results file ``resume`` keeps;
* :mod:`~hil.campaigns.sweep.execution`: inline, local pool or Dask, and resume;
* :mod:`~hil.campaigns.sweep.summary`: stable fractions and the stability map.

This package re-exports their public names.
"""

from __future__ import annotations

from hil.campaigns.sweep.campaign import (
    FORMAT,
    METRICS,
    Campaign,
    PulseSpec,
    StabilityCriteria,
)
from hil.campaigns.sweep.execution import (
    SweepOutcome,
    plan_batches,
    run_campaign,
    worker_environment,
)
from hil.campaigns.sweep.parsing import load_campaign, parse_campaign
from hil.campaigns.sweep.results import read_results, results_table
from hil.campaigns.sweep.runs import run_batch, toml_dumps
from hil.campaigns.sweep.sampling import (
    DISTRIBUTIONS,
    ParameterSpec,
    RunSpec,
    param_column,
    param_name,
    run_seed,
)
from hil.campaigns.sweep.summary import (
    BinSummary,
    plot_stability_map,
    stability_summary,
    stop_kind_counts,
)

__all__ = [
    "DISTRIBUTIONS",
    "FORMAT",
    "METRICS",
    "BinSummary",
    "Campaign",
    "ParameterSpec",
    "PulseSpec",
    "RunSpec",
    "StabilityCriteria",
    "SweepOutcome",
    "load_campaign",
    "param_column",
    "param_name",
    "parse_campaign",
    "plan_batches",
    "plot_stability_map",
    "read_results",
    "results_table",
    "run_batch",
    "run_campaign",
    "run_seed",
    "stability_summary",
    "stop_kind_counts",
    "toml_dumps",
    "worker_environment",
]

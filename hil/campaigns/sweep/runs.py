"""One run of a campaign and its metrics: the unit of work a worker executes.

Holds :func:`run_batch` (some runs, one row each), the per-run lockstep simulation through
:func:`hil.run.runner.run_once`, the metrics computed from its summary and its messages
(:func:`metric_columns` names them in file order), :func:`toml_dumps` and
:func:`run_rig_doc` (each run's rig document as its TOML file would read back).

The rig. A run's rig is its document as a rig file holding it would load
(:func:`hil.rig.config.load_rig`: TOML read back, then :func:`hil.rig.config.parse_rig`
with the file's path as the source, which messages name). :func:`run_rig_doc` gives that
document without writing and reading the file: the base document is read back once per
process and the run's scalar values are set in it, which is what reading back the run's
own file gives (a value replaced by a scalar keeps its place; anything else takes the
round trip itself; tests/hil/campaigns/sweep/test_runs.py compares the two).

The messages. With ``keep_mcap`` a run writes its MCAP log and the metrics are computed
from the log as read back (:func:`hil.runlog.mcap_read.read_run`). Without, no log is
written (it would be deleted unread): a :class:`MetricsRecorder` keeps what the metrics
read, the ``/feedback`` payloads and the last ``/controller`` one, as the loop hands them
over, and :func:`_run_metrics` reads them as it reads the log's, so the rows are the same
bit for bit (tests/hil/campaigns/sweep/test_runs.py runs both ways).
"""

from __future__ import annotations

import functools
import json
import math
import tempfile
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from hil.campaigns.sweep.campaign import Campaign, is_rig_path, resolve, run_pulses
from hil.campaigns.sweep.sampling import RunSpec, param_column
from hil.errors import ConfigError, HilError
from hil.rig.config import dump_toml

__all__ = [
    "MetricsRecorder",
    "metric_columns",
    "one_line",
    "run_batch",
    "run_rig_doc",
    "toml_dumps",
]


def toml_dumps(doc: Mapping[str, Any]) -> str:
    """Serialise a plain TOML document (:func:`hil.rig.config.dump_toml`).

    Raises:
        ValueError: a value TOML cannot hold (None, an object).
    """
    try:
        return dump_toml(doc)
    except ConfigError as err:
        raise ValueError(str(err)) from err


_SCALARS = (float, int, str, bool)


@functools.lru_cache(maxsize=8)
def _read_back(rig_json: str) -> str:
    """The base rig document (canonical JSON) as its TOML file reads back, as JSON."""
    return json.dumps(tomllib.loads(toml_dumps(json.loads(rig_json))))


def run_rig_doc(campaign: Campaign, spec: RunSpec) -> dict[str, Any]:
    """The run's rig document as a TOML file of :meth:`Campaign.run_doc` reads back
    (``tomllib.loads(toml_dumps(campaign.run_doc(spec)))``), values, types and key order.

    Raises:
        ValueError: a value TOML cannot hold.
    """
    doc: dict[str, Any] = json.loads(_read_back(campaign.rig_json))
    for name, value in spec.values:
        if not is_rig_path(name):
            continue
        container, key = resolve(doc, name, "parameter")
        old = container[key]
        if (
            type(value) not in _SCALARS
            or isinstance(old, dict)
            or (isinstance(old, list) and any(isinstance(v, dict) for v in old))
        ):
            # Not a scalar in a scalar's place: TOML may write it elsewhere in its table.
            return tomllib.loads(toml_dumps(campaign.run_doc(spec)))
        container[key] = value
    return doc


def _weight_columns(names: Sequence[str]) -> list[str]:
    return [f"w{i}_{n}" for i in (1, 2, 3) for n in names]


def metric_columns(campaign: Campaign) -> list[tuple[str, str]]:
    """(column, arrow type) of the metrics, in file order."""
    names = campaign.output_names
    cols: list[tuple[str, str]] = [("stable", "bool"), ("stop_kind", "str"), ("error", "str")]
    for group in campaign.metrics:
        if group == "rms_theta":
            cols += [(f"rms_{n}_rad", "float") for n in names[1:]]
        elif group == "weights":
            cols += [(c, "float") for c in _weight_columns(names)]
        elif group in ("cycles", "saturated_cycles"):
            cols.append((group, "int"))
        else:
            cols.append((group, "float"))
    return cols


class MetricsRecorder:
    """The record of a run whose log is not kept: what :func:`_run_metrics` reads.

    A :class:`hil.run.runner.RunRecorder`: keeps every ``/feedback`` payload and the last
    ``/controller`` one as the loop writes them (the loop builds a new payload each cycle
    and never changes one it has handed over); every other message and the metadata are
    dropped, and the run collects no raw frames and looks up no simulated truth for it
    (:attr:`topics`).
    """

    #: The topics kept (:func:`hil.run.runner.run_once` reads it).
    topics = frozenset({"/feedback", "/controller"})
    #: No metadata kept: the run's ``run`` record (the rig, the controller, the versions as
    #: JSON) is not built for it (:func:`hil.run.runner.run_once` reads it).
    keeps_metadata = False

    def __init__(self) -> None:
        self.feedback: list[dict[str, Any]] = []
        self.last_controller: dict[str, Any] | None = None

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None:
        """Keep ``payload`` if the metrics read its topic."""
        if topic == "/feedback":
            self.feedback.append(payload)
        elif topic == "/controller":
            self.last_controller = payload

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Nothing: the metrics read no metadata."""

    def __enter__(self) -> MetricsRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        return None


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _run_metrics(
    campaign: Campaign,
    spec: RunSpec,
    summary: Any,
    stop_kind: str | None,
    feedback: list[dict[str, Any]],
    last_controller: dict[str, Any] | None,
) -> dict[str, Any]:
    names = campaign.output_names
    crit = campaign.stability
    t = np.asarray([m["t"] for m in feedback], dtype=np.float64)
    th = np.asarray([m["y"][1:] for m in feedback], dtype=np.float64).reshape(
        len(feedback), len(names) - 1
    )
    # The log has no non-finite floats: inside an array they are null, which is NaN here.
    # The payloads of a MetricsRecorder still hold them: make them what the log gives.
    th[~np.isfinite(th)] = np.nan
    window = t >= campaign.duration_s - crit.window_s - 1e-9
    expected = max(1, round(campaign.duration_s / _period_s(campaign)))
    ran_out = stop_kind is None and summary.cycles >= expected
    stable = bool(
        ran_out and window.any() and float(np.max(np.abs(th[window]))) < crit.theta_max_rad
    )
    recovery: float | None = None
    pulse = campaign.run_pulse(spec)
    if stable and pulse is not None:
        ref = th[window].mean(axis=0)
        after = t >= pulse.t_start_s - 1e-9
        outside = np.any(np.abs(th - ref) >= crit.recovery_band_rad, axis=1) & after
        if outside.any():
            last = float(t[np.nonzero(outside)[0][-1]])
            recovery = last + _period_s(campaign) - pulse.t_start_s
        else:
            recovery = 0.0
    values: dict[str, Any] = {
        "max_abs_x_m": float(summary.max_abs_x_m),
        "final_x_m": _finite_or_none(float(summary.final_x_m)),
        "max_abs_theta_rad": float(np.max(np.abs(th))) if th.size else None,
        "recovery_time_s": recovery,
        "cycles": int(summary.cycles),
        "saturated_cycles": int(summary.saturated_cycles),
    }
    rms = tuple(summary.rms_theta_rad)
    for i, n in enumerate(names[1:]):
        values[f"rms_{n}_rad"] = float(rms[i]) if i < len(rms) else None
    weights = None
    if last_controller is not None:
        # A None is left out of the log's object: the same fallback for a payload's.
        weights = last_controller.get("w_next")
        if weights is None:
            weights = last_controller.get("w")
    for i, row in enumerate(weights if weights is not None else [[None] * len(names)] * 3):
        for j, n in enumerate(names):
            v = row[j]
            values[f"w{i + 1}_{n}"] = None if v is None else _finite_or_none(float(v))
    values["stable"] = stable
    return values


def _period_s(campaign: Campaign) -> float:
    return float(campaign.rig_doc()["rig"]["period_s"])


def _row(campaign: Campaign, spec: RunSpec, metrics: Mapping[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {"run_id": spec.run_id, "seed": spec.seed}
    row.update((param_column(name), v) for name, v in spec.values)
    for col, _ in metric_columns(campaign):
        row[col] = metrics.get(col)
    return row


def one_line(err: BaseException) -> str:
    """``Type: first line of the message`` (or ``Type``) of an exception."""
    text = str(err).splitlines()[0] if str(err) else ""
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


@functools.cache
def _provenance() -> tuple[dict[str, str], str | None]:
    """The versions and git revision of this process's code: read once per process (the
    code a worker runs is the code it imported, whatever changes on disk later)."""
    from hil.provenance import git_revision, versions

    return versions(), git_revision()


def _run_one(
    campaign: Campaign, spec: RunSpec, workdir: Path, keep_mcap: Path | None
) -> dict[str, Any]:
    from hil.control.loop import Interrupted
    from hil.rig.config import parse_rig
    from hil.run.runner import RunOptions, run_once
    from hil.runlog.mcap_read import read_run

    # Named as the file it stands for (messages and the log's metadata give this path).
    rig_path = workdir / "rig.toml"
    rig_doc = run_rig_doc(campaign, spec)
    log_path = None
    if keep_mcap is not None:
        keep_mcap.mkdir(parents=True, exist_ok=True)
        log_path = keep_mcap / f"run_{spec.run_id:06d}.mcap"
    settings = campaign.run_settings(spec)
    record = MetricsRecorder() if keep_mcap is None else None
    run_versions, git_rev = _provenance()
    try:
        opts = RunOptions(
            # A private bus per run: concurrent runs never share a kernel vcan0.
            backend="vcan:local",
            rig=str(rig_path),
            controller=settings["controller"],
            duration_s=campaign.duration_s,
            lockstep=True,
            log_path=log_path,
            initial_angle_rad=float(settings["initial_angle_rad"]),
            seed=spec.seed,
            eta=settings["eta"],
            eta_mode=settings["eta_mode"],
            gains=settings["gains"],
            sim_options={"disturbances": run_pulses(campaign, spec)},
        )
        rig = parse_rig(rig_doc, str(rig_path))
        result = run_once(
            opts, run_versions=run_versions, git_rev=git_rev, recorder=record, rig=rig
        )
    except (HilError, ValueError) as err:
        # A sampled value the rig or the sim rejects is a result of the run, not a crash
        # of the campaign; the temp path is replaced so that the row is deterministic.
        message = one_line(err).replace(str(rig_path), campaign.rig_label)
        return _row(
            campaign,
            spec,
            {"stable": False, "stop_kind": f"error:{type(err).__name__}", "error": message},
        )
    if isinstance(result.error, Interrupted):
        raise KeyboardInterrupt(str(result.error))
    summary = result.summary
    stop_kind = summary.stop_kind
    if stop_kind is None and result.error is not None:
        stop_kind = type(result.error).__name__
    if record is not None:
        feedback, last_controller = record.feedback, record.last_controller
    else:
        assert log_path is not None
        runlog = read_run(log_path)
        controller_msgs = runlog.topic("/controller")
        feedback = runlog.topic("/feedback")
        last_controller = controller_msgs[-1] if controller_msgs else None
    metrics = _run_metrics(campaign, spec, summary, stop_kind, feedback, last_controller)
    metrics["stop_kind"] = stop_kind
    metrics["error"] = None if result.error is None else one_line(result.error)
    return _row(campaign, spec, metrics)


def run_batch(
    campaign: Campaign, run_ids: Sequence[int], keep_mcap: str | None = None
) -> list[dict[str, Any]]:
    """Run some runs of a campaign (the unit of work of a worker); one row per run.

    Each run is a lockstep simulation through :func:`hil.run.runner.run_once`; with
    ``keep_mcap`` its MCAP log is written to ``keep_mcap/run_NNNNNN.mcap``, without it
    none is written (the metrics come from the messages as the run made them; the
    module docstring).

    Raises:
        KeyboardInterrupt: a run was interrupted (its row is not returned).
        HilError: an MCAP log cannot be read back.
    """
    keep = None if keep_mcap is None else Path(keep_mcap)
    rows = []
    # A run is single-threaded, but a multi-threaded BLAS lets its threads spin after each
    # call (the design cache's checks, a new design): measured, twice the CPU of a short
    # run with a sampled design. One thread here as in a pool worker (worker_environment).
    with (
        threadpool_limits(1, user_api="blas"),
        tempfile.TemporaryDirectory(prefix="hil-sweep-") as tmp,
    ):
        for run_id in run_ids:
            rows.append(_run_one(campaign, campaign.run_spec(int(run_id)), Path(tmp), keep))
    return rows

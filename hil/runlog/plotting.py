"""Figures of run logs for ``hil plot``, in the style of the paper's Fig. 3 and Fig. 6.

The first panel is the cart displacement versus time (the paper's figures); the others
are the pendulum angles, the command, the PIDNNC weight changes (when a run logged
them) and the loop's wake-up lateness. Several runs share the axes, one colour each,
with a legend. matplotlib is an optional dependency (the ``plot`` extra) and is used
through its object API with the Agg canvas only: no pyplot state, no display needed.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.errors import HilError
from hil.runlog.contents import COUNTERFACTUAL_MODE, require_host_log, run_metadata
from hil.runlog.info import controller_summary
from hil.runlog.mcap_read import RunLog, RunLogError

__all__ = ["RunSeries", "default_label", "make_figure", "plot_runs", "run_series"]

MATPLOTLIB_MISSING = "plotting needs matplotlib: pip install 'hil[plot]'"


@dataclass(frozen=True)
class RunSeries:
    """The time series of one run that the figure plots.

    Attributes:
        label: legend label.
        output_names: names of ``y`` (``x``, ``theta`` ...).
        t_fb_s: ``/feedback`` times, s.
        y: ``y`` per feedback sample (None for a non-finite value).
        t_cmd_s: ``/command`` times, s.
        u: command after limits, m/s^2.
        t_timing_s: ``/timing`` times, s.
        late_us: lateness, µs.
        t_w_s: ``/controller`` times of cycles with weights, s.
        dw: weight change ``w_ij(k) - w_ij(0)`` per label ``"Δw_ij"``.
        t_truth_s: ``/sim/truth`` times, s (empty without ground truth).
        theta_true: the true link angles per ``/sim/truth`` sample, rad (the simulated
            plant's, without the encoders' zero errors and quantisation).
    """

    label: str
    output_names: tuple[str, ...]
    t_fb_s: list[float]
    y: list[list[float | None]]
    t_cmd_s: list[float]
    u: list[float | None]
    t_timing_s: list[float]
    late_us: list[float | None]
    t_w_s: list[float]
    dw: dict[str, list[float]]
    t_truth_s: list[float] = field(default_factory=list)
    theta_true: list[list[float | None]] = field(default_factory=list)


def default_label(runlog: RunLog) -> str:
    """``<file stem> (<controller type>)``, plus ``open loop`` for a counterfactual."""
    meta = run_metadata(runlog)
    ctrl = meta.get("controller")
    kind = ctrl.get("type", "?") if isinstance(ctrl, Mapping) else "?"
    label = f"{Path(runlog.path).stem} ({kind})"
    if meta.get("mode") == COUNTERFACTUAL_MODE:
        label += ", open loop"
    return label


def _t(msg: Mapping[str, Any], period_s: float | None, t0_ns: int | None) -> float:
    t = msg.get("t")
    if isinstance(t, int | float):
        return float(t)
    k = msg.get("k")
    if period_s is not None and isinstance(k, int):
        return k * period_s
    ns = msg.get("log_time_ns", 0)
    return (int(ns) - (t0_ns or 0)) / 1e9


def _f(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def run_series(runlog: RunLog, label: str | None = None) -> RunSeries:
    """Extract what :func:`make_figure` plots from ``runlog``."""
    meta = run_metadata(runlog)
    period = _f(meta.get("period_s"))
    fb = runlog.topic("/feedback")
    t0 = fb[0].get("log_time_ns") if fb else None
    n = max((len(m.get("y") or []) for m in fb), default=0)
    names_raw = meta.get("outputs")
    names = (
        tuple(str(v) for v in names_raw[:n])
        if isinstance(names_raw, list) and len(names_raw) >= n
        else tuple(["x"] + [f"y{j}" for j in range(1, n)])
    )
    ys = [[_f(v) for v in (m.get("y") or [])] + [None] * (n - len(m.get("y") or [])) for m in fb]
    cmds = runlog.topic("/command")
    timing = runlog.topic("/timing")
    truth = [m for m in runlog.topic("/sim/truth") if isinstance(m.get("theta_rad"), list)]
    ctrl = [c for c in runlog.topic("/controller") if isinstance(c.get("w"), list)]
    dw: dict[str, list[float]] = {}
    if ctrl:
        w0 = ctrl[0]["w"]
        for i, row in enumerate(w0):
            for j, v0 in enumerate(row):
                series = [float(c["w"][i][j]) - float(v0) for c in ctrl]
                if float(v0) != 0.0 or any(s != 0.0 for s in series):
                    dw[f"Δw{i + 1}{j + 1}"] = series
    return RunSeries(
        label=label or default_label(runlog),
        output_names=names,
        t_fb_s=[_t(m, period, t0) for m in fb],
        y=ys,
        t_cmd_s=[_t(m, period, t0) for m in cmds],
        u=[_f(m.get("u")) for m in cmds],
        t_timing_s=[_t(m, period, t0) for m in timing],
        late_us=[_f(m.get("late_us")) for m in timing],
        t_w_s=[_t(m, period, t0) for m in ctrl],
        dw=dw,
        t_truth_s=[_t(m, period, t0) for m in truth],
        theta_true=[[_f(v) for v in m["theta_rad"]] for m in truth],
    )


def _nan(vs: Sequence[float | None]) -> list[float]:
    return [float("nan") if v is None else v for v in vs]


def _legend(axes: Any, **kwargs: Any) -> None:
    # matplotlib warns ("No artists with labels found") for a legend of an empty panel
    if axes.get_legend_handles_labels()[0]:
        axes.legend(loc="best", **kwargs)


def make_figure(series: Sequence[RunSeries], *, title: str | None = None) -> Any:
    """A :class:`matplotlib.figure.Figure` of the runs (Agg canvas attached).

    Raises:
        HilError: matplotlib is not installed, or ``series`` is empty.
    """
    if not series:
        raise HilError("nothing to plot")
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise HilError(MATPLOTLIB_MISSING) from err
    has_w = any(s.dw for s in series)
    panels = ["x", "angles", "u"] + (["w"] if has_w else []) + ["late"]
    heights = [1.6 if p == "x" else 1.0 for p in panels]
    fig = Figure(figsize=(8.0, 1.9 * len(panels) + 0.8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, gridspec_kw={"height_ratios": heights})
    ax = dict(zip(panels, axes, strict=True))
    colours = [f"C{i % 10}" for i in range(len(series))]
    styles = ["-", "--", ":", "-."]
    for s, colour in zip(series, colours, strict=True):
        if s.y:
            ax["x"].plot(s.t_fb_s, _nan([y[0] for y in s.y]), color=colour, label=s.label)
            for j, name in enumerate(s.output_names[1:], start=1):
                ax["angles"].plot(
                    s.t_fb_s,
                    _nan([y[j] for y in s.y]),
                    color=colour,
                    linestyle=styles[(j - 1) % len(styles)],
                    label=f"{name}, {s.label}" if len(series) > 1 else name,
                )
        for j, name in enumerate(s.output_names[1:]):
            # the true angle, where the simulated card logged it: a wide faint line under
            # the measured one, so the encoder's zero error shows as the gap between them
            if s.theta_true and all(len(th) > j for th in s.theta_true):
                ax["angles"].plot(
                    s.t_truth_s,
                    _nan([th[j] for th in s.theta_true]),
                    color=colour,
                    linewidth=2.2,
                    alpha=0.35,
                    label=f"{name} true, {s.label}" if len(series) > 1 else f"{name} true",
                )
        ax["u"].plot(s.t_cmd_s, _nan(s.u), color=colour, linewidth=0.9, label=s.label)
        if has_w:
            for i, (name, vals) in enumerate(s.dw.items()):
                ax["w"].plot(
                    s.t_w_s,
                    vals,
                    color=colour,
                    linestyle=styles[i % len(styles)],
                    label=f"{name}, {s.label}" if len(series) > 1 else name,
                )
        ax["late"].plot(s.t_timing_s, _nan(s.late_us), color=colour, linewidth=0.8, label=s.label)
    ax["x"].set_ylabel("Displacement (m)")
    ax["angles"].set_ylabel("Angle (rad)\nmeasured; true (wide)")
    ax["u"].set_ylabel("u (m/s²)")
    if has_w:
        ax["w"].set_ylabel("w(k) − w(0)")
    ax["late"].set_ylabel("Lateness (µs)")
    axes[-1].set_xlabel("Time (s)")
    for a in axes:
        a.grid(True, linewidth=0.4, alpha=0.6)
    _legend(ax["x"], fontsize="small")
    _legend(ax["angles"], fontsize="small")
    if has_w:
        _legend(ax["w"], fontsize="x-small", ncol=2)
    fig.suptitle(title or "Cart displacement versus time")
    return fig


def plot_runs(
    runlogs: Sequence[RunLog],
    out_path: str | os.PathLike[str],
    *,
    labels: Sequence[str] | None = None,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Plot ``runlogs`` on shared axes and save to ``out_path`` (format from the suffix,
    e.g. ``.png``, ``.pdf``, ``.svg``).

    Raises:
        RunLogError: a log is a ``hil sim`` log, or has neither ``/feedback`` nor
            ``/command`` (nothing to plot).
        HilError: matplotlib missing, no logs, or the file cannot be written.
    """
    if labels is not None and len(labels) != len(runlogs):
        raise HilError("one label per run is needed")
    for runlog in runlogs:
        require_host_log(runlog, "hil plot")
        if not runlog.topic("/feedback") and not runlog.topic("/command"):
            raise RunLogError(f"{runlog.path}: nothing to plot: no /feedback or /command messages")
    series = [run_series(r, None if labels is None else labels[i]) for i, r in enumerate(runlogs)]
    if title is None and len(runlogs) == 1:
        ctrl = run_metadata(runlogs[0]).get("controller")
        if isinstance(ctrl, Mapping):
            title = f"Cart displacement versus time: {controller_summary(ctrl).split(',')[0]}"
    fig = make_figure(series, title=title)
    out = Path(out_path)
    try:
        fig.savefig(out, dpi=dpi)
    except (OSError, ValueError) as err:
        raise HilError(f"cannot write the figure {out}: {err}") from err
    return out

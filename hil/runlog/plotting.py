"""Figures of run logs for ``hil plot``, in the style of the paper's Fig. 3 and Fig. 6.

The first panel is the cart displacement versus time (the paper's figures); the others
are the pendulum angles, the command, the PIDNNC weight changes (when a run logged
them) and the loop's wake-up lateness (real-time runs only: in lockstep it is zero).
Several runs share the axes, one colour each, with a legend. For a person reading one
run: the title names the run (file, controller, rig, backend, start), the simulated
rig's true state (``/sim/truth``) is drawn thin beside the measured one, and the events
(phase changes, trips, the card's faults, injected faults, the scripted operator, force
pulses) are vertical markers, named in the top panel. ``t_from_s``/``t_to_s`` cut a
window, ``signals`` choose the panels. Every axis has its unit. matplotlib is an
optional dependency (the ``plot`` extra) and is used through its object API with the
Agg canvas only: no pyplot state, no display needed.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, HilError
from hil.runlog.contents import COUNTERFACTUAL_MODE, require_host_log, run_metadata
from hil.runlog.info import controller_summary
from hil.runlog.mcap_read import RunLog, RunLogError

__all__ = [
    "SIGNALS",
    "RunSeries",
    "default_label",
    "make_figure",
    "plot_runs",
    "run_series",
    "run_title",
]

#: The panels ``signals`` chooses from, in their order.
SIGNALS = ("x", "theta", "u", "w", "late")
#: /events kinds that are not worth a marker (every run has them).
_QUIET_EVENTS = frozenset({"handshake", "enabled", "disabled", "feedback_missed", "bus_errors"})
#: /sim/events kinds worth a marker.
_SIM_MARKERS = frozenset(
    {"fault_injected", "operator", "limit_min", "limit_max", "watchdog", "estop", "reboot"}
)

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
        real_time: the run was not lockstep (its lateness means something).
        markers: ``(t_s, text)`` of the events worth a marker.
        t_truth_s: ``/sim/truth`` times, s.
        truth: the true ``[x, theta1, ...]`` per truth sample (angles wrapped).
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
    real_time: bool = True
    markers: list[tuple[float, str]] | None = None
    t_truth_s: list[float] | None = None
    truth: list[list[float | None]] | None = None

    @property
    def theta_true(self) -> list[list[float | None]]:
        """The true link angles per ``/sim/truth`` sample, rad (empty without truth)."""
        return [row[1:] for row in self.truth or []]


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
    ctrl = [c for c in runlog.topic("/controller") if isinstance(c.get("w"), list)]
    dw: dict[str, list[float]] = {}
    if ctrl:
        w0 = ctrl[0]["w"]
        for i, row in enumerate(w0):
            for j, v0 in enumerate(row):
                series = [float(c["w"][i][j]) - float(v0) for c in ctrl]
                if float(v0) != 0.0 or any(s != 0.0 for s in series):
                    dw[f"Δw{i + 1}{j + 1}"] = series
    truth_msgs = runlog.topic("/sim/truth")
    truth = [
        [_f(m.get("x_m"))] + [_wrap(v) for v in (m.get("theta_rad") or [])] for m in truth_msgs
    ]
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
        real_time=meta.get("lockstep") is not True,
        markers=_markers(runlog, meta, period, t0),
        t_truth_s=[_t(m, period, t0) for m in truth_msgs],
        truth=truth,
    )


def _wrap(v: Any) -> float | None:
    f = _f(v)
    return None if f is None else math.remainder(f, math.tau)


def _markers(
    runlog: RunLog, meta: Mapping[str, Any], period: float | None, t0: int | None
) -> list[tuple[float, str]]:
    """The events a person wants to see on the time axis, with a short text."""
    out: list[tuple[float, str]] = []
    for e in runlog.topic("/events"):
        kind = str(e.get("kind", ""))
        if kind in _QUIET_EVENTS:
            continue
        text = str(e.get("message", "")).split(":")[0] if kind == "phase" else kind
        out.append((_t(e, period, t0), text))
    for e in runlog.topic("/sim/events"):
        kind = str(e.get("kind", ""))
        if kind in _SIM_MARKERS:
            text = "operator" if kind == "operator" else kind.replace("_injected", "")
            out.append((_t(e, period, t0), text))
    rig = meta.get("rig")
    tables = rig.get("tables", {}) if isinstance(rig, Mapping) else {}
    pulses = tables.get("disturbance", {}).get("pulse", []) if isinstance(tables, Mapping) else []
    for pulse in pulses if isinstance(pulses, list) else []:
        if isinstance(pulse, Mapping) and _f(pulse.get("t_start_s")) is not None:
            out.append((float(pulse["t_start_s"]), f"pulse {pulse.get('force_N')} N"))
    return sorted(out)


def _nan(vs: Sequence[float | None]) -> list[float]:
    return [float("nan") if v is None else v for v in vs]


def _legend(axes: Any, **kwargs: Any) -> None:
    # matplotlib warns ("No artists with labels found") for a legend of an empty panel
    if axes.get_legend_handles_labels()[0]:
        axes.legend(loc="best", **kwargs)


def _cut(
    ts: Sequence[float], vals: Sequence[Any], t_from: float | None, t_to: float | None
) -> tuple[list[float], list[Any]]:
    """The samples of the window [t_from, t_to] (None: open)."""
    if t_from is None and t_to is None:
        return list(ts), list(vals)
    lo = -math.inf if t_from is None else t_from
    hi = math.inf if t_to is None else t_to
    keep = [i for i, t in enumerate(ts) if lo <= t <= hi]
    return [ts[i] for i in keep], [vals[i] for i in keep]


def make_figure(
    series: Sequence[RunSeries],
    *,
    title: str | None = None,
    t_from_s: float | None = None,
    t_to_s: float | None = None,
    signals: Sequence[str] | None = None,
) -> Any:
    """A :class:`matplotlib.figure.Figure` of the runs (Agg canvas attached): the panels of
    ``signals`` (default all of :data:`SIGNALS` that have data; ``late`` only for real-time
    runs), the window ``t_from_s``..``t_to_s`` (s).

    Raises:
        HilError: matplotlib is not installed, ``series`` is empty, or no chosen panel has
            data.
        ConfigError: an unknown signal, or ``t_from_s`` not before ``t_to_s``.
    """
    if not series:
        raise HilError("nothing to plot")
    wanted = tuple(signals) if signals else SIGNALS
    unknown = [w for w in wanted if w not in SIGNALS]
    if unknown:
        raise ConfigError(
            f"unknown signal(s) {', '.join(unknown)}: choose from {', '.join(SIGNALS)}"
        )
    if t_from_s is not None and t_to_s is not None and not t_from_s < t_to_s:
        raise ConfigError(f"--from {t_from_s} s must be before --to {t_to_s} s")
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise HilError(MATPLOTLIB_MISSING) from err
    has = {
        "x": True,
        "theta": True,
        "u": True,
        "w": any(s.dw for s in series),
        "late": any(s.real_time for s in series),
    }
    panels = [p for p in SIGNALS if p in wanted and has[p]]
    if not panels:
        raise HilError(f"none of the signals {', '.join(wanted)} is in the log(s)")
    heights = [1.6 if p == "x" else 1.0 for p in panels]
    fig = Figure(figsize=(8.0, 1.9 * len(panels) + 0.8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, gridspec_kw={"height_ratios": heights})
    axes = list(axes) if len(panels) > 1 else [axes]
    ax = dict(zip(panels, axes, strict=True))
    colours = [f"C{i % 10}" for i in range(len(series))]
    styles = ["-", "--", ":", "-."]
    many = len(series) > 1
    lo, hi = t_from_s, t_to_s
    for s, colour in zip(series, colours, strict=True):
        t_fb, ys = _cut(s.t_fb_s, s.y, lo, hi)
        t_tr, tr = _cut(s.t_truth_s or [], s.truth or [], lo, hi)
        if "x" in ax and ys:
            ax["x"].plot(t_fb, _nan([y[0] for y in ys]), color=colour, label=s.label)
            if tr:
                ax["x"].plot(
                    t_tr, _nan([v[0] for v in tr]), color=colour, linewidth=0.7, alpha=0.6,
                    linestyle=":", label=f"true x, {s.label}" if many else "true x (/sim/truth)",
                )  # fmt: skip
        if "theta" in ax and ys:
            for j, name in enumerate(s.output_names[1:], start=1):
                ax["theta"].plot(
                    t_fb,
                    _nan([y[j] for y in ys]),
                    color=colour,
                    linestyle=styles[(j - 1) % len(styles)],
                    label=f"{name}, {s.label}" if many else name,
                )
                if tr and len(tr[0]) > j:
                    ax["theta"].plot(
                        t_tr, _nan([v[j] for v in tr]), color=colour, linewidth=0.7, alpha=0.6,
                        linestyle=":", label=f"true {name}" + (f", {s.label}" if many else ""),
                    )  # fmt: skip
        if "u" in ax:
            t_u, us = _cut(s.t_cmd_s, s.u, lo, hi)
            ax["u"].plot(t_u, _nan(us), color=colour, linewidth=0.9, label=s.label)
        if "w" in ax:
            for i, (name, vals) in enumerate(s.dw.items()):
                t_w, ws = _cut(s.t_w_s, vals, lo, hi)
                ax["w"].plot(
                    t_w,
                    ws,
                    color=colour,
                    linestyle=styles[i % len(styles)],
                    label=f"{name}, {s.label}" if many else name,
                )
        if "late" in ax and s.real_time:
            t_l, late = _cut(s.t_timing_s, s.late_us, lo, hi)
            ax["late"].plot(t_l, _nan(late), color=colour, linewidth=0.8, label=s.label)
        for t_m, text in s.markers or []:
            if (lo is not None and t_m < lo) or (hi is not None and t_m > hi):
                continue
            for a in axes:
                a.axvline(t_m, color=colour, linewidth=0.7, alpha=0.5, linestyle="--")
            axes[0].annotate(
                text, (t_m, 1.0), xycoords=("data", "axes fraction"), rotation=90,
                fontsize=6, va="top", ha="right", color=colour,
            )  # fmt: skip
    units = {
        "x": "Displacement (m)",
        "theta": "Angle (rad)",
        "u": "u (m/s²)",
        "w": "w(k) − w(0) (u per error unit)",
        "late": "Lateness (µs)",
    }
    for name, a in ax.items():
        a.set_ylabel(units[name])
        a.grid(True, linewidth=0.4, alpha=0.6)
    axes[-1].set_xlabel("Time (s)")
    if lo is not None or hi is not None:
        axes[-1].set_xlim(left=lo, right=hi)
    for name in ("x", "theta"):
        if name in ax:
            _legend(ax[name], fontsize="small")
    if "w" in ax:
        _legend(ax["w"], fontsize="x-small", ncol=2)
    fig.suptitle(title or "Cart displacement versus time")
    return fig


def run_title(runlog: RunLog) -> str:
    """A title that names the run: its file, controller, rig, backend and start."""
    meta = run_metadata(runlog)
    parts = [Path(runlog.path).name]
    ctrl = meta.get("controller")
    if isinstance(ctrl, Mapping):
        parts.append(controller_summary(ctrl).split(",")[0])
    rig = meta.get("rig")
    if isinstance(rig, Mapping):
        parts.append(f"{rig.get('name', '?')} rig")
    backend = meta.get("backend")
    if isinstance(backend, str):
        parts.append(backend + (", lockstep" if meta.get("lockstep") is True else ""))
    start = meta.get("start")
    if isinstance(start, str) and start != "now":
        parts.append(f"start {start}")
    return " · ".join(parts)


def plot_runs(
    runlogs: Sequence[RunLog],
    out_path: str | os.PathLike[str],
    *,
    labels: Sequence[str] | None = None,
    title: str | None = None,
    dpi: int = 120,
    t_from_s: float | None = None,
    t_to_s: float | None = None,
    signals: Sequence[str] | None = None,
) -> Path:
    """Plot ``runlogs`` on shared axes and save to ``out_path`` (format from the suffix,
    e.g. ``.png``, ``.pdf``, ``.svg``); the window and the panels as for
    :func:`make_figure`.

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
        title = run_title(runlogs[0])
    fig = make_figure(series, title=title, t_from_s=t_from_s, t_to_s=t_to_s, signals=signals)
    out = Path(out_path)
    try:
        fig.savefig(out, dpi=dpi)
    except (OSError, ValueError) as err:
        raise HilError(f"cannot write the figure {out}: {err}") from err
    return out

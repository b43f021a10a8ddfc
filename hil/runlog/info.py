"""Summary of a run log for ``hil info``: configuration, events, timing, performance.

:func:`run_info` computes a :class:`RunInfo` from a :class:`hil.runlog.mcap_read.RunLog`
(truncated files included); :func:`format_info` renders it as text lines. Nothing here
prints.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from hil.control.adaptive_eta import EtaStats, eta_statistics
from hil.runlog.contents import COUNTERFACTUAL_MODE, describe_rig, run_metadata, stop_event
from hil.runlog.mcap_read import RunLog

__all__ = ["RunInfo", "Stats", "controller_summary", "format_info", "info_dict", "run_info"]


@dataclass(frozen=True)
class Stats:
    """Median, 99th percentile (linear interpolation, numpy's default) and maximum.

    All None when there were no samples.
    """

    median: float | None = None
    p99: float | None = None
    max: float | None = None
    n: int = 0

    @classmethod
    def of(cls, values: Sequence[float]) -> Stats:
        """Statistics of the finite values in ``values``."""
        arr = np.asarray([v for v in values if math.isfinite(v)], dtype=np.float64)
        if arr.size == 0:
            return cls()
        return cls(
            median=float(np.median(arr)),
            p99=float(np.percentile(arr, 99)),
            max=float(arr.max()),
            n=int(arr.size),
        )


@dataclass(frozen=True)
class RunInfo:
    """What ``hil info`` reports.

    Attributes:
        path: the file.
        truncated: the file was not closed by the recorder.
        message_count: messages recovered.
        recovered_until_s: last log time relative to the first, s (None: no messages).
        rig_name, rig_kind: from metadata ``rig``.
        controller: metadata ``controller`` (``describe()``), {} if absent.
        backend: metadata ``backend`` (and ``backend_description``).
        lockstep: metadata ``lockstep`` (None if absent).
        mode: ``"closed loop"`` or ``"open-loop counterfactual"``.
        duration_requested_s: metadata ``duration_s``.
        period_s: control period, s.
        cycles: ``/command`` messages (completed control cycles).
        feedback_samples: ``/feedback`` messages.
        duration_logged_s: ``cycles * period_s``.
        events: the ``/events`` payloads ``{t, kind, message}``.
        sim_events: the simulated card's own ``/sim/events`` (sim backend only).
        stop_kind: kind of the event that stopped the run (None: ran to the end).
        late_us: wake-up lateness statistics, µs.
        compute_us: compute-time statistics, µs.
        max_abs_x_m: largest ``|x|`` in ``/feedback``, m.
        rms_angles_rad: RMS of each angle output over ``/feedback``, rad, by name (the
            measured angles, through the encoders).
        rms_angles_true_rad: RMS of each true link angle over ``/sim/truth``, rad, by the
            same names (empty without ground truth, e.g. a run on a real card).
        eta_stats: the PIDNNC's learning rate and Theorem 1 over ``/controller``
            (:func:`hil.control.adaptive_eta.eta_statistics`; None for another controller):
            how often the adaptive cap bound η, how often η was inside (14)/(15).
        saturated_cycles: commands that were clamped.
        topics: message count per topic (the typed ones, the 3D scene's, counted too).
        final_weights: the last PIDNNC ``w_next`` (3 x s), if logged.
        kind: always ``"run"`` (tells a run summary from a sim log's,
            :class:`hil.runlog.sim_info.SimInfo`, in ``--json``).
    """

    path: str
    truncated: bool
    message_count: int
    recovered_until_s: float | None
    rig_name: str | None
    rig_kind: str | None
    controller: dict[str, Any]
    backend: str | None
    backend_description: str | None
    lockstep: bool | None
    mode: str
    duration_requested_s: float | None
    period_s: float | None
    cycles: int
    feedback_samples: int
    duration_logged_s: float | None
    events: list[dict[str, Any]]
    sim_events: list[dict[str, Any]]
    stop_kind: str | None
    late_us: Stats
    compute_us: Stats
    max_abs_x_m: float | None
    rms_angles_rad: dict[str, float]
    saturated_cycles: int
    topics: dict[str, int] = field(default_factory=dict)
    final_weights: list[list[float]] | None = None
    kind: str = "run"
    rms_angles_true_rad: dict[str, float] = field(default_factory=dict)
    eta_stats: EtaStats | None = None


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def _first_log_time_ns(runlog: RunLog) -> int | None:
    times = [
        m["log_time_ns"]
        for msgs in runlog.messages_by_topic.values()
        for m in msgs
        if isinstance(m.get("log_time_ns"), int)
    ]
    return min(times) if times else None


def _output_names(meta: Mapping[str, Any], n: int) -> list[str]:
    names = meta.get("outputs")
    if isinstance(names, list) and len(names) >= n:
        return [str(v) for v in names[:n]]
    return ["x"] + [f"theta{j}" if n > 2 else "theta" for j in range(1, n)]


def _events(runlog: RunLog, topic: str) -> list[dict[str, Any]]:
    return [{k: v for k, v in e.items() if k != "log_time_ns"} for e in runlog.topic(topic)]


def run_info(runlog: RunLog) -> RunInfo:
    """Summarise ``runlog``. Never raises on missing topics or metadata (fields are None)."""
    meta = run_metadata(runlog)
    rig_raw = meta.get("rig")
    rig: Mapping[str, Any] = rig_raw if isinstance(rig_raw, Mapping) else {}
    ctrl = meta.get("controller")
    feedback = runlog.topic("/feedback")
    commands = runlog.topic("/command")
    timing = runlog.topic("/timing")
    period = _num(meta.get("period_s", rig.get("period_s")))

    first = _first_log_time_ns(runlog)
    until = None
    if first is not None and runlog.last_log_time_ns is not None:
        until = (runlog.last_log_time_ns - first) / 1e9

    ys = [fb["y"] for fb in feedback if isinstance(fb.get("y"), list) and fb["y"]]
    n_out = max((len(y) for y in ys), default=0)
    max_x: float | None = None
    rms: dict[str, float] = {}
    if ys:
        xs = [abs(v) for v in (_num(y[0]) for y in ys) if v is not None and math.isfinite(v)]
        max_x = max(xs) if xs else None
        for j, name in enumerate(_output_names(meta, n_out)[1:], start=1):
            vals = [v for v in (_num(y[j]) for y in ys if len(y) > j) if v is not None]
            vals = [v for v in vals if math.isfinite(v)]
            if vals:
                rms[name] = math.sqrt(sum(v * v for v in vals) / len(vals))

    # The simulated plant's own link angles, named as the measured ones (x is not in them).
    rms_true: dict[str, float] = {}
    truth = runlog.topic("/sim/truth")
    thetas = [m["theta_rad"] for m in truth if isinstance(m.get("theta_rad"), list)]
    n_links = max((len(th) for th in thetas), default=0)
    for j, name in enumerate(_output_names(meta, 1 + n_links)[1:]):
        vals = [v for v in (_num(th[j]) for th in thetas if len(th) > j) if v is not None]
        vals = [v for v in vals if math.isfinite(v)]
        if vals:
            rms_true[name] = math.sqrt(sum(v * v for v in vals) / len(vals))

    final_w = None
    for c in reversed(runlog.topic("/controller")):
        w = c.get("w_next")
        if isinstance(w, list):
            final_w = w
            break

    stop = stop_event(runlog)
    backend = meta.get("backend")
    desc = meta.get("backend_description")
    lockstep = meta.get("lockstep")
    return RunInfo(
        path=runlog.path,
        truncated=runlog.truncated,
        message_count=runlog.recovered_count,
        recovered_until_s=until,
        rig_name=str(rig["name"]) if "name" in rig else None,
        rig_kind=str(rig["kind"]) if "kind" in rig else None,
        controller=dict(ctrl) if isinstance(ctrl, Mapping) else {},
        backend=None if backend is None else str(backend),
        backend_description=None if desc is None else str(desc),
        lockstep=lockstep if isinstance(lockstep, bool) else None,
        mode=COUNTERFACTUAL_MODE if meta.get("mode") == COUNTERFACTUAL_MODE else "closed loop",
        duration_requested_s=_num(meta.get("duration_s")),
        period_s=period,
        cycles=len(commands),
        feedback_samples=len(feedback),
        duration_logged_s=None if period is None else len(commands) * period,
        events=_events(runlog, "/events"),
        sim_events=_events(runlog, "/sim/events"),
        stop_kind=None if stop is None else str(stop.get("kind")),
        late_us=Stats.of([v for v in (_num(t.get("late_us")) for t in timing) if v is not None]),
        compute_us=Stats.of(
            [v for v in (_num(t.get("compute_us")) for t in timing) if v is not None]
        ),
        max_abs_x_m=max_x,
        rms_angles_rad=rms,
        saturated_cycles=sum(1 for c in commands if c.get("saturated") is True),
        topics=dict(
            sorted(
                {
                    **{t: len(m) for t, m in runlog.messages_by_topic.items()},
                    **runlog.undecoded,
                }.items()
            )
        ),
        final_weights=final_w,
        rms_angles_true_rad=rms_true,
        eta_stats=eta_statistics(runlog.topic("/controller")),
    )


def controller_summary(desc: Mapping[str, Any]) -> str:
    """One line describing a controller from its ``describe()`` record."""
    kind = desc.get("type")
    if kind == "lqr":
        k = desc.get("K", [])
        gains = ", ".join(f"{v:.4g}" for v in k if isinstance(v, int | float))
        return f"lqr '{desc.get('name', 'lqr')}', u = -K x_hat, K = [{gains}]"
    if kind == "pidnnc":
        nodes = "".join(desc.get("nodes", []))
        mode = desc.get("eta_mode")
        eta = (
            f"eta {desc.get('eta')!r}"
            if mode == "fixed"
            else f"adaptive eta ({desc.get('adaptive_fraction')} x bound, "
            f"|eta| <= {desc.get('eta_max')})"
        )
        return (
            f"pidnnc '{desc.get('name', 'pidnnc')}', nodes {nodes}, {eta}, "
            f"history {desc.get('history_init')}"
        )
    plugin = desc.get("plugin")
    if isinstance(plugin, Mapping) and isinstance(plugin.get("ref"), str):
        settings = plugin.get("settings")
        shown = ", ".join(f"{k} = {v!r}" for k, v in settings.items()) if settings else ""
        return f"{kind} ({plugin['ref']}){f', {shown}' if shown else ''}"
    return "unknown" if not desc else f"{kind!r}"


def _fmt(v: float | None, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _stats_line(name: str, st: Stats) -> str:
    if st.n == 0:
        return f"{name}: n/a"
    return (
        f"{name}: median {_fmt(st.median, '.1f')}, p99 {_fmt(st.p99, '.1f')}, "
        f"max {_fmt(st.max, '.1f')} us"
    )


def _eta_line(st: EtaStats) -> str:
    def share(n: int) -> str:
        return f"{n} of {st.bound_defined} ({100 * n / st.bound_defined:.0f} %)"

    if not st.bound_defined:
        return f"eta:        Theorem-1 bound never defined ({st.cycles} cycles)"
    median = "" if st.median_abs_bound is None else f"; median |bound| {st.median_abs_bound:.3g}"
    return (
        f"eta:        cap bound on {share(st.capped)} cycles with a Theorem-1 bound; "
        f"inside (14)/(15) on {share(st.in_bound)}{median}"
    )


def format_info(info: RunInfo, *, max_events: int = 20) -> list[str]:
    """Render ``info`` as text lines for ``hil info``."""
    lines = [f"run log:    {info.path}"]
    if info.truncated:
        until = "n/a" if info.recovered_until_s is None else f"{info.recovered_until_s:.3f}"
        lines.append(
            f"truncated: {info.message_count} messages recovered up to t = {until} s "
            "(the recorder did not close the file)"
        )
    else:
        lines.append(f"messages:   {info.message_count} (file complete)")
    rig = describe_rig(info.rig_name, info.rig_kind, info.period_s)
    lines.append(f"rig:        {rig}")
    lines.append(f"controller: {controller_summary(info.controller)}")
    backend = info.backend or "n/a"
    if info.lockstep is not None:
        backend += ", lockstep" if info.lockstep else ", real time"
    lines.append(f"backend:    {backend}")
    if info.backend_description:
        lines.append(f"            {info.backend_description}")
    lines.append(f"mode:       {info.mode}")
    req = "" if info.duration_requested_s is None else f" of {info.duration_requested_s:g} s asked"
    logged = _fmt(info.duration_logged_s, ".3f")
    lines.append(
        f"duration:   {logged} s logged{req}; {info.cycles} cycles "
        f"({info.feedback_samples} feedback samples)"
    )
    if info.stop_kind is not None:
        stop = info.stop_kind
    elif info.truncated:
        stop = "unknown (the file ends before the run did)"
    else:
        stop = "none (ran to the end)"
    lines.append(f"stop:       {stop}")
    lines.append(f"events:     {len(info.events)}")
    for ev in info.events[:max_events]:
        t = _num(ev.get("t"))
        lines.append(f"  t = {_fmt(t, '8.3f')} s  {ev.get('kind')}: {ev.get('message')}")
    if len(info.events) > max_events:
        lines.append(f"  ... {len(info.events) - max_events} more")
    if info.sim_events:
        lines.append(f"sim events: {len(info.sim_events)} (the simulated card's own)")
        for ev in info.sim_events[:max_events]:
            t = _num(ev.get("t"))
            lines.append(f"  t = {_fmt(t, '8.3f')} s  {ev.get('kind')}: {ev.get('message')}")
    lines.append(_stats_line("lateness", info.late_us))
    lines.append(_stats_line("compute ", info.compute_us))
    lines.append(f"max |x|:    {_fmt(info.max_abs_x_m, '.4f')} m")
    if info.rms_angles_rad:
        rms = ", ".join(f"{n} {v:.5f}" for n, v in info.rms_angles_rad.items())
        lines.append(f"RMS angle:  {rms} rad")
    if info.rms_angles_true_rad:
        rms = ", ".join(f"{n} {v:.5f}" for n, v in info.rms_angles_true_rad.items())
        lines.append(f"RMS true:   {rms} rad (/sim/truth, without the encoders)")
    if info.eta_stats is not None:
        lines.append(_eta_line(info.eta_stats))
    lines.append(f"saturated:  {info.saturated_cycles} cycles")
    if info.final_weights is not None:
        rows = "; ".join(
            f"w{i + 1}: [" + ", ".join(f"{w:.5g}" for w in row) + "]"
            for i, row in enumerate(info.final_weights)
        )
        lines.append(f"final weights: {rows}")
    lines.append("topics:     " + ", ".join(f"{t} {n}" for t, n in info.topics.items()))
    return lines


def info_dict(info: RunInfo) -> dict[str, Any]:
    """``info`` as a JSON-serialisable dict (for ``hil info --json``)."""
    return asdict(info)

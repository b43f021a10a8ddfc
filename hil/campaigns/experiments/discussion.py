"""The facts behind the discussion of ``paper-reproduction.md``, computed from the runs.

:func:`rig_discussions` compares, on each rig, the PIDNNC at the paper's η and at η* with
the LQR, summarises the η sweep, the long run and the fine-encoder runs; :func:`rig_study`
gathers the adaptive-η and velocity-estimate studies. The words are in
``templates/_discussion.md.j2`` and ``templates/_studies.md.j2``; this module only decides
what is true (which is larger, which η first has an effect, whether the PIDNNC beats the
LQR, which cap first loses the rig).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from hil.campaigns.experiments.formatting import fmt_eta
from hil.campaigns.experiments.metrics import steady_state_offset
from hil.campaigns.experiments.scenarios import Results, ScenarioRun
from hil.campaigns.experiments.settings import (
    EFFECT_THRESHOLD_M,
    PAPER_FIGURES,
    RECOVERY_BAND_M,
    Kind,
)
from hil.control.adaptive_eta import CapDerivation

#: A long run's P weights "kept drifting" when they moved by more than this fraction between
#: the end of a normal run and the end of the long run (the template says "5 %").
WEIGHTS_DRIFT_FRACTION = 0.05

Relation = Literal["within", "smaller", "larger"]


@dataclass(frozen=True)
class SweepSummary:
    """What the η sweep of one rig shows, against the LQR run with the same pulse.

    Attributes:
        onset_positive_eta: smallest η > 0 that changes x_ss or the pulse peak by more than
            :data:`EFFECT_THRESHOLD_M` or trips (None: none does).
        onset_negative_eta: the same for η < 0 (signed).
        trip_positive_eta: smallest η > 0 whose run stopped on a safety event (None: none).
        trip_negative_eta: the same for η < 0 (signed).
        n_reducing_positive: completed runs with η > 0 whose x_ss is below the LQR's by more
            than :data:`EFFECT_THRESHOLD_M`.
        n_reducing_negative: the same for η < 0.
        smallest_peak: the completed run with a pulse peak that has the smallest peak (None
            when no completed run has one).
        smallest_offset: among the same runs, the one with the smallest |x_ss|.
        opposite_signs: ``smallest_peak`` and ``smallest_offset`` have η of opposite signs.
    """

    onset_positive_eta: float | None
    onset_negative_eta: float | None
    trip_positive_eta: float | None
    trip_negative_eta: float | None
    n_reducing_positive: int
    n_reducing_negative: int
    smallest_peak: ScenarioRun | None
    smallest_offset: ScenarioRun | None
    opposite_signs: bool


@dataclass(frozen=True)
class LongRunSummary:
    """The long run at η* of one rig.

    Attributes:
        run: the run.
        mark_s: the time compared with the end: a normal run's length (or the run's end), s.
        x_mark_m: steady offset at ``mark_s`` (mean over the steady window before it), m.
        w2_mark: P weights at ``mark_s`` (None without weight samples).
        w2_end: P weights at the end (None without weight samples).
        w2_change: max relative change between the two (None without weight samples).
        weights_drifting: ``w2_change > WEIGHTS_DRIFT_FRACTION``.
    """

    run: ScenarioRun
    mark_s: float
    x_mark_m: float
    w2_mark: tuple[float, ...] | None
    w2_end: tuple[float, ...] | None
    w2_change: float | None
    weights_drifting: bool


@dataclass(frozen=True)
class RigDiscussion:
    """The facts the discussion states about one rig.

    Attributes:
        kind: the rig.
        paper: the paper's cart figures for the rig (:data:`PAPER_FIGURES`).
        lqr, pid, best: LQR, PIDNNC at the paper's η and at η*, no disturbance.
        lqr_b, pid_b, best_b: the same with the pulse.
        eta_best: η*.
        pid_offset_change_m: PIDNNC (paper's η) x_ss minus the LQR's, m.
        pid_like_lqr: that change is at most :data:`EFFECT_THRESHOLD_M`.
        pid_beats_pulse: the PIDNNC at the paper's η beats the LQR on the pulse.
        best_beats_offset: the PIDNNC at η* beats the LQR on the steady offset.
        best_beats_pulse: the PIDNNC at η* beats the LQR on the pulse.
        best_oscillates: at η* the x standard deviation is over twice the LQR's.
        best_pulse_oscillates: at η* with the pulse it completed with an x standard
            deviation above a quarter of :data:`RECOVERY_BAND_M`.
        sweep: the η sweep.
        long_run: the long run (None: none was made).
        fine: LQR and PIDNNC at η* with finer encoders (None: not run).
    """

    kind: Kind
    paper: Mapping[str, float]
    lqr: ScenarioRun
    pid: ScenarioRun
    best: ScenarioRun
    lqr_b: ScenarioRun
    pid_b: ScenarioRun
    best_b: ScenarioRun
    eta_best: float
    pid_offset_change_m: float
    pid_like_lqr: bool
    pid_beats_pulse: bool
    best_beats_offset: bool
    best_beats_pulse: bool
    best_oscillates: bool
    best_pulse_oscillates: bool
    sweep: SweepSummary
    long_run: LongRunSummary | None
    fine: tuple[ScenarioRun, ScenarioRun] | None


def relation(a: float, b: float) -> Relation:
    """``a`` against ``b``: ``"within"`` :data:`EFFECT_THRESHOLD_M`, else smaller or larger."""
    if abs(a - b) <= EFFECT_THRESHOLD_M:
        return "within"
    return "smaller" if a < b else "larger"


def beats_lqr(run: ScenarioRun, lqr: ScenarioRun, pulse: bool) -> bool:
    """Whether ``run`` beats ``lqr``: with a pulse, a peak smaller by more than
    :data:`EFFECT_THRESHOLD_M` and a recovery no slower; without, a |x_ss| smaller by more
    than :data:`EFFECT_THRESHOLD_M`. A stopped run never does."""
    m, lm = run.metrics, lqr.metrics
    if not m.completed:
        return False
    if pulse:
        better_peak = (m.max_dev_after_pulse_m or 0.0) < (
            lm.max_dev_after_pulse_m or 0.0
        ) - EFFECT_THRESHOLD_M
        rec, lrec = m.recovery_time_s, lm.recovery_time_s
        no_worse_rec = lrec is None or (rec is not None and rec <= lrec)
        return better_peak and no_worse_rec
    return abs(m.steady_offset_m) < abs(lm.steady_offset_m) - EFFECT_THRESHOLD_M


def _effect_onset(
    runs: Sequence[ScenarioRun], lqr: ScenarioRun, sign: int
) -> tuple[float | None, float | None]:
    """(smallest |η| of one sign that changes x_ss or the pulse peak by more than
    :data:`EFFECT_THRESHOLD_M` or trips, smallest |η| that trips), signed; None: no such η."""
    pts = sorted(
        (r for r in runs if (r.scenario.eta or 0.0) * sign > 0),
        key=lambda r: abs(r.scenario.eta or 0.0),
    )
    onset: float | None = None
    trip: float | None = None
    for r in pts:
        m = r.metrics
        eta = r.scenario.eta
        if not m.completed:
            trip = eta if trip is None else trip
            onset = eta if onset is None else onset
            continue
        d_ss = abs(m.steady_offset_m - lqr.metrics.steady_offset_m)
        d_pk = abs((m.max_dev_after_pulse_m or 0.0) - (lqr.metrics.max_dev_after_pulse_m or 0.0))
        if onset is None and max(d_ss, d_pk) > EFFECT_THRESHOLD_M:
            onset = eta
    return onset, trip


def _sweep_summary(sweep: Sequence[ScenarioRun], lqr_b: ScenarioRun) -> SweepSummary:
    on_p, trip_p = _effect_onset(sweep, lqr_b, 1)
    on_n, trip_n = _effect_onset(sweep, lqr_b, -1)

    def reducers(sign: int) -> int:
        return sum(
            1
            for r in sweep
            if (r.scenario.eta or 0.0) * sign > 0
            and r.metrics.completed
            and r.metrics.steady_offset_m < lqr_b.metrics.steady_offset_m - EFFECT_THRESHOLD_M
        )

    done = [r for r in sweep if r.metrics.completed and r.metrics.max_dev_after_pulse_m]
    peak = off = None
    if done:
        peak = min(done, key=lambda r: r.metrics.max_dev_after_pulse_m or 0.0)
        off = min(done, key=lambda r: abs(r.metrics.steady_offset_m))
    opposite = (
        peak is not None
        and off is not None
        and (peak.scenario.eta or 0.0) * (off.scenario.eta or 0.0) < 0
    )
    return SweepSummary(
        onset_positive_eta=on_p,
        onset_negative_eta=on_n,
        trip_positive_eta=trip_p,
        trip_negative_eta=trip_n,
        n_reducing_positive=reducers(1),
        n_reducing_negative=reducers(-1),
        smallest_peak=peak,
        smallest_offset=off,
        opposite_signs=opposite,
    )


def _long_run_summary(long: ScenarioRun, duration_s: float, window_s: float) -> LongRunSummary:
    t = long.t_s
    mark = min(duration_s, float(t[-1]))
    early = t <= mark
    x_mark = steady_state_offset(t[early], long.y[early, 0], window_s)
    w_mark = w_end = None
    change: float | None = None
    if long.w2 is not None and long.w2.shape[0] > 1:
        i_mark = int(np.searchsorted(t[: long.w2.shape[0]], mark))
        i_mark = min(max(i_mark, 1), long.w2.shape[0] - 1)
        w_mark = tuple(float(v) for v in long.w2[i_mark])
        w_end = tuple(float(v) for v in long.w2[-1])
        change = max(abs(b - a) / abs(a) for a, b in zip(w_mark, w_end, strict=True) if a != 0.0)
    return LongRunSummary(
        run=long,
        mark_s=mark,
        x_mark_m=x_mark,
        w2_mark=w_mark,
        w2_end=w_end,
        w2_change=change,
        weights_drifting=change is not None and change > WEIGHTS_DRIFT_FRACTION,
    )


def rig_discussion(res: Results, kind: Kind) -> RigDiscussion:
    """The facts the discussion states about the rig ``kind`` of ``res``.

    Raises:
        KeyError: ``res`` lacks the figure or sweep runs of ``kind``.
    """
    fa, fb = ("3a", "3b") if kind == "single" else ("6a", "6b")
    lqr, pid, best = res.figures[fa]
    lqr_b, pid_b, best_b = res.figures[fb]
    d_ss = pid.metrics.steady_offset_m - lqr.metrics.steady_offset_m
    long = res.long_runs.get(kind)
    return RigDiscussion(
        kind=kind,
        paper=PAPER_FIGURES[kind],
        lqr=lqr,
        pid=pid,
        best=best,
        lqr_b=lqr_b,
        pid_b=pid_b,
        best_b=best_b,
        eta_best=res.eta_best[kind],
        pid_offset_change_m=d_ss,
        pid_like_lqr=abs(d_ss) <= EFFECT_THRESHOLD_M,
        pid_beats_pulse=beats_lqr(pid_b, lqr_b, pulse=True),
        best_beats_offset=beats_lqr(best, lqr, pulse=False),
        best_beats_pulse=beats_lqr(best_b, lqr_b, pulse=True),
        best_oscillates=best.metrics.steady_std_m > 2 * lqr.metrics.steady_std_m,
        best_pulse_oscillates=(
            best_b.metrics.completed and best_b.metrics.steady_std_m > RECOVERY_BAND_M / 4
        ),
        sweep=_sweep_summary(res.sweeps[kind], lqr_b),
        long_run=(
            None
            if long is None
            else _long_run_summary(long, res.settings.duration_s, res.settings.steady_window_s)
        ),
        fine=res.fine_runs.get(kind),
    )


def rig_discussions(res: Results) -> list[RigDiscussion]:
    """:func:`rig_discussion` of the single and the double rig, in that order."""
    kinds: tuple[Kind, ...] = ("single", "double")
    return [rig_discussion(res, kind) for kind in kinds]


# --- the studies of issue #15 ---------------------------------------------------------


@dataclass(frozen=True)
class EstimatorRow:
    """One row of the velocity-estimate table: a controller with one estimate.

    Attributes:
        estimator: the ``[estimator] kind``.
        controller: the controller's label (``LQR``, ``PIDNNC η = ...``).
        quiet: the run without disturbance (steady offset, chatter, angles).
        pulse: the run with the pulse (peak, recovery).
    """

    estimator: str
    controller: str
    quiet: ScenarioRun
    pulse: ScenarioRun


@dataclass(frozen=True)
class RigStudy:
    """The facts of the adaptive-η and velocity-estimate studies on one rig.

    Attributes:
        kind: ``"single"`` or ``"double"``.
        names: the output names (x, angles).
        cap: the derived cap (``Results.caps``).
        preset_cap: the preset's ``[pidnnc] eta_max`` (None: not set).
        adaptive: the adaptive runs (``Results.adaptive``), pulse runs first.
        first_unstable_cap: the smallest cap whose run at fraction 0.5 with the pulse
            stopped on a safety event (None: none did).
        largest_stable_cap: the largest cap whose run at fraction 0.5 completed (None).
        in_bound_positive: (min, max) share of the defined cycles whose fixed η > 0 was
            inside (14)/(15), over the sweep (None: no such run).
        in_bound_negative: the same for η < 0.
        in_bound_stopped: (min, max) of that share over the sweep runs that stopped (None).
        in_bound_completed: the same over the sweep runs that completed (None).
        median_bound: (min, max) of the sweep runs' median |b| (None).
        max_stable_eta: the largest |η| of a completed sweep run (None).
        lqr_quiet: the LQR without disturbance (its angles).
        best_quiet: the PIDNNC at η* without disturbance.
        estimators: the rows of the velocity-estimate table.
    """

    kind: str
    names: tuple[str, ...]
    cap: CapDerivation
    preset_cap: float | None
    adaptive: list[ScenarioRun]
    first_unstable_cap: float | None
    largest_stable_cap: float | None
    in_bound_positive: tuple[float, float] | None
    in_bound_negative: tuple[float, float] | None
    in_bound_stopped: tuple[float, float] | None
    in_bound_completed: tuple[float, float] | None
    median_bound: tuple[float, float] | None
    max_stable_eta: float | None
    lqr_quiet: ScenarioRun
    best_quiet: ScenarioRun
    estimators: list[EstimatorRow]


def _span(values: Sequence[float]) -> tuple[float, float] | None:
    return (min(values), max(values)) if values else None


def _in_bound(runs: Sequence[ScenarioRun]) -> list[float]:
    out = []
    for r in runs:
        st = r.metrics.eta_stats
        if st is not None and st.in_bound_fraction is not None:
            out.append(st.in_bound_fraction)
    return out


def rig_study(res: Results, kind: Kind, preset_cap: float | None) -> RigStudy:
    """The :class:`RigStudy` of ``kind`` (``res`` has run the studies)."""
    sweep = res.sweeps[kind]
    half = [r for r in res.adaptive[kind] if r.scenario.pulse is not None]
    half = sorted(
        (r for r in half if r.scenario.adaptive_fraction == 0.5),
        key=lambda r: r.scenario.eta_max or 0.0,
    )
    unstable = [r.scenario.eta_max for r in half if not r.metrics.completed]
    stable = [r.scenario.eta_max for r in half if r.metrics.completed]
    bounds = [
        st.median_abs_bound
        for r in sweep
        if (st := r.metrics.eta_stats) is not None and st.median_abs_bound is not None
    ]
    rows: list[EstimatorRow] = []
    runs = res.estimators[kind]
    for quiet in (r for r in runs if r.scenario.pulse is None):
        pulse = next(
            r
            for r in runs
            if r.scenario.pulse is not None
            and r.scenario.estimator == quiet.scenario.estimator
            and r.scenario.controller == quiet.scenario.controller
        )
        eta = quiet.scenario.eta
        label = "LQR" if quiet.scenario.controller == "lqr" else f"PIDNNC η = {fmt_eta(eta)}"
        rows.append(EstimatorRow(quiet.scenario.estimator, label, quiet, pulse))
    fig = "3a" if kind == "single" else "6a"
    return RigStudy(
        kind=kind,
        names=tuple(res.rigs[kind].output_names),
        cap=res.caps[kind],
        preset_cap=preset_cap,
        adaptive=sorted(res.adaptive[kind], key=lambda r: r.scenario.pulse is None),
        first_unstable_cap=min((c for c in unstable if c is not None), default=None),
        largest_stable_cap=max((c for c in stable if c is not None), default=None),
        in_bound_positive=_span(_in_bound([r for r in sweep if (r.scenario.eta or 0) > 0])),
        in_bound_negative=_span(_in_bound([r for r in sweep if (r.scenario.eta or 0) < 0])),
        in_bound_stopped=_span(_in_bound([r for r in sweep if not r.metrics.completed])),
        in_bound_completed=_span(_in_bound([r for r in sweep if r.metrics.completed])),
        median_bound=_span(bounds),
        max_stable_eta=max(
            (abs(r.scenario.eta or 0.0) for r in sweep if r.metrics.completed), default=None
        ),
        lqr_quiet=res.figures[fig][0],
        best_quiet=res.figures[fig][2],
        estimators=rows,
    )

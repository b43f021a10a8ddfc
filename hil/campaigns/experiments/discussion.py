"""The discussion section of ``paper-reproduction.md``, written from the numbers of the runs."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hil.campaigns.experiments.formatting import (
    fmt_eta,
    fmt_m,
    fmt_mm,
    fmt_pct,
    recovery_cell,
    weights_cell,
)
from hil.campaigns.experiments.metrics import steady_state_offset
from hil.campaigns.experiments.scenarios import Results, ScenarioRun
from hil.campaigns.experiments.settings import (
    EFFECT_THRESHOLD_M,
    FINE_ENCODER_SCALE,
    PAPER_FIGURES,
    RECOVERY_BAND_M,
    Kind,
)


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


def _compare(a: float, b: float) -> str:
    """'within 1 mm of', 'smaller than' or 'larger than' (a against b)."""
    if abs(a - b) <= EFFECT_THRESHOLD_M:
        return f"within {EFFECT_THRESHOLD_M * 1e3:g} mm of"
    return "smaller than" if a < b else "larger than"


def _at_eta(eta: float | None) -> str:
    return "at no η of the sweep" if eta is None else f"at η = {fmt_eta(eta)}"


def _pulse_sentence(run: ScenarioRun, lqr: ScenarioRun) -> str:
    m, lm = run.metrics, lqr.metrics
    if not m.completed:
        return f"With the pulse the run stopped: {m.safety_events[0]} (t = {m.duration_s:.2f} s)."
    if not lm.completed:
        return "With the pulse the LQR run stopped; no comparison."
    peak = _compare(m.max_dev_after_pulse_m or 0.0, lm.max_dev_after_pulse_m or 0.0)
    return (
        f"With the pulse its largest deviation from x_ss, {fmt_m(m.max_dev_after_pulse_m)} m, is "
        f"{peak} the LQR's {fmt_m(lm.max_dev_after_pulse_m)} m; recovery to ±"
        f"{RECOVERY_BAND_M * 1e3:g} mm: {recovery_cell(m)} vs {recovery_cell(lm)} for the LQR."
    )


def _beats_lqr(run: ScenarioRun, lqr: ScenarioRun, pulse: bool) -> bool:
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


def _rig_discussion(res: Results, kind: Kind) -> list[str]:
    fa, fb = ("3a", "3b") if kind == "single" else ("6a", "6b")
    lqr, pid, best = res.figures[fa]
    lqr_b, pid_b, best_b = res.figures[fb]
    paper = PAPER_FIGURES[kind]
    name = kind.capitalize()
    out: list[str] = []

    d_ss = pid.metrics.steady_offset_m - lqr.metrics.steady_offset_m
    rel = pid.metrics.max_rel_weight_change or 0.0
    text = f"**{name} rig, η = 1e-3 (the paper's).** "
    if not pid.metrics.completed:
        text += f"The run stopped: {pid.metrics.safety_events[0]}."
    elif abs(d_ss) <= EFFECT_THRESHOLD_M:
        text += (
            f"The PIDNNC is practically the LQR: its steady offset "
            f"{fmt_m(pid.metrics.steady_offset_m)} m is {fmt_mm(abs(d_ss))} from the LQR's "
            f"{fmt_m(lqr.metrics.steady_offset_m)} m, and over the "
            f"{pid.scenario.duration_s:g} s run its weights moved by at most "
            f"{fmt_pct(rel)} of their initial values. This is the expected scale: "
            "Δw = η·p·e_j with errors of order 1e-2 (m, rad) is of order η·1e-4 per cycle, "
            "against weights of 1e1–1e3 (docs/pidnnc.md, 'Units and the scale of η'). The "
            f"paper's PIDNNC offset of {paper['pidnnc_offset_m']:g} m against "
            f"{paper['lqr_offset_m']:g} m for the LQR is **not reproduced at η = 1e-3** with "
            "the errors in SI units; the paper does not state its units for e, and so "
            "what its η means."
        )
    else:
        text += (
            f"The PIDNNC's steady offset is {fmt_m(pid.metrics.steady_offset_m)} m against the "
            f"LQR's {fmt_m(lqr.metrics.steady_offset_m)} m ({fmt_mm(d_ss)}); its weights moved "
            f"by up to {fmt_pct(rel)}."
        )
    text += " " + _pulse_sentence(pid_b, lqr_b)
    if not _beats_lqr(pid_b, lqr_b, pulse=True):
        text += (
            " The paper's 'much smaller displacement and much shorter time of coming back' "
            "is not seen at this η."
        )
    out += [text, ""]

    eta = res.eta_best[kind]
    bm = best.metrics
    text = (
        f"**{name} rig, η\\* = {fmt_eta(eta)}** (picked from the sweep for the smallest "
        "offset: a best case for the PIDNNC, not a prediction). "
    )
    if bm.completed:
        text += (
            f"Without disturbance the steady offset is {fmt_m(bm.steady_offset_m)} m "
            f"(± {fmt_m(bm.steady_std_m)} m), "
            f"{_compare(bm.steady_offset_m, lqr.metrics.steady_offset_m)} the LQR's "
            f"{fmt_m(lqr.metrics.steady_offset_m)} m; the paper reports "
            f"{paper['pidnnc_offset_m']:g} m for the PIDNNC and {paper['lqr_offset_m']:g} m "
            f"for the LQR. The weights ended at {weights_cell(bm)}."
        )
        if "pidnnc_max_m" in paper:
            text += (
                f" Max |x| is {fmt_m(bm.max_abs_x_m, 3)} m vs "
                f"{fmt_m(lqr.metrics.max_abs_x_m, 3)} m "
                f"for the LQR (paper: {paper['pidnnc_max_m']:g} m vs {paper['lqr_max_m']:g} m)."
            )
        if bm.steady_std_m > 2 * lqr.metrics.steady_std_m:
            text += (
                " The price is a larger cart oscillation about x_ss (standard deviation "
                f"{fmt_mm(bm.steady_std_m)} vs {fmt_mm(lqr.metrics.steady_std_m)} for the LQR)."
            )
    else:
        text += f"The undisturbed run stopped: {bm.safety_events[0]} (t = {bm.duration_s:.2f} s)."
    text += " " + _pulse_sentence(best_b, lqr_b)
    if best_b.metrics.completed and best_b.metrics.steady_std_m > RECOVERY_BAND_M / 4:
        text += (
            f" (Its oscillation about x_ss, std {fmt_mm(best_b.metrics.steady_std_m)}, "
            "is not small "
            f"against the ±{RECOVERY_BAND_M * 1e3:g} mm band, which lengthens the measured "
            "recovery.)"
        )
    losses = []
    if not _beats_lqr(best, lqr, pulse=False):
        losses.append("the steady offset")
    if not _beats_lqr(best_b, lqr_b, pulse=True):
        losses.append("the pulse (peak and recovery)")
    if losses:
        text += f" **The PIDNNC does not beat the LQR here on {' nor on '.join(losses)}.**"
    out += [text, ""]

    sweep = res.sweeps[kind]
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

    n_neg, n_pos = reducers(-1), reducers(1)
    text = (
        f"**{name} rig, sweep.** The adaptation first changes x_ss or the pulse peak by more "
        f"than {EFFECT_THRESHOLD_M * 1e3:g} mm {_at_eta(on_p)} (positive η) and "
        f"{_at_eta(on_n)} (negative η). The first safety stop comes {_at_eta(trip_p)} "
        f"(positive) and {_at_eta(trip_n)} (negative). Of the sweep, {n_neg} negative and "
        f"{n_pos} positive η reduce the offset by more than {EFFECT_THRESHOLD_M * 1e3:g} mm."
    )
    if n_neg > n_pos:
        text += (
            " The negative sign works better on this rig, as the paper says of Fig. 3(c) "
            '("system can work even better than it works with the positive one").'
        )
    elif n_pos > n_neg:
        text += " Here the positive sign reduces the offset more often."
    done = [r for r in sweep if r.metrics.completed and r.metrics.max_dev_after_pulse_m]
    if done:
        peak = min(done, key=lambda r: r.metrics.max_dev_after_pulse_m or 0.0)
        off = min(done, key=lambda r: abs(r.metrics.steady_offset_m))
        text += (
            " The smallest pulse peak of the sweep is "
            f"{fmt_m(peak.metrics.max_dev_after_pulse_m)} m "
            f"at η = {fmt_eta(peak.scenario.eta)} (LQR {fmt_m(lqr_b.metrics.max_dev_after_pulse_m)}"
            f" m), the smallest offset {fmt_m(off.metrics.steady_offset_m)} m at "
            f"η = {fmt_eta(off.scenario.eta)}"
        )
        if (peak.scenario.eta or 0.0) * (off.scenario.eta or 0.0) < 0:
            text += ": the offset and the pulse response are best at opposite signs of η."
        else:
            text += "."
    out += [text, ""]
    long = res.long_runs.get(kind)
    if long is not None:
        out += [_long_run_sentence(res, long, kind), ""]
    if kind in res.fine_runs:
        out += [_fine_sentence(res, kind), ""]
    return out


def _long_run_sentence(res: Results, long: ScenarioRun, kind: Kind) -> str:
    lm = long.metrics
    t = long.t_s
    mark = min(res.settings.duration_s, float(t[-1]))
    early = t <= mark
    x_mark = steady_state_offset(t[early], long.y[early, 0], res.settings.steady_window_s)
    drift = ""
    if long.w2 is not None and long.w2.shape[0] > 1:
        i_mark = int(np.searchsorted(t[: long.w2.shape[0]], mark))
        i_mark = min(max(i_mark, 1), long.w2.shape[0] - 1)
        w_mark, w_end = long.w2[i_mark], long.w2[-1]
        change = max(abs(b - a) / abs(a) for a, b in zip(w_mark, w_end, strict=True) if a != 0.0)
        state = "kept drifting" if change > 0.05 else "had nearly settled (within 5 %)"
        drift = (
            f" The P weights {state}: w2 = [{', '.join(f'{v:.2f}' for v in w_mark)}] at "
            f"t = {mark:g} s and [{', '.join(f'{v:.2f}' for v in w_end)}] at the end "
            f"(up to {fmt_pct(change)} apart)."
        )
    head = (
        f"**{kind.capitalize()} rig, long run ({long.scenario.duration_s:g} s at "
        f"η\\* = {fmt_eta(long.scenario.eta)}, no disturbance).** "
    )
    if lm.completed:
        body = (
            f"It stayed up: x_ss = {fmt_m(x_mark)} m at t = {mark:g} s and "
            f"{fmt_m(lm.steady_offset_m)} m at the end (max |x| {fmt_m(lm.max_abs_x_m, 3)} m)."
        )
    else:
        body = f"It stopped: {lm.safety_events[0]} (t = {lm.duration_s:.1f} s)."
    lqr_std = res.figures["3a" if kind == "single" else "6a"][0].metrics.steady_std_m
    tail = (
        f" In its last {res.settings.steady_window_s:g} s, "
        f"{fmt_pct(lm.learning_active_fraction or 0.0)} of the cycles still changed the weights "
        f"(p ≠ 0). The loop never comes to rest (even the LQR keeps a limit cycle of x std "
        f"{fmt_mm(lqr_std)}), and sgn(Δy/Δu) discards the size of Δy, so motion of a few "
        "encoder counts gives full-size updates."
    )
    return head + body + drift + tail


def _fine_sentence(res: Results, kind: Kind) -> str:
    lqr_f, pid_f = res.fine_runs[kind]
    coarse = res.figures["3a" if kind == "single" else "6a"][2]
    text = (
        f"**{kind.capitalize()} rig, encoder resolution.** With {FINE_ENCODER_SCALE:g}× finer "
        "encoders (the same offset angle), the LQR settles at "
        f"{fmt_m(lqr_f.metrics.steady_offset_m)} "
        f"m and the PIDNNC at η\\* = {fmt_eta(pid_f.scenario.eta)} "
    )
    if pid_f.metrics.completed:
        text += (
            f"at {fmt_m(pid_f.metrics.steady_offset_m)} m (with the rig's encoders: "
            f"{fmt_m(coarse.metrics.steady_offset_m)} m), learning in "
            f"{fmt_pct(pid_f.metrics.learning_active_fraction or 0.0)} of the steady cycles "
            f"(vs {fmt_pct(coarse.metrics.learning_active_fraction or 0.0)})."
        )
    else:
        text += (
            f"**stopped**: {pid_f.metrics.safety_events[0]} (t = {pid_f.metrics.duration_s:.1f}"
            " s), where it stayed up with the rig's encoders."
        )
    text += (
        " sgn(Δy/Δu) only asks whether Δy is 0, and how often it is exactly 0 depends on the "
        "encoder resolution, so the effective adaptation rate does too"
    )
    text += (
        ": an η found on one rig need not carry over to another."
        if not pid_f.metrics.completed
        else "."
    )
    return text


def discussion(res: Results) -> list[str]:
    lines = ["## Discussion (written by the tool from the numbers above)", ""]
    if res.settings.quick:
        lines += [
            "*Quick mode*: the runs are too short for a steady state; the numbers only "
            "exercise the pipeline.",
            "",
        ]
    kinds: tuple[Kind, ...] = ("single", "double")
    for kind in kinds:
        lines += _rig_discussion(res, kind)
    lines += [
        "**Mechanism.** At rest Δy = 0, so p = 0 and nothing is learnt; the weights move "
        "only in transients and in the small limit cycle about the equilibrium. "
        "Δw_ij = η p e_j is the same for the P and the D row, so it moves the P weights "
        "(tens) much more in relative terms than the D weights (thousands), and the offset "
        "x_ss = −Σ_j w2j δ_j / w21 follows the ratio of the P weights. The sweep and the "
        "weight plot show which way each sign of η drives them on these rigs. Theorem 1 "
        "bounds η for the paper's local model (20) of ∂e/∂w, which is not this plant, so "
        "it does not predict where the sweep loses stability.",
        "",
    ]
    if res.cart_pulse is not None:
        cm = res.cart_pulse.metrics
        lines += [
            f"**Why the pulse is on the pole.** A pulse of "
            f"{res.settings.cart_pulse.describe()} moved the LQR's cart by at most "
            f"{fmt_mm(cm.max_dev_after_pulse_m)} from x_ss: the card's servo closes the force "
            "loop (acceleration set point, velocity-tracking gain), so a force on the cart is "
            "largely rejected by the drive before the pendulum loop sees it. A tap on the "
            "pole is what the controller itself has to correct.",
            "",
        ]
    return lines

"""The two generated documents: ``paper-reproduction.md`` (:func:`render_reproduction`) and
``paper-gains.md`` (:func:`render_gains_report`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from hil.campaigns.experiments.discussion import discussion
from hil.campaigns.experiments.formatting import (
    eig_list,
    fmt_eta,
    fmt_m,
    fmt_mm,
    fmt_pct,
    recovery_cell,
    safety_cell,
    theta_cell,
    weights_cell,
)
from hil.campaigns.experiments.gains import GainVariant, gain_eigenvalues, paper_gain_analysis
from hil.campaigns.experiments.scenarios import Results, Scenario, ScenarioRun
from hil.campaigns.experiments.settings import PAPER_ETA, PAPER_FIGURES, RECOVERY_BAND_M
from hil.control.design import design_matrices, lqr_design
from hil.rig.config import RigConfig


def _masses(links: Sequence[Mapping[str, Any]]) -> str:
    return ", ".join(f"{float(link['mass_kg']):.4g}" for link in links)


def _settings_section(res: Results) -> list[str]:
    s = res.settings
    lines = ["## Settings", ""]
    lines.append(
        '* **Stack**: every run is `hil.run.runner.run_once` with `backend="vcan"`, '
        "`lockstep=True`: rig file → controller → `CanCard` → python-can bus → simulated "
        "card firmware → nonlinear physics (RK4, cart servo with a "
        f"{float(res.rigs['single'].table('servo').get('bandwidth_hz', 0.0)):g} Hz "
        "acceleration lag, cart and joint friction, rail) and back, logged to MCAP. The "
        "figures below are computed from the MCAP files (`hil.runlog.mcap_read.read_run`)."
    )
    extra = f"; the long runs {s.long_duration_s:g} s" if s.long_duration_s > 0 else ""
    lines.append(
        f"* **Runs**: {s.duration_s:g} s each{extra}; T = {res.rigs['single'].period_s:g} s; "
        f"every link starting at {s.initial_angle_rad:g} rad from upright, cart at rest "
        "at x = 0; encoder noise off (quantisation only), seed "
        f"{s.seed}."
    )
    lines.append(f"* **Disturbance** (Fig. 3(b), 6(b) and the sweep): {s.pulse.describe()}.")
    for kind, rig in res.rigs.items():
        b = res.biases[kind]
        model_links = rig.table("model")["links"]
        plant_links = rig.table("plant")["links"]
        lines.append(
            f"* **{kind} rig** = the `{kind}` preset with (a) model mismatch: the design "
            f"model (`[model]`) is the preset's plant, the simulated plant's link masses and "
            f"inertias are {s.link_mass_scale:g}× larger (link masses "
            f"{_masses(model_links)} kg in the model, {_masses(plant_links)} kg in the "
            "plant); "
            f"(b) an upright-calibration error of the `{b.axis_name}` encoder of "
            f"{b.offset_counts} counts ({b.offset_rad:.5f} rad = "
            f"{math.degrees(b.offset_rad):.3f}°). At rest u = −KX = 0 with the true angles 0, "
            f"so the loop reads δ = {b.offset_rad:.5f} rad and the cart settles at "
            f"x_ss = −k_{b.axis_name}·δ/k_x = {b.predicted_offset_m:.4f} m "
            f"(linear prediction, designed K = [{', '.join(f'{v:.3f}' for v in b.K)}]). "
            f"**The offset was fitted to the paper's LQR figure "
            f"({b.target_offset_m:g} m)**; a track tilt of the same angle has the same "
            "effect on the controller (the encoders measure from the track normal)."
        )
    lines.append(
        "* **Controllers**: LQR = the designed discrete LQR of the rig (`--gains designed`, "
        "weights `[lqr]` of the preset, velocities by backward difference). PIDNNC = P and "
        "D nodes (no I node, as in the paper), initial weights from the same K "
        '(w2j = k_pos_j, w3j = k_vel_j/T), fixed η, `history_init = "first-sample"` '
        "(bumpless: at η = 0 it is the LQR exactly; the paper's history gives a one-cycle "
        "derivative kick, see docs/pidnnc.md). The paper states η = 0.001 for the single "
        "experiment only; the same value stands for 'the paper's η' on the double rig."
    )
    lines.append(
        "* **η\\***: the η of the sweep with the smallest |steady-state offset| among the "
        "sweep runs without a safety event: "
        + ", ".join(f"{k}: η\\* = {fmt_eta(v)}" for k, v in res.eta_best.items())
        + ". It is chosen from the disturbed sweep runs and then used in the figures. "
        "The paper does not report such a choice; it is shown beside the paper's η = 1e-3 "
        "to show what the adaptation can do in this simulation."
    )
    lines.append(
        f"* **Metrics**: steady-state offset x_ss = mean x over the last "
        f"{s.steady_window_s:g} s (± its standard deviation); max |x| over the whole run; "
        f"recovery time = from the pulse start until x is back within "
        f"{RECOVERY_BAND_M * 1e3:g} mm of x_ss and stays there to the end; RMS and max of "
        f"the angles from t = {s.settle_s:g} s on; safety events = any loop trip or card "
        "fault in `/events` or `/sim/events`; final PIDNNC weights = `w_next` of the last "
        "cycle; 'learning active' = share of the steady-window cycles with p ≠ 0 (the only "
        "cycles that change a weight)."
    )
    lines.append("")
    return lines


def _run_table(runs: Sequence[ScenarioRun], paper: Mapping[str, str], pulse: bool) -> list[str]:
    head = "| run | x_ss (m) | paper x_ss | max \\|x\\| (m) | paper max |"
    sep = "|---|---|---|---|---|"
    if pulse:
        head += " max \\|x − x_ss\\| after pulse | recovery |"
        sep += "---|---|"
    head += " RMS θ (rad) | safety | PIDNNC weights at the end | learning active |"
    sep += "---|---|---|---|"
    lines = [head, sep]
    for r in runs:
        m = r.metrics
        key = r.scenario.controller if r.scenario.eta in (None, PAPER_ETA) else ""
        row = (
            f"| {r.scenario.label} | {fmt_m(m.steady_offset_m)} ± {fmt_m(m.steady_std_m)} | "
            f"{paper.get(key + '_offset', '—')} | {fmt_m(m.max_abs_x_m, 3)} | "
            f"{paper.get(key + '_max', '—')} |"
        )
        if pulse:
            row += f" {fmt_m(m.max_dev_after_pulse_m)} | {recovery_cell(m)} |"
        frac = m.learning_active_fraction
        row += (
            f" {theta_cell(m.rms_theta_rad)} | {safety_cell(m)} | {weights_cell(m)} | "
            f"{'—' if frac is None else f'{100 * frac:.0f} %'} |"
        )
        lines.append(row)
    lines.append("")
    return lines


def _paper_cells(kind: str, with_values: bool) -> dict[str, str]:
    if not with_values:
        return {}
    f = PAPER_FIGURES[kind]
    cells = {"lqr_offset": f"{f['lqr_offset_m']:g}", "pidnnc_offset": f"{f['pidnnc_offset_m']:g}"}
    if "lqr_max_m" in f:
        cells["lqr_max"] = f"{f['lqr_max_m']:g}"
        cells["pidnnc_max"] = f"{f['pidnnc_max_m']:g}"
    return cells


def _sweep_table(runs: Sequence[ScenarioRun], lqr: ScenarioRun) -> list[str]:
    lines = [
        "| η | x_ss (m) | Δx_ss vs LQR | max \\|x − x_ss\\| after pulse | recovery | safety | "
        "max rel. weight change | learning active |",
        "|---|---|---|---|---|---|---|---|",
    ]
    lm = lqr.metrics
    lines.append(
        f"| LQR | {fmt_m(lm.steady_offset_m)} | — | {fmt_m(lm.max_dev_after_pulse_m)} | "
        f"{recovery_cell(lm)} | {safety_cell(lm)} | — | — |"
    )
    for r in sorted(runs, key=lambda r: r.scenario.eta or 0.0):
        m = r.metrics
        delta = m.steady_offset_m - lm.steady_offset_m if m.completed else math.nan
        rel = m.max_rel_weight_change
        frac = m.learning_active_fraction
        lines.append(
            f"| {fmt_eta(r.scenario.eta)} | {fmt_m(m.steady_offset_m) if m.completed else '—'} | "
            f"{fmt_mm(delta) if m.completed else '—'} | "
            f"{fmt_m(m.max_dev_after_pulse_m) if m.completed else '—'} | {recovery_cell(m)} | "
            f"{safety_cell(m)} | {'—' if rel is None else fmt_pct(rel)} | "
            f"{'—' if frac is None else f'{100 * frac:.0f} %'} |"
        )
    lines.append("")
    return lines


def render_reproduction(res: Results, date: str, elapsed_s: float) -> str:
    s = res.settings
    lines = [
        "# The paper's experiments (Fig. 3 and Fig. 6) in simulation",
        "",
        f"Generated by `python tools/reproduce_paper.py` on {date}; do not edit by hand.",
        "",
        f"Mode: {'**quick** (tests only)' if s.quick else 'full'}; "
        f"{sum(1 for _ in all_runs(res))} runs, {elapsed_s:.0f} s wall time. "
        "Issue #3; paper: Cong & Liang, section V-B; sign and unit analysis of the paper's "
        "K: [paper-gains.md](paper-gains.md); PIDNNC implementation: [pidnnc.md](pidnnc.md).",
        "",
    ]
    lines += _settings_section(res)
    blocks = (
        ("3a", "single", "Fig. 3(a): single pendulum, LQR vs PIDNNC, no disturbance", False, True),
        ("3b", "single", "Fig. 3(b): single pendulum, pulse on the pole", True, False),
        (
            "3c",
            "single",
            "Fig. 3(c): PIDNNC with positive and negative η, no disturbance",
            False,
            False,
        ),
        ("6a", "double", "Fig. 6(a): double pendulum, LQR vs PIDNNC, no disturbance", False, True),
        ("6b", "double", "Fig. 6(b): double pendulum, pulse on the upper link", True, False),
    )
    for key, kind, title, pulse, with_paper in blocks:
        lines += [f"## {title}", "", f"![Fig. {key}]({res.figure_files[key]})", ""]
        if key in ("3b", "6b"):
            lines += [
                "Paper: the PIDNNC has 'much smaller displacement and much shorter time of "
                "coming back to the equilibrium position' than the LQR (no numbers given).",
                "",
            ]
        if key == "3c":
            lines += [
                "Paper: with negative η the 'system can work even better than it works with "
                "the positive one' (no numbers given).",
                "",
            ]
        lines += _run_table(res.figures[key], _paper_cells(kind, with_paper), pulse)
    lines += [
        "## η sweep (not in the paper)",
        "",
        f"PIDNNC with the pulse of Fig. 3(b)/6(b), {s.duration_s:g} s runs, fixed η of both "
        "signs over several decades. Crosses at the top of the plots mark runs stopped by a "
        "safety trip.",
        "",
        f"![η sweep]({res.figure_files['sweep']})",
        "",
    ]
    for kind, ref in (("single", res.figures["3b"][0]), ("double", res.figures["6b"][0])):
        lines += [f"### {kind} rig", ""]
        lines += _sweep_table(res.sweeps[kind], ref)
    lines += [
        "## PIDNNC weights at η*",
        "",
        "Proportional weights relative to their LQR-taught initial values"
        + (
            f" over the {s.long_duration_s:g} s runs without disturbance."
            if res.long_runs
            else " (Fig. 3(a)/6(a) runs)."
        ),
        "",
        f"![weights]({res.figure_files['weights']})",
        "",
    ]
    lines += discussion(res)
    return "\n".join(lines).rstrip() + "\n"


def all_runs(res: Results) -> Iterable[ScenarioRun]:
    seen: set[Scenario] = set()
    groups: list[Iterable[ScenarioRun]] = [
        *res.figures.values(),
        *res.sweeps.values(),
        res.long_runs.values(),
        res.paper_k_runs.values(),
        [r for pair in res.fine_runs.values() for r in pair],
        [res.cart_pulse] if res.cart_pulse is not None else [],
    ]
    for group in groups:
        for r in group:
            if r.scenario not in seen:
                seen.add(r.scenario)
                yield r


def render_gains_report(
    rigs: Mapping[str, RigConfig],
    date: str,
    paper_k_runs: Mapping[str, ScenarioRun] | None = None,
    settle_s: float = 3.0,
) -> str:
    """``docs/paper-gains.md``: the eigenvalue analysis of the paper's K on each rig.

    Args:
        rigs: the rigs by kind (normally the presets).
        date: the generation date for the header line.
        paper_k_runs: optional sim runs of the paper's K as printed, by kind.
        settle_s: the time from which their angle statistics were taken, s.

    Raises:
        ConfigError: a rig's design model is invalid.
    """
    lines = [
        "# The paper's gains on this project's rigs",
        "",
        f"Generated by `python tools/reproduce_paper.py` on {date}; do not edit by hand.",
        "",
        "The paper prints its LQR gains (section V-B, `u = −KX`) but not its plant model, "
        "its sign conventions or its units. This page checks each K as printed, and the "
        "readings a different convention or unit would give, against the rigs' design "
        "models (`hil.control.design.design_matrices`, this repository's convention: angles from "
        "upright, counter-clockwise positive, u = cart acceleration in m/s², SI). The "
        "numbers come from `hil.campaigns.experiments.paper_gain_analysis`.",
        "",
        "Four closed loops per K, all on the design model of the preset:",
        "",
        "* **cont.**: eigenvalues of A − BK (stable: max Re λ < 0);",
        "* **ZOH**: Ad − Bd K, zero-order hold at T (`hil.control.design.closed_loop_eigenvalues`; "
        "stable: spectral radius ρ < 1);",
        "* **BD**: the implemented law: velocities by backward difference, "
        "u(k) = −Σ k_pos y(k) − Σ k_vel (y(k) − y(k−1))/T, which is the PIDNNC's at η = 0;",
        "* **BD + lag**: BD with the card servo's first-order acceleration lag "
        "(`[servo].bandwidth_hz`), as the simulated card has it.",
        "",
    ]
    conclusions: list[str] = []
    for kind, rig in rigs.items():
        checks = paper_gain_analysis(rig)
        a, b = design_matrices(rig)
        designed = lqr_design(rig)
        dcheck = gain_eigenvalues(rig, designed.gains)
        lines += [f"## {kind} rig (preset `{rig.name}`)", ""]
        if kind == "single":
            lines += [
                f"Design model: θ'' = {a[3, 2]:.3f} θ {a[3, 3]:+.4f} θ' + {b[3, 0]:.3f} u, "
                "x'' = u.",
                "",
            ]
        lines += [
            "| K variant | K (SI, u = −KX) | max Re λ (cont.) | min ζ (cont.) | ρ (ZOH) | "
            "ρ (BD) | ρ (BD + lag) | stable |",
            "|---|---|---|---|---|---|---|---|",
        ]
        rows = [
            (GainVariant("designed LQR", "the default", designed.gains), dcheck),
            *((c.variant, c) for c in checks),
        ]
        for variant, c in rows:
            lines.append(
                f"| {variant.name} — {variant.description} | "
                f"[{', '.join(f'{v:.4g}' for v in variant.K)}] | {c.max_real:.3f} | "
                f"{c.min_damping:.3f} | "
                f"{c.radius:.5f} | {c.radius_bd:.5f} | {c.radius_bd_lag:.5f} | "
                f"{'**yes**' if c.stable else 'no'} |"
            )
        lines += ["", "Continuous closed-loop eigenvalues (1/s):", ""]
        for variant, c in rows:
            lines.append(f"* {variant.name}: {eig_list(c.continuous, 2)}")
        lines.append("")
        stable = [
            f"{c.variant.name} (least-damped continuous mode ζ = {c.min_damping:.3f})"
            for c in checks
            if c.stable
        ]
        conclusions.append(
            f"* {kind}: stable readings of the paper's K: "
            + (", ".join(stable) if stable else "none")
            + "."
        )
        if kind == "single":
            printed = checks[0]
            k = printed.variant.K
            aa = a[3, 2]
            bb = b[3, 0]
            lines += [
                "### Why no convention or unit rescues the single K as printed",
                "",
                "With x'' = u, θ'' = aθ + bu (joint damping neglected) and "
                "u = −(k_x x + k_ẋ ẋ + k_θ θ + k_θ̇ θ̇), the closed-loop characteristic "
                "polynomial is",
                "",
                "    s⁴ + (k_ẋ + b k_θ̇) s³ + (k_x + b k_θ − a) s² − a k_ẋ s − a k_x.",
                "",
                "An upright pendulum has a > 0, so the last two coefficients are positive "
                "(a necessary condition for stability) only if **k_x < 0 and k_ẋ < 0**, "
                "whatever b and the other gains are. The printed K has k_x = "
                f"{k[0]:g} and k_ẋ = {k[1]:g}: opposite signs, so with "
                f"a = {aa:.3f}, −a k_ẋ = {-aa * k[1]:.2f} < 0 and the loop is unstable on "
                "any single pendulum with an acceleration input. Sign conventions negate "
                "(k_x, k_ẋ) together or not at all, and unit changes scale them by the same "
                "positive factor, so none fixes it. Flipping k_ẋ alone (a sign typo) gives "
                f"coefficients [1, {k[1] * -1 + bb * k[3]:.3f}, {k[0] + bb * k[2] - aa:.3f}, "
                f"{aa * k[1]:.3f}, {-aa * k[0]:.3f}] for a = {aa:.3f}, b = {bb:.3f}, and the "
                "table shows it stable in all four loops.",
                "",
            ]
        if paper_k_runs is not None and kind in paper_k_runs:
            run = paper_k_runs[kind]
            m = run.metrics
            lines += [
                f"**In the simulator** (`run_once`, `--gains paper`, LQR, lockstep, the "
                f"unmodified preset, {run.scenario.initial_angle_rad:g} rad start, "
                f"{run.scenario.duration_s:g} s): "
                + (
                    f"it balanced; max |x| = {m.max_abs_x_m:.3f} m, RMS angles "
                    f"{theta_cell(m.rms_theta_rad)} rad from t = {settle_s:g} s."
                    if m.completed
                    else f"it did not balance: {m.safety_events[0]} (t = {m.duration_s:.2f} s)."
                ),
                "",
            ]
    lines += [
        "## Conclusion",
        "",
        *conclusions,
        "* The default stays the designed LQR (`--gains designed`); `--gains paper` uses "
        "the K as printed. The single rig's paper K needs the k_ẋ sign flip to be usable, "
        "which the code does not do silently.",
        "",
    ]
    return "\n".join(lines)

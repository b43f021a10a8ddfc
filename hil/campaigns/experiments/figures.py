"""The figures of the paper reproduction (``figures/*.png``): cart displacement per figure of
the paper, the η sweep and the PIDNNC weight drift, the true against the measured angles,
Theorem 1 over the sweep, the adaptive-η runs and the velocity estimates, drawn with
matplotlib (imported lazily: it is an optional dependency).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from hil.campaigns.experiments.formatting import fmt_eta
from hil.campaigns.experiments.scenarios import Results, ScenarioRun
from hil.campaigns.experiments.settings import ESTIMATOR_LABELS, PAPER_ETA, Pulse
from hil.rig.config import load_rig


def _figure(rows: int = 1, cols: int = 1, size: tuple[float, float] = (7.0, 3.6)) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _style(run: ScenarioRun, index: int) -> dict[str, Any]:
    if run.scenario.controller == "lqr":
        return {"color": "black", "linestyle": "--", "linewidth": 1.1}
    colours = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple")
    return {"color": colours[index % len(colours)], "linestyle": "-", "linewidth": 1.0}


def _displacement_axis(
    ax: Any, runs: Sequence[ScenarioRun], title: str, pulse: Pulse | None
) -> None:
    k = 0
    for run in runs:
        style = _style(run, k)
        if run.scenario.controller != "lqr":
            k += 1
        label = run.scenario.label
        if run.metrics.safety_events:
            label += " — stopped"
        ax.plot(run.t_s, run.y[:, 0], label=label, **style)
    if pulse is not None:
        ax.axvline(pulse.t_start_s, color="grey", linewidth=0.8, linestyle=":")
        ax.annotate(
            "pulse",
            (pulse.t_start_s, 0.0),
            xycoords=("data", "axes fraction"),
            xytext=(3, 4),
            textcoords="offset points",
            fontsize=8,
            color="grey",
        )
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("cart displacement x (m)")
    ax.grid(True, linewidth=0.4, alpha=0.6)
    ax.legend(fontsize=8, loc="best")


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _displacement_figure(
    path: Path, runs: Sequence[ScenarioRun], title: str, pulse: Pulse | None
) -> Path:
    fig, axes = _figure()
    _displacement_axis(axes[0][0], runs, title, pulse)
    return _save(fig, path)


def _panels_figure(
    path: Path, panels: Sequence[tuple[str, Sequence[ScenarioRun]]], pulse: Pulse | None
) -> Path:
    fig, axes = _figure(1, len(panels), (5.0 * len(panels), 3.6))
    for ax, (title, runs) in zip(axes[0], panels, strict=True):
        _displacement_axis(ax, runs, title, pulse)
    return _save(fig, path)


def _sweep_figure(
    path: Path,
    sweeps: Mapping[str, Sequence[ScenarioRun]],
    references: Mapping[str, ScenarioRun],
) -> Path:
    from matplotlib.transforms import blended_transform_factory

    kinds = list(sweeps)
    fig, axes = _figure(2, len(kinds), (5.2 * len(kinds), 6.4))
    metrics = (
        ("steady_offset_m", "steady-state offset x_ss (m)"),
        ("max_dev_after_pulse_m", "max |x - x_ss| after the pulse (m)"),
    )
    for col, kind in enumerate(kinds):
        ref = references[kind].metrics
        for row, (attr, ylabel) in enumerate(metrics):
            ax = axes[row][col]
            trans = blended_transform_factory(ax.transData, ax.transAxes)
            for sign, colour, name in ((1, "tab:red", "η > 0"), (-1, "tab:blue", "η < 0")):
                pts = sorted(
                    (
                        (abs(r.scenario.eta or 0.0), r)
                        for r in sweeps[kind]
                        if (r.scenario.eta or 0.0) * sign > 0
                    ),
                    key=lambda item: item[0],
                )
                ok = [(e, getattr(r.metrics, attr)) for e, r in pts if r.metrics.completed]
                bad = [e for e, r in pts if not r.metrics.completed]
                if ok:
                    ax.plot([e for e, _ in ok], [v for _, v in ok], "o-", color=colour, label=name)
                if bad:
                    ax.plot(
                        bad,
                        [0.97 if sign > 0 else 0.91] * len(bad),
                        "x",
                        color=colour,
                        transform=trans,
                        markersize=7,
                        label=f"{name}: safety stop",
                    )
            ax.axhline(
                getattr(ref, attr), color="black", linestyle="--", linewidth=1.0, label="LQR"
            )
            ax.set_xscale("log")
            ax.set_xlabel("|η|")
            ax.set_ylabel(ylabel)
            ax.set_title(f"{kind} rig", fontsize=10)
            ax.grid(True, linewidth=0.4, alpha=0.6)
            ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def _weights_figure(path: Path, runs: Sequence[tuple[str, ScenarioRun]]) -> Path:
    fig, axes = _figure(1, len(runs), (5.2 * len(runs), 3.6))
    for ax, (kind, run) in zip(axes[0], runs, strict=True):
        if run.w2 is not None and run.w2.size:
            names = load_rig(kind).output_names
            w0 = run.w2[0]
            t = run.t_s[: run.w2.shape[0]]
            for j, name in enumerate(names):
                if w0[j] != 0:
                    ax.plot(t, run.w2[:, j] / w0[j], label=f"w2{j + 1} ({name})", linewidth=1.0)
        ax.set_title(f"{kind}: {run.scenario.label}, {run.scenario.duration_s:g} s", fontsize=10)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("w2j(t) / w2j(0)")
        ax.grid(True, linewidth=0.4, alpha=0.6)
        ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def _grid(ax: Any) -> None:
    ax.grid(True, linewidth=0.4, alpha=0.6)
    ax.legend(fontsize=7, loc="best")


def _angles_figure(path: Path, runs: Mapping[str, Sequence[ScenarioRun]]) -> Path:
    """The top link's measured angle (through the encoder) against the true one."""
    fig, axes = _figure(1, len(runs), (5.2 * len(runs), 3.6))
    for ax, (kind, group) in zip(axes[0], runs.items(), strict=True):
        name = load_rig(kind).output_names[-1]
        for i, run in enumerate(group):
            colour = _style(run, i)["color"]
            ax.plot(
                run.t_s,
                run.y[:, -1],
                color=colour,
                linewidth=0.7,
                linestyle=":",
                label=f"{run.scenario.label}: measured",
            )
            if run.theta_true is not None:
                ax.plot(
                    run.t_s,
                    run.theta_true[:, -1],
                    color=colour,
                    linewidth=1.0,
                    label=f"{run.scenario.label}: true",
                )
        ax.set_title(f"{kind} rig, top link ({name}), no disturbance", fontsize=10)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("angle (rad)")
        _grid(ax)
    return _save(fig, path)


def _theorem1_figure(path: Path, res: Results) -> Path:
    """Per rig: the share of cycles whose fixed η satisfied (14)/(15), and the median
    bound |b|, over the η sweep; the derived cap and the sweep's stable range."""
    kinds = list(res.sweeps)
    fig, axes = _figure(2, len(kinds), (5.2 * len(kinds), 6.4))
    for col, kind in enumerate(kinds):
        top, bottom = axes[0][col], axes[1][col]
        for sign, colour, name in ((1, "tab:red", "η > 0"), (-1, "tab:blue", "η < 0")):
            pts = sorted(
                (
                    (abs(r.scenario.eta or 0.0), r.metrics.eta_stats, r.metrics.completed)
                    for r in res.sweeps[kind]
                    if (r.scenario.eta or 0.0) * sign > 0
                ),
                key=lambda item: item[0],
            )
            for marker, done in (("o", True), ("x", False)):
                sel = [(e, st) for e, st, ok in pts if ok is done and st is not None]
                stats = [st for _, st in sel]
                label = f"{name}{'' if done else ': safety stop'}"
                top.plot(
                    [e for e, _ in sel],
                    [100 * (st.in_bound_fraction or 0) for st in stats],
                    marker,
                    color=colour,
                    label=label,
                )
                bottom.plot(
                    [e for e, _ in sel],
                    [st.median_abs_bound or 0 for st in stats],
                    marker,
                    color=colour,
                    label=label,
                )
        ok = [abs(r.scenario.eta or 0.0) for r in res.sweeps[kind] if r.metrics.completed]
        cap = res.caps.get(kind)
        for ax in (top, bottom):
            ax.set_xscale("log")
            if ok:
                ax.axvspan(
                    min(ok),
                    max(ok),
                    color="tab:green",
                    alpha=0.08,
                    label="|η| range of stable sweep runs",
                )
            if cap is not None:
                ax.axvline(
                    cap.rounded,
                    color="black",
                    linestyle="--",
                    linewidth=1.0,
                    label=f"derived cap η_max = {fmt_eta(cap.rounded)}",
                )
            ax.set_xlabel("|η| (fixed)")
        lo, hi = bottom.get_xlim()
        bottom.plot(
            [lo, hi],
            [lo, hi],
            color="grey",
            linewidth=0.8,
            linestyle=":",
            label="|b| = |η| (below: |η| beyond the bound)",
        )
        bottom.set_xlim(lo, hi)
        top.set_ylim(0, 100)
        top.set_ylabel("cycles with η inside (14)/(15) (%)")
        top.set_title(f"{kind} rig: Theorem 1 over the η sweep", fontsize=10)
        bottom.set_yscale("log")
        bottom.set_ylabel("median |b| of the bound")
        _grid(top)
        _grid(bottom)
    return _save(fig, path)


def _adaptive_figure(path: Path, res: Results) -> Path:
    """Per rig: x(t) and w21(t)/w21(0) of the adaptive runs at fraction 0.5, with the LQR."""
    kinds = list(res.adaptive)
    fig, axes = _figure(2, len(kinds), (5.2 * len(kinds), 6.4))
    for col, kind in enumerate(kinds):
        lqr = res.figures["3b" if kind == "single" else "6b"][0]
        runs = [
            r
            for r in res.adaptive[kind]
            if r.scenario.pulse is not None and r.scenario.adaptive_fraction == 0.5
        ]
        _displacement_axis(
            axes[0][col], [lqr, *runs], f"{kind} rig: adaptive η, pulse", res.settings.pulse
        )
        ax = axes[1][col]
        for i, run in enumerate(runs):
            if run.w2 is not None and run.w2.size and run.w2[0, 0] != 0:
                t = run.t_s[: run.w2.shape[0]]
                ax.plot(t, run.w2[:, 0] / run.w2[0, 0], label=run.scenario.label, **_style(run, i))
        ax.set_xlabel("t (s)")
        ax.set_ylabel("w21(t) / w21(0)  (cart position weight)")
        _grid(ax)
    return _save(fig, path)


def _estimators_figure(path: Path, res: Results) -> Path:
    """Per rig: the LQR's command over the last second without disturbance, and its cart
    after the pulse, with each velocity estimate."""
    kinds = list(res.estimators)
    fig, axes = _figure(2, len(kinds), (5.2 * len(kinds), 6.4))
    colours = {
        "backward_difference": "black",
        "filtered_derivative": "tab:orange",
        "observer": "tab:purple",
    }
    for col, kind in enumerate(kinds):
        lqr = [r for r in res.estimators[kind] if r.scenario.controller == "lqr"]
        top, bottom = axes[0][col], axes[1][col]
        for run in lqr:
            est = run.scenario.estimator
            style = {"color": colours.get(est, "grey"), "linewidth": 0.9}
            if run.scenario.pulse is None and run.u is not None and run.u.size:
                t = run.t_s[: run.u.size]
                sel = t >= t[-1] - 1.0
                top.step(t[sel], run.u[sel], where="post", label=ESTIMATOR_LABELS[est], **style)
            elif run.scenario.pulse is not None:
                bottom.plot(run.t_s, run.y[:, 0], label=ESTIMATOR_LABELS[est], **style)
        top.set_title(f"{kind} rig, LQR: command u, last second, no disturbance", fontsize=10)
        top.set_xlabel("t (s)")
        top.set_ylabel("u (m/s²)")
        bottom.axvline(res.settings.pulse.t_start_s, color="grey", linewidth=0.8, linestyle=":")
        bottom.set_title(f"{kind} rig, LQR: cart with the pulse", fontsize=10)
        bottom.set_xlabel("t (s)")
        bottom.set_ylabel("cart displacement x (m)")
        _grid(top)
        _grid(bottom)
    return _save(fig, path)


def write_figures(res: Results, fig_dir: Path) -> None:
    """Draw every figure of ``res`` into ``fig_dir`` and record each file, relative to the
    documents (``figures/<name>.png``), in ``res.figure_files``.

    Raises:
        ImportError: matplotlib is not installed.
        OSError: a file cannot be written.
    """
    files: dict[str, str] = {}
    p = res.settings.pulse

    def put(key: str, path: Path) -> None:
        files[key] = f"figures/{path.name}"

    put(
        "3a",
        _displacement_figure(
            fig_dir / "fig3a_single_no_disturbance.png",
            res.figures["3a"],
            "Fig. 3(a): single pendulum, no disturbance",
            None,
        ),
    )
    put(
        "3b",
        _displacement_figure(
            fig_dir / "fig3b_single_pulse.png",
            res.figures["3b"],
            "Fig. 3(b): single pendulum, pulse on the pole",
            p,
        ),
    )
    c = res.figures["3c"]
    put(
        "3c",
        _panels_figure(
            fig_dir / "fig3c_single_eta_sign.png",
            [
                (f"Fig. 3(c): η = ±{fmt_eta(PAPER_ETA)} (paper)", c[:2]),
                (f"Fig. 3(c): η = ±{fmt_eta(abs(res.eta_best['single']))}", c[2:]),
            ],
            None,
        ),
    )
    put(
        "6a",
        _displacement_figure(
            fig_dir / "fig6a_double_no_disturbance.png",
            res.figures["6a"],
            "Fig. 6(a): double pendulum, no disturbance",
            None,
        ),
    )
    put(
        "6b",
        _displacement_figure(
            fig_dir / "fig6b_double_pulse.png",
            res.figures["6b"],
            "Fig. 6(b): double pendulum, pulse on the upper link",
            p,
        ),
    )
    refs = {"single": res.figures["3b"][0], "double": res.figures["6b"][0]}
    put("sweep", _sweep_figure(fig_dir / "eta_sweep.png", res.sweeps, refs))
    weight_runs = [
        (kind, res.long_runs.get(kind) or res.figures["3a" if kind == "single" else "6a"][2])
        for kind in ("single", "double")
    ]
    put("weights", _weights_figure(fig_dir / "weights_drift.png", weight_runs))
    angle_runs = {
        kind: [res.figures[key][0], res.figures[key][2]]
        for kind, key in (("single", "3a"), ("double", "6a"))
    }
    put("angles", _angles_figure(fig_dir / "angles_true_measured.png", angle_runs))
    put("theorem1", _theorem1_figure(fig_dir / "theorem1_sweep.png", res))
    if res.adaptive:
        put("adaptive", _adaptive_figure(fig_dir / "adaptive_eta.png", res))
    if res.estimators:
        put("estimators", _estimators_figure(fig_dir / "velocity_estimates.png", res))
    res.figure_files = files

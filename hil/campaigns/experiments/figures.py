"""The figures of the paper reproduction (``figures/*.png``): cart displacement per figure of
the paper, the η sweep and the PIDNNC weight drift, drawn with matplotlib (imported lazily:
it is an optional dependency).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from hil.campaigns.experiments.formatting import fmt_eta
from hil.campaigns.experiments.scenarios import Results, ScenarioRun
from hil.campaigns.experiments.settings import PAPER_ETA, Pulse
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
    res.figure_files = files

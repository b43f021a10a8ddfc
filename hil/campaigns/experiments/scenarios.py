"""The scenarios of the paper reproduction and how they are run.

Holds the biased scenario rigs (:func:`scenario_rig_tables`: heavier true links than the
design model, and a top-link encoder zero error fitted to the paper's LQR offset), one run
(:func:`run_scenario`, through :func:`hil.run.runner.run_once` on the lockstep simulated
card), and the whole set of runs behind the figures and the sweep (:func:`run_all`, collected
in :class:`Results`).

The force pulses are built by :func:`hil.rig.backends.sim_pulse` (only ``hil.rig`` and
``hil.run`` reach into ``sim_backend``).
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from hil.campaigns.experiments.formatting import fmt_eta
from hil.campaigns.experiments.metrics import RunMetrics, metrics_from_log
from hil.campaigns.experiments.progress import RunProgress
from hil.campaigns.experiments.settings import (
    ESTIMATOR_LABELS,
    ESTIMATOR_SETUPS,
    FINE_ENCODER_SCALE,
    PAPER_ETA,
    PAPER_FIGURES,
    ExperimentSettings,
    Kind,
    Pulse,
)
from hil.control.adaptive_eta import CapDerivation
from hil.control.design import lqr_design
from hil.errors import ConfigError
from hil.rig.config import RigConfig, dump_toml, load_rig, parse_rig
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RigBias:
    """The bias that gives the designed LQR a steady cart offset (an encoder zero error).

    With an acceleration input the loop is at rest only when ``u = -K X = 0``; the true
    angles are then 0, so the measured angles are the encoder offsets ``delta`` and
    ``x_ss = -(sum_j k_theta_j delta_j) / k_x``.

    Attributes:
        axis: card axis whose encoder has the zero error (the top link's angle).
        axis_name: its name (``theta``, ``theta2``).
        offset_counts: the error, counts (the sim adds it to the true count).
        offset_rad: the same in rad.
        target_offset_m: the paper's LQR cart offset the bias was fitted to, m.
        predicted_offset_m: linear prediction of the LQR offset for ``offset_counts``, m.
        K: the designed LQR gains used for the fit.
    """

    axis: int
    axis_name: str
    offset_counts: int
    offset_rad: float
    target_offset_m: float
    predicted_offset_m: float
    K: tuple[float, ...]


@dataclass(frozen=True)
class Scenario:
    """One run.

    Attributes:
        kind: ``"single"`` or ``"double"``.
        controller: ``"lqr"`` or ``"pidnnc"``.
        eta: PIDNNC fixed learning rate (None for the LQR).
        duration_s: run length, s.
        pulse: disturbance, or None.
        initial_angle_rad: start angle of every link, rad.
        gains: ``"designed"`` or ``"paper"``.
        rig: ``"scenario"`` (the biased rig of :func:`scenario_rig_tables`), ``"fine"``
            (the same with :data:`FINE_ENCODER_SCALE` times finer encoders) or
            ``"preset"`` (the unmodified preset).
        eta_mode: the PIDNNC's ``fixed`` η (``eta``) or ``adaptive`` (Theorem 1, capped at
            ``eta_max``, ``adaptive_fraction`` of the bound).
        eta_max: the adaptive cap (``[pidnnc] eta_max``; None: the rig's).
        adaptive_fraction: the adaptive fraction (None: the rig's).
        estimator: the velocity estimate, a key of :data:`ESTIMATOR_SETUPS`.
    """

    kind: Kind
    controller: Literal["lqr", "pidnnc"]
    eta: float | None
    duration_s: float
    pulse: Pulse | None = None
    initial_angle_rad: float = 0.02
    gains: Literal["designed", "paper"] = "designed"
    rig: Literal["scenario", "preset", "fine"] = "scenario"
    eta_mode: Literal["fixed", "adaptive"] = "fixed"
    eta_max: float | None = None
    adaptive_fraction: float | None = None
    estimator: str = "backward_difference"

    @property
    def label(self) -> str:
        """Legend label."""
        if self.controller == "lqr":
            name = "LQR"
        elif self.eta_mode == "adaptive":
            cap = "rig's" if self.eta_max is None else fmt_eta(self.eta_max)
            frac = "" if self.adaptive_fraction is None else f", f = {self.adaptive_fraction:g}"
            name = f"PIDNNC adaptive η (η_max = {cap}{frac})"
        else:
            name = f"PIDNNC η = {fmt_eta(self.eta)}"
        if self.estimator != "backward_difference":
            name += f", {ESTIMATOR_LABELS[self.estimator]}"
        return name + (" (paper K)" if self.gains == "paper" else "")

    def assignments(self) -> tuple[tuple[str, object], ...]:
        """The ``--set`` overrides of the rig this scenario needs (estimator, adaptive η)."""
        out = list(ESTIMATOR_SETUPS[self.estimator])
        if self.eta_max is not None:
            out.append(("pidnnc.eta_max", self.eta_max))
        if self.adaptive_fraction is not None:
            out.append(("pidnnc.adaptive_fraction", self.adaptive_fraction))
        return tuple(out)

    @property
    def stem(self) -> str:
        """A file name stem unique to the run's parameters."""
        parts: list[str] = [self.kind, self.rig, self.controller, self.gains]
        if self.eta is not None:
            parts.append(f"eta{self.eta:+.0e}".replace("+", "p").replace("-", "m"))
        if self.eta_mode == "adaptive":
            parts.append("adaptive")
            if self.eta_max is not None:
                parts.append(f"cap{self.eta_max:.0e}".replace("+", "p").replace("-", "m"))
            if self.adaptive_fraction is not None:
                parts.append(f"f{self.adaptive_fraction:g}")
        if self.estimator != "backward_difference":
            parts.append(self.estimator)
        if self.pulse is not None:
            parts.append(f"{self.pulse.target}{self.pulse.force_N:g}N")
        parts.append(f"{self.duration_s:g}s")
        return "_".join(parts).replace(".", "_")


@dataclass(frozen=True, eq=False)
class ScenarioRun:
    """A finished run: its scenario, log file, metrics and the series to plot.

    Attributes:
        scenario: what was run.
        mcap_path: the run's log.
        metrics: its figures.
        t_s: feedback times, s.
        y: outputs per sample (x, angles), SI.
        w2: PIDNNC proportional-row weights per sample (None for the LQR).
        theta_true: the true link angles per ``/sim/truth`` sample (rad), at ``t_s``'s
            cycles (None without ground truth).
        u: the command per cycle (``/command`` u, after the limits), m/s^2.
    """

    scenario: Scenario
    mcap_path: Path
    metrics: RunMetrics
    t_s: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    w2: npt.NDArray[np.float64] | None = None
    theta_true: npt.NDArray[np.float64] | None = None
    u: npt.NDArray[np.float64] | None = None


# --- the scenario rigs ----------------------------------------------------------------


def rig_toml(tables: Mapping[str, Any]) -> str:
    """Serialise rig tables (``RigConfig.to_dict()["tables"]``) to a TOML document.

    Raises:
        ConfigError: a value TOML cannot hold.
    """
    body = dump_toml(tables)
    return (
        "# Written by hil.campaigns.experiments (a scenario rig of the paper reproduction).\n\n"
        + body
    )


def write_rig_file(tables: Mapping[str, Any], path: Path) -> RigConfig:
    """Write ``tables`` as a rig TOML file and load it back (the runner loads it by path).

    Raises:
        ConfigError: the tables are not a valid rig, or the file cannot be written.
    """
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(rig_toml(tables), encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"cannot write the rig file {path}: {err.strerror}") from err
    return load_rig(str(path))


def calibrate_bias(rig: RigConfig, target_offset_m: float) -> RigBias:
    """Size the top link's encoder zero error so the designed LQR settles at ``target_offset_m``.

    Uses the linear equilibrium ``x_ss = -k_theta_top * delta / k_x`` of ``u = -K X = 0``
    and rounds ``delta`` to whole counts.

    Raises:
        ConfigError: the design fails or ``k_x`` is 0.
    """
    K = lqr_design(rig).gains
    k_x = K[0]
    k_top = K[-2]
    if k_x == 0.0 or k_top == 0.0:
        raise ConfigError("calibrate_bias: k_x or the top angle gain is 0")
    axis = rig.n_outputs - 1
    enc = rig.encoders[axis]
    delta_rad = -target_offset_m * k_x / k_top
    counts = round(delta_rad * enc.counts_per_unit)
    offset_rad = counts / enc.counts_per_unit
    return RigBias(
        axis=axis,
        axis_name=enc.name,
        offset_counts=int(counts),
        offset_rad=offset_rad,
        target_offset_m=target_offset_m,
        predicted_offset_m=-k_top * offset_rad / k_x,
        K=K,
    )


def scenario_rig_tables(kind: Kind, settings: ExperimentSettings) -> tuple[dict[str, Any], RigBias]:
    """The tables of the biased scenario rig of ``kind`` and the bias it carries.

    Starting from the preset: ``[model]`` is the preset's ``[plant]`` (the design sees the
    nominal rig); the true ``[plant]`` has every link's mass and inertia scaled by
    ``settings.link_mass_scale``; the top link's encoder has the zero error of
    :func:`calibrate_bias` for the paper's LQR offset; ``[pidnnc]`` sets
    ``history_init = "first-sample"`` (bumpless, so the PIDNNC at eta = 0 is the LQR
    exactly, and no derivative kick at k = 0 as with the paper's history).

    Raises:
        ConfigError: the preset is invalid.
    """
    preset = load_rig(kind)
    tables: dict[str, Any] = copy.deepcopy(preset.to_dict()["tables"])
    tables["model"] = copy.deepcopy(tables["plant"])
    for link in tables["plant"]["links"]:
        link["mass_kg"] = link["mass_kg"] * settings.link_mass_scale
        link["inertia_kgm2"] = link["inertia_kgm2"] * settings.link_mass_scale
    tables["rig"]["name"] = f"{kind}-paper-scenario"
    tables["pidnnc"] = {"history_init": "first-sample"}
    bias = calibrate_bias(
        parse_rig(tables, f"scenario:{kind}"), PAPER_FIGURES[kind]["lqr_offset_m"]
    )
    n_enc = len(tables["encoders"])
    offsets = list(tables.get("sim", {}).get("encoder_offset_counts", [0] * n_enc))
    offsets[bias.axis] = bias.offset_counts
    tables.setdefault("sim", {})["encoder_offset_counts"] = offsets
    return tables, bias


def fine_encoder_tables(tables: Mapping[str, Any], scale: float) -> dict[str, Any]:
    """A copy of rig ``tables`` whose encoders have ``scale`` times the counts per unit, with
    the sim's encoder offsets scaled to the same angle (rounded to whole counts).

    Raises:
        ConfigError: ``scale`` is not positive.
    """
    if not scale > 0:
        raise ConfigError(f"scale must be > 0, got {scale}")
    out: dict[str, Any] = copy.deepcopy(dict(tables))
    for enc in out["encoders"]:
        enc["counts_per_unit"] = enc["counts_per_unit"] * scale
    sim = out.setdefault("sim", {})
    sim["encoder_offset_counts"] = [round(v * scale) for v in sim.get("encoder_offset_counts", [])]
    out["rig"]["name"] = f"{out['rig'].get('name', 'rig')}-fine-encoders"
    return out


# --- running ------------------------------------------------------------------------


def _sim_options(pulse: Pulse | None) -> dict[str, Any]:
    if pulse is None:
        return {}
    from hil.rig.backends import sim_pulse

    return {
        "disturbances": [sim_pulse(pulse.t_start_s, pulse.width_s, pulse.force_N, pulse.target)]
    }


def run_scenario(
    scenario: Scenario, rig: str, runs_dir: Path, settings: ExperimentSettings
) -> ScenarioRun:
    """Run one scenario in the lockstep sim through :func:`hil.run.runner.run_once`.

    Args:
        scenario: what to run.
        rig: the rig for ``run_once`` (a preset name or a rig file path).
        runs_dir: the MCAP goes to ``runs_dir / (scenario.stem + ".mcap")``.
        settings: windows for the metrics and the seed.

    A run that trips (fallen pendulum, soft limit, weight clamp ...) is a result, not an
    error: it shows in ``metrics.safety_events``.

    Raises:
        ConfigError, BackendUnavailable, HilError: the run could not start.
        RunLogError: its log cannot be read.
    """
    path = runs_dir / f"{scenario.stem}.mcap"
    opts = RunOptions(
        backend="vcan",
        rig=rig,
        controller=scenario.controller,
        duration_s=scenario.duration_s,
        lockstep=True,
        log_path=path,
        initial_angle_rad=scenario.initial_angle_rad,
        seed=settings.seed,
        eta=scenario.eta,
        eta_mode=scenario.eta_mode if scenario.controller == "pidnnc" else None,
        gains=scenario.gains,
        sim_options=_sim_options(scenario.pulse),
        assignments=scenario.assignments(),
    )
    result = run_once(opts)
    if result.error is not None:
        log.info("%s ended early: %s", scenario.stem, result.error)
    runlog = read_run(path)
    metrics = metrics_from_log(
        runlog,
        expected_duration_s=scenario.duration_s,
        steady_window_s=settings.steady_window_s,
        settle_s=settings.settle_s,
        pulse=scenario.pulse,
    )
    fb = runlog.topic("/feedback")
    t = np.array([float(m["t"]) for m in fb])
    y = np.array([[float(v) for v in m["y"]] for m in fb])
    ctl = runlog.topic("/controller")
    w2 = np.array([[float(v) for v in m["w"][1]] for m in ctl]) if ctl and "w" in ctl[0] else None
    by_k = {m["k"]: m["theta_rad"] for m in runlog.topic("/sim/truth") if "theta_rad" in m}
    ks = [m["k"] for m in fb]
    theta_true = (
        np.array([[float(v) for v in by_k[k]] for k in ks])
        if by_k and all(k in by_k for k in ks)
        else None
    )
    u = np.array([float(m["u"]) for m in runlog.topic("/command")])
    return ScenarioRun(
        scenario=scenario,
        mcap_path=path,
        metrics=metrics,
        t_s=t,
        y=y,
        w2=w2,
        theta_true=theta_true,
        u=u,
    )


class Runner:
    """Runs scenarios once each (identical scenarios share a run) on prepared rigs.

    Attributes:
        runs_dir: where the MCAP files and the scenario rig files go.
        settings: the experiment settings.
        progress: called with one line per finished run (None: silent).
        rig_paths: rig file per ``(kind, "scenario" | "fine")``.
        biases: the bias of each scenario rig, by kind.
        rigs: the scenario rigs, by kind.
        cache: every finished run, by scenario.
        wall_s: wall time spent in runs, s.
    """

    def __init__(
        self,
        runs_dir: Path,
        settings: ExperimentSettings,
        progress: Callable[[RunProgress], None] | None,
    ) -> None:
        self.started = time.monotonic()
        self.runs_dir = runs_dir
        self.settings = settings
        self.progress = progress
        self.rig_paths: dict[tuple[str, str], str] = {}
        self.biases: dict[str, RigBias] = {}
        self.rigs: dict[str, RigConfig] = {}
        self.cache: dict[Scenario, ScenarioRun] = {}
        self.wall_s = 0.0

    def prepare(self, kind: Kind) -> None:
        """Write the scenario and fine-encoder rig files of ``kind`` to ``runs_dir``.

        Raises:
            ConfigError: the preset is invalid or a file cannot be written.
        """
        tables, bias = scenario_rig_tables(kind, self.settings)
        path = self.runs_dir / f"rig-{kind}-scenario.toml"
        self.rigs[kind] = write_rig_file(tables, path)
        self.rig_paths[(kind, "scenario")] = str(path)
        fine = fine_encoder_tables(tables, FINE_ENCODER_SCALE)
        fine_path = self.runs_dir / f"rig-{kind}-fine-encoders.toml"
        write_rig_file(fine, fine_path)
        self.rig_paths[(kind, "fine")] = str(fine_path)
        self.biases[kind] = bias

    def run(self, scenario: Scenario) -> ScenarioRun:
        """The run of ``scenario``: from the cache, else :func:`run_scenario` on its rig.

        Raises:
            ConfigError, BackendUnavailable, HilError: the run could not start.
            RunLogError: its log cannot be read.
        """
        if scenario in self.cache:
            return self.cache[scenario]
        rig = self.rig_paths.get((scenario.kind, scenario.rig), scenario.kind)
        t0 = time.monotonic()
        res = run_scenario(scenario, rig, self.runs_dir, self.settings)
        self.wall_s += time.monotonic() - t0
        self.cache[scenario] = res
        if self.progress is not None:
            m = res.metrics
            self.progress(
                RunProgress(
                    done=len(self.cache),
                    expected=self.settings.expected_runs,
                    scenario=scenario.stem,
                    elapsed_s=time.monotonic() - self.started,
                    summary=f"x_ss = {m.steady_offset_m:+.4f} m, max|x| = {m.max_abs_x_m:.3f} m"
                    f"{', ' + m.safety_events[0] if m.safety_events else ''}",
                )
            )
        return res


@dataclass
class Results:
    """Every run of the reproduction, grouped as the figures and the report use them.

    Attributes:
        settings: the experiment settings.
        biases: the bias of each scenario rig, by kind.
        rigs: the scenario rigs, by kind.
        figures: runs per figure key (``"3a"``, ``"3b"``, ``"3c"``, ``"6a"``, ``"6b"``):
            LQR, PIDNNC at the paper's η, PIDNNC at η* (Fig. 3(c): ±paper η, ±|η*|).
        sweeps: the η sweep runs (with the pulse), by kind.
        eta_best: η* (:func:`choose_eta`), by kind.
        long_runs: the long runs at η*, by kind (empty when not made).
        cart_pulse: the LQR run with the pulse on the cart (single rig).
        paper_k_runs: the paper's K as printed on the unmodified preset, by kind.
        fine_runs: LQR and PIDNNC at η* with finer encoders, by kind.
        figure_files: figure key (and ``"sweep"``, ``"weights"``) to the PNG's path
            relative to the documents (filled by ``figures.write_figures``).
        caps: the adaptive cap derived for each scenario rig (``studies.run_adaptive``).
        adaptive: the adaptive-η runs, by kind (``studies.run_adaptive``).
        estimators: the velocity-estimate comparison runs, by kind
            (``studies.run_estimators``).
    """

    settings: ExperimentSettings
    biases: dict[str, RigBias]
    rigs: dict[str, RigConfig]
    figures: dict[str, list[ScenarioRun]] = field(default_factory=dict)
    sweeps: dict[str, list[ScenarioRun]] = field(default_factory=dict)
    eta_best: dict[str, float] = field(default_factory=dict)
    long_runs: dict[str, ScenarioRun] = field(default_factory=dict)
    cart_pulse: ScenarioRun | None = None
    paper_k_runs: dict[str, ScenarioRun] = field(default_factory=dict)
    fine_runs: dict[str, tuple[ScenarioRun, ScenarioRun]] = field(default_factory=dict)
    figure_files: dict[str, str] = field(default_factory=dict)
    caps: dict[str, CapDerivation] = field(default_factory=dict)
    adaptive: dict[str, list[ScenarioRun]] = field(default_factory=dict)
    estimators: dict[str, list[ScenarioRun]] = field(default_factory=dict)


def choose_eta(runs: Sequence[ScenarioRun]) -> float:
    """The sweep eta with the smallest |steady offset| among runs without a safety event."""
    ok = [r for r in runs if r.metrics.completed and r.scenario.eta is not None]
    if not ok:
        return PAPER_ETA
    best = min(ok, key=lambda r: (abs(r.metrics.steady_offset_m), abs(r.scenario.eta or 0.0)))
    return float(best.scenario.eta or PAPER_ETA)


def run_all(runner: Runner, settings: ExperimentSettings) -> Results:
    """Run every scenario of the reproduction with ``runner`` (whose rigs are prepared).

    Raises:
        ConfigError, BackendUnavailable, HilError: a run could not start.
        RunLogError: a log cannot be read.
    """
    res = Results(settings=settings, biases=runner.biases, rigs=runner.rigs)
    d = settings.duration_s
    th0 = settings.initial_angle_rad
    pulse = settings.pulse
    kinds: tuple[Kind, ...] = ("single", "double")
    for kind in kinds:

        def scn(
            controller: Literal["lqr", "pidnnc"],
            eta: float | None,
            p: Pulse | None,
            duration_s: float = d,
            kind: Kind = kind,
        ) -> Scenario:
            return Scenario(kind, controller, eta, duration_s, p, th0)

        sweep = [runner.run(scn("pidnnc", eta, pulse)) for eta in settings.sweep_etas]
        res.sweeps[kind] = sweep
        best = choose_eta(sweep)
        res.eta_best[kind] = best
        fig_a, fig_b = ("3a", "3b") if kind == "single" else ("6a", "6b")
        res.figures[fig_a] = [
            runner.run(scn("lqr", None, None)),
            runner.run(scn("pidnnc", PAPER_ETA, None)),
            runner.run(scn("pidnnc", best, None)),
        ]
        res.figures[fig_b] = [
            runner.run(scn("lqr", None, pulse)),
            runner.run(scn("pidnnc", PAPER_ETA, pulse)),
            runner.run(scn("pidnnc", best, pulse)),
        ]
        if kind == "single":
            res.figures["3c"] = [
                runner.run(scn("pidnnc", PAPER_ETA, None)),
                runner.run(scn("pidnnc", -PAPER_ETA, None)),
                runner.run(scn("pidnnc", abs(best), None)),
                runner.run(scn("pidnnc", -abs(best), None)),
            ]
            res.cart_pulse = runner.run(scn("lqr", None, settings.cart_pulse))
        if settings.long_duration_s > 0:
            res.long_runs[kind] = runner.run(scn("pidnnc", best, None, settings.long_duration_s))
        res.fine_runs[kind] = (
            runner.run(Scenario(kind, "lqr", None, d, None, th0, rig="fine")),
            runner.run(Scenario(kind, "pidnnc", best, d, None, th0, rig="fine")),
        )
        res.paper_k_runs[kind] = runner.run(
            Scenario(kind, "lqr", None, settings.paper_gain_run_s, None, th0, "paper", "preset")
        )
    return res


def all_runs(res: Results) -> Iterator[ScenarioRun]:
    """Each distinct run of ``res`` once (identical scenarios share a run)."""
    seen: set[Scenario] = set()
    groups: list[Iterable[ScenarioRun]] = [
        *res.figures.values(),
        *res.sweeps.values(),
        res.long_runs.values(),
        *res.adaptive.values(),
        *res.estimators.values(),
        res.paper_k_runs.values(),
        [r for pair in res.fine_runs.values() for r in pair],
        [res.cart_pulse] if res.cart_pulse is not None else [],
    ]
    for group in groups:
        for r in group:
            if r.scenario not in seen:
                seen.add(r.scenario)
                yield r

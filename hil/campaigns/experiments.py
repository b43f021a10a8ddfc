"""The paper's experiments (Cong & Liang, Fig. 3 and Fig. 6) reproduced in simulation.

Everything here runs through :func:`hil.run.runner.run_once` against the lockstep simulated
card (``--backend vcan --lockstep``), so every run uses the whole stack (wire protocol,
CanCard, loop, safety, MCAP) and leaves an MCAP file; the metrics are computed from
those files (:func:`hil.runlog.mcap_read.read_run`), never from the loop's objects.

Entry points:

* :func:`run_paper_experiments` runs every scenario and writes
  ``paper-reproduction.md``, ``paper-gains.md`` and ``figures/*.png`` (used by
  ``tools/reproduce_paper.py`` and ``hil experiment paper``).
* :func:`paper_gain_analysis` the closed-loop eigenvalues of the paper's K and of its
  sign/unit variants on a rig (``docs/paper-gains.md``).
* the metric functions :func:`steady_state_offset`, :func:`recovery_time`,
  :func:`rms` and :func:`metrics_from_log`.

The scenario rigs are the presets with a documented bias (see :func:`scenario_rig_tables`):
the true plant's links are heavier than the design model, and the top link's angle
encoder has a zero offset sized so that the designed LQR's linear steady-state cart
offset matches the paper's LQR figure. That bias is *fitted* to the paper's LQR number;
the PIDNNC figures are then predictions of this simulation.

``hil`` imports ``sim_backend`` only to start simulated cards; this module does so too,
lazily, to build the force pulses (:class:`sim_backend.firmware.PulseDisturbance`).
"""

from __future__ import annotations

import copy
import datetime as _dt
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import control
import numpy as np
import numpy.typing as npt

from hil.control.controllers.lqr import PAPER_K_DOUBLE, PAPER_K_SINGLE
from hil.control.design import closed_loop_eigenvalues, design_matrices, lqr_design
from hil.control.loop import ROUTINE_EVENTS
from hil.errors import ConfigError
from hil.rig.config import RigConfig, dump_toml, load_rig, parse_rig
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import RunLog, read_run

__all__ = [
    "PAPER_ETA",
    "PAPER_FIGURES",
    "RECOVERY_BAND_M",
    "ExperimentSettings",
    "GainCheck",
    "GainVariant",
    "Pulse",
    "RigBias",
    "RunMetrics",
    "Scenario",
    "ScenarioRun",
    "calibrate_bias",
    "fine_encoder_tables",
    "gain_eigenvalues",
    "metrics_from_log",
    "paper_gain_analysis",
    "paper_gain_variants",
    "recovery_time",
    "render_gains_report",
    "rig_toml",
    "rms",
    "run_paper_experiments",
    "run_scenario",
    "scenario_rig_tables",
    "steady_state_offset",
    "write_rig_file",
]

log = logging.getLogger(__name__)

#: The paper's fixed learning rate in the single-pendulum experiment (section V-B.1).
PAPER_ETA = 1.0e-3

#: Recovery after a disturbance: back within this distance of the steady state, m.
RECOVERY_BAND_M = 0.005

#: The encoder-resolution check runs the scenario rig with this many times the counts.
FINE_ENCODER_SCALE = 100.0

#: A change of a cart figure smaller than this (m) counts as "no effect" in the discussion.
EFFECT_THRESHOLD_M = 0.001

#: The paper's reported cart figures (section V-B), metres.
PAPER_FIGURES: Mapping[str, Mapping[str, float]] = {
    "single": {"lqr_offset_m": 0.014, "pidnnc_offset_m": 0.006},
    "double": {
        "lqr_offset_m": 0.07,
        "lqr_max_m": 0.08,
        "pidnnc_offset_m": 0.05,
        "pidnnc_max_m": 0.06,
    },
}

_BENIGN_LOOP_EVENTS = ROUTINE_EVENTS
_BENIGN_SIM_EVENTS = frozenset({"enable", "disable", "clear_fault"})

Kind = Literal["single", "double"]


# --- settings -------------------------------------------------------------------------


@dataclass(frozen=True)
class Pulse:
    """A rectangular force pulse on the simulated plant (the host never sees it).

    Attributes:
        t_start_s: start, s of simulation time.
        width_s: duration, s.
        force_N: horizontal force, N (positive towards +x).
        target: ``"pole"`` (at the top link's tip) or ``"cart"`` (on the cart body).
    """

    t_start_s: float
    width_s: float
    force_N: float
    target: Literal["cart", "pole"] = "pole"

    @property
    def impulse_Ns(self) -> float:
        """Force times width, N s."""
        return self.force_N * self.width_s

    def describe(self) -> str:
        """One line for the reports."""
        where = "at the top link's tip" if self.target == "pole" else "on the cart body"
        return (
            f"{self.force_N:g} N for {self.width_s * 1e3:g} ms {where} from "
            f"t = {self.t_start_s:g} s (impulse {self.impulse_Ns:g} N s)"
        )


@dataclass(frozen=True)
class ExperimentSettings:
    """How the experiments are run (one set for the full tool, one for quick tests).

    Attributes:
        quick: short runs for the tests (figures then mean little).
        duration_s: length of each figure/sweep run, s.
        pulse: the disturbance of Fig. 3(b)/6(b) and of the sweep.
        cart_pulse: a pulse on the cart body (one LQR run, to show why the pole is used).
        steady_window_s: the steady-state offset is the mean x over the last this many s.
        settle_s: RMS and max of the angles are taken from this time on, s.
        initial_angle_rad: start angle of every link, rad.
        link_mass_scale: true link mass and inertia over the design model's.
        sweep_etas: the learning rates of the sweep (both signs).
        long_duration_s: length of the long runs at the chosen eta (0: none), s.
        paper_gain_run_s: length of the sim runs of the paper's K as printed, s.
        seed: sim seed (encoder noise is off, so it only matters if a rig adds noise).
    """

    quick: bool
    duration_s: float
    pulse: Pulse
    cart_pulse: Pulse
    steady_window_s: float
    settle_s: float
    initial_angle_rad: float = 0.02
    link_mass_scale: float = 1.1
    sweep_etas: tuple[float, ...] = ()
    long_duration_s: float = 0.0
    paper_gain_run_s: float = 10.0
    seed: int = 0

    @classmethod
    def full(cls) -> ExperimentSettings:
        """The settings of the committed documents (30 s runs, pulse at 10 s)."""
        decades = tuple(10.0**k for k in range(-3, 5))
        return cls(
            quick=False,
            duration_s=30.0,
            pulse=Pulse(10.0, 0.05, 0.1, "pole"),
            cart_pulse=Pulse(10.0, 0.1, 10.0, "cart"),
            steady_window_s=5.0,
            settle_s=3.0,
            sweep_etas=decades + tuple(-e for e in decades),
            long_duration_s=120.0,
            paper_gain_run_s=10.0,
        )

    @classmethod
    def quick_settings(cls) -> ExperimentSettings:
        """Short runs for tests: the same pipeline, numbers without meaning."""
        return cls(
            quick=True,
            duration_s=1.5,
            pulse=Pulse(0.75, 0.05, 0.1, "pole"),
            cart_pulse=Pulse(0.75, 0.1, 10.0, "cart"),
            steady_window_s=0.3,
            settle_s=0.5,
            sweep_etas=(1.0e-3, 1.0e2, -1.0e-3, -1.0e2),
            long_duration_s=0.0,
            paper_gain_run_s=1.0,
        )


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
    """

    kind: Kind
    controller: Literal["lqr", "pidnnc"]
    eta: float | None
    duration_s: float
    pulse: Pulse | None = None
    initial_angle_rad: float = 0.02
    gains: Literal["designed", "paper"] = "designed"
    rig: Literal["scenario", "preset", "fine"] = "scenario"

    @property
    def label(self) -> str:
        """Legend label."""
        name = "LQR" if self.controller == "lqr" else f"PIDNNC η = {_fmt_eta(self.eta)}"
        return name + (" (paper K)" if self.gains == "paper" else "")

    @property
    def stem(self) -> str:
        """A file name stem unique to the run's parameters."""
        parts: list[str] = [self.kind, self.rig, self.controller, self.gains]
        if self.eta is not None:
            parts.append(f"eta{self.eta:+.0e}".replace("+", "p").replace("-", "m"))
        if self.pulse is not None:
            parts.append(f"{self.pulse.target}{self.pulse.force_N:g}N")
        parts.append(f"{self.duration_s:g}s")
        return "_".join(parts).replace(".", "_")


@dataclass(frozen=True)
class RunMetrics:
    """Figures of one run, computed from its MCAP file.

    Attributes:
        duration_s: time of the last feedback sample, s.
        completed: the run lasted its full duration without a safety event.
        steady_offset_m: mean x over the last ``steady_window_s`` of the run, m.
        steady_std_m: standard deviation of x over the same window, m.
        max_abs_x_m: max |x| over the run, m.
        max_dev_after_pulse_m: max |x - steady_offset| after the pulse start, m (None
            without a pulse).
        recovery_time_s: s from the pulse start until x is back within
            :data:`RECOVERY_BAND_M` of the steady offset and stays there (None without a
            pulse or when not recovered by the end; see ``recovered``).
        recovered: whether it recovered (None without a pulse).
        rms_theta_rad: RMS of each angle from ``settle_s`` on, rad.
        max_abs_theta_rad: max |angle| from ``settle_s`` on, rad.
        safety_events: ``"kind: message"`` of every non-routine loop or card event.
        initial_weights: PIDNNC ``[w1, w2, w3]`` rows at k = 0 (None for the LQR).
        final_weights: PIDNNC rows after the last update (None for the LQR).
        max_rel_weight_change: max over active weights of ``|w - w(0)| / |w(0)|``.
        learning_active_fraction: fraction of the steady-window cycles with ``p != 0``
            (a weight update happens only then); None for the LQR.
    """

    duration_s: float
    completed: bool
    steady_offset_m: float
    steady_std_m: float
    max_abs_x_m: float
    max_dev_after_pulse_m: float | None
    recovery_time_s: float | None
    recovered: bool | None
    rms_theta_rad: tuple[float, ...]
    max_abs_theta_rad: tuple[float, ...]
    safety_events: tuple[str, ...]
    initial_weights: tuple[tuple[float, ...], ...] | None = None
    final_weights: tuple[tuple[float, ...], ...] | None = None
    max_rel_weight_change: float | None = None
    learning_active_fraction: float | None = None

    @property
    def safety_event(self) -> bool:
        """Whether any safety event occurred."""
        return bool(self.safety_events)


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
    """

    scenario: Scenario
    mcap_path: Path
    metrics: RunMetrics
    t_s: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    w2: npt.NDArray[np.float64] | None = None


# --- metrics ----------------------------------------------------------------------------


def _arrays(t_s: Sequence[float] | npt.ArrayLike, x: Sequence[float] | npt.ArrayLike) -> Any:
    t = np.asarray(t_s, dtype=np.float64).ravel()
    v = np.asarray(x, dtype=np.float64).ravel()
    if t.shape != v.shape:
        raise ValueError(f"t and x differ in length: {t.size} != {v.size}")
    return t, v


def steady_state_offset(
    t_s: Sequence[float] | npt.ArrayLike, x_m: Sequence[float] | npt.ArrayLike, window_s: float
) -> float:
    """Mean of ``x_m`` over the samples with ``t >= t_last - window_s`` (m).

    Returns NaN for empty input.

    Raises:
        ValueError: ``t_s`` and ``x_m`` differ in length, or ``window_s < 0``.
    """
    if window_s < 0:
        raise ValueError(f"window_s must be >= 0, got {window_s}")
    t, x = _arrays(t_s, x_m)
    if t.size == 0:
        return math.nan
    sel = t >= t[-1] - window_s - 1e-12
    return float(np.mean(x[sel]))


def recovery_time(
    t_s: Sequence[float] | npt.ArrayLike,
    x_m: Sequence[float] | npt.ArrayLike,
    t_event_s: float,
    x_ref_m: float,
    band_m: float = RECOVERY_BAND_M,
) -> float | None:
    """Seconds from ``t_event_s`` until ``x`` is within ``band_m`` of ``x_ref_m`` and stays.

    The recovery instant is the first sample at or after ``t_event_s`` from which every
    later sample satisfies ``|x - x_ref| <= band_m``; if x never leaves the band after
    the event the recovery time is 0.

    Returns:
        The time in s, or None when the last sample is outside the band (not recovered)
        or there is no sample at or after ``t_event_s``.

    Raises:
        ValueError: lengths differ or ``band_m <= 0``.
    """
    if band_m <= 0:
        raise ValueError(f"band_m must be > 0, got {band_m}")
    t, x = _arrays(t_s, x_m)
    after = np.nonzero(t >= t_event_s - 1e-12)[0]
    if after.size == 0:
        return None
    dev = np.abs(x[after] - x_ref_m)
    outside = np.nonzero(dev > band_m)[0]
    if outside.size == 0:
        return 0.0
    last_out = int(outside[-1])
    if last_out == after.size - 1:
        return None
    return float(t[after[last_out + 1]] - t_event_s)


def rms(values: Sequence[float] | npt.ArrayLike) -> float:
    """Root mean square (NaN for empty input)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    return math.nan if v.size == 0 else float(np.sqrt(np.mean(v * v)))


def _safety_events(runlog: RunLog) -> tuple[str, ...]:
    out = [
        f"{m.get('kind')}: {m.get('message', '')}"
        for m in runlog.topic("/events")
        if m.get("kind") not in _BENIGN_LOOP_EVENTS
    ]
    out += [
        f"card {m.get('kind')}: {m.get('message', '')}"
        for m in runlog.topic("/sim/events")
        if m.get("kind") not in _BENIGN_SIM_EVENTS
    ]
    return tuple(out)


def _weights(rows: Any) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in rows)


def metrics_from_log(
    runlog: RunLog,
    *,
    expected_duration_s: float,
    steady_window_s: float,
    settle_s: float,
    pulse: Pulse | None = None,
) -> RunMetrics:
    """Compute the :class:`RunMetrics` of one recorded run.

    Args:
        runlog: the run as read by :func:`hil.runlog.mcap_read.read_run`.
        expected_duration_s: the duration asked for, s (to tell a full run from a trip).
        steady_window_s: window of the steady-state offset, s.
        settle_s: the angle statistics start here, s.
        pulse: the disturbance of the run, if any.

    Raises:
        ConfigError: the log holds no feedback.
    """
    fb = runlog.topic("/feedback")
    if not fb:
        raise ConfigError(f"{runlog.path}: no /feedback messages")
    t = np.array([float(m["t"]) for m in fb])
    y = np.array([[float(v) for v in m["y"]] for m in fb])
    x = y[:, 0]
    events = _safety_events(runlog)
    period = float(t[1] - t[0]) if t.size > 1 else 0.0
    completed = not events and t[-1] >= expected_duration_s - 1.5 * period - 1e-9
    x_ss = steady_state_offset(t, x, steady_window_s)
    sel = t >= t[-1] - steady_window_s - 1e-12
    steady_std = float(np.std(x[sel]))
    later = t >= settle_s
    rms_th = tuple(rms(y[later, j]) for j in range(1, y.shape[1]))
    max_th = tuple(
        float(np.max(np.abs(y[later, j]))) if later.any() else math.nan
        for j in range(1, y.shape[1])
    )
    max_dev: float | None = None
    rec: float | None = None
    recovered: bool | None = None
    if pulse is not None:
        after = t >= pulse.t_start_s
        max_dev = float(np.max(np.abs(x[after] - x_ss))) if after.any() else math.nan
        rec = recovery_time(t, x, pulse.t_start_s, x_ss) if completed else None
        recovered = rec is not None
    ctl = runlog.topic("/controller")
    w0 = w_end = None
    rel: float | None = None
    active: float | None = None
    if ctl and "w" in ctl[0]:
        w0 = _weights(ctl[0]["w"])
        w_end = _weights(ctl[-1].get("w_next", ctl[-1]["w"]))
        changes = [
            abs(b - a) / abs(a)
            for r0, r1 in zip(w0, w_end, strict=True)
            for a, b in zip(r0, r1, strict=True)
            if a != 0.0
        ]
        rel = max(changes) if changes else 0.0
        t_ctl = np.array([float(m["t"]) for m in ctl])
        p = np.array([float(m.get("p", 0.0)) for m in ctl])
        csel = t_ctl >= t_ctl[-1] - steady_window_s - 1e-12
        active = float(np.mean(p[csel] != 0.0))
    return RunMetrics(
        duration_s=float(t[-1]),
        completed=bool(completed),
        steady_offset_m=x_ss,
        steady_std_m=steady_std,
        max_abs_x_m=float(np.max(np.abs(x))),
        max_dev_after_pulse_m=max_dev,
        recovery_time_s=rec,
        recovered=recovered,
        rms_theta_rad=rms_th,
        max_abs_theta_rad=max_th,
        safety_events=events,
        initial_weights=w0,
        final_weights=w_end,
        max_rel_weight_change=rel,
        learning_active_fraction=active,
    )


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
    from sim_backend.firmware import PulseDisturbance

    return {
        "disturbances": [
            PulseDisturbance(pulse.t_start_s, pulse.width_s, pulse.force_N, pulse.target)
        ]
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
        eta_mode="fixed" if scenario.controller == "pidnnc" else None,
        gains=scenario.gains,
        sim_options=_sim_options(scenario.pulse),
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
    return ScenarioRun(scenario=scenario, mcap_path=path, metrics=metrics, t_s=t, y=y, w2=w2)


class _Runner:
    """Runs scenarios once each (identical scenarios share a run) on prepared rigs."""

    def __init__(
        self,
        runs_dir: Path,
        settings: ExperimentSettings,
        progress: Callable[[str], None] | None,
    ) -> None:
        self.runs_dir = runs_dir
        self.settings = settings
        self.progress = progress
        self.rig_paths: dict[tuple[str, str], str] = {}
        self.biases: dict[str, RigBias] = {}
        self.rigs: dict[str, RigConfig] = {}
        self.cache: dict[Scenario, ScenarioRun] = {}
        self.wall_s = 0.0

    def prepare(self, kind: Kind) -> None:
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
                f"{scenario.stem}: x_ss = {m.steady_offset_m:+.4f} m, max|x| = "
                f"{m.max_abs_x_m:.3f} m{', ' + m.safety_events[0] if m.safety_events else ''}"
            )
        return res


# --- the paper's gains ------------------------------------------------------------------


@dataclass(frozen=True)
class GainVariant:
    """One reading of the paper's K.

    Attributes:
        name: short name.
        description: what convention or typo the variant assumes.
        K: the gains in this repository's convention (SI, ``u = -K X``).
    """

    name: str
    description: str
    K: tuple[float, ...]


@dataclass(frozen=True)
class GainCheck:
    """Closed-loop eigenvalues of one gain variant on a rig's design model.

    Attributes:
        variant: the gains checked.
        continuous: eigenvalues of ``A - B K`` (1/s).
        discrete: eigenvalues of ``Ad - Bd K`` (ZOH at the rig period, state feedback).
        discrete_bd: discrete, velocities by backward difference (the implemented law,
            which is the PIDNNC's at eta = 0).
        discrete_bd_lag: as ``discrete_bd`` with the servo's first-order acceleration lag
            (``[servo].bandwidth_hz``), as in the simulated card.
    """

    variant: GainVariant
    continuous: tuple[complex, ...]
    discrete: tuple[complex, ...]
    discrete_bd: tuple[complex, ...]
    discrete_bd_lag: tuple[complex, ...]

    @property
    def max_real(self) -> float:
        """max Re(λ) of the continuous loop (< 0: stable)."""
        return max(v.real for v in self.continuous)

    @property
    def min_damping(self) -> float:
        """Smallest damping ratio ``-Re(λ)/|λ|`` of the continuous loop (< 0: unstable)."""
        return min(-v.real / abs(v) if abs(v) > 0 else 0.0 for v in self.continuous)

    @property
    def radius(self) -> float:
        """Spectral radius of ``Ad - Bd K``."""
        return max(abs(v) for v in self.discrete)

    @property
    def radius_bd(self) -> float:
        """Spectral radius with backward-difference velocities."""
        return max(abs(v) for v in self.discrete_bd)

    @property
    def radius_bd_lag(self) -> float:
        """Spectral radius with backward differences and the servo lag."""
        return max(abs(v) for v in self.discrete_bd_lag)

    @property
    def stable(self) -> bool:
        """Stable in all four models."""
        return (
            self.max_real < 0 and self.radius < 1 and self.radius_bd < 1 and self.radius_bd_lag < 1
        )


def paper_gain_variants(kind: Kind) -> tuple[GainVariant, ...]:
    """The paper's K as printed and the sign, unit and ordering variants worth checking.

    Sign conventions: measuring the angles the other way, or x and u the other way,
    negates the angle gains; ``u = +K X`` negates all; both negate the x gains. No
    consistent convention change alters the relative sign of ``k_x`` and ``k_xdot``.
    Units: angles in degrees multiply the angle gains by 180/π in SI; x in cm
    multiplies the x gains by 100; x and u both in cm divide the angle gains by 100.
    """
    deg = 180.0 / math.pi
    if kind == "single":
        k = PAPER_K_SINGLE
        flip = (k[0], -k[1], k[2], k[3])

        def scaled(base: Sequence[float], sx: float, sa: float) -> tuple[float, ...]:
            return (base[0] * sx, base[1] * sx, base[2] * sa, base[3] * sa)

        return (
            GainVariant("as printed", "section V-B.1, SI units, u = -K X", tuple(k)),
            GainVariant("k_xdot flipped", "a sign typo in k_xdot", flip),
            GainVariant(
                "angles negated", "θ (or x and u) measured the other way", scaled(k, 1, -1)
            ),
            GainVariant("all negated", "u = +K X", scaled(k, -1, -1)),
            GainVariant("x gains negated", "u = +K X and θ the other way", scaled(k, -1, 1)),
            GainVariant("θ in degrees", "angle gains per degree", scaled(k, 1, deg)),
            GainVariant("x in cm", "x gains per cm", scaled(k, 100, 1)),
            GainVariant("x, u in cm", "x in cm and u in cm/s^2", scaled(k, 1, 0.01)),
            GainVariant("k_xdot flipped, θ in degrees", "typo + degrees", scaled(flip, 1, deg)),
            GainVariant("k_xdot flipped, x in cm", "typo + x gains per cm", scaled(flip, 100, 1)),
            GainVariant(
                "k_xdot flipped, x, u in cm", "typo + x and u in cm", scaled(flip, 1, 0.01)
            ),
        )
    k = PAPER_K_DOUBLE
    sign = (1, 1, -1, -1, -1, -1)
    return (
        GainVariant("as printed", "section V-B.2, SI units, u = -K X", tuple(k)),
        GainVariant(
            "angles negated",
            "θ1, θ2 (or x and u) measured the other way",
            tuple(a * s for a, s in zip(k, sign, strict=True)),
        ),
        GainVariant("all negated", "u = +K X", tuple(-a for a in k)),
        GainVariant(
            "x gains negated",
            "u = +K X and the angles the other way",
            tuple(-a * s for a, s in zip(k, sign, strict=True)),
        ),
        GainVariant(
            "links swapped",
            "θ1 is the upper link, θ2 the lower",
            (k[0], k[1], k[4], k[5], k[2], k[3]),
        ),
        GainVariant(
            "θ2 relative",
            "θ2 measured relative to link 1 (θ2 - θ1)",
            (k[0], k[1], k[2] - k[4], k[3] - k[5], k[4], k[5]),
        ),
        GainVariant(
            "order x, θ1, θ2, ẋ, θ̇1, θ̇2",
            "the printed 2×3 block read row-wise as positions then rates",
            (k[0], k[3], k[1], k[4], k[2], k[5]),
        ),
        GainVariant(
            "θ in degrees",
            "angle gains per degree",
            (k[0], k[1], k[2] * deg, k[3] * deg, k[4] * deg, k[5] * deg),
        ),
    )


def _bd_closed_loop(ad: Any, bd: Any, c: Any, K: Sequence[float], period_s: float) -> Any:
    kp = np.asarray(K[0::2], dtype=np.float64).reshape(1, -1)
    kv = np.asarray(K[1::2], dtype=np.float64).reshape(1, -1) / period_s
    n = ad.shape[0]
    s = c.shape[0]
    # u(k) = -Kp y(k) - Kv (y(k) - y(k-1)): the memory state holds y(k-1).
    top = np.hstack([ad - bd @ (kp + kv) @ c, bd @ kv])
    bottom = np.hstack([c, np.zeros((s, s))])
    m = np.vstack([top, bottom])
    assert m.shape == (n + s, n + s)
    return np.linalg.eigvals(m)


def gain_eigenvalues(rig: RigConfig, K: Sequence[float]) -> GainCheck:
    """Closed-loop eigenvalues of ``u = -K X`` on the rig's design model in four ways.

    See :class:`GainCheck`. The discrete state-feedback case is
    :func:`hil.control.design.closed_loop_eigenvalues`.

    Raises:
        ConfigError: the rig's design model is invalid or K has the wrong length.
    """
    gains = tuple(float(v) for v in K)
    a, b = design_matrices(rig)
    n = a.shape[0]
    if len(gains) != n:
        raise ConfigError(f"K needs {n} gains for a {rig.kind} rig, got {len(gains)}")
    period = rig.period_s
    k_row = np.asarray(gains).reshape(1, n)
    cont = np.linalg.eigvals(a - b @ k_row)
    disc = closed_loop_eigenvalues(rig, gains)
    c = np.zeros((rig.n_outputs, n))
    for j in range(rig.n_outputs):
        c[j, 2 * j] = 1.0
    sysd = control.c2d(control.ss(a, b, np.eye(n), np.zeros((n, 1))), period, method="zoh")
    bd_eigs = _bd_closed_loop(np.asarray(sysd.A), np.asarray(sysd.B), c, gains, period)
    bandwidth_hz = float(rig.table("servo").get("bandwidth_hz", 0.0))
    if bandwidth_hz > 0:
        tau = 1.0 / (2.0 * math.pi * bandwidth_hz)
        # The cart (and so the links) follow an acceleration that lags u: a' = (u - a) / tau.
        a_lag = np.zeros((n + 1, n + 1))
        a_lag[:n, :n] = a
        a_lag[:n, n] = b.ravel()
        a_lag[n, n] = -1.0 / tau
        b_lag = np.zeros((n + 1, 1))
        b_lag[n, 0] = 1.0 / tau
        sys_lag = control.c2d(
            control.ss(a_lag, b_lag, np.eye(n + 1), np.zeros((n + 1, 1))), period, method="zoh"
        )
        c_lag = np.hstack([c, np.zeros((rig.n_outputs, 1))])
        lag_eigs = _bd_closed_loop(
            np.asarray(sys_lag.A), np.asarray(sys_lag.B), c_lag, gains, period
        )
    else:
        lag_eigs = bd_eigs
    variant = GainVariant("K", "", gains)
    return GainCheck(
        variant=variant,
        continuous=tuple(complex(v) for v in cont),
        discrete=tuple(complex(v) for v in disc),
        discrete_bd=tuple(complex(v) for v in bd_eigs),
        discrete_bd_lag=tuple(complex(v) for v in lag_eigs),
    )


def paper_gain_analysis(rig: RigConfig) -> tuple[GainCheck, ...]:
    """:func:`gain_eigenvalues` of every :func:`paper_gain_variants` on ``rig``.

    Raises:
        ConfigError: the rig's design model is invalid.
    """
    return tuple(
        replace(gain_eigenvalues(rig, v.K), variant=v) for v in paper_gain_variants(rig.kind)
    )


# --- formatting helpers ---------------------------------------------------------------


def _fmt_eta(eta: float | None) -> str:
    if eta is None:
        return "—"
    if eta == 0:
        return "0"
    exp = math.floor(math.log10(abs(eta)) + 1e-12)
    mant = eta / 10**exp
    if abs(mant - round(mant)) < 1e-9 and round(abs(mant)) == 1:
        return f"{'-' if eta < 0 else ''}1e{exp}"
    return f"{eta:g}"


def _m(v: float | None, digits: int = 4) -> str:
    if v is None or not math.isfinite(v):
        return "—"
    return f"{v:.{digits}f}"


def _mm(v: float | None) -> str:
    if v is None or not math.isfinite(v):
        return "—"
    return f"{v * 1e3:.1f} mm"


def _cplx(v: complex, digits: int = 3) -> str:
    if abs(v.imag) < 10 ** (-digits):
        return f"{v.real:.{digits}f}"
    return f"{v.real:.{digits}f} ± {abs(v.imag):.{digits}f}j"


def _eig_list(values: Iterable[complex], digits: int = 3) -> str:
    seen: list[str] = []
    for v in sorted(values, key=lambda z: (-z.real, -abs(z.imag))):
        if v.imag < -(10 ** (-digits)):
            continue  # the conjugate is listed with ±
        seen.append(_cplx(v, digits))
    return ", ".join(seen)


def _pct(fraction: float) -> str:
    p = 100.0 * fraction
    return f"{p:.0f} %" if p >= 100 else f"{p:.3g} %"


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _safety_cell(m: RunMetrics) -> str:
    if not m.safety_events:
        return "none"
    first = m.safety_events[0].split(":")[0]
    return f"**{first}** at t = {m.duration_s:.2f} s"


def _recovery_cell(m: RunMetrics) -> str:
    if m.recovered is None:
        return "—"
    if not m.completed:
        return "— (run stopped)"
    if m.recovery_time_s is None:
        return "not recovered"
    return f"{m.recovery_time_s:.2f} s"


def _weights_cell(m: RunMetrics) -> str:
    if m.final_weights is None or m.initial_weights is None:
        return "—"
    w2 = ", ".join(f"{v:.2f}" for v in m.final_weights[1])
    return f"w2 = [{w2}] (max rel. change {_pct(m.max_rel_weight_change or 0.0)})"


def _theta_cell(values: tuple[float, ...]) -> str:
    return ", ".join(_m(v, 4) for v in values)


# --- figures -----------------------------------------------------------------------------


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


# --- the report -----------------------------------------------------------------------


@dataclass
class _Results:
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


def _choose_eta(runs: Sequence[ScenarioRun]) -> float:
    """The sweep eta with the smallest |steady offset| among runs without a safety event."""
    ok = [r for r in runs if r.metrics.completed and r.scenario.eta is not None]
    if not ok:
        return PAPER_ETA
    best = min(ok, key=lambda r: (abs(r.metrics.steady_offset_m), abs(r.scenario.eta or 0.0)))
    return float(best.scenario.eta or PAPER_ETA)


def _run_all(runner: _Runner, settings: ExperimentSettings) -> _Results:
    res = _Results(settings=settings, biases=runner.biases, rigs=runner.rigs)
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
        best = _choose_eta(sweep)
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


def _write_figures(res: _Results, fig_dir: Path) -> None:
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
                (f"Fig. 3(c): η = ±{_fmt_eta(PAPER_ETA)} (paper)", c[:2]),
                (f"Fig. 3(c): η = ±{_fmt_eta(abs(res.eta_best['single']))}", c[2:]),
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


def _masses(links: Sequence[Mapping[str, Any]]) -> str:
    return ", ".join(f"{float(link['mass_kg']):.4g}" for link in links)


def _settings_section(res: _Results) -> list[str]:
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
        + ", ".join(f"{k}: η\\* = {_fmt_eta(v)}" for k, v in res.eta_best.items())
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
            f"| {r.scenario.label} | {_m(m.steady_offset_m)} ± {_m(m.steady_std_m)} | "
            f"{paper.get(key + '_offset', '—')} | {_m(m.max_abs_x_m, 3)} | "
            f"{paper.get(key + '_max', '—')} |"
        )
        if pulse:
            row += f" {_m(m.max_dev_after_pulse_m)} | {_recovery_cell(m)} |"
        frac = m.learning_active_fraction
        row += (
            f" {_theta_cell(m.rms_theta_rad)} | {_safety_cell(m)} | {_weights_cell(m)} | "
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
        f"| LQR | {_m(lm.steady_offset_m)} | — | {_m(lm.max_dev_after_pulse_m)} | "
        f"{_recovery_cell(lm)} | {_safety_cell(lm)} | — | — |"
    )
    for r in sorted(runs, key=lambda r: r.scenario.eta or 0.0):
        m = r.metrics
        delta = m.steady_offset_m - lm.steady_offset_m if m.completed else math.nan
        rel = m.max_rel_weight_change
        frac = m.learning_active_fraction
        lines.append(
            f"| {_fmt_eta(r.scenario.eta)} | {_m(m.steady_offset_m) if m.completed else '—'} | "
            f"{_mm(delta) if m.completed else '—'} | "
            f"{_m(m.max_dev_after_pulse_m) if m.completed else '—'} | {_recovery_cell(m)} | "
            f"{_safety_cell(m)} | {'—' if rel is None else _pct(rel)} | "
            f"{'—' if frac is None else f'{100 * frac:.0f} %'} |"
        )
    lines.append("")
    return lines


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
    return "at no η of the sweep" if eta is None else f"at η = {_fmt_eta(eta)}"


def _pulse_sentence(run: ScenarioRun, lqr: ScenarioRun) -> str:
    m, lm = run.metrics, lqr.metrics
    if not m.completed:
        return f"With the pulse the run stopped: {m.safety_events[0]} (t = {m.duration_s:.2f} s)."
    if not lm.completed:
        return "With the pulse the LQR run stopped; no comparison."
    peak = _compare(m.max_dev_after_pulse_m or 0.0, lm.max_dev_after_pulse_m or 0.0)
    return (
        f"With the pulse its largest deviation from x_ss, {_m(m.max_dev_after_pulse_m)} m, is "
        f"{peak} the LQR's {_m(lm.max_dev_after_pulse_m)} m; recovery to ±"
        f"{RECOVERY_BAND_M * 1e3:g} mm: {_recovery_cell(m)} vs {_recovery_cell(lm)} for the LQR."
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


def _rig_discussion(res: _Results, kind: Kind) -> list[str]:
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
            f"{_m(pid.metrics.steady_offset_m)} m is {_mm(abs(d_ss))} from the LQR's "
            f"{_m(lqr.metrics.steady_offset_m)} m, and over the "
            f"{pid.scenario.duration_s:g} s run its weights moved by at most "
            f"{_pct(rel)} of their initial values. This is the expected scale: "
            "Δw = η·p·e_j with errors of order 1e-2 (m, rad) is of order η·1e-4 per cycle, "
            "against weights of 1e1–1e3 (docs/pidnnc.md, 'Units and the scale of η'). The "
            f"paper's PIDNNC offset of {paper['pidnnc_offset_m']:g} m against "
            f"{paper['lqr_offset_m']:g} m for the LQR is **not reproduced at η = 1e-3** with "
            "the errors in SI units; the paper does not state its units for e, and so "
            "what its η means."
        )
    else:
        text += (
            f"The PIDNNC's steady offset is {_m(pid.metrics.steady_offset_m)} m against the "
            f"LQR's {_m(lqr.metrics.steady_offset_m)} m ({_mm(d_ss)}); its weights moved "
            f"by up to {_pct(rel)}."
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
        f"**{name} rig, η\\* = {_fmt_eta(eta)}** (picked from the sweep for the smallest "
        "offset: a best case for the PIDNNC, not a prediction). "
    )
    if bm.completed:
        text += (
            f"Without disturbance the steady offset is {_m(bm.steady_offset_m)} m "
            f"(± {_m(bm.steady_std_m)} m), "
            f"{_compare(bm.steady_offset_m, lqr.metrics.steady_offset_m)} the LQR's "
            f"{_m(lqr.metrics.steady_offset_m)} m; the paper reports "
            f"{paper['pidnnc_offset_m']:g} m for the PIDNNC and {paper['lqr_offset_m']:g} m "
            f"for the LQR. The weights ended at {_weights_cell(bm)}."
        )
        if "pidnnc_max_m" in paper:
            text += (
                f" Max |x| is {_m(bm.max_abs_x_m, 3)} m vs {_m(lqr.metrics.max_abs_x_m, 3)} m "
                f"for the LQR (paper: {paper['pidnnc_max_m']:g} m vs {paper['lqr_max_m']:g} m)."
            )
        if bm.steady_std_m > 2 * lqr.metrics.steady_std_m:
            text += (
                " The price is a larger cart oscillation about x_ss (standard deviation "
                f"{_mm(bm.steady_std_m)} vs {_mm(lqr.metrics.steady_std_m)} for the LQR)."
            )
    else:
        text += f"The undisturbed run stopped: {bm.safety_events[0]} (t = {bm.duration_s:.2f} s)."
    text += " " + _pulse_sentence(best_b, lqr_b)
    if best_b.metrics.completed and best_b.metrics.steady_std_m > RECOVERY_BAND_M / 4:
        text += (
            f" (Its oscillation about x_ss, std {_mm(best_b.metrics.steady_std_m)}, is not small "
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
            f" The smallest pulse peak of the sweep is {_m(peak.metrics.max_dev_after_pulse_m)} m "
            f"at η = {_fmt_eta(peak.scenario.eta)} (LQR {_m(lqr_b.metrics.max_dev_after_pulse_m)}"
            f" m), the smallest offset {_m(off.metrics.steady_offset_m)} m at "
            f"η = {_fmt_eta(off.scenario.eta)}"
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


def _long_run_sentence(res: _Results, long: ScenarioRun, kind: Kind) -> str:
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
            f"(up to {_pct(change)} apart)."
        )
    head = (
        f"**{kind.capitalize()} rig, long run ({long.scenario.duration_s:g} s at "
        f"η\\* = {_fmt_eta(long.scenario.eta)}, no disturbance).** "
    )
    if lm.completed:
        body = (
            f"It stayed up: x_ss = {_m(x_mark)} m at t = {mark:g} s and "
            f"{_m(lm.steady_offset_m)} m at the end (max |x| {_m(lm.max_abs_x_m, 3)} m)."
        )
    else:
        body = f"It stopped: {lm.safety_events[0]} (t = {lm.duration_s:.1f} s)."
    lqr_std = res.figures["3a" if kind == "single" else "6a"][0].metrics.steady_std_m
    tail = (
        f" In its last {res.settings.steady_window_s:g} s, "
        f"{_pct(lm.learning_active_fraction or 0.0)} of the cycles still changed the weights "
        f"(p ≠ 0). The loop never comes to rest (even the LQR keeps a limit cycle of x std "
        f"{_mm(lqr_std)}), and sgn(Δy/Δu) discards the size of Δy, so motion of a few "
        "encoder counts gives full-size updates."
    )
    return head + body + drift + tail


def _fine_sentence(res: _Results, kind: Kind) -> str:
    lqr_f, pid_f = res.fine_runs[kind]
    coarse = res.figures["3a" if kind == "single" else "6a"][2]
    text = (
        f"**{kind.capitalize()} rig, encoder resolution.** With {FINE_ENCODER_SCALE:g}× finer "
        f"encoders (the same offset angle), the LQR settles at {_m(lqr_f.metrics.steady_offset_m)} "
        f"m and the PIDNNC at η\\* = {_fmt_eta(pid_f.scenario.eta)} "
    )
    if pid_f.metrics.completed:
        text += (
            f"at {_m(pid_f.metrics.steady_offset_m)} m (with the rig's encoders: "
            f"{_m(coarse.metrics.steady_offset_m)} m), learning in "
            f"{_pct(pid_f.metrics.learning_active_fraction or 0.0)} of the steady cycles "
            f"(vs {_pct(coarse.metrics.learning_active_fraction or 0.0)})."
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


def _discussion(res: _Results) -> list[str]:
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
            f"{_mm(cm.max_dev_after_pulse_m)} from x_ss: the card's servo closes the force "
            "loop (acceleration set point, velocity-tracking gain), so a force on the cart is "
            "largely rejected by the drive before the pendulum loop sees it. A tap on the "
            "pole is what the controller itself has to correct.",
            "",
        ]
    return lines


def _render_reproduction(res: _Results, date: str, elapsed_s: float) -> str:
    s = res.settings
    lines = [
        "# The paper's experiments (Fig. 3 and Fig. 6) in simulation",
        "",
        f"Generated by `python tools/reproduce_paper.py` on {date}; do not edit by hand.",
        "",
        f"Mode: {'**quick** (tests only)' if s.quick else 'full'}; "
        f"{sum(1 for _ in _all_runs(res))} runs, {elapsed_s:.0f} s wall time. "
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
    lines += _discussion(res)
    return "\n".join(lines).rstrip() + "\n"


def _all_runs(res: _Results) -> Iterable[ScenarioRun]:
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


# --- the gains report -------------------------------------------------------------------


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
            lines.append(f"* {variant.name}: {_eig_list(c.continuous, 2)}")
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
                    f"{_theta_cell(m.rms_theta_rad)} rad from t = {settle_s:g} s."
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


# --- entry point ----------------------------------------------------------------------


def run_paper_experiments(
    out_dir: Path,
    quick: bool = False,
    *,
    runs_dir: Path | None = None,
    progress: Callable[[str], None] | None = None,
    date: str | None = None,
) -> Path:
    """Run every scenario and write the reports and figures.

    Writes ``out_dir/paper-reproduction.md``, ``out_dir/paper-gains.md`` and
    ``out_dir/figures/*.png``; each run's MCAP and the scenario rig files go to
    ``runs_dir`` (default ``out_dir / "runs"``).

    Args:
        out_dir: where the documents go (``docs/`` for the committed ones).
        quick: short runs for tests (:meth:`ExperimentSettings.quick_settings`).
        runs_dir: where the MCAP files go.
        progress: called with one line per finished run.
        date: date for the header line (default today, ISO format).

    Returns:
        The path of ``paper-reproduction.md``.

    Raises:
        ConfigError: a rig is invalid or a file cannot be written.
        BackendUnavailable, HilError: a run could not start.
    """
    t0 = time.monotonic()
    settings = ExperimentSettings.quick_settings() if quick else ExperimentSettings.full()
    out_dir = Path(out_dir)
    runs = Path(runs_dir) if runs_dir is not None else out_dir / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    day = date or _dt.date.today().isoformat()
    runner = _Runner(runs, settings, progress)
    kinds: tuple[Kind, ...] = ("single", "double")
    for kind in kinds:
        runner.prepare(kind)
    res = _run_all(runner, settings)
    _write_figures(res, out_dir / "figures")
    gains_md = render_gains_report(
        {"single": load_rig("single"), "double": load_rig("double")},
        day,
        res.paper_k_runs,
        settings.settle_s,
    )
    report = _render_reproduction(res, day, time.monotonic() - t0)
    try:
        (out_dir / "paper-gains.md").write_text(gains_md, encoding="utf-8")
        path = out_dir / "paper-reproduction.md"
        path.write_text(report, encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"cannot write the reports in {out_dir}: {err.strerror}") from err
    log.info("paper experiments: %d runs in %.1f s", len(runner.cache), time.monotonic() - t0)
    return path

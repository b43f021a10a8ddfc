"""The campaign: a parsed campaign file as plain, picklable data, and what one run is.

Holds :class:`Campaign` (base rig document, base controller, pulse, varied parameters,
stability criteria), :class:`PulseSpec`, :class:`StabilityCriteria`, and what a run's
parameters do to the base: :meth:`Campaign.run_doc` (the run's rig document),
:meth:`Campaign.run_pulse`, :meth:`Campaign.run_settings` and :func:`run_pulses` (the
force pulses its simulated card applies). Which names are rig paths and how a dotted
path is resolved in the rig document (:func:`is_rig_path`, :func:`resolve`) live here
too, since both the parser and the runs need them.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.campaigns.sweep.sampling import ParameterSpec, RunSpec, Scalar, param_rng, run_seed
from hil.errors import ConfigError

__all__ = [
    "CONTROLLER_OPTIONS",
    "FORMAT",
    "METRICS",
    "PULSE_KEYS",
    "Campaign",
    "PulseSpec",
    "StabilityCriteria",
    "is_rig_path",
    "resolve",
    "run_pulses",
]

FORMAT = "hil-sweep/1"
"""Format tag stored in the results file's metadata."""

METRICS = (
    "max_abs_x_m",
    "final_x_m",
    "max_abs_theta_rad",
    "recovery_time_s",
    "rms_theta",
    "weights",
    "cycles",
    "saturated_cycles",
)
"""Selectable metric groups; ``stable``, ``stop_kind`` and ``error`` are always written."""

CONTROLLER_OPTIONS = {
    "controller.eta": "eta",
    "controller.eta_mode": "eta_mode",
    "controller.gains": "gains",
    "controller.name": "controller",
}
"""Controller parameters (``[[parameter]]`` names) and the ``hil run`` option each sets."""
PULSE_KEYS = ("t_start_s", "width_s", "force_N", "target")
"""Keys of ``[disturbance]``; ``disturbance.KEY`` parameters vary them."""


@dataclass(frozen=True)
class PulseSpec:
    """The campaign's force pulse (see :func:`hil.rig.backends.sim_pulse`).

    Attributes:
        t_start_s: start, s of simulation time.
        width_s: duration, s.
        force_N: horizontal force, N (positive towards +x).
        target: ``"cart"`` or ``"pole"`` (at the top link's tip).
    """

    t_start_s: float
    width_s: float
    force_N: float
    target: str = "cart"


@dataclass(frozen=True)
class StabilityCriteria:
    """How a run is judged (``[stability]``).

    Attributes:
        window_s: the final window of the run, s.
        theta_max_rad: a run is stable if it ran its full duration without a trip and
            every measured ``|theta_i|`` stayed below this over the final window, rad.
        recovery_band_rad: recovery = time from the pulse start until every angle stays
            within this band of its final-window mean, rad.
    """

    window_s: float = 0.5
    theta_max_rad: float = 0.05
    recovery_band_rad: float = 0.02


@dataclass(frozen=True)
class Campaign:
    """A parsed campaign file. Picklable (plain data only), shipped to every worker.

    Attributes:
        name: campaign name.
        seed: campaign seed (>= 0); every run's randomness derives from it and its id.
        rig_label: the rig as named in the file (preset name or path), for messages.
        rig_json: the base rig document (after the design freeze and ``[set]``), as
            canonical JSON.
        controller, gains, eta, eta_mode: base controller (``hil run`` options).
        duration_s: run length, s of simulated time.
        initial_angle_rad: initial angle of every link, rad.
        design: ``"nominal"`` (the controller is designed on the base rig, however the
            plant is varied) or ``"sampled"`` (redesigned on each run's plant).
        pulse: base force pulse, or None.
        parameters: the varied parameters, in file order.
        runs: runs per grid point (with grid parameters) or in total (without).
        stability: stability and recovery criteria.
        metrics: metric groups written (see :data:`METRICS`).
        batch_size: runs per task (execution only; does not change the results).
        plot_x, plot_y: default axes of the stability map (parameter names).
        source: where the campaign was read from.
    """

    name: str
    seed: int
    rig_label: str
    rig_json: str
    controller: str = "pidnnc"
    gains: str = "designed"
    eta: float | None = None
    eta_mode: str | None = None
    duration_s: float = 3.0
    initial_angle_rad: float = 0.05
    design: str = "nominal"
    pulse: PulseSpec | None = None
    parameters: tuple[ParameterSpec, ...] = ()
    runs: int = 1
    stability: StabilityCriteria = field(default_factory=StabilityCriteria)
    metrics: tuple[str, ...] = METRICS
    batch_size: int = 8
    plot_x: str | None = None
    plot_y: str | None = None
    source: str = "<string>"

    # -- derived ------------------------------------------------------------------------

    @property
    def grid_parameters(self) -> tuple[ParameterSpec, ...]:
        """The grid parameters, in file order (the first varies slowest)."""
        return tuple(p for p in self.parameters if p.kind == "grid")

    @property
    def grid_shape(self) -> tuple[int, ...]:
        """Number of values of each grid parameter."""
        return tuple(len(p.values) for p in self.grid_parameters)

    @property
    def n_runs(self) -> int:
        """Total number of runs: grid points times ``runs``, or ``runs``."""
        return math.prod(self.grid_shape) * self.runs

    def rig_doc(self) -> dict[str, Any]:
        """A fresh plain copy of the base rig document."""
        doc: dict[str, Any] = json.loads(self.rig_json)
        return doc

    @property
    def output_names(self) -> tuple[str, ...]:
        """Measured outputs of the rig (``x``, ``theta`` ...)."""
        doc = self.rig_doc()
        n_out = 2 if doc["rig"]["kind"] == "single" else 3
        return tuple(str(e.get("name", f"axis{i}")) for i, e in enumerate(doc["encoders"][:n_out]))

    def to_dict(self) -> dict[str, Any]:
        """Everything that determines the results (not batch size, plot axes, source)."""
        return {
            "format": FORMAT,
            "name": self.name,
            "seed": self.seed,
            "rig_label": self.rig_label,
            "rig": self.rig_doc(),
            "controller": self.controller,
            "gains": self.gains,
            "eta": self.eta,
            "eta_mode": self.eta_mode,
            "duration_s": self.duration_s,
            "initial_angle_rad": self.initial_angle_rad,
            "design": self.design,
            "pulse": None if self.pulse is None else vars(self.pulse),
            "parameters": [p.to_dict() for p in self.parameters],
            "runs": self.runs,
            "stability": vars(self.stability),
            "metrics": list(self.metrics),
        }

    def fingerprint(self) -> str:
        """SHA-256 of :meth:`to_dict` (canonical JSON): ties a results file to its campaign."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    # -- runs ----------------------------------------------------------------------------

    def run_spec(self, run_id: int) -> RunSpec:
        """Parameters and seed of run ``run_id``: a function of (seed, run_id) only.

        Grid runs are numbered point-major (``run_id // runs`` is the grid point in
        row-major order, the first grid parameter slowest).

        Raises:
            ValueError: ``run_id`` out of range.
        """
        if not 0 <= run_id < self.n_runs:
            raise ValueError(f"run_id {run_id} not in 0..{self.n_runs - 1}")
        point = run_id // self.runs
        grid_idx = np.unravel_index(point, self.grid_shape) if self.grid_shape else ()
        grid_pos = {p.name: int(i) for p, i in zip(self.grid_parameters, grid_idx, strict=True)}
        values: list[tuple[str, Scalar]] = []
        for p in self.parameters:
            if p.kind == "grid":
                values.append((p.name, p.values[grid_pos[p.name]]))
            else:
                values.append((p.name, p.sample(param_rng(self.seed, run_id, p.name))))
        return RunSpec(run_id=run_id, seed=run_seed(self.seed, run_id), values=tuple(values))

    def run_doc(self, spec: RunSpec) -> dict[str, Any]:
        """The rig document of one run (base rig with its rig-table parameters set)."""
        doc = self.rig_doc()
        for name, value in spec.values:
            if is_rig_path(name):
                container, key = resolve(doc, name, "parameter")
                container[key] = value
        return doc

    def run_pulse(self, spec: RunSpec) -> PulseSpec | None:
        """The run's pulse: the base pulse with its ``disturbance.*`` parameters applied."""
        if self.pulse is None:
            return None
        fields = dict(vars(self.pulse))
        for name, value in spec.values:
            if name.startswith("disturbance.") and name.split(".", 1)[1] in PULSE_KEYS:
                fields[name.split(".", 1)[1]] = value
        return PulseSpec(**fields)

    def run_settings(self, spec: RunSpec) -> dict[str, Any]:
        """Controller name, gains, eta, eta_mode and initial angle of one run."""
        out: dict[str, Any] = {
            "controller": self.controller,
            "gains": self.gains,
            "eta": self.eta,
            "eta_mode": self.eta_mode,
            "initial_angle_rad": self.initial_angle_rad,
        }
        for name, value in spec.values:
            if name in CONTROLLER_OPTIONS:
                out[CONTROLLER_OPTIONS[name]] = value
            elif name == "initial_angle_rad":
                out["initial_angle_rad"] = value
        return out


def is_rig_path(name: str) -> bool:
    """True if parameter ``name`` sets a value of the rig document (not a ``hil run``
    option, the start angle or the campaign's pulse)."""
    if name in CONTROLLER_OPTIONS or name == "initial_angle_rad":
        return False
    head, _, rest = name.partition(".")
    return not (head == "disturbance" and rest in PULSE_KEYS)


def resolve(doc: Any, path: str, what: str) -> tuple[Any, Any]:
    """The container and key of an existing dotted path (integer parts index arrays).

    Raises:
        ConfigError: a part of the path does not exist in the rig.
    """
    parts = path.split(".")
    node = doc
    for i, part in enumerate(parts):
        here = ".".join(parts[: i + 1])
        last = i == len(parts) - 1
        if isinstance(node, list):
            if not (part.isascii() and part.isdigit()) or int(part) >= len(node):
                raise ConfigError(f"{what} {path}: {here} is not an element of the rig's array")
            key: Any = int(part)
        elif isinstance(node, dict):
            if part not in node:
                close = difflib.get_close_matches(part, [str(k) for k in node], n=1)
                if close:
                    hint = f"did you mean {'.'.join([*parts[:i], close[0]])}?"
                else:
                    hint = "add it to the rig file with its nominal value"
                raise ConfigError(f"{what} {path}: the rig has no {here} ({hint})")
            key = part
        else:
            raise ConfigError(f"{what} {path}: {'.'.join(parts[:i])} is not a table or array")
        if last:
            return node, key
        node = node[key]
    raise ConfigError(f"{what}: empty path")


def run_pulses(campaign: Campaign, spec: RunSpec) -> list[Any]:
    """The run's force pulses: the rig file's own ``[[disturbance.pulse]]`` and the campaign's.

    Raises:
        ValueError: an invalid pulse.
    """
    from hil.rig.backends import sim_pulse

    out = []
    rig_pulses = campaign.run_doc(spec).get("disturbance", {}).get("pulse", [])
    for p in [rig_pulses] if isinstance(rig_pulses, dict) else rig_pulses:
        out.append(
            sim_pulse(
                float(p["t_start_s"]),
                float(p["width_s"]),
                float(p["force_N"]),
                p.get("target", "cart"),
            )
        )
    pulse = campaign.run_pulse(spec)
    if pulse is not None:
        out.append(
            sim_pulse(
                float(pulse.t_start_s),
                float(pulse.width_s),
                float(pulse.force_N),
                pulse.target,
            )
        )
    return out

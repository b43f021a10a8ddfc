"""Monte-Carlo robustness campaigns: many lockstep runs of the full stack, one Parquet file.

A campaign file (TOML, schema in ``docs/campaigns.md``) names a base rig and controller
and the parameters to vary, on a grid or drawn from distributions. Every run is an
ordinary lockstep simulation through :func:`hil.run.runner.run_once` (the wire protocol,
the card firmware, the loop, the safety monitor and the MCAP recorder), so a campaign
tests exactly what ``hil run`` runs. The metrics are computed from the run's summary and
its MCAP log, which is deleted afterwards unless ``keep_mcap`` names a directory.

Determinism: run ``i`` draws its parameters and its simulator seed from
``SeedSequence(campaign seed, spawn_key=(i, ...))`` only, never from a shared stream, so
what a run does does not depend on which worker ran it, in which order, or whether the
campaign was resumed. Rows are sorted by ``run_id`` and the file carries no timestamps or
host names: the same campaign and seed give byte-identical Parquet files whether run in
this process, on a local process pool or on a Dask cluster.

Incremental results: the Parquet file is rewritten (temporary file, then
:func:`os.replace`) after every completed batch, so a killed campaign loses at most the
batches in flight, and ``resume=True`` runs only the ``run_id`` s missing from it.

``pyarrow`` (results), ``dask[distributed]`` (``scheduler=``) and ``matplotlib``
(stability map) are optional: ``pip install 'hil[sweep]'``.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import logging
import math
import multiprocessing
import os
import signal
import tempfile
import tomllib
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hil.errors import BackendUnavailable, ConfigError, HilError
from hil.rig.config import PRESETS, dump_toml, load_rig, parse_rig

__all__ = [
    "DISTRIBUTIONS",
    "FORMAT",
    "METRICS",
    "BinSummary",
    "Campaign",
    "ParameterSpec",
    "PulseSpec",
    "RunSpec",
    "StabilityCriteria",
    "SweepOutcome",
    "load_campaign",
    "parse_campaign",
    "plan_batches",
    "plot_stability_map",
    "read_results",
    "results_table",
    "run_batch",
    "run_campaign",
    "run_seed",
    "stability_summary",
    "toml_dumps",
    "worker_environment",
]

log = logging.getLogger(__name__)

FORMAT = "hil-sweep/1"
"""Format tag stored in the results file's metadata."""

DISTRIBUTIONS = ("uniform", "normal", "loguniform", "choice")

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

SWEEP_EXTRA_HINT = "pip install 'hil[sweep]'"
_META_KEY = b"hil.campaigns.sweep"
_CONTROLLER_OPTIONS = {
    "controller.eta": "eta",
    "controller.eta_mode": "eta_mode",
    "controller.gains": "gains",
    "controller.name": "controller",
}
_PULSE_KEYS = ("t_start_s", "width_s", "force_N", "target")
_STR_CHOICES: dict[str, tuple[str, ...]] = {
    "controller.eta_mode": ("fixed", "adaptive"),
    "controller.gains": ("designed", "paper"),
    "controller.name": ("lqr", "pidnnc"),
    "disturbance.target": ("cart", "pole"),
}
_NORMAL_MAX_TRIES = 10_000

Scalar = float | int | str | bool
DType = Literal["float", "int", "str", "bool"]


def _require(module: str, what: str) -> Any:
    """Import an optional dependency or fail with a one-line install hint."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise HilError(f"{what} needs '{module}': {SWEEP_EXTRA_HINT}") from err


# -- TOML writing (the rig a worker runs is shipped as a document, written per run) --------


def toml_dumps(doc: Mapping[str, Any]) -> str:
    """Serialise a plain TOML document (:func:`hil.rig.config.dump_toml`).

    Raises:
        ValueError: a value TOML cannot hold (None, an object).
    """
    try:
        return dump_toml(doc)
    except ConfigError as err:
        raise ValueError(str(err)) from err


# -- the campaign ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PulseSpec:
    """The campaign's force pulse (see :class:`sim_backend.firmware.PulseDisturbance`).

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
class ParameterSpec:
    """One varied parameter (a ``[[parameter]]`` table).

    Attributes:
        name: the target, e.g. ``plant.cart_mass_kg`` (see ``docs/campaigns.md``).
        kind: ``"grid"`` (every value in ``values``) or ``"random"`` (drawn per run).
        dtype: column type: ``"float"``, ``"int"`` (rounded), ``"str"`` or ``"bool"``.
        values: grid points, or the choices of ``distribution = "choice"``.
        distribution: random parameters: one of :data:`DISTRIBUTIONS`.
        low, high: bounds (uniform, loguniform; optional truncation of normal).
        mean, std: normal distribution.
        weights: choice probabilities (normalised), or None for equal ones.
        log_scale: loguniform or a log-spaced grid (plots and bins use a log axis).
    """

    name: str
    kind: Literal["grid", "random"]
    dtype: DType = "float"
    values: tuple[Scalar, ...] = ()
    distribution: str | None = None
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    weights: tuple[float, ...] | None = None
    log_scale: bool = False

    @property
    def discrete(self) -> bool:
        """True for grid and choice parameters (summarised per value, not per bin)."""
        return self.kind == "grid" or self.distribution == "choice"

    def sample(self, rng: np.random.Generator) -> Scalar:
        """Draw one value of a random parameter.

        Raises:
            HilError: a truncated normal that keeps missing its bounds.
        """
        if self.distribution == "choice":
            p = None
            if self.weights is not None:
                w = np.asarray(self.weights, dtype=np.float64)
                p = w / w.sum()
            return self._cast(self.values[int(rng.choice(len(self.values), p=p))])
        if self.distribution == "uniform":
            assert self.low is not None and self.high is not None
            return self._cast(float(rng.uniform(self.low, self.high)))
        if self.distribution == "loguniform":
            assert self.low is not None and self.high is not None
            return self._cast(float(math.exp(rng.uniform(math.log(self.low), math.log(self.high)))))
        assert self.mean is not None and self.std is not None
        lo = -math.inf if self.low is None else self.low
        hi = math.inf if self.high is None else self.high
        for _ in range(_NORMAL_MAX_TRIES):
            # Truncation by rejection: clipping would pile probability mass on the bounds.
            v = float(rng.normal(self.mean, self.std))
            if lo <= v <= hi:
                return self._cast(v)
        raise HilError(f"parameter {self.name}: normal draws keep missing [{lo}, {hi}]")

    def _cast(self, value: Scalar) -> Scalar:
        if self.dtype == "int" and not isinstance(value, bool):
            return round(float(value))
        if self.dtype == "float" and not isinstance(value, bool | str):
            return float(value)
        return value

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (for the fingerprint and the file's metadata)."""
        return {
            "name": self.name,
            "kind": self.kind,
            "dtype": self.dtype,
            "values": list(self.values),
            "distribution": self.distribution,
            "low": self.low,
            "high": self.high,
            "mean": self.mean,
            "std": self.std,
            "weights": None if self.weights is None else list(self.weights),
            "log_scale": self.log_scale,
        }


@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign: its id, simulator seed and parameter values."""

    run_id: int
    seed: int
    values: tuple[tuple[str, Scalar], ...]

    def value_map(self) -> dict[str, Scalar]:
        """The parameter values by name."""
        return dict(self.values)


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
                values.append((p.name, p.sample(_param_rng(self.seed, run_id, p.name))))
        return RunSpec(run_id=run_id, seed=run_seed(self.seed, run_id), values=tuple(values))

    def run_doc(self, spec: RunSpec) -> dict[str, Any]:
        """The rig document of one run (base rig with its rig-table parameters set)."""
        doc = self.rig_doc()
        for name, value in spec.values:
            if _is_rig_path(name):
                container, key = _resolve(doc, name, "parameter")
                container[key] = value
        return doc

    def run_pulse(self, spec: RunSpec) -> PulseSpec | None:
        """The run's pulse: the base pulse with its ``disturbance.*`` parameters applied."""
        if self.pulse is None:
            return None
        fields = dict(vars(self.pulse))
        for name, value in spec.values:
            if name.startswith("disturbance.") and name.split(".", 1)[1] in _PULSE_KEYS:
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
            if name in _CONTROLLER_OPTIONS:
                out[_CONTROLLER_OPTIONS[name]] = value
            elif name == "initial_angle_rad":
                out["initial_angle_rad"] = value
        return out


def run_seed(campaign_seed: int, run_id: int) -> int:
    """The simulator seed of run ``run_id`` (32 bits), from the campaign seed and id only."""
    seq = np.random.SeedSequence(campaign_seed, spawn_key=(run_id,))
    return int(seq.generate_state(1, np.uint32)[0])


def _param_rng(campaign_seed: int, run_id: int, name: str) -> np.random.Generator:
    # One stream per (run, parameter name): adding or reordering parameters leaves the
    # draws of the others unchanged.
    key = zlib.crc32(name.encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence(campaign_seed, spawn_key=(run_id, key)))


def _is_rig_path(name: str) -> bool:
    if name in _CONTROLLER_OPTIONS or name == "initial_angle_rad":
        return False
    head, _, rest = name.partition(".")
    return not (head == "disturbance" and rest in _PULSE_KEYS)


def _resolve(doc: Any, path: str, what: str) -> tuple[Any, Any]:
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
            if not part.isdigit() or int(part) >= len(node):
                raise ConfigError(f"{what} {path}: {here} is not an element of the rig's array")
            key: Any = int(part)
        elif isinstance(node, dict):
            if part not in node:
                raise ConfigError(
                    f"{what} {path}: the rig has no {here} (add it to the rig file with its "
                    "nominal value)"
                )
            key = part
        else:
            raise ConfigError(f"{what} {path}: {'.'.join(parts[:i])} is not a table or array")
        if last:
            return node, key
        node = node[key]
    raise ConfigError(f"{what}: empty path")


# -- parsing ----------------------------------------------------------------------------


def _check_keys(table: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    unknown = set(table) - set(allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")


def _number(table: Mapping[str, Any], key: str, where: str, default: float | None = None) -> float:
    value = table.get(key, default)
    if value is None:
        raise ConfigError(f"{where}: missing key '{key}'")
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}.{key}: expected a finite number, got {value!r}")
    return float(value)


def _opt_number(table: Mapping[str, Any], key: str, where: str) -> float | None:
    return None if key not in table else _number(table, key, where)


def _integer(table: Mapping[str, Any], key: str, where: str, default: int, minimum: int) -> int:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{where}.{key}: expected an integer >= {minimum}, got {value!r}")
    return value


def _string(table: Mapping[str, Any], key: str, where: str, default: str) -> str:
    value = table.get(key, default)
    if not isinstance(value, str):
        raise ConfigError(f"{where}.{key}: expected a string, got {value!r}")
    return value


def _flatten(table: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out += _flatten(value, path + ".")
        else:
            out.append((path, value))
    return out


def _target_dtype(name: str, base_doc: Mapping[str, Any], where: str) -> DType:
    """Column type of a parameter, from what it sets."""
    if name in ("controller.eta_mode", "controller.gains", "controller.name"):
        return "str"
    if name == "disturbance.target":
        return "str"
    if not _is_rig_path(name):
        return "float"
    container, key = _resolve(base_doc, name, where)
    base = container[key]
    if isinstance(base, bool):
        return "bool"
    if isinstance(base, int):
        return "int"
    if isinstance(base, float):
        return "float"
    if isinstance(base, str):
        return "str"
    raise ConfigError(f"{where}: {name} is a table or array; vary one element (e.g. {name}.0)")


def _parse_parameter(
    t: Mapping[str, Any], where: str, base_doc: Mapping[str, Any], has_pulse: bool
) -> ParameterSpec:
    _check_keys(
        t,
        (
            "name",
            "values",
            "low",
            "high",
            "num",
            "spacing",
            "distribution",
            "mean",
            "std",
            "weights",
            "integer",
        ),
        where,
    )
    name = t.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where}: missing 'name'")
    where = f"{where} ({name})"
    if name.startswith("controller.") and name not in _CONTROLLER_OPTIONS:
        raise ConfigError(
            f"{where}: controller parameters are {', '.join(_CONTROLLER_OPTIONS)}; other "
            "PIDNNC settings are rig paths (pidnnc.KEY)"
        )
    if name.startswith("disturbance.") and not _is_rig_path(name) and not has_pulse:
        raise ConfigError(f"{where}: varies the pulse, but the campaign has no [disturbance]")
    dtype = _target_dtype(name, base_doc, where)
    if "integer" in t:
        if not isinstance(t["integer"], bool):
            raise ConfigError(f"{where}.integer: expected true or false")
        if dtype in ("int", "float"):
            dtype = "int" if t["integer"] else "float"
    dist = t.get("distribution")
    values_raw = t.get("values")
    spacing = _string(t, "spacing", where, "linear")
    if spacing not in ("linear", "log"):
        raise ConfigError(f"{where}.spacing must be 'linear' or 'log'")

    def cast_values(raw: Any) -> tuple[Scalar, ...]:
        if not isinstance(raw, list) or not raw:
            raise ConfigError(f"{where}.values: expected a non-empty array")
        out: list[Scalar] = []
        for v in raw:
            if dtype == "str":
                if not isinstance(v, str):
                    raise ConfigError(f"{where}.values: {name} takes strings, got {v!r}")
                allowed = _STR_CHOICES.get(name)
                if allowed is not None and v not in allowed:
                    raise ConfigError(f"{where}.values: {v!r} is not one of {', '.join(allowed)}")
                out.append(v)
            elif dtype == "bool":
                if not isinstance(v, bool):
                    raise ConfigError(f"{where}.values: {name} takes true/false, got {v!r}")
                out.append(v)
            else:
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise ConfigError(f"{where}.values: expected finite numbers, got {v!r}")
                out.append(round(v) if dtype == "int" else float(v))
        return tuple(out)

    if dist is None:
        _check_keys(t, ("name", "values", "low", "high", "num", "spacing", "integer"), where)
        if values_raw is not None:
            if {"low", "high", "num"} & set(t):
                raise ConfigError(f"{where}: give 'values' or 'low'/'high'/'num', not both")
            return ParameterSpec(
                name=name,
                kind="grid",
                dtype=dtype,
                values=cast_values(values_raw),
                log_scale=spacing == "log",
            )
        if dtype in ("str", "bool"):
            raise ConfigError(f"{where}: {name} needs 'values'")
        low, high = _number(t, "low", where), _number(t, "high", where)
        num = _integer(t, "num", where, 0, 1)
        if spacing == "log":
            if low <= 0 or high <= 0:
                raise ConfigError(f"{where}: a log grid needs low, high > 0")
            points = np.geomspace(low, high, num)
        else:
            points = np.linspace(low, high, num)
        return ParameterSpec(
            name=name,
            kind="grid",
            dtype=dtype,
            # 12 significant digits: linspace's 0.6000000000000001 reads as the 0.6 meant.
            values=cast_values([float(f"{v:.12g}") for v in points]),
            log_scale=spacing == "log",
        )
    if dist not in DISTRIBUTIONS:
        raise ConfigError(f"{where}.distribution must be one of {', '.join(DISTRIBUTIONS)}")
    if dist == "choice":
        _check_keys(t, ("name", "distribution", "values", "weights", "integer"), where)
        values = cast_values(values_raw)
        weights: tuple[float, ...] | None = None
        if "weights" in t:
            raw_w = t["weights"]
            if not isinstance(raw_w, list) or len(raw_w) != len(values):
                raise ConfigError(f"{where}.weights: expected {len(values)} numbers")
            weights = tuple(_number({"w": w}, "w", f"{where}.weights") for w in raw_w)
            if any(w < 0 for w in weights) or sum(weights) <= 0:
                raise ConfigError(f"{where}.weights must be >= 0 and not all 0")
        return ParameterSpec(
            name=name,
            kind="random",
            dtype=dtype,
            values=values,
            distribution=dist,
            weights=weights,
        )
    if dtype in ("str", "bool"):
        raise ConfigError(f"{where}: {name} takes distribution = 'choice' only")
    if dist in ("uniform", "loguniform"):
        _check_keys(t, ("name", "distribution", "low", "high", "integer"), where)
        low, high = _number(t, "low", where), _number(t, "high", where)
        if not low < high:
            raise ConfigError(f"{where}: need low < high")
        if dist == "loguniform" and low <= 0:
            raise ConfigError(f"{where}: loguniform needs low > 0")
        return ParameterSpec(
            name=name,
            kind="random",
            dtype=dtype,
            distribution=dist,
            low=low,
            high=high,
            log_scale=dist == "loguniform",
        )
    _check_keys(t, ("name", "distribution", "mean", "std", "low", "high", "integer"), where)
    std = _number(t, "std", where)
    if std <= 0:
        raise ConfigError(f"{where}.std must be > 0")
    low_n, high_n = _opt_number(t, "low", where), _opt_number(t, "high", where)
    if low_n is not None and high_n is not None and not low_n < high_n:
        raise ConfigError(f"{where}: need low < high")
    return ParameterSpec(
        name=name,
        kind="random",
        dtype=dtype,
        distribution=dist,
        mean=_number(t, "mean", where),
        std=std,
        low=low_n,
        high=high_n,
    )


def _load_base_rig(rig_name: str, base_dir: Path | None) -> tuple[str, dict[str, Any]]:
    """(label, plain document) of the campaign's base rig."""
    path_str = rig_name
    if rig_name not in PRESETS and base_dir is not None and not Path(rig_name).is_absolute():
        path_str = str(base_dir / rig_name)
    rig = load_rig(path_str)
    doc: dict[str, Any] = rig.to_dict()["tables"]
    return rig_name, doc


def parse_campaign(
    doc: Mapping[str, Any], source: str = "<string>", base_dir: Path | None = None
) -> Campaign:
    """Build a :class:`Campaign` from a parsed campaign document, and dry-run its first
    run's configuration (rig, sim parameters and controller) so that a bad campaign
    fails here, not on every worker.

    Args:
        doc: the parsed TOML.
        source: where it came from (for messages).
        base_dir: a relative ``base.rig`` path is relative to this directory.

    Raises:
        ConfigError: an unknown key, a bad value, a parameter that names nothing in the
            rig, or a first run that cannot be configured.
    """
    _check_keys(
        doc, ("campaign", "base", "set", "disturbance", "stability", "parameter", "plot"), source
    )
    camp = doc.get("campaign", {})
    base = doc.get("base", {})
    if not isinstance(camp, Mapping) or not isinstance(base, Mapping):
        raise ConfigError(f"{source}: [campaign] and [base] must be tables")
    w = f"{source} [campaign]"
    _check_keys(camp, ("name", "seed", "runs", "batch_size", "metrics"), w)
    seed = _integer(camp, "seed", w, 0, 0)
    batch_size = _integer(camp, "batch_size", w, 8, 1)
    metrics_raw = camp.get("metrics", list(METRICS))
    if not isinstance(metrics_raw, list) or any(m not in METRICS for m in metrics_raw):
        raise ConfigError(f"{w}.metrics: a list of {', '.join(METRICS)}")
    metrics = tuple(m for m in METRICS if m in metrics_raw)

    wb = f"{source} [base]"
    _check_keys(
        base,
        (
            "rig",
            "controller",
            "gains",
            "eta",
            "eta_mode",
            "duration_s",
            "initial_angle_rad",
            "design",
        ),
        wb,
    )
    rig_name = _string(base, "rig", wb, "single")
    design = _string(base, "design", wb, "nominal")
    if design not in ("nominal", "sampled"):
        raise ConfigError(f"{wb}.design must be 'nominal' or 'sampled'")
    rig_label, rig_doc = _load_base_rig(rig_name, base_dir)
    if design == "nominal" and not rig_doc.get("model"):
        # Freeze the design: the controller is designed on the base plant, so varying
        # plant.* tests robustness instead of redesigning for every sample.
        rig_doc["model"] = json.loads(json.dumps(rig_doc["plant"]))

    set_table = doc.get("set", {})
    if not isinstance(set_table, Mapping):
        raise ConfigError(f"{source}: [set] must be a table")
    for path, value in _flatten(set_table):
        if not _is_rig_path(path):
            raise ConfigError(f"{source} [set] {path}: use [base] or [disturbance] for it")
        container, key = _resolve(rig_doc, path, f"{source} [set]")
        container[key] = value

    pulse: PulseSpec | None = None
    if "disturbance" in doc:
        d = doc["disturbance"]
        wd = f"{source} [disturbance]"
        if not isinstance(d, Mapping):
            raise ConfigError(f"{wd} must be a table")
        _check_keys(d, _PULSE_KEYS, wd)
        target = _string(d, "target", wd, "cart")
        if target not in ("cart", "pole"):
            raise ConfigError(f"{wd}.target must be 'cart' or 'pole'")
        pulse = PulseSpec(
            t_start_s=_number(d, "t_start_s", wd),
            width_s=_number(d, "width_s", wd),
            force_N=_number(d, "force_N", wd),
            target=target,
        )

    st = doc.get("stability", {})
    ws = f"{source} [stability]"
    if not isinstance(st, Mapping):
        raise ConfigError(f"{ws} must be a table")
    _check_keys(st, ("window_s", "theta_max_rad", "recovery_band_rad"), ws)
    stability = StabilityCriteria(
        window_s=_number(st, "window_s", ws, 0.5),
        theta_max_rad=_number(st, "theta_max_rad", ws, 0.05),
        recovery_band_rad=_number(st, "recovery_band_rad", ws, 0.02),
    )
    if min(vars(stability).values()) <= 0:
        raise ConfigError(f"{ws}: values must be > 0")

    raw_params = doc.get("parameter", [])
    if not isinstance(raw_params, list):
        raise ConfigError(f"{source}: parameters are [[parameter]] tables")
    params = tuple(
        _parse_parameter(t, f"{source} [[parameter]] #{i}", rig_doc, pulse is not None)
        for i, t in enumerate(raw_params)
    )
    names = [p.name for p in params]
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: a parameter is listed twice")

    has_grid = any(p.kind == "grid" for p in params)
    if "runs" not in camp and not has_grid:
        raise ConfigError(f"{w}: 'runs' is required when no parameter is a grid")
    runs = _integer(camp, "runs", w, 1, 1)

    plot = doc.get("plot", {})
    wp = f"{source} [plot]"
    if not isinstance(plot, Mapping):
        raise ConfigError(f"{wp} must be a table")
    _check_keys(plot, ("x", "y"), wp)
    for axis in ("x", "y"):
        if axis in plot and plot[axis] not in names:
            raise ConfigError(f"{wp}.{axis}: {plot[axis]!r} is not a parameter")

    eta = _opt_number(base, "eta", wb)
    eta_mode = base.get("eta_mode")
    if eta_mode is not None and eta_mode not in ("fixed", "adaptive"):
        raise ConfigError(f"{wb}.eta_mode must be 'fixed' or 'adaptive'")
    duration_s = _number(base, "duration_s", wb, 3.0)
    if duration_s <= 0:
        raise ConfigError(f"{wb}.duration_s must be > 0")
    campaign = Campaign(
        name=_string(camp, "name", w, Path(source).stem),
        seed=seed,
        rig_label=rig_label,
        rig_json=json.dumps(rig_doc, sort_keys=True),
        controller=_string(base, "controller", wb, "pidnnc"),
        gains=_string(base, "gains", wb, "designed"),
        eta=eta,
        eta_mode=eta_mode,
        duration_s=duration_s,
        initial_angle_rad=_number(base, "initial_angle_rad", wb, 0.05),
        design=design,
        pulse=pulse,
        parameters=params,
        runs=runs,
        stability=stability,
        metrics=metrics,
        batch_size=batch_size,
        plot_x=plot.get("x"),
        plot_y=plot.get("y"),
        source=source,
    )
    _dry_run(campaign, 0)
    return campaign


def load_campaign(path: str | os.PathLike[str]) -> Campaign:
    """Read and parse a campaign TOML file (see :func:`parse_campaign`).

    Raises:
        ConfigError: unreadable file, invalid TOML or an invalid campaign.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"cannot read campaign file {p}: {err.strerror}") from err
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: invalid TOML: {err}") from err
    return parse_campaign(doc, str(p), p.parent)


def _dry_run(campaign: Campaign, run_id: int) -> None:
    """Configure (not run) one run: rig, sim parameters, pulse and controller."""
    from hil.control.design import build_controller
    from hil.rig.backends import sim_params

    spec = campaign.run_spec(run_id)
    where = f"{campaign.source}: run {run_id}"
    try:
        rig = parse_rig(campaign.run_doc(spec), campaign.rig_label)
        sim_params(rig)
        _pulses(campaign, spec)
        s = campaign.run_settings(spec)
        build_controller(
            s["controller"], rig, eta=s["eta"], eta_mode=s["eta_mode"], gains=s["gains"]
        )
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from err
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{where}: {err}") from err


# -- one run ----------------------------------------------------------------------------


def _pulses(campaign: Campaign, spec: RunSpec) -> list[Any]:
    """The run's force pulses: the rig file's own ``[[disturbance.pulse]]`` and the campaign's.

    Raises:
        ValueError: an invalid pulse.
    """
    from sim_backend.firmware import PulseDisturbance

    out = []
    rig_pulses = campaign.run_doc(spec).get("disturbance", {}).get("pulse", [])
    for p in [rig_pulses] if isinstance(rig_pulses, dict) else rig_pulses:
        out.append(
            PulseDisturbance(
                float(p["t_start_s"]),
                float(p["width_s"]),
                float(p["force_N"]),
                p.get("target", "cart"),
            )
        )
    pulse = campaign.run_pulse(spec)
    if pulse is not None:
        out.append(
            PulseDisturbance(
                float(pulse.t_start_s),
                float(pulse.width_s),
                float(pulse.force_N),
                pulse.target,  # type: ignore[arg-type]
            )
        )
    return out


def _weight_columns(names: Sequence[str]) -> list[str]:
    return [f"w{i}_{n}" for i in (1, 2, 3) for n in names]


def _metric_columns(campaign: Campaign) -> list[tuple[str, str]]:
    """(column, arrow type) of the metrics, in file order."""
    names = campaign.output_names
    cols: list[tuple[str, str]] = [("stable", "bool"), ("stop_kind", "str"), ("error", "str")]
    for group in campaign.metrics:
        if group == "rms_theta":
            cols += [(f"rms_{n}_rad", "float") for n in names[1:]]
        elif group == "weights":
            cols += [(c, "float") for c in _weight_columns(names)]
        elif group in ("cycles", "saturated_cycles"):
            cols.append((group, "int"))
        else:
            cols.append((group, "float"))
    return cols


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _run_metrics(
    campaign: Campaign,
    spec: RunSpec,
    summary: Any,
    stop_kind: str | None,
    feedback: list[dict[str, Any]],
    last_controller: dict[str, Any] | None,
) -> dict[str, Any]:
    names = campaign.output_names
    crit = campaign.stability
    t = np.asarray([m["t"] for m in feedback], dtype=np.float64)
    th = np.asarray([m["y"][1:] for m in feedback], dtype=np.float64).reshape(
        len(feedback), len(names) - 1
    )
    window = t >= campaign.duration_s - crit.window_s - 1e-9
    expected = max(1, round(campaign.duration_s / _period_s(campaign)))
    ran_out = stop_kind is None and summary.cycles >= expected
    stable = bool(
        ran_out and window.any() and float(np.max(np.abs(th[window]))) < crit.theta_max_rad
    )
    recovery: float | None = None
    pulse = campaign.run_pulse(spec)
    if stable and pulse is not None:
        ref = th[window].mean(axis=0)
        after = t >= pulse.t_start_s - 1e-9
        outside = np.any(np.abs(th - ref) >= crit.recovery_band_rad, axis=1) & after
        if outside.any():
            last = float(t[np.nonzero(outside)[0][-1]])
            recovery = last + _period_s(campaign) - pulse.t_start_s
        else:
            recovery = 0.0
    values: dict[str, Any] = {
        "max_abs_x_m": float(summary.max_abs_x_m),
        "final_x_m": _finite_or_none(float(summary.final_x_m)),
        "max_abs_theta_rad": float(np.max(np.abs(th))) if th.size else None,
        "recovery_time_s": recovery,
        "cycles": int(summary.cycles),
        "saturated_cycles": int(summary.saturated_cycles),
    }
    rms = tuple(summary.rms_theta_rad)
    for i, n in enumerate(names[1:]):
        values[f"rms_{n}_rad"] = float(rms[i]) if i < len(rms) else None
    weights = None
    if last_controller is not None:
        weights = last_controller.get("w_next", last_controller.get("w"))
    for i, row in enumerate(weights if weights is not None else [[None] * len(names)] * 3):
        for j, n in enumerate(names):
            v = row[j]
            values[f"w{i + 1}_{n}"] = None if v is None else _finite_or_none(float(v))
    values["stable"] = stable
    return values


def _period_s(campaign: Campaign) -> float:
    return float(campaign.rig_doc()["rig"]["period_s"])


def _row(campaign: Campaign, spec: RunSpec, metrics: Mapping[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {"run_id": spec.run_id, "seed": spec.seed}
    row.update(spec.values)
    for col, _ in _metric_columns(campaign):
        row[col] = metrics.get(col)
    return row


def _one_line(err: BaseException) -> str:
    text = str(err).splitlines()[0] if str(err) else ""
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _run_one(
    campaign: Campaign, spec: RunSpec, workdir: Path, keep_mcap: Path | None
) -> dict[str, Any]:
    from hil.control.loop import Interrupted
    from hil.run.runner import RunOptions, run_once
    from hil.runlog.mcap_read import read_run

    rig_path = workdir / "rig.toml"
    rig_path.write_text(toml_dumps(campaign.run_doc(spec)), encoding="utf-8")
    if keep_mcap is not None:
        keep_mcap.mkdir(parents=True, exist_ok=True)
        log_path = keep_mcap / f"run_{spec.run_id:06d}.mcap"
    else:
        log_path = workdir / "run.mcap"
    settings = campaign.run_settings(spec)
    try:
        opts = RunOptions(
            # A private bus per run: concurrent runs never share a kernel vcan0.
            backend="vcan:virtual",
            rig=str(rig_path),
            controller=settings["controller"],
            duration_s=campaign.duration_s,
            lockstep=True,
            log_path=log_path,
            initial_angle_rad=float(settings["initial_angle_rad"]),
            seed=spec.seed,
            eta=settings["eta"],
            eta_mode=settings["eta_mode"],
            gains=settings["gains"],
            sim_options={"disturbances": _pulses(campaign, spec)},
        )
        result = run_once(opts)
    except (HilError, ValueError) as err:
        # A sampled value the rig or the sim rejects is a result of the run, not a crash
        # of the campaign; the temp path is replaced so that the row is deterministic.
        message = _one_line(err).replace(str(rig_path), campaign.rig_label)
        return _row(
            campaign,
            spec,
            {"stable": False, "stop_kind": f"error:{type(err).__name__}", "error": message},
        )
    if isinstance(result.error, Interrupted):
        raise KeyboardInterrupt(str(result.error))
    summary = result.summary
    stop_kind = summary.stop_kind
    if stop_kind is None and result.error is not None:
        stop_kind = type(result.error).__name__
    runlog = read_run(log_path)
    controller_msgs = runlog.topic("/controller")
    metrics = _run_metrics(
        campaign,
        spec,
        summary,
        stop_kind,
        runlog.topic("/feedback"),
        controller_msgs[-1] if controller_msgs else None,
    )
    metrics["stop_kind"] = stop_kind
    metrics["error"] = None if result.error is None else _one_line(result.error)
    if keep_mcap is None:
        log_path.unlink(missing_ok=True)
    return _row(campaign, spec, metrics)


def run_batch(
    campaign: Campaign, run_ids: Sequence[int], keep_mcap: str | None = None
) -> list[dict[str, Any]]:
    """Run some runs of a campaign (the unit of work of a worker); one row per run.

    Each run is a lockstep simulation through :func:`hil.run.runner.run_once`; its MCAP log
    goes to a temporary directory (deleted) or to ``keep_mcap/run_NNNNNN.mcap``.

    Raises:
        KeyboardInterrupt: a run was interrupted (its row is not returned).
        HilError: an MCAP log cannot be read back.
    """
    keep = None if keep_mcap is None else Path(keep_mcap)
    rows = []
    with tempfile.TemporaryDirectory(prefix="hil-sweep-") as tmp:
        for run_id in run_ids:
            rows.append(_run_one(campaign, campaign.run_spec(int(run_id)), Path(tmp), keep))
    return rows


def plan_batches(run_ids: Sequence[int], batch_size: int) -> list[list[int]]:
    """Split run ids (in order) into batches of at most ``batch_size``.

    Raises:
        ValueError: ``batch_size < 1``.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    ids = list(run_ids)
    return [ids[i : i + batch_size] for i in range(0, len(ids), batch_size)]


# -- results ----------------------------------------------------------------------------


def _arrow_schema(campaign: Campaign) -> Any:
    pa = _require("pyarrow", "writing campaign results")
    types = {"float": pa.float64(), "int": pa.int64(), "str": pa.string(), "bool": pa.bool_()}
    fields = [pa.field("run_id", pa.int64(), nullable=False), pa.field("seed", pa.int64())]
    fields += [pa.field(p.name, types[p.dtype]) for p in campaign.parameters]
    fields += [pa.field(c, types[t]) for c, t in _metric_columns(campaign)]
    meta = {
        "format": FORMAT,
        "fingerprint": campaign.fingerprint(),
        "campaign": campaign.to_dict(),
    }
    return pa.schema(fields, metadata={_META_KEY: json.dumps(meta, sort_keys=True).encode()})


def results_table(campaign: Campaign, rows: Iterable[Mapping[str, Any]]) -> Any:
    """The ``pyarrow.Table`` of some rows: fixed schema, sorted by ``run_id``, one row per id.

    Raises:
        HilError: pyarrow is not installed; ValueError: a duplicated ``run_id``.
    """
    pa = _require("pyarrow", "writing campaign results")
    by_id: dict[int, Mapping[str, Any]] = {}
    for row in rows:
        rid = int(row["run_id"])
        if rid in by_id:
            raise ValueError(f"run_id {rid} appears twice")
        by_id[rid] = row
    ordered = [dict(by_id[k]) for k in sorted(by_id)]
    return pa.Table.from_pylist(ordered, schema=_arrow_schema(campaign))


def _write_atomic(table: Any, path: Path) -> None:
    pq = _require("pyarrow.parquet", "writing campaign results")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_results(path: str | os.PathLike[str]) -> tuple[Any, dict[str, Any]]:
    """Read a results file: ``(pyarrow.Table, metadata)`` where the metadata holds
    ``format``, ``fingerprint`` and ``campaign`` (see :meth:`Campaign.to_dict`).

    Raises:
        ConfigError: not a results file of this tool, or unreadable.
    """
    pq = _require("pyarrow.parquet", "reading campaign results")
    pa = _require("pyarrow", "reading campaign results")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as err:
        raise ConfigError(f"cannot read results file {path}: {err}") from err
    raw = (table.schema.metadata or {}).get(_META_KEY)
    if raw is None:
        raise ConfigError(f"{path} is not a results file of hil sweep")
    meta: dict[str, Any] = json.loads(raw)
    if meta.get("format") != FORMAT:
        raise ConfigError(f"{path}: unsupported results format {meta.get('format')!r}")
    return table, meta


# -- execution --------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepOutcome:
    """What :func:`run_campaign` did.

    Attributes:
        table: the full results (``pyarrow.Table``), sorted by ``run_id``.
        path: the results file.
        n_total: runs in the campaign.
        n_skipped: runs already in the file (``resume``).
        n_run: runs executed now.
        executor: ``"inline"``, ``"process-pool(N)"``, ``"dask(ADDRESS)"`` or
            ``"nothing to run"``.
    """

    table: Any
    path: Path
    n_total: int
    n_skipped: int
    n_run: int
    executor: str


SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}
"""Environment of local pool workers (unless already set), as Dask's nanny sets it."""


@contextmanager
def worker_environment() -> Iterator[None]:
    """Within the block, processes spawned get :data:`SINGLE_THREAD_ENV` (variables the
    user has set are kept); ``os.environ`` is restored afterwards.

    A run is single-threaded, but OpenBLAS starts a thread per core for the LQR design
    and lets it spin after each call: with one worker per core those threads take about
    half of the CPU (measured: 2 workers on 2 cores 1.2x faster than 1 instead of 1.9x).
    BLAS reads these variables once, when it is loaded, hence at spawn time.
    """
    added = {k: v for k, v in SINGLE_THREAD_ENV.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for key in added:
            os.environ.pop(key, None)


def _init_pool_worker(log_level: int) -> None:
    # Ctrl-C is the parent's business: it stops submitting and collects the batches in
    # flight, so workers must not die of the SIGINT the terminal sends the whole group.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=log_level, format="%(levelname)s %(name)s: %(message)s")


def _remove_stale_temps(path: Path) -> None:
    for stale in path.parent.glob(f".{path.name}.tmp-*"):
        log.info("removing %s left by a killed sweep", stale)
        stale.unlink(missing_ok=True)


def run_campaign(
    campaign: Campaign,
    out: str | os.PathLike[str],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    batch_size: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    keep_mcap: str | os.PathLike[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
    worker_log_level: int = logging.ERROR,
) -> SweepOutcome:
    """Run a campaign and write its results to ``out`` (Parquet), after every batch.

    Args:
        campaign: the parsed campaign.
        out: results file.
        scheduler: a Dask scheduler address (``tcp://host:8786``): one task per batch on
            its workers (which must be able to import hil). None: run locally.
        workers: local processes (default: all cores); 1 runs in this process.
        batch_size: runs per task (default: the campaign's).
        resume: keep the runs already in ``out`` and run only the missing ones.
        overwrite: replace an existing ``out`` instead of refusing.
        keep_mcap: keep each run's MCAP log in this directory (on the worker's host).
        progress: called as ``progress(done, total)`` after each batch (runs).
        worker_log_level: logging level of local pool workers.

    Raises:
        ConfigError: ``out`` exists (without ``resume``/``overwrite``) or belongs to
            another campaign.
        BackendUnavailable: the Dask scheduler cannot be reached.
        HilError: a missing optional dependency, or a batch that failed.
        KeyboardInterrupt: after the batches in flight were collected and written.
    """
    path = Path(out)
    size = batch_size if batch_size is not None else campaign.batch_size
    if size < 1:
        raise ConfigError(f"batch size must be >= 1, got {size}")
    _require("pyarrow.parquet", "writing campaign results")
    rows: dict[int, dict[str, Any]] = {}
    _remove_stale_temps(path)
    if path.exists():
        if resume:
            table, meta = read_results(path)
            if meta.get("fingerprint") != campaign.fingerprint():
                raise ConfigError(
                    f"{path} holds the results of a different campaign (or rig); "
                    "use another --out, or --force to start again"
                )
            for r in table.to_pylist():
                rows[int(r["run_id"])] = r
        elif not overwrite:
            raise ConfigError(
                f"{path} exists: use --resume to continue it or --force to replace it"
            )
    n_total = campaign.n_runs
    bad = [rid for rid in rows if not 0 <= rid < n_total]
    if bad:
        raise ConfigError(f"{path}: run_id {bad[0]} is not part of this campaign")
    n_skipped = len(rows)
    pending = [i for i in range(n_total) if i not in rows]
    batches = plan_batches(pending, size)
    keep = None if keep_mcap is None else str(keep_mcap)
    path.parent.mkdir(parents=True, exist_ok=True)

    def done(batch_rows: list[dict[str, Any]]) -> None:
        for r in batch_rows:
            rows[int(r["run_id"])] = r
        _write_atomic(results_table(campaign, rows.values()), path)
        if progress is not None:
            progress(len(rows), n_total)

    if progress is not None:
        progress(len(rows), n_total)
    if not batches:
        executor = "nothing to run"
    elif scheduler:
        executor = f"dask({scheduler})"
        _run_dask(campaign, batches, scheduler, keep, done)
    else:
        n_workers = max(1, min(workers or os.cpu_count() or 1, len(batches) or 1))
        if n_workers == 1:
            executor = "inline"
            for batch in batches:
                done(run_batch(campaign, batch, keep))
        else:
            executor = f"process-pool({n_workers})"
            _run_pool(campaign, batches, n_workers, keep, done, worker_log_level)
    if not batches and not path.exists():
        _write_atomic(results_table(campaign, rows.values()), path)
    table = results_table(campaign, rows.values())
    return SweepOutcome(
        table=table,
        path=path,
        n_total=n_total,
        n_skipped=n_skipped,
        n_run=len(pending),
        executor=executor,
    )


def _batch_failed(err: BaseException) -> HilError:
    if isinstance(err, HilError):
        return err
    return HilError(f"a batch failed: {_one_line(err)}")


def _run_pool(
    campaign: Campaign,
    batches: list[list[int]],
    n_workers: int,
    keep: str | None,
    done: Callable[[list[dict[str, Any]]], None],
    log_level: int,
) -> None:
    # spawn: a forked child of a process with threads (rich's refresher, Dask's loop)
    # can inherit a held lock and hang.
    ctx = multiprocessing.get_context("spawn")
    pool = cf.ProcessPoolExecutor(
        max_workers=n_workers, mp_context=ctx, initializer=_init_pool_worker, initargs=(log_level,)
    )
    # With spawn the pool starts its processes on demand, inside submit(): all of them
    # are started by the end of this loop (there are at least n_workers batches).
    with worker_environment():
        futures = [pool.submit(run_batch, campaign, b, keep) for b in batches]
    try:
        for fut in cf.as_completed(futures):
            try:
                batch_rows = fut.result()
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as err:
                raise _batch_failed(err) from err
            done(batch_rows)
    except KeyboardInterrupt:
        log.warning("interrupted: collecting the batches in flight")
        for f in futures:
            f.cancel()
        for f in futures:
            if not f.cancelled():
                try:
                    done(f.result())
                except Exception as err:  # the interrupt wins; a failed batch is redone
                    log.warning("a batch in flight failed: %s", _one_line(err))
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_dask(
    campaign: Campaign,
    batches: list[list[int]],
    address: str,
    keep: str | None,
    done: Callable[[list[dict[str, Any]]], None],
) -> None:
    distributed = _require("distributed", "--scheduler")
    try:
        client = distributed.Client(address, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError) as err:
        raise BackendUnavailable(
            f"cannot reach the Dask scheduler at {address}: {_one_line(err)}"
        ) from err
    try:
        futures = [client.submit(run_batch, campaign, b, keep, pure=False) for b in batches]
        try:
            for fut in distributed.as_completed(futures, loop=client.loop):
                try:
                    batch_rows = fut.result()
                except (KeyboardInterrupt, SystemExit):
                    raise
                except Exception as err:
                    raise _batch_failed(err) from err
                done(batch_rows)
        except BaseException:
            client.cancel(futures)
            raise
    finally:
        client.close()


# -- summary and stability map ----------------------------------------------------------


@dataclass(frozen=True)
class BinSummary:
    """Stable fraction of the runs in one bin of one parameter.

    Attributes:
        parameter: parameter name ("" for the whole campaign).
        label: the value (discrete parameters) or ``[lo, hi)`` range.
        runs: runs in the bin.
        stable: stable runs in the bin.
    """

    parameter: str
    label: str
    runs: int
    stable: int

    @property
    def fraction(self) -> float:
        """Stable fraction (NaN for an empty bin)."""
        return self.stable / self.runs if self.runs else math.nan


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _bin_edges(values: np.ndarray, n_bins: int, log_scale: bool) -> np.ndarray:
    lo, hi = float(values.min()), float(values.max())
    if log_scale and lo > 0:
        return np.geomspace(lo, hi if hi > lo else lo * 1.0001, n_bins + 1)
    return np.linspace(lo, hi if hi > lo else lo + 1e-12, n_bins + 1)


def _bins(spec: ParameterSpec, column: list[Any], n_bins: int) -> tuple[list[str], list[int]]:
    """(bin labels, bin index of every row)."""
    if spec.discrete:
        levels = list(spec.values)
        index = {v: i for i, v in enumerate(levels)}
        return [_fmt(v) for v in levels], [index[v] for v in column]
    values = np.asarray(column, dtype=np.float64)
    edges = _bin_edges(values, n_bins, spec.log_scale)
    idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, n_bins - 1)
    labels = [
        f"[{_fmt(float(edges[i]))}, {_fmt(float(edges[i + 1]))}{']' if i == n_bins - 1 else ')'}"
        for i in range(n_bins)
    ]
    return labels, [int(i) for i in idx]


def stability_summary(campaign: Campaign, table: Any, n_bins: int = 5) -> list[BinSummary]:
    """Stable fraction overall (first row, ``parameter=""``) and per bin of every parameter.

    Grid and choice parameters get one bin per value; continuous ones ``n_bins``
    equal-width bins (log-width for loguniform) between the smallest and largest value.
    """
    stable = [bool(v) for v in table.column("stable").to_pylist()]
    out = [BinSummary("", "all runs", len(stable), sum(stable))]
    if not stable:
        return out
    for spec in campaign.parameters:
        labels, idx = _bins(spec, table.column(spec.name).to_pylist(), n_bins)
        runs = [0] * len(labels)
        ok = [0] * len(labels)
        for i, s in zip(idx, stable, strict=True):
            runs[i] += 1
            ok[i] += int(s)
        out += [
            BinSummary(spec.name, lab, n, k) for lab, n, k in zip(labels, runs, ok, strict=True)
        ]
    return out


def stop_kind_counts(table: Any) -> dict[str, int]:
    """How many runs ended each way (``"completed"`` for no trip), most frequent first."""
    counts: dict[str, int] = {}
    for v in table.column("stop_kind").to_pylist():
        key = v or "completed"
        counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def plot_stability_map(
    campaign: Campaign,
    table: Any,
    path: str | os.PathLike[str],
    *,
    x: str | None = None,
    y: str | None = None,
    n_bins: int = 8,
) -> Path:
    """Write a PNG heat map of the stable fraction over two parameters.

    Axes default to ``[plot]`` x/y, else the first two parameters. Grid and choice
    parameters get one cell per value; continuous ones ``n_bins`` bins.

    Raises:
        ConfigError: fewer than two parameters, or an unknown axis.
        HilError: matplotlib is not installed.
    """
    _require("matplotlib", "--plot")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    specs = {p.name: p for p in campaign.parameters}
    xs = x or campaign.plot_x or (campaign.parameters[0].name if campaign.parameters else None)
    ys = y or campaign.plot_y
    if ys is None:
        ys = next((p.name for p in campaign.parameters if p.name != xs), None)
    if xs not in specs or ys not in specs or xs == ys:
        raise ConfigError("a stability map needs two different parameters of the campaign")
    stable = np.asarray([bool(v) for v in table.column("stable").to_pylist()])
    xl, xi = _bins(specs[xs], table.column(xs).to_pylist(), n_bins)
    yl, yi = _bins(specs[ys], table.column(ys).to_pylist(), n_bins)
    runs = np.zeros((len(yl), len(xl)), dtype=np.int64)
    ok = np.zeros_like(runs)
    for i, j, s in zip(yi, xi, stable, strict=True):
        runs[i, j] += 1
        ok[i, j] += int(s)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(runs > 0, ok / np.maximum(runs, 1), np.nan)

    fig = Figure(figsize=(max(4.5, 1.8 + 0.8 * len(xl)), max(3.5, 1.4 + 0.5 * len(yl))), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    image = ax.imshow(
        np.ma.masked_invalid(frac), origin="lower", cmap="RdYlGn", vmin=0, vmax=1, aspect="auto"
    )
    for i in range(len(yl)):
        for j in range(len(xl)):
            if runs[i, j]:
                ax.text(j, i, f"{ok[i, j]}/{runs[i, j]}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(xl)), xl, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(yl)), yl, fontsize=8)
    ax.set_xlabel(xs)
    ax.set_ylabel(ys)
    ax.set_title(f"{campaign.name}: stable fraction ({len(stable)} runs)", fontsize=10)
    fig.colorbar(image, ax=ax, label="stable fraction")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, metadata={"Software": None})
    return out

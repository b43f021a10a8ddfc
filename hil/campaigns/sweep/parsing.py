"""Reading and checking a campaign file (TOML, schema in ``docs/campaigns.md``).

Holds :func:`load_campaign` and :func:`parse_campaign`, which turn the file into a
:class:`~hil.campaigns.sweep.campaign.Campaign` or raise one
:class:`~hil.errors.ConfigError` naming the table and key: unknown keys, bad values,
parameters that name nothing in the rig, and a first run that cannot be configured (it
is dry-run here, so that a bad campaign fails at once rather than on every worker).
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Mapping, MutableMapping
from pathlib import Path
from typing import Any

import numpy as np

from hil.campaigns.sweep import checks
from hil.campaigns.sweep.campaign import (
    CONTROLLER_OPTIONS,
    METRICS,
    PULSE_KEYS,
    Campaign,
    PulseSpec,
    StabilityCriteria,
    is_rig_path,
    resolve,
    run_pulses,
)
from hil.campaigns.sweep.sampling import (
    DISTRIBUTIONS,
    INT_PARAMETER_MAX,
    DType,
    ParameterSpec,
    Scalar,
    check_column_name,
)
from hil.errors import ConfigError
from hil.rig.config import PRESETS, load_rig, parse_rig

__all__ = ["load_campaign", "parse_campaign"]

_STR_CHOICES: dict[str, tuple[str, ...]] = {
    "controller.eta_mode": ("fixed", "adaptive"),
    "controller.gains": ("designed", "paper"),
    "controller.name": ("lqr", "pidnnc"),
    "disturbance.target": ("cart", "pole"),
}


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
    if not is_rig_path(name):
        return "float"
    container, key = resolve(base_doc, name, where)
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


def _int_range(value: float, where: str) -> float:
    """``value`` if it is within the range of an integer parameter.

    Raises:
        ConfigError: ``|value| > INT_PARAMETER_MAX``.
    """
    if abs(value) > INT_PARAMETER_MAX:
        raise ConfigError(
            f"{where}: {value!r} is beyond +-2**53 ({INT_PARAMETER_MAX:,}), the range of an "
            "integer parameter"
        )
    return value


def _finite_range(low: float, high: float, where: str) -> None:
    """``high - low`` fits a float (a uniform draw or a linear grid needs the difference).

    Raises:
        ConfigError: the difference overflows.
    """
    if not math.isfinite(high - low):
        raise ConfigError(f"{where}: high - low overflows a float; narrow the range")


def _parse_parameter(
    t: Any, where: str, base_doc: Mapping[str, Any], has_pulse: bool
) -> ParameterSpec:
    if not isinstance(t, Mapping):
        raise ConfigError(f"{where}: expected a table ([[parameter]]), got {t!r}")
    checks.check_keys(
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
    check_column_name(name, where)
    # controller.NAME.KEY: a setting of the campaign's controller (a rig path)
    if name.startswith("controller.") and name not in CONTROLLER_OPTIONS and name.count(".") < 2:
        raise ConfigError(
            f"{where}: controller parameters are {', '.join(CONTROLLER_OPTIONS)} and "
            "controller.NAME.KEY (a setting of the controller); other PIDNNC settings are "
            "rig paths (pidnnc.KEY)"
        )
    if name.startswith("disturbance.") and not is_rig_path(name) and not has_pulse:
        raise ConfigError(f"{where}: varies the pulse, but the campaign has no [disturbance]")
    dtype = _target_dtype(name, base_doc, where)
    if "integer" in t:
        if not isinstance(t["integer"], bool):
            raise ConfigError(f"{where}.integer: expected true or false")
        if dtype in ("int", "float"):
            dtype = "int" if t["integer"] else "float"
    dist = t.get("distribution")
    values_raw = t.get("values")
    spacing = checks.string(t, "spacing", where, "linear")
    if spacing not in ("linear", "log"):
        raise ConfigError(f"{where}.spacing must be 'linear' or 'log'")

    def cast_values(raw: Any) -> tuple[Scalar, ...]:
        if not isinstance(raw, list) or not raw:
            raise ConfigError(f"{where}.values: expected a non-empty array")
        if len(raw) > checks.MAX_GRID_POINTS:
            raise ConfigError(
                f"{where}.values: {len(raw):,} values, more than the "
                f"{checks.MAX_GRID_POINTS:,} a parameter may have"
            )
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
                if dtype == "int":
                    out.append(round(_int_range(v, f"{where}.values")))
                else:
                    out.append(float(v))
        return tuple(out)

    if dist is None:
        checks.check_keys(t, ("name", "values", "low", "high", "num", "spacing", "integer"), where)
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
        low, high = checks.number(t, "low", where), checks.number(t, "high", where)
        # Before linspace allocates: num = 10**11 asked for 745 GiB.
        num = checks.integer(t, "num", where, 0, 1, checks.MAX_GRID_POINTS)
        if dtype == "int":
            _int_range(low, f"{where}.low")
            _int_range(high, f"{where}.high")
        if spacing == "log":
            if low <= 0 or high <= 0:
                raise ConfigError(f"{where}: a log grid needs low, high > 0")
            points = np.geomspace(low, high, num)
        else:
            _finite_range(low, high, where)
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
        checks.check_keys(t, ("name", "distribution", "values", "weights", "integer"), where)
        values = cast_values(values_raw)
        weights: tuple[float, ...] | None = None
        if "weights" in t:
            raw_w = t["weights"]
            if not isinstance(raw_w, list) or len(raw_w) != len(values):
                raise ConfigError(f"{where}.weights: expected {len(values)} numbers")
            weights = tuple(checks.number({"w": w}, "w", f"{where}.weights") for w in raw_w)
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
        checks.check_keys(t, ("name", "distribution", "low", "high", "integer"), where)
        low, high = checks.number(t, "low", where), checks.number(t, "high", where)
        if not low < high:
            raise ConfigError(f"{where}: need low < high")
        if dist == "loguniform" and low <= 0:
            raise ConfigError(f"{where}: loguniform needs low > 0")
        if dist == "uniform":
            _finite_range(low, high, where)
        if dtype == "int":
            _int_range(low, f"{where}.low")
            _int_range(high, f"{where}.high")
        return ParameterSpec(
            name=name,
            kind="random",
            dtype=dtype,
            distribution=dist,
            low=low,
            high=high,
            log_scale=dist == "loguniform",
        )
    checks.check_keys(t, ("name", "distribution", "mean", "std", "low", "high", "integer"), where)
    std = checks.number(t, "std", where)
    if std <= 0:
        raise ConfigError(f"{where}.std must be > 0")
    low_n, high_n = checks.opt_number(t, "low", where), checks.opt_number(t, "high", where)
    if low_n is not None and high_n is not None and not low_n < high_n:
        raise ConfigError(f"{where}: need low < high")
    mean = checks.number(t, "mean", where)
    if dtype == "int":
        for key, value in (("mean", mean), ("low", low_n), ("high", high_n)):
            if value is not None:
                _int_range(value, f"{where}.{key}")
    spec = ParameterSpec(
        name=name,
        kind="random",
        dtype=dtype,
        distribution=dist,
        mean=mean,
        std=std,
        low=low_n,
        high=high_n,
    )
    lo, hi = spec.normal_bounds()
    mass = checks.normal_mass(mean, std, lo, hi)
    if mass < checks.NORMAL_MIN_MASS:
        # Draws are redrawn until they fall in the bounds: with this little mass there,
        # every run would spin (or, after the tries, fail) in a worker.
        raise ConfigError(
            f"{where}: normal(mean={mean:g}, std={std:g}) puts {mass:.2g} of its probability "
            f"in [{lo:g}, {hi:g}], less than the {checks.NORMAL_MIN_MASS:g} needed; widen "
            "low/high or move the mean"
        )
    return spec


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
        ConfigError: an unknown key, a bad value, a value beyond the bounds of
            :mod:`~hil.campaigns.sweep.checks` (runs, grid points, 64-bit integers, finite
            numbers, a truncated normal with too little mass), a parameter that names
            nothing in the rig, or a first run that cannot be configured.
    """
    checks.check_keys(
        doc, ("campaign", "base", "set", "disturbance", "stability", "parameter", "plot"), source
    )
    checks.check_numbers(doc, source)
    camp = doc.get("campaign", {})
    base = doc.get("base", {})
    if not isinstance(camp, Mapping) or not isinstance(base, Mapping):
        raise ConfigError(f"{source}: [campaign] and [base] must be tables")
    w = f"{source} [campaign]"
    checks.check_keys(camp, ("name", "seed", "runs", "batch_size", "metrics"), w)
    seed = checks.integer(camp, "seed", w, 0, 0)
    batch_size = checks.integer(camp, "batch_size", w, 8, 1)
    metrics_raw = camp.get("metrics", list(METRICS))
    if not isinstance(metrics_raw, list) or any(m not in METRICS for m in metrics_raw):
        raise ConfigError(f"{w}.metrics: a list of {', '.join(METRICS)}")
    metrics = tuple(m for m in METRICS if m in metrics_raw)

    wb = f"{source} [base]"
    checks.check_keys(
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
    rig_name = checks.string(base, "rig", wb, "single")
    design = checks.string(base, "design", wb, "nominal")
    if design not in ("nominal", "sampled"):
        raise ConfigError(f"{wb}.design must be 'nominal' or 'sampled'")
    rig_label, rig_doc = _load_base_rig(rig_name, base_dir)
    if design == "nominal" and not rig_doc.get("model"):
        # Freeze the design: the controller is designed on the base plant, so varying
        # plant.* tests robustness instead of redesigning for every sample.
        rig_doc["model"] = json.loads(json.dumps(rig_doc["plant"]))

    controller = _prepare_controller(
        checks.string(base, "controller", wb, "pidnnc"), rig_doc, base_dir
    )

    set_table = doc.get("set", {})
    if not isinstance(set_table, Mapping):
        raise ConfigError(f"{source}: [set] must be a table")
    for path, value in _flatten(set_table):
        if not is_rig_path(path):
            raise ConfigError(f"{source} [set] {path}: use [base] or [disturbance] for it")
        container, key = resolve(rig_doc, path, f"{source} [set]")
        container[key] = value

    pulse: PulseSpec | None = None
    if "disturbance" in doc:
        d = doc["disturbance"]
        wd = f"{source} [disturbance]"
        if not isinstance(d, Mapping):
            raise ConfigError(f"{wd} must be a table")
        checks.check_keys(d, PULSE_KEYS, wd)
        target = checks.string(d, "target", wd, "cart")
        if target not in ("cart", "pole"):
            raise ConfigError(f"{wd}.target must be 'cart' or 'pole'")
        pulse = PulseSpec(
            t_start_s=checks.in_range(
                checks.number(d, "t_start_s", wd), "disturbance.t_start_s", f"{wd}.t_start_s"
            ),
            width_s=checks.in_range(
                checks.number(d, "width_s", wd), "disturbance.width_s", f"{wd}.width_s"
            ),
            force_N=checks.in_range(
                checks.number(d, "force_N", wd), "disturbance.force_N", f"{wd}.force_N"
            ),
            target=target,
        )

    st = doc.get("stability", {})
    ws = f"{source} [stability]"
    if not isinstance(st, Mapping):
        raise ConfigError(f"{ws} must be a table")
    checks.check_keys(st, ("window_s", "theta_max_rad", "recovery_band_rad"), ws)
    stability = StabilityCriteria(
        **{
            key: checks.in_range(
                checks.number(st, key, ws, dflt), f"stability.{key}", f"{ws}.{key}"
            )
            for key, dflt in (
                ("window_s", 0.5),
                ("theta_max_rad", 0.05),
                ("recovery_band_rad", 0.02),
            )
        }
    )

    raw_params = doc.get("parameter", [])
    if not isinstance(raw_params, list):
        raise ConfigError(f"{source}: parameters are [[parameter]] tables")
    params = tuple(
        checks.check_parameter_range(
            _parse_parameter(t, f"{source} [[parameter]] #{i}", rig_doc, pulse is not None),
            f"{source} [[parameter]] #{i} ({t.get('name') if isinstance(t, Mapping) else t})",
        )
        for i, t in enumerate(raw_params)
    )
    names = [p.name for p in params]
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: a parameter is listed twice")

    has_grid = any(p.kind == "grid" for p in params)
    if "runs" not in camp and not has_grid:
        raise ConfigError(f"{w}: 'runs' is required when no parameter is a grid")
    runs = checks.integer(camp, "runs", w, 1, 1, checks.MAX_RUNS)
    grid_shape = [len(p.values) for p in params if p.kind == "grid"]
    n_runs = math.prod(grid_shape) * runs
    if n_runs > checks.MAX_RUNS:
        # Before anything is planned: the run ids of 10**12 runs took 24 GB.
        points = " x ".join(f"{n:,}" for n in grid_shape)
        raise ConfigError(
            f"{w}.runs: {points} grid points x {runs:,} runs = {n_runs:,} runs, more than the "
            f"{checks.MAX_RUNS:,} a campaign may have; split it into campaigns with different "
            "seeds"
        )

    plot = doc.get("plot", {})
    wp = f"{source} [plot]"
    if not isinstance(plot, Mapping):
        raise ConfigError(f"{wp} must be a table")
    checks.check_keys(plot, ("x", "y"), wp)
    for axis in ("x", "y"):
        if axis in plot and plot[axis] not in names:
            raise ConfigError(f"{wp}.{axis}: {plot[axis]!r} is not a parameter")

    eta = checks.opt_number(base, "eta", wb)
    if eta is not None:
        checks.in_range(eta, "controller.eta", f"{wb}.eta")
    eta_mode = base.get("eta_mode")
    if eta_mode is not None and eta_mode not in ("fixed", "adaptive"):
        raise ConfigError(f"{wb}.eta_mode must be 'fixed' or 'adaptive'")
    duration_s = checks.number(base, "duration_s", wb, 3.0)
    if duration_s <= 0:  # the upper bound: MAX_RUN_CYCLES, below (tighter than a day)
        raise ConfigError(f"{wb}.duration_s must be > 0")
    period_s = float(rig_doc["rig"]["period_s"])
    if duration_s / period_s > checks.MAX_RUN_CYCLES:
        raise ConfigError(
            f"{wb}.duration_s: {duration_s:g} s is {duration_s / period_s:,.0f} control "
            f"cycles of {period_s:g} s, more than the {checks.MAX_RUN_CYCLES:,} a run may have"
        )
    campaign = Campaign(
        name=checks.string(camp, "name", w, Path(source).stem),
        seed=seed,
        rig_label=rig_label,
        rig_json=json.dumps(rig_doc, sort_keys=True),
        controller=controller,
        gains=checks.string(base, "gains", wb, "designed"),
        eta=eta,
        eta_mode=eta_mode,
        duration_s=duration_s,
        initial_angle_rad=checks.in_range(
            checks.number(base, "initial_angle_rad", wb, 0.05),
            "initial_angle_rad",
            f"{wb}.initial_angle_rad",
        ),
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


def _prepare_controller(ref: str, rig_doc: MutableMapping[str, Any], base_dir: Path | None) -> str:
    """A controller of one's own (``[base] controller = "FILE.py:Class"``): its
    reference made absolute (every worker loads it by that path), after adding its
    declared settings' defaults to ``rig_doc``'s ``[controller.<name>]`` (keys already
    there are kept), so that ``[[parameter]]`` and ``[set]`` vary them as
    ``controller.<name>.<key>`` like any other rig value.

    Raises:
        ConfigError: the controller cannot be resolved (one line).
    """
    from hil.control.controllers.plugin import Plugin

    plugin = Plugin.load(ref, base_dir=base_dir, where="[base] controller")
    if plugin.builtin:
        return ref  # their settings are [base]'s gains, eta and eta_mode, as before
    ref = plugin.resolved.ref
    table = rig_doc.setdefault("controller", {}).setdefault(plugin.name, {})
    for key, spec in plugin.settings.items():
        value = getattr(spec, "default", None)
        if value is not None and key not in table:
            table[key] = list(value) if isinstance(value, tuple) else value
    if not table:
        del rig_doc["controller"][plugin.name]
        if not rig_doc["controller"]:
            del rig_doc["controller"]
    return ref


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
    except ValueError as err:  # an integer of more than 4300 digits
        raise ConfigError(f"{p}: invalid TOML: {str(err).split(';')[0]}") from err
    return parse_campaign(doc, str(p), p.parent)


def _dry_run(campaign: Campaign, run_id: int) -> None:
    """Configure (not run) one run: rig, sim parameters, pulse and controller."""
    from hil.control.controllers.plugin import build
    from hil.rig.backends import sim_params

    spec = campaign.run_spec(run_id)
    where = f"{campaign.source}: run {run_id}"
    try:
        rig = parse_rig(campaign.run_doc(spec), campaign.rig_label)
        sim_params(rig)
        run_pulses(campaign, spec)
        s = campaign.run_settings(spec)
        build(s["controller"], rig, eta=s["eta"], eta_mode=s["eta_mode"], gains=s["gains"])
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from err
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{where}: {err}") from err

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
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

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
from hil.campaigns.sweep.sampling import DISTRIBUTIONS, DType, ParameterSpec, Scalar
from hil.errors import ConfigError
from hil.rig.config import PRESETS, load_rig, parse_rig

__all__ = ["load_campaign", "parse_campaign"]

_STR_CHOICES: dict[str, tuple[str, ...]] = {
    "controller.eta_mode": ("fixed", "adaptive"),
    "controller.gains": ("designed", "paper"),
    "controller.name": ("lqr", "pidnnc"),
    "disturbance.target": ("cart", "pole"),
}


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
    if name.startswith("controller.") and name not in CONTROLLER_OPTIONS:
        raise ConfigError(
            f"{where}: controller parameters are {', '.join(CONTROLLER_OPTIONS)}; other "
            "PIDNNC settings are rig paths (pidnnc.KEY)"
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
        _check_keys(d, PULSE_KEYS, wd)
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
        run_pulses(campaign, spec)
        s = campaign.run_settings(spec)
        build_controller(
            s["controller"], rig, eta=s["eta"], eta_mode=s["eta_mode"], gains=s["gains"]
        )
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from err
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{where}: {err}") from err

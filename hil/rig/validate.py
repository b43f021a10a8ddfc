"""Validation of a parsed rig document: the walk over :data:`hil.rig.schema.RIG_SCHEMA`
and the checks of the keys that constrain each other (one place for every rule).

Raises :class:`~hil.rig.specs.RigFileError` (exit code 2), one line naming the table and key.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from hil.rig.schema import (
    RIG_SCHEMA,
    default,
    spec_at,
)
from hil.rig.specs import (
    Array,
    RigFileError,
    Spec,
    Table,
    Tables,
    _fmt,
    _show,
    suggest,
)

# --- the walk -----------------------------------------------------------------------------


def _all_keys() -> Iterator[tuple[str, str]]:
    """(table label, key) of every key in the schema."""

    def walk(spec: Spec, name: str, array: bool) -> Iterator[tuple[str, str]]:
        if isinstance(spec, Tables) and spec.table is not None:
            yield from walk(spec.table, name, True)
        elif isinstance(spec, Table):
            for key, sub in spec.keys.items():
                if isinstance(sub, Table | Tables):
                    yield from walk(sub, f"{name}.{key}" if name else key, False)
                elif name:
                    yield (f"[[{name}]]" if array else f"[{name}]", key)

    yield from walk(RIG_SCHEMA, "", False)


@dataclass
class _Walker:
    """Checks a rig document against the schema; ``fail`` makes the error to raise, one
    line naming ``source`` (the file or the preset)."""

    source: str
    errors: list[RigFileError] = field(default_factory=list)

    def fail(self, where: str, problem: str, *paths: tuple[Any, ...]) -> RigFileError:
        return RigFileError(self.source, where, problem, paths)

    def root(self, doc: Any) -> None:
        if not isinstance(doc, Mapping):
            raise self.fail("", f"a rig file must be a TOML table, got {_show(doc)}", ())
        for name, value in doc.items():
            if name in RIG_SCHEMA.keys:
                continue
            hint = suggest(name, RIG_SCHEMA.keys, "[{}]")
            if not hint:
                import difflib  # only for a bad name (specs.suggest says why)

                keys: dict[str, str] = {}
                for label, key in _all_keys():
                    keys.setdefault(key, label)
                close = difflib.get_close_matches(name, list(keys), n=1, cutoff=0.6)
                if close:
                    hint = f" (did you mean {close[0]!r} in {keys[close[0]]}?)"
            what = "table" if isinstance(value, Mapping | list) else "key"
            shown = f"[{name}]" if what == "table" else repr(name)
            raise self.fail("", f"unknown {what} {shown} at the top level{hint}", (name,))
        for name, spec in RIG_SCHEMA.keys.items():
            self._value(spec, doc.get(name), name, (name,), name, top=True, present=name in doc)

    def _value(
        self,
        spec: Spec,
        value: Any,
        where: str,
        path: tuple[Any, ...],
        tname: str,
        *,
        top: bool = False,
        present: bool = True,
    ) -> None:
        if not present:
            if spec.required:
                label = f"[[{tname}]]" if isinstance(spec, Tables) else f"[{tname}]"
                raise self.fail("", f"missing the table {label}", path)
            return
        if isinstance(spec, Table):
            self._table(spec, value, f"[{tname}]", path, tname)
        elif isinstance(spec, Tables):
            self._tables(spec, value, path, tname)
        elif isinstance(spec, Array):
            self._array(spec, value, where, path)
        else:
            problem = spec.problem(value)
            if problem is not None:
                raise self.fail(where, problem, path)

    def _table(
        self, spec: Table, value: Any, label: str, path: tuple[Any, ...], tname: str
    ) -> None:
        if not isinstance(value, Mapping):
            raise self.fail(label, f"must be a table, got {_show(value)}", path)
        for key in value:
            if key not in spec.keys:
                if spec.open_tables and isinstance(value[key], Mapping):
                    continue  # checked by its owner (check_settings)
                raise self.fail(
                    label, f"has no key {key!r}{suggest(str(key), spec.keys)}", (*path, key)
                )
        for key, sub in spec.keys.items():
            here = (*path, key)
            where = f"{label} {key}".strip()
            if key not in value:
                if isinstance(sub, Table | Tables):
                    self._value(sub, None, where, here, f"{tname}.{key}", present=False)
                elif sub.required:
                    raise self.fail(label, f"is missing the key {key!r}", here)
                continue
            if isinstance(sub, Table):
                self._table(sub, value[key], f"[{tname}.{key}]", here, f"{tname}.{key}")
            elif isinstance(sub, Tables):
                self._tables(sub, value[key], here, f"{tname}.{key}")
            else:
                self._value(sub, value[key], where, here, tname)

    def _tables(self, spec: Tables, value: Any, path: tuple[Any, ...], tname: str) -> None:
        label = f"[[{tname}]]"
        if spec.single_ok and isinstance(value, Mapping):
            value = [value]
        if not isinstance(value, list | tuple) or not all(isinstance(v, Mapping) for v in value):
            raise self.fail(label, f"must be an array of tables, got {_show(value)}", path)
        if not spec.min_len <= len(value) <= spec.max_len:
            raise self.fail(
                label,
                f"must have {spec.min_len} to {spec.max_len} tables, got {len(value)}",
                path,
            )
        for i, item in enumerate(value):
            item_label = f"{label} #{i}"
            if spec.table is not None:
                self._table(spec.table, item, item_label, (*path, i), tname)

    def _array(self, spec: Array, value: Any, where: str, path: tuple[Any, ...]) -> None:
        if not isinstance(value, list | tuple):
            raise self.fail(where, f"must be an array, got {_show(value)}", path)
        if not spec.min_len <= len(value) <= spec.max_len:
            raise self.fail(
                where,
                f"must have {spec.min_len} to {spec.max_len} entries, got {len(value)}",
                path,
            )
        for i, item in enumerate(value):
            problem = spec.item.problem(item)
            if problem is not None:
                raise self.fail(f"{where}[{i}]", problem, (*path, i))


def _cross_checks(doc: Mapping[str, Any], w: _Walker) -> None:
    """The keys that constrain each other (every single value is already in range)."""
    rig = doc["rig"]
    kind = rig["kind"]
    n_links = 1 if kind == "single" else 2
    n_out = 1 + n_links
    period_s = float(rig["period_s"])
    for tname in ("plant", "model"):
        if tname not in doc:
            continue
        links = doc[tname]["links"]
        links = [links] if isinstance(links, Mapping) else links
        if len(links) != n_links:
            raise w.fail(
                f"[[{tname}.links]]",
                f"must have {n_links} table(s) for [rig] kind = {kind!r}, got {len(links)}",
                (tname, "links"),
                ("rig", "kind"),
            )
        for i, link in enumerate(links):
            if link["com_m"] > link["length_m"]:
                raise w.fail(
                    f"[[{tname}.links]] #{i} com_m",
                    f"= {_fmt(link['com_m'])} m must not exceed length_m = "
                    f"{_fmt(link['length_m'])} m",
                    (tname, "links", i, "com_m"),
                    (tname, "links", i, "length_m"),
                )

    encoders = doc["encoders"]
    if len(encoders) != n_out:
        raise w.fail(
            "[[encoders]]",
            f"must have {n_out} tables for [rig] kind = {kind!r} (x and one angle per link), "
            f"got {len(encoders)}",
            ("encoders",),
            ("rig", "kind"),
        )
    names = [str(e.get("name", f"axis{i}")) for i, e in enumerate(encoders)]
    for i, e in enumerate(encoders):
        want = "m" if i == 0 else "rad"
        if e["unit"] != want:
            axis = "the cart (axis 0)" if i == 0 else f"an angle (axis {i})"
            raise w.fail(
                f"[[encoders]] #{i} unit",
                f"must be {want!r} for {axis}, got {e['unit']!r}",
                ("encoders", i, "unit"),
            )
        if names.index(names[i]) != i:
            raise w.fail(
                f"[[encoders]] #{i} name",
                f"{names[i]!r} is already the name of axis {names.index(names[i])}",
                ("encoders", i, "name"),
            )

    rail = doc["rail"]
    if not rail["soft_limit_m"] < rail["limit_switch_m"] < rail["stop_m"]:
        raise w.fail(
            "[rail]",
            "needs soft_limit_m < limit_switch_m < stop_m, got "
            f"{_fmt(rail['soft_limit_m'])} / {_fmt(rail['limit_switch_m'])} / "
            f"{_fmt(rail['stop_m'])}",
            ("rail", "soft_limit_m"),
            ("rail", "limit_switch_m"),
            ("rail", "stop_m"),
        )

    q_diag = doc["lqr"]["q_diag"]
    if len(q_diag) != 2 * n_out:
        raise w.fail(
            "[lqr] q_diag",
            f"must list {2 * n_out} numbers (one per state of a {kind} rig), got {len(q_diag)}",
            ("lqr", "q_diag"),
            ("rig", "kind"),
        )

    sim = doc.get("sim", {})
    offsets = sim.get("encoder_offset_counts")
    if offsets is not None and len(offsets) != len(encoders):
        raise w.fail(
            "[sim] encoder_offset_counts",
            f"must have one entry per [[encoders]] table ({len(encoders)}), got {len(offsets)}",
            ("sim", "encoder_offset_counts"),
        )
    rk4_hz = float(sim.get("rk4_hz", default("sim", "rk4_hz")))
    n_sub = rk4_hz * period_s
    if abs(n_sub - round(n_sub)) > 1e-9 * max(1.0, n_sub):
        raise w.fail(
            "[sim] rk4_hz",
            f"= {_fmt(rk4_hz)} Hz times [rig] period_s = {_fmt(period_s)} s must be a whole "
            f"number of sub-steps, got {_fmt(n_sub)}",
            ("sim", "rk4_hz"),
            ("rig", "period_s"),
        )

    # Fixed-step RK4 is stable for real eigenvalues up to ~2.78 per sub-step; the sim
    # refuses more than 2 for its stiffest cart mode (sim_backend.plant_state.PlantState).
    from sim_backend.rig_model import COULOMB_SMOOTHING_MPS

    plant, servo = doc["plant"], doc["servo"]
    stiff_per_s = (
        plant.get("cart_coulomb_N", default("plant", "cart_coulomb_N")) / COULOMB_SMOOTHING_MPS
        + plant.get("cart_viscous_Ns_per_m", default("plant", "cart_viscous_Ns_per_m"))
        + servo["velocity_gain_Ns_per_m"]
    ) / plant["cart_mass_kg"]
    if stiff_per_s / rk4_hz > 2.0:
        raise w.fail(
            "[sim] rk4_hz",
            f"= {_fmt(rk4_hz)} Hz is too coarse for the cart: (cart_coulomb_N / "
            f"{_fmt(COULOMB_SMOOTHING_MPS)} m/s + cart_viscous_Ns_per_m + [servo] "
            f"velocity_gain_Ns_per_m) / [plant] cart_mass_kg = {stiff_per_s:.0f} 1/s needs "
            f"rk4_hz >= {_fmt(math.ceil(stiff_per_s / 2.0))} Hz",
            ("sim", "rk4_hz"),
            ("plant", "cart_mass_kg"),
            ("plant", "cart_coulomb_N"),
            ("plant", "cart_viscous_Ns_per_m"),
            ("servo", "velocity_gain_Ns_per_m"),
        )

    _rk4_stiffness_check(doc, w, rk4_hz)
    _estimator_check(doc, w, n_out)

    safety = doc["safety"]
    periods = safety.get("feedback_timeout_periods", default("safety", "feedback_timeout_periods"))
    watchdog_ms = safety.get("watchdog_ms", default("safety", "watchdog_ms"))
    blind_ms = periods * period_s * 1000.0
    # The host holds its last command while feedback is missing, and those Commands feed
    # the card's watchdog: the host's own timeout must come first, or nothing bounds it.
    if not blind_ms < watchdog_ms:
        raise w.fail(
            "[safety]",
            f"feedback_timeout_periods = {periods} times [rig] period_s = {_fmt(period_s)} s = "
            f"{_fmt(blind_ms)} ms without feedback must be shorter than the card watchdog, "
            f"[safety] watchdog_ms = {watchdog_ms} ms",
            ("safety", "feedback_timeout_periods"),
            ("safety", "watchdog_ms"),
            ("rig", "period_s"),
        )
    late_limit_us = safety.get("late_limit_us", default("safety", "late_limit_us"))
    if not late_limit_us < period_s * 1e6:
        raise w.fail(
            "[safety] late_limit_us",
            f"= {_fmt(late_limit_us)} µs must be shorter than [rig] period_s = "
            f"{_fmt(period_s)} s (a cycle that late has lost its slot)",
            ("safety", "late_limit_us"),
            ("rig", "period_s"),
        )
    window_s = safety.get("late_window_s", default("safety", "late_window_s"))
    if not window_s >= period_s:
        raise w.fail(
            "[safety] late_window_s",
            f"= {_fmt(window_s)} s must be at least [rig] period_s = {_fmt(period_s)} s",
            ("safety", "late_window_s"),
            ("rig", "period_s"),
        )
    _blind_interval_check(doc, w, periods * period_s, watchdog_ms / 1000.0)


def blind_interval_max_s(u_max_mps2: float, limit_switch_m: float, soft_limit_m: float) -> float:
    """The longest time the cart may be driven without the host seeing it, s: at
    ``u_max_mps2`` from rest at the soft limit it must not reach the limit switch,
    ½·u_max·t² ≤ limit_switch_m − soft_limit_m (0.1095 s on the single preset)."""
    return math.sqrt(2.0 * (limit_switch_m - soft_limit_m) / u_max_mps2)


def _blind_interval_check(
    doc: Mapping[str, Any], w: _Walker, feedback_blind_s: float, watchdog_s: float
) -> None:
    """Both ways of driving blind are bounded by the rig's physics: the host holding its
    last command through ``feedback_timeout_periods`` missed feedback sets, and the card
    holding it until its watchdog fires when the host stops sending (docs/safety.md,
    "Signals and a card that lies")."""
    rail, safety = doc["rail"], doc["safety"]
    u_max = safety["u_max_mps2"]
    gap_m = rail["limit_switch_m"] - rail["soft_limit_m"]
    t_max_s = blind_interval_max_s(u_max, rail["limit_switch_m"], rail["soft_limit_m"])
    why = (
        f"at [safety] u_max_mps2 = {_fmt(u_max)} m/s^2 the cart gets from the soft limit to "
        f"the limit switch ([rail] limit_switch_m - soft_limit_m = {_fmt(gap_m)} m) in "
        f"{t_max_s * 1e3:.1f} ms (1/2 u_max t^2), the longest it may be driven blind"
    )
    for key, blind_s, what in (
        ("watchdog_ms", watchdog_s, "the card watchdog holds the last command"),
        ("feedback_timeout_periods", feedback_blind_s, "the host holds its last command"),
    ):
        if blind_s > t_max_s:
            paths = [("safety", key), ("safety", "u_max_mps2")]
            paths += [("rail", "limit_switch_m"), ("rail", "soft_limit_m")]
            if key == "feedback_timeout_periods":
                paths.append(("rig", "period_s"))
            raise w.fail(
                f"[safety] {key}",
                f"gives {blind_s * 1e3:.4g} ms of driving blind ({what}), but {why}",
                *paths,
            )


def _rk4_stiffness_check(doc: Mapping[str, Any], w: _Walker, rk4_hz: float) -> None:
    """The simulated rig must be numerically sound at its RK4 step: every eigenvalue of
    its dynamics (the drive's velocity loop closed, linearised at rest at a few link
    angles) within the 2 / h that the sim allows its cart mode. Tiny inertias with
    joint friction, say, make a mode too fast for the step, and the sim then blows up to
    NaN counts in the middle of a run.

    Every |eigenvalue| is at most the Jacobian's row-sum and column-sum norms: where
    those are well within the limit (the rigs' files), the check passes without the
    eigenvalues, and without numpy (~0.15 s of imports a run, issue #24); otherwise
    the eigenvalues decide, as always. The dynamics are the sim's own
    (:class:`sim_backend.plant_state.PlantState`: its checks and model, without the
    integrator that a compiled-sim run does not import)."""
    from sim_backend.params import SimParams
    from sim_backend.plant_state import PlantState

    try:
        params = SimParams.from_dict(doc)
        phys = PlantState(params.plant, params.servo, params.rail, params.encoders, rk4_hz)
    except ValueError as err:  # every value passed the schema; the sim disagrees
        raise w.fail("", str(err), ("plant",), ("servo",), ("sim",)) from None
    n_links = params.plant.n_links
    kv = params.servo.velocity_gain_Ns_per_m
    grid = (0.0, math.pi / 2, math.pi)
    configs: list[tuple[float, ...]] = (
        [(a,) for a in grid] if n_links == 1 else [(a, b) for a in grid for b in grid]
    )
    if _norm_bound(phys, kv, configs, n_links) <= 0.999 * 2.0 * rk4_hz:
        return
    import numpy as np

    worst = 0.0
    for angles in configs:
        s0 = np.zeros(2 + 2 * n_links)
        s0[2::2] = angles

        def rate(s: Any) -> Any:
            return np.asarray(phys.force_derivative(s, -kv * s[1]))

        jac = np.empty((s0.size, s0.size))
        for i in range(s0.size):
            step = np.zeros(s0.size)
            step[i] = 1e-7
            jac[:, i] = (rate(s0 + step) - rate(s0 - step)) / 2e-7
        worst = max(worst, float(np.max(np.abs(np.linalg.eigvals(jac)))))
    if not worst / rk4_hz <= 2.0:
        raise w.fail(
            "[sim] rk4_hz",
            f"= {_fmt(rk4_hz)} Hz is too coarse for this rig: its fastest mode, from the "
            f"[plant] masses, inertias and frictions and [servo] velocity_gain_Ns_per_m, is "
            f"{worst:.0f} 1/s and needs rk4_hz >= {_fmt(math.ceil(worst / 2.0))} Hz",
            ("sim", "rk4_hz"),
            ("plant",),
            ("servo", "velocity_gain_Ns_per_m"),
        )


def _norm_bound(phys: Any, kv: float, configs: list[tuple[float, ...]], n_links: int) -> float:
    """An upper bound of every |eigenvalue| :func:`_rk4_stiffness_check` looks at: the
    smaller of the row-sum and column-sum norms of each central-difference Jacobian
    (in Python floats), the largest over the configurations."""
    n = 2 + 2 * n_links
    worst = 0.0
    for angles in configs:
        s0 = [0.0] * n
        s0[2::2] = angles
        cols = []
        for i in range(n):
            up, down = list(s0), list(s0)
            up[i] += 1e-7
            down[i] -= 1e-7
            hi = phys.force_derivative(up, -kv * up[1])
            lo = phys.force_derivative(down, -kv * down[1])
            cols.append([(h - lo_j) / 2e-7 for h, lo_j in zip(hi, lo, strict=True)])
        rows = [sum(abs(cols[j][i]) for j in range(n)) for i in range(n)]
        columns = [sum(abs(v) for v in col) for col in cols]
        if not all(math.isfinite(v) for v in rows + columns):
            return math.inf  # (max() would pass a NaN over): the eigenvalues decide
        worst = max(worst, min(max(rows), max(columns)))
    return worst


def _estimator_check(doc: Mapping[str, Any], w: _Walker, n_out: int) -> None:
    """``[estimator]``: each kind's keys, and the observer's arrays one per output."""
    est = doc.get("estimator")
    if est is None:
        return
    kind = est.get("kind", default("estimator", "kind"))
    own = {
        "backward_difference": set(),
        "filtered_derivative": {"cutoff_hz"},
        "observer": {"input_noise", "accel_noise", "measurement_noise"},
    }[kind]
    for key in ("cutoff_hz", "input_noise", "accel_noise", "measurement_noise"):
        if key in est and key not in own:
            raise w.fail(
                f"[estimator] {key}",
                f"does not apply to kind = {kind!r}",
                ("estimator", key),
                ("estimator", "kind"),
            )
    if kind == "filtered_derivative" and "cutoff_hz" not in est:
        raise w.fail(
            "[estimator] cutoff_hz",
            "is required with kind = 'filtered_derivative'",
            ("estimator", "cutoff_hz"),
            ("estimator", "kind"),
        )
    for key in ("accel_noise", "measurement_noise"):
        if key in est and len(est[key]) not in (1, n_out):
            raise w.fail(
                f"[estimator] {key}",
                f"must have 1 or {n_out} entries (one per output), got {len(est[key])}",
                ("estimator", key),
                ("rig", "kind"),
            )


def validate(doc: Any, source: str) -> None:
    """Check a parsed rig document against :data:`RIG_SCHEMA` and the cross-checks.

    Raises:
        RigFileError: the first problem found, one line naming ``source``, the table
            and the key (with a "did you mean" hint for an unknown name).
    """
    w = _Walker(source)
    w.root(doc)
    _cross_checks(doc, w)
    _fault_checks(doc, w)


def _fault_checks(doc: Mapping[str, Any], w: _Walker) -> None:
    """Each ``[[fault]]`` table's kind, keys and values, as the simulated card reads them.

    Checked here, with the rest of the file, so that every command that loads the rig
    (``hil design``, ``hil doctor``, ``hil config show``, ...) refuses a bad one, not only
    the ones that build a simulated card. Whether a fault can travel on the chosen
    transport (a ``corrupt`` fault needs serial) depends on the backend and is checked when
    the card is built.
    """
    tables = doc.get("fault", ())
    if isinstance(tables, Mapping):
        tables = [tables]
    if not tables:
        return
    from sim_backend.fault_plan import fault_from_table

    for i, table in enumerate(tables):
        try:
            fault_from_table(table, f"[[fault]] #{i}")
        except ValueError as err:
            raise w.fail("", str(err), ("fault", i)) from err


def check_pulse(pulse: Mapping[str, Any], label: str) -> None:
    """Check one ``[[disturbance.pulse]]`` table (e.g. from ``--pulse``).

    Raises:
        RigFileError: an unknown or missing key, or a bad value; ``label`` comes first.
    """
    spec = spec_at(["disturbance", "pulse"])
    assert isinstance(spec, Tables) and spec.table is not None
    _Walker(label)._table(spec.table, pulse, "", ("disturbance", "pulse", 0), "disturbance.pulse")


def check_settings(
    settings: Mapping[str, Spec], table: Any, label: str, source: str, path: tuple[Any, ...]
) -> dict[str, Any]:
    """Check a table of settings declared by its owner (a controller's
    ``[controller.<name>]``) as a rig-file table is checked: an unknown key is an error
    with a "did you mean", every value of its type, finite and in its range; returns the
    table with the declared defaults filled in (arrays as lists).

    Raises:
        RigFileError: the first problem, one line naming ``source``, ``label`` and the key.
    """
    w = _Walker(source)
    spec = Table(dict(settings))
    w._table(spec, {} if table is None else table, label, path, label.strip("[]"))
    out: dict[str, Any] = {}
    for key, sub in settings.items():
        value = table.get(key) if isinstance(table, Mapping) else None
        if value is None:
            value = getattr(sub, "default", None)
        if isinstance(value, list | tuple):
            value = list(value)
        if value is not None:
            out[key] = value
    return out

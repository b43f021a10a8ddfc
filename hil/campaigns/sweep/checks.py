"""The bounds of a campaign and the value checks of its tables, applied before anything
is allocated.

Holds the documented limits (:data:`MAX_RUNS` per campaign, :data:`MAX_RUN_CYCLES` per
run, :data:`MAX_GRID_POINTS` per grid axis or ``values`` list, 64-bit TOML integers,
:data:`NORMAL_MIN_MASS` for a truncated normal; integer parameters stay within
:data:`~hil.campaigns.sweep.sampling.INT_PARAMETER_MAX`) and the helpers the parser reads
tables with. Every violation is one :class:`~hil.errors.ConfigError` naming the table and
key (the CLI prints it as ``hil: error: ...`` and exits 2).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

from hil.errors import ConfigError
from hil.rig.schema import OPTION_SPECS, spec_at
from hil.rig.specs import DAY_S, Num

if TYPE_CHECKING:
    from hil.campaigns.sweep.sampling import ParameterSpec

__all__ = [
    "INT64_MAX",
    "INT64_MIN",
    "MAX_GRID_POINTS",
    "MAX_RUNS",
    "MAX_RUN_CYCLES",
    "NORMAL_MIN_MASS",
    "NORMAL_SPAN_STD",
    "RANGES",
    "check_keys",
    "check_numbers",
    "check_parameter_range",
    "in_range",
    "integer",
    "normal_mass",
    "number",
    "opt_number",
    "string",
]

MAX_RUNS = 100_000
"""Most runs a campaign may have (grid points times ``runs``, or ``runs``). The parent holds
every row and rewrites the whole results file after each batch: 100,000 rows of 21
columns held 57 MB and took 1.4 s to rebuild and rewrite (1,000,000: 562 MB, 9.7 s;
``python tools/bench_sweep.py --limits`` on the 2-core dev box). Split a larger study
into campaigns with different seeds."""

MAX_RUN_CYCLES = 60_000
"""Most control cycles of one run (``duration_s / period_s``: 300 s at 200 Hz). A run's log
is read back into memory for its metrics: a 60 s run (12,000 cycles) raised a worker's
peak RSS from 148 MB to 268 MB, 10 kB per cycle (``tools/bench_sweep.py --limits``), so
a run at the bound needs ~0.6 GB per worker."""

MAX_GRID_POINTS = 10_000
"""Most points of one grid axis (``num`` or ``values``), and most ``values`` of a choice."""

INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1
"""TOML integers are 64-bit; :mod:`tomllib` accepts larger ones, the campaign does not."""

NORMAL_MIN_MASS = 1e-3
"""Least probability a truncated normal must put in ``[low, high]``. Draws are redrawn until
they fall inside (at most 100,000 times), so a run misses with probability below
``(1 - 1e-3) ** 100_000``, about ``e**-100``."""


def check_keys(table: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    """Reject keys of ``table`` that are not ``allowed``, with a "did you mean" hint.

    Raises:
        ConfigError: ``where: unknown key 'x' (did you mean 'y'?)``.
    """
    known = sorted(set(allowed))
    unknown = sorted(set(table) - set(known))
    if not unknown:
        return
    named = []
    for key in unknown:
        close = difflib.get_close_matches(key, known, n=1)
        named.append(f"'{key}'" + (f" (did you mean '{close[0]}'?)" if close else ""))
    plural = "s" if len(unknown) > 1 else ""
    raise ConfigError(f"{where}: unknown key{plural} {', '.join(named)}")


def _walk(node: Any, where: str) -> None:
    if isinstance(node, Mapping):
        for key, value in node.items():
            _walk(value, f"{where}.{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            _walk(value, f"{where}[{i}]")
    elif isinstance(node, bool):
        return
    elif isinstance(node, int):
        if not INT64_MIN <= node <= INT64_MAX:
            # Not the value itself: str() of a 4,000-digit integer is a page (or an error).
            raise ConfigError(f"{where}: integer out of the 64-bit range -2**63 .. 2**63 - 1")
    elif isinstance(node, float) and not math.isfinite(node):
        raise ConfigError(f"{where}: expected a finite number, got {node!r}")


def check_numbers(doc: Mapping[str, Any], source: str) -> None:
    """Every number of a campaign document is finite, and every integer is 64-bit.

    Raises:
        ConfigError: naming the table and key (``c.toml [[parameter]] #0 (NAME).low``).
    """
    for table, value in doc.items():
        if table == "parameter" and isinstance(value, list):
            for i, t in enumerate(value):
                label = f"{source} [[parameter]] #{i}"
                if isinstance(t, Mapping) and isinstance(t.get("name"), str):
                    label += f" ({t['name']})"
                _walk(t, label)
        else:
            _walk(value, f"{source} [{table}]")


def number(table: Mapping[str, Any], key: str, where: str, default: float | None = None) -> float:
    """``table[key]`` (or ``default``) as a finite float.

    Raises:
        ConfigError: missing without a default, not a number, or not finite.
    """
    value = table.get(key, default)
    if value is None:
        raise ConfigError(f"{where}: missing key '{key}'")
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}.{key}: expected a finite number, got {value!r}")
    return float(value)


def opt_number(table: Mapping[str, Any], key: str, where: str) -> float | None:
    """``table[key]`` as a finite float, or None if absent.

    Raises:
        ConfigError: not a finite number.
    """
    return None if key not in table else number(table, key, where)


def integer(
    table: Mapping[str, Any],
    key: str,
    where: str,
    default: int,
    minimum: int,
    maximum: int | None = None,
) -> int:
    """``table[key]`` (or ``default``) as an integer in ``minimum .. maximum``.

    Raises:
        ConfigError: not an integer, or out of range.
    """
    value = table.get(key, default)
    if maximum is None:
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ConfigError(f"{where}.{key}: expected an integer >= {minimum}, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, int) or not minimum <= value <= maximum:
        raise ConfigError(
            f"{where}.{key}: expected an integer from {minimum:,} to {maximum:,}, got {value!r}"
        )
    return value


def string(table: Mapping[str, Any], key: str, where: str, default: str) -> str:
    """``table[key]`` (or ``default``) as a string.

    Raises:
        ConfigError: not a string.
    """
    value = table.get(key, default)
    if not isinstance(value, str):
        raise ConfigError(f"{where}.{key}: expected a string, got {value!r}")
    return value


def normal_mass(mean: float, std: float, low: float, high: float) -> float:
    """Probability that a normal(``mean``, ``std``) draw falls in ``[low, high]`` (bounds
    may be infinite), accurate far in the tails (from :func:`math.erfc`)."""
    a = (low - mean) / std
    b = (high - mean) / std
    r = math.sqrt(2.0)
    if a >= 0:
        return 0.5 * (math.erfc(a / r) - math.erfc(b / r))
    if b <= 0:
        return 0.5 * (math.erfc(-b / r) - math.erfc(-a / r))
    return 1.0 - 0.5 * math.erfc(-a / r) - 0.5 * math.erfc(b / r)


def _pulse_spec(key: str) -> Num:
    spec = spec_at(["disturbance", "pulse", key])
    assert isinstance(spec, Num)
    return spec


#: The ranges of what a campaign sets outside the rig document (which the rig schema
#: checks run by run): those of ``hil run --initial-angle``, ``--eta`` and ``--pulse``.
RANGES: dict[str, Num] = {
    "initial_angle_rad": OPTION_SPECS["--initial-angle"],
    "duration_s": OPTION_SPECS["--duration"],  # (the cycles bound above is tighter)
    "controller.eta": OPTION_SPECS["--eta"],
    "disturbance.t_start_s": _pulse_spec("t_start_s"),
    "disturbance.width_s": _pulse_spec("width_s"),
    "disturbance.force_N": _pulse_spec("force_N"),
    "stability.window_s": Num(0.0, DAY_S, "s", lo_open=True),
    "stability.theta_max_rad": Num(0.0, math.pi, "rad", lo_open=True, range_text="(0, pi]"),
    "stability.recovery_band_rad": Num(0.0, math.pi, "rad", lo_open=True, range_text="(0, pi]"),
}


#: How far from its mean an unbounded normal parameter is taken to reach, in std.
NORMAL_SPAN_STD = 10.0


def in_range(value: float, name: str, where: str) -> float:
    """``value`` if it is in the range of ``name`` (:data:`RANGES`).

    Raises:
        ConfigError: out of range (one line naming the key and the range).
    """
    problem = RANGES[name].problem(value)
    if problem is not None:
        raise ConfigError(f"{where} {problem}")
    return value


def check_parameter_range(spec: ParameterSpec, where: str) -> ParameterSpec:
    """Every value a parameter of :data:`RANGES` can take is in its range: each grid or
    choice value, a uniform's ends, a normal's bounds (where one is not given: the mean
    -+ :data:`NORMAL_SPAN_STD` std).

    Raises:
        ConfigError: a value out of range.
    """
    if spec.name not in RANGES:
        return spec
    for v in spec.values:
        if isinstance(v, int | float) and not isinstance(v, bool):
            in_range(v, spec.name, f"{where}.values:")
    if spec.kind == "random" and spec.distribution != "choice":
        low, high = spec.low, spec.high
        if spec.distribution == "normal":
            # Unbounded, a normal draw stays within 10 std of its mean (but for 1e-23).
            assert spec.mean is not None and spec.std is not None
            low = spec.mean - NORMAL_SPAN_STD * spec.std if low is None else low
            high = spec.mean + NORMAL_SPAN_STD * spec.std if high is None else high
        assert low is not None and high is not None
        span = "" if (spec.low, spec.high) == (low, high) else " (mean -+ 10 std)"
        in_range(low, spec.name, f"{where}.low{span}")
        in_range(high, spec.name, f"{where}.high{span}")
    return spec

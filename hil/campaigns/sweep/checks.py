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
from typing import Any

from hil.errors import ConfigError

__all__ = [
    "INT64_MAX",
    "INT64_MIN",
    "MAX_GRID_POINTS",
    "MAX_RUNS",
    "MAX_RUN_CYCLES",
    "NORMAL_MIN_MASS",
    "check_keys",
    "check_numbers",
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

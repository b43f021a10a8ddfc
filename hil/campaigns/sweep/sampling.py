"""Per-run randomness of a campaign: the varied parameters and how each run draws them.

Holds :class:`ParameterSpec` (one ``[[parameter]]`` table: a grid, or a distribution and
how to draw from it), :class:`RunSpec` (one run's id, simulator seed and values) and the
seeding scheme: run ``i`` draws each parameter from ``SeedSequence(seed, spawn_key=(i,
crc32(name)))`` and its simulator seed from ``SeedSequence(seed, spawn_key=(i,))``, never
from a shared stream, so a run's values depend on (seed, run id, name) only.
"""

from __future__ import annotations

import math
import re
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, Literal

import numpy as np

from hil.errors import ConfigError

__all__ = [
    "COLUMN_SEP",
    "DISTRIBUTIONS",
    "INT_PARAMETER_MAX",
    "DType",
    "ParameterSpec",
    "RunSpec",
    "Scalar",
    "check_column_name",
    "param_column",
    "param_name",
    "param_rng",
    "run_seed",
]

COLUMN_SEP: Final = "__"
"""What a dot of a parameter name becomes in its results column."""

_IDENTIFIER: Final = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def param_column(name: str) -> str:
    """The results column of parameter ``name``: each dot becomes :data:`COLUMN_SEP`
    (``controller.eta`` -> ``controller__eta``, ``plant.masses.0`` -> ``plant__masses__0``),
    a name that works unquoted in SQL (duckdb) and in ``pandas.DataFrame.query``."""
    return name.replace(".", COLUMN_SEP)


def param_name(column: str, columns: Mapping[str, str] | None = None) -> str:
    """The parameter name of results column ``column`` (the inverse of :func:`param_column`).

    Args:
        column: a results column, e.g. ``controller__eta``.
        columns: the file's ``parameter_columns`` metadata (column -> parameter name; see
            :func:`hil.campaigns.sweep.results.read_results`); without it every
            :data:`COLUMN_SEP` becomes a dot again, which is exact too, since a parameter
            name never holds one (:func:`check_column_name`).
    """
    if columns is not None and column in columns:
        return columns[column]
    return column.replace(COLUMN_SEP, ".")


def check_column_name(name: str, where: str) -> None:
    """Refuse a parameter name whose results column would not be a plain identifier.

    Raises:
        ConfigError: ``name`` holds characters other than letters, digits, ``_`` and
            dots, or a ``_`` next to a dot or another ``_`` (its column could not be
            mapped back).
    """
    column = param_column(name)
    if not _IDENTIFIER.fullmatch(column) or param_name(column) != name:
        raise ConfigError(
            f"{where}: {name!r} cannot name a results column: use letters, digits, single "
            f"'_' within words and dots (a dot becomes {COLUMN_SEP!r} in the column)"
        )


DISTRIBUTIONS = ("uniform", "normal", "loguniform", "choice")

INT_PARAMETER_MAX = 2**53
"""Largest magnitude of an integer parameter (bounds, values, draws). Draws are made in
float64 and rounded, and float64 holds every integer exactly only up to 2**53."""

# Enough for any normal that keeps checks.NORMAL_MIN_MASS in its bounds (a miss has
# probability ~e**-100); the draws before a hit are the same whatever the limit.
_NORMAL_MAX_TRIES = 100_000

Scalar = float | int | str | bool
DType = Literal["float", "int", "str", "bool"]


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
    def column(self) -> str:
        """Its results column (:func:`param_column`)."""
        return param_column(self.name)

    @property
    def discrete(self) -> bool:
        """True for grid and choice parameters (summarised per value, not per bin)."""
        return self.kind == "grid" or self.distribution == "choice"

    def sample(self, rng: np.random.Generator) -> Scalar:
        """Draw one value of a random parameter.

        Raises:
            ConfigError: a truncated normal that keeps missing its bounds (the parser
                rejects bounds that hold less than ``checks.NORMAL_MIN_MASS``).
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
        lo, hi = self.normal_bounds()
        for _ in range(_NORMAL_MAX_TRIES):
            # Truncation by rejection: clipping would pile probability mass on the bounds.
            v = float(rng.normal(self.mean, self.std))
            if lo <= v <= hi:
                return self._cast(v)
        raise ConfigError(f"parameter {self.name}: normal draws keep missing [{lo}, {hi}]")

    def normal_bounds(self) -> tuple[float, float]:
        """The interval a normal parameter is truncated to: ``[low, high]``, an absent bound
        infinite, or :data:`INT_PARAMETER_MAX` for an integer parameter."""
        unbounded = float(INT_PARAMETER_MAX) if self.dtype == "int" else math.inf
        lo = -unbounded if self.low is None else self.low
        hi = unbounded if self.high is None else self.high
        return lo, hi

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


def run_seed(campaign_seed: int, run_id: int) -> int:
    """The simulator seed of run ``run_id`` (32 bits), from the campaign seed and id only."""
    seq = np.random.SeedSequence(campaign_seed, spawn_key=(run_id,))
    return int(seq.generate_state(1, np.uint32)[0])


def param_rng(campaign_seed: int, run_id: int, name: str) -> np.random.Generator:
    """The generator parameter ``name`` of run ``run_id`` draws from."""
    # One stream per (run, parameter name): adding or reordering parameters leaves the
    # draws of the others unchanged.
    key = zlib.crc32(name.encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence(campaign_seed, spawn_key=(run_id, key)))

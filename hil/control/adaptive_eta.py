"""The PIDNNC's learning rate: a cap derived from the weights' stability margin, and the
statistics of Theorem 1 over a run.

**The cap** (docs/pidnnc.md, "The adaptive cap"). Update (13) moves every active node's
weight on output j by the same ``Δw_j = η p e_j``, so after N cycles the loop runs with the
LQR gains perturbed along s directions, ``δK = Σ_j δ_j (E_pos_j + T E_vel_j)``
(``w2j = k_pos_j``, ``w3j = k_vel_j / T``). :func:`weight_margin` finds how far the
weights may move before the design model's closed loop ``Ad - Bd (K + δK)`` loses
stability. Because ``|p| <= ||e||_1``, the drift is bounded by the errors alone::

    |w_j(N) - w_j(0)| <= |η|max  Σ_k ||e(k)||_1 |e_j(k)|  =  |η|max  X_j

(:func:`drift_exposure` gives X_j from a run's errors). :func:`derived_eta_max` is then
the largest cap for which even updates that all pushed the same way keep every weight
within ``epsilon`` of the box margin: ``eta_max = epsilon r_box / max_j X_j``.

**The statistics** (:class:`EtaStats`, :func:`eta_statistics`) count, over a run's
``/controller`` messages, the cycles with a defined Theorem-1 bound, those on which the
adaptive cap bound η, those whose η satisfied (14)/(15), and each branch.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from hil.control import design_data
from hil.control.controllers.base import FloatArray
from hil.errors import ConfigError

__all__ = [
    "DEFAULT_EPSILON",
    "CapDerivation",
    "EtaStats",
    "WeightMargin",
    "derive_cap",
    "derived_eta_max",
    "drift_exposure",
    "eta_statistics",
    "round_down_125",
    "weight_margin",
]

#: The share of the weights' box margin a run's worst-case drift may use.
DEFAULT_EPSILON: Final = 0.1

#: Bisection on a margin stops at this relative width.
_REL_TOL: Final = 1e-6


@dataclass(frozen=True)
class WeightMargin:
    """How far the PIDNNC's weights may drift before the design loop is unstable.

    Attributes:
        column_intervals: per output j, ``(lo, hi)`` with ``lo < 0 < hi``: the range of
            ``δ_j`` (added to ``w2j`` and ``w3j`` alike, the others unchanged) that keeps
            ``Ad - Bd (K + δK)`` stable; ``±inf`` where no bound was found up to
            ``limit``. In the weights' units (``w2j``'s: m/s^2 per m or per rad).
        box_radius: the largest r for which every sampled ``δ`` with ``|δ_j| <= r`` for all
            j (the box's corners, its axes and random points) keeps the loop stable.
        spectral_radius: ``max |λ|`` of the unperturbed loop.
    """

    column_intervals: tuple[tuple[float, float], ...]
    box_radius: float
    spectral_radius: float


def _radius(ad: FloatArray, bd: FloatArray, k: FloatArray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(ad - bd @ k[None, :]))))


def _bisect(stable_at: Any, limit: float) -> float:
    """The largest r in (0, limit] with ``stable_at(r)`` (monotone by assumption)."""
    if stable_at(limit):
        return math.inf
    lo, hi = 0.0, limit
    while hi - lo > _REL_TOL * max(hi, 1e-12):
        mid = 0.5 * (lo + hi)
        if stable_at(mid):
            lo = mid
        else:
            hi = mid
    return lo


def weight_margin(
    Ad: npt.ArrayLike,
    Bd: npt.ArrayLike,
    K: Sequence[float],
    period_s: float,
    *,
    samples: int = 400,
    seed: int = 0,
    limit: float = 1.0e6,
    use_committed: bool = True,
) -> WeightMargin:
    """The stability margin of update (13)'s weight drift on a discrete design model.

    Args:
        Ad: discrete state matrix ``(n, n)``, paper ordering.
        Bd: discrete input matrix ``(n, 1)``.
        K: the LQR gains the weights were taught by (``u = -K X``), n entries.
        period_s: the period T, s (``w3j = k_vel_j / T``).
        samples: random points of the box tried besides its corners and axes.
        seed: their seed (the result is deterministic).
        limit: the largest drift searched, in weight units.
        use_committed: with the default search, a preset's design takes the committed
            margin (:mod:`hil.control.design_data`); False searches afresh.

    Raises:
        ConfigError: inconsistent shapes, or a loop that is unstable without drift.
    """
    ad = np.atleast_2d(np.asarray(Ad, dtype=np.float64))
    n = ad.shape[0]
    bd = np.asarray(Bd, dtype=np.float64).reshape(n, 1)
    k = np.asarray(K, dtype=np.float64).ravel()
    if ad.shape != (n, n) or k.shape != (n,) or n % 2:
        raise ConfigError(f"weight_margin: Ad {ad.shape}, Bd {bd.shape}, K {k.shape} do not fit")
    if use_committed and (samples, seed, limit) == (400, 0, 1.0e6):
        committed = design_data.weight_margin(ad, bd, k, period_s)
        if committed is not None:
            # A preset's design: the committed margin (its bisections on eigenvalues from
            # LAPACK may end a last step apart on another build).
            return WeightMargin(
                tuple((float(lo), float(hi)) for lo, hi in committed["column_intervals"]),
                float(committed["box_radius"]),
                float(committed["spectral_radius"]),
            )
    rho0 = _radius(ad, bd, k)
    if not rho0 < 1.0:
        raise ConfigError(f"weight_margin: the loop is unstable without drift (|λ| = {rho0:.4f})")
    s = n // 2
    directions = np.zeros((s, n))
    for j in range(s):
        directions[j, 2 * j] = 1.0
        directions[j, 2 * j + 1] = period_s

    def stable(delta: FloatArray) -> bool:
        return _radius(ad, bd, k + delta @ directions) < 1.0

    intervals = []
    for j in range(s):
        unit = np.zeros(s)
        unit[j] = 1.0
        hi = _bisect(lambda r, u=unit: stable(r * u), limit)
        lo = -_bisect(lambda r, u=unit: stable(-r * u), limit)
        intervals.append((lo, hi))
    rng = np.random.default_rng(seed)
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=s)))
    axes = np.vstack([np.eye(s), -np.eye(s)])
    points = np.vstack([corners, axes, rng.uniform(-1.0, 1.0, (samples, s))])
    box = _bisect(lambda r: all(stable(r * p) for p in points), limit)
    return WeightMargin(tuple(intervals), box, rho0)


def drift_exposure(errors: npt.ArrayLike) -> FloatArray:
    """``X_j = Σ_k ||e(k)||_1 |e_j(k)|``: the drift of ``w_j`` per unit |η| if every update
    pushed the same way (``|p(k)| <= ||e(k)||_1``).

    Args:
        errors: the errors ``e(k)`` of a run, shape ``(N, s)``, SI.
    """
    e = np.abs(np.atleast_2d(np.asarray(errors, dtype=np.float64)))
    return np.asarray((e.sum(axis=1)[:, None] * e).sum(axis=0), dtype=np.float64)


def derived_eta_max(
    margin: WeightMargin, exposure: npt.ArrayLike, epsilon: float = DEFAULT_EPSILON
) -> float:
    """``epsilon * r_box / max_j X_j``: the cap whose worst-case drift over the errors of
    ``exposure`` stays within ``epsilon`` of the box margin.

    Raises:
        ConfigError: ``epsilon`` not in (0, 1], or no exposure (all errors zero).
    """
    if not 0.0 < epsilon <= 1.0:
        raise ConfigError(f"derived_eta_max: epsilon must be in (0, 1], got {epsilon}")
    x = float(np.max(np.asarray(exposure, dtype=np.float64)))
    if not x > 0.0:
        raise ConfigError("derived_eta_max: the errors are all zero; no drift to bound")
    return epsilon * margin.box_radius / x


@dataclass(frozen=True)
class CapDerivation:
    """The adaptive cap of a rig, from its design model and a run's errors.

    Attributes:
        margin: the weights' margin on the design model (:func:`weight_margin`).
        exposure: ``X_j`` of the run's errors (:func:`drift_exposure`), one per output.
        cycles: how many cycles the errors cover.
        epsilon: the share of the box margin the worst-case drift may use.
        eta_max: ``epsilon r_box / max_j X_j``.
        rounded: ``eta_max`` rounded down to 1, 2 or 5 times a power of ten (the default).
    """

    margin: WeightMargin
    exposure: tuple[float, ...]
    cycles: int
    epsilon: float
    eta_max: float
    rounded: float


def derive_cap(
    Ad: npt.ArrayLike,
    Bd: npt.ArrayLike,
    K: Sequence[float],
    period_s: float,
    errors: npt.ArrayLike,
    epsilon: float = DEFAULT_EPSILON,
) -> CapDerivation:
    """The cap of :func:`derived_eta_max` for the design ``(Ad, Bd, K)`` and ``errors``
    (``(N, s)``, e.g. a run of the LQR the weights were taught by).

    Raises:
        ConfigError: see :func:`weight_margin` and :func:`derived_eta_max`.
    """
    margin = weight_margin(Ad, Bd, K, period_s)
    e = np.atleast_2d(np.asarray(errors, dtype=np.float64))
    x = drift_exposure(e)
    cap = derived_eta_max(margin, x, epsilon)
    return CapDerivation(
        margin, tuple(float(v) for v in x), int(e.shape[0]), epsilon, cap, round_down_125(cap)
    )


def round_down_125(value: float) -> float:
    """The largest of 1, 2, 5 times a power of ten not above ``value`` (> 0)."""
    if not value > 0.0 or not math.isfinite(value):
        raise ValueError(f"round_down_125 needs a finite value > 0, got {value}")
    exp = math.floor(math.log10(value))
    # exp - 1 too: log10 may round a value just below a power of ten up to it.
    for e, mant in itertools.product((exp, exp - 1), (5.0, 2.0, 1.0)):
        cand = mant * 10.0**e
        if cand <= value * (1 + 1e-12):
            return cand
    raise AssertionError("unreachable: 5 * 10**(exp - 1) <= value")


@dataclass(frozen=True)
class EtaStats:
    """Theorem 1 and the learning rate over a run's ``/controller`` messages.

    Attributes:
        cycles: messages with a learning rate (PIDNNC cycles).
        bound_defined: cycles whose Theorem-1 bound was defined (``D q != 0``).
        capped: cycles on which the adaptive cap ``eta_max`` bound η.
        in_bound: defined cycles whose η satisfied (14)/(15).
        branch_14: defined cycles in branch (14) (η must be > 0).
        branch_15: defined cycles in branch (15) (η must be <= 0).
        median_abs_uncapped: median ``|eta_uncapped|`` over the defined cycles (adaptive:
            fraction x bound; fixed: η), or None.
        median_abs_bound: median of the bound's magnitude ``|b|`` (the end of
            ``eta_bound`` that is not 0) over the defined cycles, or None.
    """

    cycles: int
    bound_defined: int
    capped: int
    in_bound: int
    branch_14: int
    branch_15: int
    median_abs_uncapped: float | None
    median_abs_bound: float | None = None

    @property
    def capped_fraction(self) -> float | None:
        """``capped / bound_defined`` (None without a defined bound)."""
        return self.capped / self.bound_defined if self.bound_defined else None

    @property
    def in_bound_fraction(self) -> float | None:
        """``in_bound / bound_defined`` (None without a defined bound)."""
        return self.in_bound / self.bound_defined if self.bound_defined else None


def eta_statistics(messages: Iterable[Mapping[str, Any]]) -> EtaStats | None:
    """Count :class:`EtaStats` over ``/controller`` messages (None: no PIDNNC cycles).

    Logs written before ``eta_capped`` existed count as never capped.
    """
    cycles = defined = capped = inside = b14 = b15 = 0
    unc: list[float] = []
    bounds: list[float] = []
    for m in messages:
        if "eta" not in m:
            continue
        cycles += 1
        if m.get("eta_bound_defined") is not True:
            continue
        defined += 1
        capped += m.get("eta_capped") is True
        inside += m.get("eta_in_bound") is True
        branch = m.get("eta_branch")
        b14 += branch == "14"
        b15 += branch == "15"
        value = m.get("eta_uncapped", m.get("eta"))
        if isinstance(value, int | float) and math.isfinite(value):
            unc.append(abs(float(value)))
        bound = m.get("eta_bound")
        if isinstance(bound, list | tuple) and len(bound) == 2:
            bounds.append(max(abs(float(bound[0])), abs(float(bound[1]))))
    if not cycles:
        return None
    median = float(np.median(unc)) if unc else None
    median_b = float(np.median(bounds)) if bounds else None
    return EtaStats(cycles, defined, capped, inside, b14, b15, median, median_b)

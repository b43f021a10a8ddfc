"""Gain analysis: the closed-loop eigenvalues of the paper's K, and of its sign, unit and
ordering variants, on a rig's design model (continuous, ZOH, backward-difference velocities,
and backward differences with the servo lag). Rendered as ``docs/paper-gains.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import control
import numpy as np

from hil.campaigns.experiments.settings import Kind
from hil.control.controllers.lqr import PAPER_K_DOUBLE, PAPER_K_SINGLE
from hil.control.design import closed_loop_eigenvalues, design_matrices
from hil.errors import ConfigError
from hil.rig.config import RigConfig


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

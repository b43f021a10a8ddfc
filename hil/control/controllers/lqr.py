"""Discrete LQR design and the LQR state-feedback controller.

Convention (the paper's, section V-B): ``u = -K X`` with ``X`` in the paper
ordering ``[x, xdot, theta, thetadot, ...]`` (m, m/s, rad, rad/s) and ``u`` the
commanded cart acceleration in m/s^2.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypedDict

from hil.control import design_cache, design_data
from hil.control.controllers.base import ControlOutput, Measurement, control_output, is_ndarray
from hil.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    from hil.control.controllers.base import FloatArray

__all__ = [
    "PAPER_K_DOUBLE",
    "PAPER_K_SINGLE",
    "PAPER_PERIOD_S",
    "InitialWeights",
    "LqrController",
    "LqrDesign",
    "design_lqr",
    "pidnnc_initial_weights",
    "solve_lqr",
]

log = logging.getLogger(__name__)

#: The paper's sampling period T (section V-B), seconds.
PAPER_PERIOD_S = 0.005

#: The paper's single-pendulum gains ``[k_x, k_xdot, k_theta, k_thetadot]``, ``u = -K X``,
#: as printed (section V-B.1). With this repo's sign convention
#: (``theta'' = +26.2 theta + 2.67 u``) they do NOT stabilise the linearised
#: single rig; see docs/pidnnc.md.
PAPER_K_SINGLE: tuple[float, ...] = (-21.49, 14.79, 54.74, 9.00)

#: The paper's double-pendulum gains
#: ``[k_x, k_xdot, k_theta1, k_theta1dot, k_theta2, k_theta2dot]``, ``u = -K X``
#: (section V-B.2).
PAPER_K_DOUBLE: tuple[float, ...] = (32.1522, 28.1289, 129.3426, 1.9087, -234.6127, -33.4221)


class InitialWeights(TypedDict):
    """PIDNNC initial hidden-layer weights, each of length s (a plain dict at runtime)."""

    w1: tuple[float, ...]
    w2: tuple[float, ...]
    w3: tuple[float, ...]


def _flat_floats(K: Any) -> list[float]:
    """``[float(v) for v in np.asarray(K, dtype=np.float64).ravel()]``: for a flat tuple
    or list of numbers (the designed and the paper's gains) the same floats, without numpy
    (a PIDNNC run imports none, issue #24)."""
    if isinstance(K, tuple | list) and all(v.__class__ is float or v.__class__ is int for v in K):
        return [float(v) for v in K]
    import numpy as np

    return [float(v) for v in np.asarray(K, dtype=np.float64).ravel()]


def _frozen(a: npt.ArrayLike) -> FloatArray:
    import numpy as np

    arr = np.array(a, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class LqrDesign:
    """The result of :func:`design_lqr` (arrays are read-only).

    Attributes:
        K: gain row, shape ``(1, n)``, for ``u = -K X``.
        Ad: zero-order-hold discretised state matrix, ``(n, n)``.
        Bd: zero-order-hold discretised input matrix, ``(n, 1)``.
        eigenvalues: discrete closed-loop eigenvalues of ``Ad - Bd K`` (complex).
        period_s: sampling period T in seconds.
        q_diag: diagonal of the state weight Q.
        r: input weight R.
        source: where the design came from: ``"committed"`` (the package's
            :mod:`~hil.control.design_data`, the same on every machine), ``"cache"`` or
            ``"python-control"`` (designed in this process).
    """

    K: FloatArray
    Ad: FloatArray
    Bd: FloatArray
    eigenvalues: npt.NDArray[np.complex128]
    period_s: float
    q_diag: tuple[float, ...]
    r: float
    source: str = "python-control"

    @property
    def gains(self) -> tuple[float, ...]:
        """``K`` as a flat tuple of floats."""
        return tuple(float(v) for v in self.K.ravel())

    @property
    def spectral_radius(self) -> float:
        """``max |lambda|`` of the closed loop (< 1 means stable)."""
        import numpy as np

        return float(np.max(np.abs(self.eigenvalues)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable design record (for MCAP metadata)."""
        return {
            "K": list(self.gains),
            "period_s": self.period_s,
            "q_diag": list(self.q_diag),
            "r": self.r,
            "eigenvalues_re": [float(v.real) for v in self.eigenvalues],
            "eigenvalues_im": [float(v.imag) for v in self.eigenvalues],
        }


def design_lqr(
    A: npt.ArrayLike,
    B: npt.ArrayLike,
    q_diag: Sequence[float],
    r: float,
    period_s: float,
) -> LqrDesign:
    """Design a discrete LQR for the continuous plant ``Xdot = A X + B u``.

    The plant is discretised with a zero-order hold at ``period_s`` and
    ``K`` minimises ``sum X' Q X + R u^2`` with ``Q = diag(q_diag)``.

    Args:
        A: continuous state matrix ``(n, n)``, paper state ordering.
        B: continuous input matrix ``(n, 1)`` (or length n), input in m/s^2.
        q_diag: n non-negative state weights.
        r: positive input weight.
        period_s: sampling period T in seconds (> 0).

    Raises:
        ConfigError: on inconsistent shapes or invalid weights/period, or when
            the Riccati equation has no stabilising solution.
    """
    import numpy as np

    a = np.atleast_2d(np.asarray(A, dtype=np.float64))
    b = np.asarray(B, dtype=np.float64).reshape(a.shape[0], -1)
    n = a.shape[0]
    if a.shape != (n, n) or b.shape != (n, 1):
        raise ConfigError(f"design_lqr: A must be (n, n) and B (n, 1), got {a.shape}, {b.shape}")
    q = tuple(float(v) for v in q_diag)
    if len(q) != n or not all(math.isfinite(v) and v >= 0 for v in q):
        raise ConfigError(f"design_lqr: q_diag must be {n} finite numbers >= 0, got {q}")
    if not (math.isfinite(r) and r > 0):
        raise ConfigError(f"design_lqr: r must be finite and > 0, got {r}")
    if not (math.isfinite(period_s) and period_s > 0):
        raise ConfigError(f"design_lqr: period_s must be finite and > 0, got {period_s}")
    # A preset's design is the committed one (bit for bit the same on every machine); a
    # rig of the user's own is designed here, once, and cached.
    source = "committed"
    entry = design_data.lqr(a, b, q, float(r), float(period_s))
    if entry is None:
        source = "cache"
        entry = design_cache.load(a, b, q, float(r), float(period_s))
    if entry is None:
        source = "python-control"
        entry = solve_lqr(a, b, q, float(r), float(period_s))
        design_cache.store(a, b, q, float(r), float(period_s), entry)
    ad = np.asarray(entry["Ad"], dtype=np.float64)
    bd = np.asarray(entry["Bd"], dtype=np.float64)
    k = np.asarray(entry["K"], dtype=np.float64)
    eig = np.array([complex(re, im) for re, im in entry["eigenvalues"]], dtype=np.complex128)
    design = LqrDesign(
        K=_frozen(np.asarray(k).reshape(1, n)),
        Ad=_frozen(ad),
        Bd=_frozen(bd),
        eigenvalues=np.asarray(eig, dtype=np.complex128),
        period_s=float(period_s),
        q_diag=q,
        r=float(r),
        source=source,
    )
    log.debug("LQR K=%s, spectral radius %.6f (%s)", design.gains, design.spectral_radius, source)
    return design


def solve_lqr(
    a: npt.NDArray[np.float64],
    b: npt.NDArray[np.float64],
    q: tuple[float, ...],
    r: float,
    period_s: float,
) -> design_cache.CacheEntry:
    """The design itself, with python-control (imported here: it takes ~1 s, with scipy
    and matplotlib, and a cached design does not need it).

    Raises:
        ConfigError: no stabilising solution.
    """
    import control
    import numpy as np

    n = a.shape[0]
    sysd = control.c2d(control.ss(a, b, np.eye(n), np.zeros((n, 1))), period_s, method="zoh")
    ad = np.asarray(sysd.A, dtype=np.float64)
    bd = np.asarray(sysd.B, dtype=np.float64)
    try:
        k, s, eig = control.dlqr(ad, bd, np.diag(q), np.array([[r]]))
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as err:
        raise ConfigError(f"design_lqr: no stabilising solution: {err}") from err
    return {
        "K": np.asarray(k, dtype=np.float64).reshape(1, n).tolist(),
        "Ad": ad.tolist(),
        "Bd": bd.tolist(),
        "S": np.asarray(s, dtype=np.float64).tolist(),
        "eigenvalues": [[float(v.real), float(v.imag)] for v in np.asarray(eig).ravel()],
    }


def pidnnc_initial_weights(
    K: Sequence[float] | npt.ArrayLike,
    period_s: float,
    integral_gains: Sequence[float] | None = None,
) -> InitialWeights:
    """Initial PIDNNC hidden-layer weights from state-feedback gains (section V-B.2).

    With ``e_j = -y_j`` and backward-difference velocities, ``u = -K X`` equals
    the PIDNNC output (4) with ``w2j = k_pos_j`` (``K[0::2]``) and
    ``w3j = k_vel_j / T`` (``K[1::2] / T``). ``w1j`` maps an integral gain of
    ``u = -k_int_j * integral(y_j dt)``: the I node sums ``e_j`` once per period,
    so ``w1j = k_int_j * T``; it is 0 where there is no integral gain (LQR).

    Args:
        K: ``2 s`` gains in the paper ordering, ``u = -K X``.
        period_s: sampling period T in seconds.
        integral_gains: optional ``s`` integral gains ``k_int_j`` (u per output·s).

    Returns:
        ``{"w1": (...), "w2": (...), "w3": (...)}``, each of length s, usable as
        ``PidnncConfig(**pidnnc_initial_weights(K, T), ...)``.

    Raises:
        ConfigError: if K has odd length, or lengths or the period are invalid.
    """
    gains = _flat_floats(K)
    if len(gains) == 0 or len(gains) % 2:
        raise ConfigError(f"K must have 2*s entries, got {len(gains)}")
    if not (math.isfinite(period_s) and period_s > 0):
        raise ConfigError(f"period_s must be finite and > 0, got {period_s}")
    s = len(gains) // 2
    if integral_gains is None:
        w1 = (0.0,) * s
    else:
        ki = [float(v) for v in integral_gains]
        if len(ki) != s:
            raise ConfigError(f"integral_gains must have {s} entries, got {len(ki)}")
        w1 = tuple(v * period_s for v in ki)
    return {
        "w1": w1,
        "w2": tuple(gains[0::2]),
        "w3": tuple(v / period_s for v in gains[1::2]),
    }


class LqrController:
    """State feedback ``u = -K x_hat`` (pure, stateless apart from nothing).

    Args:
        K: ``n`` gains in the paper ordering (``u = -K X``), any shape that
            flattens to n.
        name: controller name for logs.
        design: the :class:`LqrDesign` it came from, recorded by :meth:`describe`.
    """

    #: The step takes ``meas.x_hat`` as a list of floats (base.Controller).
    takes_floats = True
    #: The internals begin with the measurement's ``k`` and ``t``: the loop writes them as
    #: ``/controller``'s record itself, not a copy with k and t put in front (as the
    #: PIDNNC's, hil.control.controllers.pidnnc).
    internals_logged = True

    def __init__(
        self,
        K: Sequence[float] | npt.ArrayLike,
        name: str = "lqr",
        design: LqrDesign | None = None,
    ) -> None:
        gains = tuple(_flat_floats(K))
        if not gains or not all(math.isfinite(v) for v in gains):
            raise ConfigError(f"LQR gains must be non-empty and finite, got {gains}")
        self.name = name
        self.K = gains
        self.design = design
        #: False (the loop's, when nothing logs /controller: base.Controller): a step's
        #: internals are empty (the loop reads none of them), the command the same
        self.log_internals = True

    def set_gains(
        self, K: Sequence[float] | npt.ArrayLike, design: LqrDesign | None = None
    ) -> None:
        """New gains from the next step on (live tuning: a design made off the loop, swapped
        in between two cycles, :mod:`hil.control.tuning`).

        Raises:
            ConfigError: not as many finite gains as before.
        """
        gains = tuple(_flat_floats(K))
        if len(gains) != len(self.K) or not all(math.isfinite(v) for v in gains):
            raise ConfigError(f"LQR gains must be {len(self.K)} finite numbers, got {gains}")
        self.K = gains
        self.design = design

    def reset(self) -> None:
        """Nothing to forget: LQR is memoryless (the estimator holds the history)."""

    def step(self, meas: Measurement) -> ControlOutput:
        """``u = -K @ meas.x_hat`` in m/s^2; internals ``{"k": meas.k, "t": meas.t_s,
        "x_hat": [...]}`` (``{}`` while :attr:`log_internals` is False).

        Raises:
            ValueError: if ``x_hat`` does not have ``len(K)`` entries.
        """
        xv = meas.x_hat
        # A list is the estimator's, new each cycle (base.Measurement): logged as it is.
        x = xv if xv.__class__ is list else (xv.tolist() if is_ndarray(xv) else list(xv))
        gains = self.K
        if len(x) != len(gains):
            raise ValueError(f"x_hat has {len(x)} entries, K has {len(gains)}")
        u = 0.0
        # the lengths are checked: no strict=, whose keyword CPython parses on every call
        for k, xi in zip(gains, x):  # noqa: B905
            u -= k * xi
        if not self.log_internals:
            return control_output(u, {})
        return control_output(u, {"k": meas.k, "t": meas.t_s, "x_hat": x})

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable configuration: gains and, if known, the design inputs."""
        out: dict[str, Any] = {"type": "lqr", "name": self.name, "K": list(self.K)}
        if self.design is not None:
            out["design"] = self.design.to_dict()
        return out

    @classmethod
    def from_describe(cls, d: dict[str, Any]) -> LqrController:
        """Rebuild from :meth:`describe` output (the design record is not rebuilt).

        Raises:
            ConfigError: if ``d`` is not an LQR description.
        """
        if d.get("type") != "lqr" or "K" not in d:
            raise ConfigError(f"not an LQR description: {d!r}")
        return cls(d["K"], name=str(d.get("name", "lqr")))

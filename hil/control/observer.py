"""A steady-state Kalman observer of the rig's design model: velocities a real encoder can feed.

The design model (:func:`hil.control.model.linear_model`, the model the LQR is designed
on) is discretised with a zero-order hold at the period T, ``X(k+1) = Ad X(k) + Bd u(k)
+ G w(k)``, ``y(k) = C X(k) + v(k)``, with ``C`` picking the positions (the encoders).
Process noise ``w`` is a white acceleration on each degree of freedom held over the
period (``G`` has ``T^2/2`` and ``T`` in the DOF's position and velocity rows),
standard deviation ``accel_noise`` (m/s^2 for the cart, rad/s^2 for the angles): what
the design model leaves out (the servo's lag, friction, mass errors, force pulses).
Measurement noise ``v`` defaults to the encoder's quantisation, ``q/sqrt(12)`` with
``q = 1 / counts_per_unit``. ``control.dlqe`` solves the Riccati equation for the
prediction covariance ``P``; the observer is used in its *current* (filter) form,

    prediction  X^-(k) = Ad(dt) X^(k-1) + Bd(dt) u(k-1)
    correction  X^(k)  = X^-(k) + M (y(k) - C X^-(k)),   M = P C' (C P C' + R)^-1

so ``y(k)`` enters the estimate used at k (the predictor form, ``Ad M``, would add a
sample of delay). ``dt`` is the card's time between the two samples
(:func:`hil.control.estimator.sample_periods` periods of T): after a missed sample or a
host stall the prediction runs over the time that really passed, with the command the
card held. The gain ``M`` stays the one designed for T.

A preset's observer (and those of the paper reproduction's rigs) is committed data
(:mod:`hil.control.design_data`), the same on every machine; any other is designed here.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from hil.control import design_data
from hil.control.controllers.base import FloatArray
from hil.errors import ConfigError

__all__ = ["KalmanObserver", "noise_model", "observer_gain", "solve_observer"]

log = logging.getLogger(__name__)

#: Transition matrices for intervals other than one period are cached up to this many.
_CACHE_MAX: Final = 64

_Rows = tuple[tuple[float, ...], ...]


def _rows(matrix: npt.ArrayLike) -> _Rows:
    return tuple(tuple(float(v) for v in row) for row in np.atleast_2d(np.asarray(matrix)))


def _dot(row: tuple[float, ...], xs: Sequence[float]) -> float:
    """``sum(row[i] * xs[i])`` left to right in IEEE doubles (no FMA, no reordering)."""
    total = 0.0
    for a, b in zip(row, xs, strict=True):
        total += a * b
    return total


def _zoh(a: FloatArray, b: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """``(Ad, Bd)`` of ``Xdot = A X + B u`` held over ``dt_s`` (matrix exponential)."""
    n, m = b.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a * dt_s
    aug[:n, n:] = b * dt_s
    import scipy.linalg  # only for an interval other than a committed design's period

    e = scipy.linalg.expm(aug)
    return e[:n, :n].copy(), e[:n, n:].copy()


def observer_gain(
    A: npt.ArrayLike,
    B: npt.ArrayLike,
    period_s: float,
    accel_noise: Sequence[float],
    measurement_noise: Sequence[float],
    input_noise: float = 0.0,
) -> tuple[FloatArray, FloatArray, FloatArray, npt.NDArray[np.complex128]]:
    """Design the steady-state Kalman filter of the discretised design model.

    Args:
        A: continuous state matrix ``(n, n)``, paper ordering ``[x, xdot, theta, ...]``.
        B: continuous input matrix ``(n, 1)``, input in m/s^2.
        period_s: sampling period T, s.
        accel_noise: standard deviation of the white acceleration on each of the
            ``s = n/2`` degrees of freedom, SI (m/s^2, rad/s^2), > 0.
        measurement_noise: standard deviation of each position measurement, SI, > 0.
        input_noise: standard deviation of the error of the cart's acceleration against
            the command, m/s^2 (>= 0): it enters where u enters, through ``Bd``, so it
            moves the angles as the model says a cart acceleration does.

    Returns:
        ``(Ad, Bd, M, eigenvalues)``: the ZOH model, the current-form gain ``M``
        (``n x s``) and the eigenvalues of the estimation error's dynamics
        ``(I - M C) Ad``.

    Raises:
        ConfigError: inconsistent shapes, non-positive noises or period, or a
            Riccati equation without a stabilising solution.
    """
    a = np.atleast_2d(np.asarray(A, dtype=np.float64))
    n = a.shape[0]
    b = np.asarray(B, dtype=np.float64).reshape(n, -1)
    if a.shape != (n, n) or b.shape != (n, 1) or n % 2:
        raise ConfigError(f"observer: A must be (n, n), n even, B (n, 1); got {a.shape}, {b.shape}")
    s = n // 2
    qa = [float(v) for v in accel_noise]
    rv = [float(v) for v in measurement_noise]
    if len(qa) != s or len(rv) != s:
        raise ConfigError(f"observer: accel_noise and measurement_noise need {s} entries each")
    if not all(math.isfinite(v) and v > 0 for v in qa + rv):
        raise ConfigError(f"observer: noises must be finite and > 0, got {qa}, {rv}")
    if not (math.isfinite(input_noise) and input_noise >= 0):
        raise ConfigError(f"observer: input_noise must be finite and >= 0, got {input_noise}")
    if not (math.isfinite(period_s) and period_s > 0):
        raise ConfigError(f"observer: period_s must be finite and > 0, got {period_s}")
    committed = design_data.observer(a, b, float(period_s), tuple(qa), tuple(rv), input_noise)
    if committed is not None:
        # A preset's observer: the committed design, the same on every machine.
        return (
            np.asarray(committed["Ad"], dtype=np.float64),
            np.asarray(committed["Bd"], dtype=np.float64),
            np.asarray(committed["M"], dtype=np.float64),
            np.array([complex(re, im) for re, im in committed["eigenvalues"]]),
        )
    return solve_observer(a, b, float(period_s), qa, rv, input_noise)[:4]


def noise_model(
    bd: FloatArray,
    period_s: float,
    accel_noise: Sequence[float],
    measurement_noise: Sequence[float],
    input_noise: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(C, G, Q, R)`` of the module docstring's noise model (``Bd`` is the ZOH input
    matrix, for the input noise)."""
    n = bd.shape[0]
    s = n // 2
    c = np.zeros((s, n))
    g = np.zeros((n, s))
    for j in range(s):
        c[j, 2 * j] = 1.0
        g[2 * j, j] = period_s**2 / 2.0
        g[2 * j + 1, j] = period_s
    qn = np.diag(np.square(list(accel_noise)))
    if input_noise > 0:
        g = np.hstack([g, bd])
        qn = np.diag(np.square([*accel_noise, input_noise]))
    rn = np.diag(np.square(list(measurement_noise)))
    return c, g, qn, rn


def solve_observer(
    a: FloatArray,
    b: FloatArray,
    period_s: float,
    accel_noise: Sequence[float],
    measurement_noise: Sequence[float],
    input_noise: float,
) -> tuple[FloatArray, FloatArray, FloatArray, npt.NDArray[np.complex128], FloatArray]:
    """:func:`observer_gain` computed here with scipy and python-control (no committed
    design; the arguments are checked by the caller), and the prediction covariance ``P``
    last: ``(Ad, Bd, M, eigenvalues, P)``.

    Raises:
        ConfigError: the Riccati equation has no stabilising solution.
    """
    n = a.shape[0]
    ad, bd = _zoh(a, b, period_s)
    c, g, qn, rn = noise_model(bd, period_s, accel_noise, measurement_noise, input_noise)
    import control  # only without a committed design: ~1 s with scipy.signal and matplotlib

    try:
        _l, p, _e = control.dlqe(ad, g, c, qn, rn)
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as err:
        raise ConfigError(f"observer: no stabilising Kalman gain: {err}") from err
    p = np.asarray(p, dtype=np.float64)
    m = p @ c.T @ np.linalg.inv(c @ p @ c.T + rn)
    eig = np.linalg.eigvals((np.eye(n) - m @ c) @ ad).astype(np.complex128)
    return ad, bd, m, eig, p


class KalmanObserver:
    """The current-form steady-state Kalman filter of the design model (module docstring).

    Args:
        A: continuous design model ``(n, n)``, paper ordering.
        B: continuous input matrix ``(n, 1)``, m/s^2 input.
        period_s: sampling period T, s.
        accel_noise: per degree of freedom, SI (see :func:`observer_gain`).
        measurement_noise: per position output, SI.
        history_init: ``"first-sample"`` (the first estimate is ``[y(0), 0, ...]``,
            no velocity kick) or ``"zero"`` (the prior before the first sample is 0,
            like the paper's ``e(-1) = 0``).
        input_noise: the cart's acceleration error against the command, m/s^2.

    Raises:
        ConfigError: see :func:`observer_gain`, or an unknown ``history_init``.
    """

    kind = "observer"

    def __init__(
        self,
        A: npt.ArrayLike,
        B: npt.ArrayLike,
        period_s: float,
        accel_noise: Sequence[float],
        measurement_noise: Sequence[float],
        history_init: str = "first-sample",
        input_noise: float = 0.0,
    ) -> None:
        if history_init not in ("first-sample", "zero"):
            raise ConfigError(f"observer: unknown history_init {history_init!r}")
        self._a = np.atleast_2d(np.asarray(A, dtype=np.float64))
        self._b = np.asarray(B, dtype=np.float64).reshape(self._a.shape[0], -1)
        self.period_s = float(period_s)
        self.accel_noise = tuple(float(v) for v in accel_noise)
        self.measurement_noise = tuple(float(v) for v in measurement_noise)
        self.history_init = history_init
        self.input_noise = float(input_noise)
        ad, bd, m, eig = observer_gain(
            self._a, self._b, period_s, self.accel_noise, self.measurement_noise, self.input_noise
        )
        self.n_outputs = self._a.shape[0] // 2
        self.Ad, self.Bd, self.M, self.eigenvalues = ad, bd, m, eig
        # The per-step maths is plain Python floats, row by row in a fixed order: numpy's
        # matrix products of small arrays go to the BLAS, whose kernels (FMA, summation
        # order) differ between builds and CPUs, and a run must be the same on any machine.
        # (Ad rows, Bd's column) per interval; one period's is kept apart (the common case).
        self._cache: dict[float, tuple[_Rows, tuple[float, ...]]] = {}
        self._one_period = (_rows(ad), tuple(float(v) for v in bd[:, 0]))
        self._m_rows = _rows(m)
        self.reset()

    def reset(self) -> None:
        """Forget the estimate and the last command."""
        self._x: list[float] | None = None
        self._u = 0.0

    def command_applied(self, u_mps2: float) -> None:
        """The command the card applies from this sample on (after the loop's limits)."""
        self._u = float(u_mps2)

    def _transition(self, periods: float) -> tuple[_Rows, tuple[float, ...]]:
        """``(Ad, Bd[:, 0])`` over ``periods`` periods."""
        if periods == 1:
            return self._one_period
        hit = self._cache.get(periods)
        if hit is None:
            if len(self._cache) >= _CACHE_MAX:
                self._cache.clear()
            ad, bd = _zoh(self._a, self._b, periods * self.period_s)
            hit = self._cache[periods] = (_rows(ad), tuple(float(v) for v in bd[:, 0]))
        return hit

    def update(self, y: FloatArray, periods: float = 1) -> FloatArray:
        """``[y_0, v^_0, y_1, v^_1, ...]``: the measured positions and the filter's velocities.

        Args:
            y: the measured positions (SI), ``s`` entries.
            periods: the card's time since the previous sample, in periods
                (:func:`hil.control.estimator.sample_periods`); not positive counts as 1.
        """
        ys = [float(v) for v in y]
        s = len(ys)
        if self._x is None:
            prior = [0.0] * (2 * s)
            if self.history_init == "first-sample":
                prior[0::2] = ys
        else:
            ad, bd_col = self._transition(periods if periods > 0 else 1)
            xs, u = self._x, self._u
            prior = [_dot(row, xs) + bj * u for row, bj in zip(ad, bd_col, strict=True)]
        innovation = [yj - pj for yj, pj in zip(ys, prior[0::2], strict=True)]
        x = [pi + _dot(row, innovation) for pi, row in zip(prior, self._m_rows, strict=True)]
        self._x = x
        # The controllers get the measured positions and the estimated velocities: the
        # choice of estimator changes the velocities only (and with eta = 0 the PIDNNC,
        # whose P node reads y, stays the LQR whatever the estimator).
        out = list(x)
        out[0::2] = ys
        return np.array(out, dtype=np.float64)

    @property
    def state(self) -> FloatArray | None:
        """The filter's own estimate ``X^(k)`` (filtered positions too), or None."""
        return None if self._x is None else np.array(self._x, dtype=np.float64)

    def describe(self) -> dict[str, Any]:
        """The design inputs and the resulting gain and poles (JSON-serialisable)."""
        # |ln z| / (2 pi T): the natural frequency of each error mode, Hz.
        poles_hz = [
            abs(complex(np.log(max(abs(z), 1e-300) * np.exp(1j * np.angle(z)))))
            / (2 * math.pi * self.period_s)
            for z in self.eigenvalues
        ]
        return {
            "kind": self.kind,
            "history_init": self.history_init,
            "input_noise": self.input_noise,
            "accel_noise": list(self.accel_noise),
            "measurement_noise": list(self.measurement_noise),
            "gain": [[float(v) for v in row] for row in self.M],
            "eigenvalues_re": [float(z.real) for z in self.eigenvalues],
            "eigenvalues_im": [float(z.imag) for z in self.eigenvalues],
            "poles_hz": sorted(float(v) for v in poles_hz),
        }

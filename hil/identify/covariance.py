"""The covariance of ``hil identify``'s estimates: a HAC (Newey-West) sandwich.

An output-error fit's residuals are not independent: the encoders' quantisation, a
slowly wandering model error and the simulation's own state carry an error from one
sample into the next. ``cov = s^2 (J^T J)^-1`` assumes they are, and is too narrow when
they are not. The sandwich ``cov = H^-1 S H^-1`` with ``H = J^T J`` and ``S`` the
long-run covariance of the scores ``g_t = sum_channels J_t r_t`` (one per sample) does not:
``S = sum_l w_l Gamma_l`` over the lags ``|l| <= L`` with Bartlett weights
``w_l = 1 - |l| / (L + 1)`` (Newey & West 1987, positive semi-definite by construction),
summed over the records (independent of one another). The lag ``L`` is Andrews' (1991)
plug-in for the Bartlett kernel from the scores' AR(1) coefficients,
``L = 1.1447 (alpha n)^(1/3)``: a few samples for white residuals, and as many as their
correlation needs otherwise. For white residuals it is the usual ``s^2 (J^T J)^-1``.

References: W. K. Newey, K. D. West, "A simple, positive semi-definite,
heteroskedasticity and autocorrelation consistent covariance matrix", Econometrica 55
(1987); D. W. K. Andrews, "Heteroskedasticity and autocorrelation consistent covariance
matrix estimation", Econometrica 59 (1991), eq. 6.4 and the Bartlett row of its table.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Block", "Covariance", "andrews_lag", "hac_covariance"]


@dataclass(frozen=True)
class Block:
    """One record's rows in the residual vector: ``n_t`` samples of ``n_ch`` channels,
    sample-major, from row ``start``."""

    start: int
    n_t: int
    n_ch: int

    @property
    def stop(self) -> int:
        """One past the block's last row."""
        return self.start + self.n_t * self.n_ch


@dataclass(frozen=True)
class Covariance:
    """The sandwich covariance and what it was made from.

    Attributes:
        cov: ``(p, p)`` covariance of the fit's coordinates.
        white: ``s^2 (J^T J)^-1``, what independent residuals would give.
        lags: each block's Bartlett lag ``L`` (samples of the fit).
    """

    cov: np.ndarray
    white: np.ndarray
    lags: tuple[int, ...]

    @property
    def inflation(self) -> np.ndarray:
        """Each coordinate's standard deviation over the independent-residual one."""
        w = np.sqrt(np.maximum(np.diag(self.white), 1e-300))
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0)) / w


def andrews_lag(scores: np.ndarray) -> int:
    """Andrews' (1991) Bartlett lag for the score series ``(n, p)``: each column's AR(1)
    coefficient ``rho`` (columns scaled to unit variance, so none dominates), ``alpha =
    sum 4 rho^2 / ((1 - rho)^6 (1 + rho)^2) / sum 1 / (1 - rho)^4``, ``L = 1.1447 (alpha
    n)^(1/3)``, at least 1 and at most ``n / 4``."""
    n = scores.shape[0]
    if n < 8:
        return 1
    g = scores - scores.mean(axis=0)
    num = den = 0.0
    for col in g.T:
        ss = float(col[:-1] @ col[:-1])
        if ss <= 0.0:
            continue
        rho = min(max(float(col[1:] @ col[:-1]) / ss, -0.97), 0.97)
        num += 4.0 * rho * rho / ((1.0 - rho) ** 6 * (1.0 + rho) ** 2)
        den += 1.0 / (1.0 - rho) ** 4
    alpha = num / den if den > 0 else 0.0
    return int(min(max(math.ceil(1.1447 * (alpha * n) ** (1.0 / 3.0)), 1), n // 4))


def hac_covariance(
    jac: np.ndarray, resid: np.ndarray, blocks: Sequence[Block], lags: int | None = None
) -> Covariance:
    """The HAC sandwich covariance of a least-squares fit (module docstring).

    Args:
        jac: ``(m, p)`` Jacobian of the residuals at the optimum.
        resid: ``(m,)`` the residuals there.
        blocks: the records' layout in ``resid`` (they cover it).
        lags: a fixed Bartlett lag (None: Andrews' plug-in per block).

    Raises:
        numpy.linalg.LinAlgError: ``J^T J`` is singular.
    """
    m, p = jac.shape
    h_inv = np.linalg.inv(jac.T @ jac)
    dof = m / max(m - p, 1)  # the usual small-sample correction
    s = np.zeros((p, p))
    used = []
    for b in blocks:
        jb = jac[b.start : b.stop]
        rb = resid[b.start : b.stop]
        g = (jb * rb[:, None]).reshape(b.n_t, b.n_ch, p).sum(axis=1)
        lag = andrews_lag(g) if lags is None else lags
        used.append(lag)
        s += g.T @ g
        for k in range(1, min(lag, b.n_t - 1) + 1):
            gam = g[k:].T @ g[:-k]
            s += (1.0 - k / (lag + 1.0)) * (gam + gam.T)
    cov = dof * h_inv @ s @ h_inv
    white = h_inv * float(resid @ resid) / max(m - p, 1)
    return Covariance(0.5 * (cov + cov.T), white, tuple(used))

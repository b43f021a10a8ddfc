"""The HAC sandwich of ``hil identify``'s intervals (hil/identify/covariance.py) on
linear least squares, where the true covariance is known: it is the usual one for
independent residuals, and holds where the usual one is far too narrow (correlated
residuals), across seeded replications."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import toeplitz

from hil.identify.covariance import Block, andrews_lag, hac_covariance

N = 600
RHO = 0.8


def _design() -> np.ndarray:
    t = np.linspace(0.0, 6.0, N)
    return np.column_stack([np.ones(N), np.sin(1.3 * t), t / 6.0])


def _ar1(rng: np.random.Generator, rho: float) -> np.ndarray:
    e = rng.standard_normal(N)
    out = np.empty(N)
    out[0] = e[0] / np.sqrt(1 - rho * rho)
    for k in range(1, N):
        out[k] = rho * out[k - 1] + e[k]
    return out


def _fit(x: np.ndarray, y: np.ndarray, lags: int | None = None) -> tuple[np.ndarray, object]:
    beta = np.linalg.lstsq(x, y, rcond=None)[0]
    return beta, hac_covariance(x, y - x @ beta, [Block(0, N, 1)], lags)


def test_independent_residuals_give_the_usual_covariance() -> None:
    rng = np.random.default_rng(1)
    x = _design()
    _, cov = _fit(x, x @ [1.0, 2.0, 3.0] + 0.1 * rng.standard_normal(N))
    assert max(cov.lags) <= 6
    np.testing.assert_allclose(np.diag(cov.cov), np.diag(cov.white), rtol=0.25)


def test_correlated_residuals_the_sandwich_holds_and_the_usual_one_does_not() -> None:
    x = _design()
    sigma = toeplitz(RHO ** np.arange(N)) / (1 - RHO * RHO)
    xtx_inv = np.linalg.inv(x.T @ x)
    true_sd = np.sqrt(np.diag(xtx_inv @ x.T @ sigma @ x @ xtx_inv))
    rng = np.random.default_rng(7)
    hac_hits = white_hits = 0
    reps = 200
    ratios = []
    for _ in range(reps):
        beta, cov = _fit(x, x @ [1.0, 2.0, 3.0] + _ar1(rng, RHO))
        err = np.abs(beta - [1.0, 2.0, 3.0])
        sd = np.sqrt(np.diag(cov.cov))
        hac_hits += int(err[1] <= 1.96 * sd[1])
        white_hits += int(err[1] <= 1.96 * np.sqrt(cov.white[1, 1]))
        ratios.append(sd / true_sd)
    # the slope of the sine: independent-residual intervals cover far less than 95 %
    assert white_hits / reps < 0.7
    assert hac_hits / reps >= 0.88
    assert np.median(np.array(ratios), axis=0)[1] == pytest.approx(1.0, abs=0.3)


def test_the_lag_grows_with_the_correlation() -> None:
    rng = np.random.default_rng(3)
    white = andrews_lag(rng.standard_normal((N, 2)))
    correlated = andrews_lag(np.column_stack([_ar1(rng, 0.9), _ar1(rng, 0.9)]))
    assert white <= 4 < 15 < correlated <= N // 4


def test_channels_of_one_sample_are_summed_into_one_score() -> None:
    """Two channels per sample, sample-major: the same as the one-channel sum when a
    sample's two rows share their noise."""
    rng = np.random.default_rng(5)
    x = _design()
    e = _ar1(rng, 0.5)
    x2 = np.repeat(x, 2, axis=0)
    y2 = np.repeat(x @ [1.0, 2.0, 3.0] + e, 2)
    beta = np.linalg.lstsq(x2, y2, rcond=None)[0]
    two = hac_covariance(x2, y2 - x2 @ beta, [Block(0, N, 2)], lags=10)
    _, one = _fit(x, x @ [1.0, 2.0, 3.0] + e, lags=10)
    # the same scores; only the small-sample factor m / (m - p) differs
    dof = (2 * N / (2 * N - 3)) / (N / (N - 3))
    np.testing.assert_allclose(two.cov, one.cov * dof, rtol=1e-9)

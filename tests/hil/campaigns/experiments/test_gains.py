"""The paper's K on the preset rigs: closed-loop eigenvalues of the printed gains and of
their sign/unit variants (hil.campaigns.experiments.gains).

Expected results are decided from first principles: a spectral radius above or below 1
from the design functions, and a characteristic polynomial derived by hand.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.campaigns.experiments.gains import (
    gain_eigenvalues,
    paper_gain_analysis,
    paper_gain_variants,
)
from hil.control.controllers.base import Measurement
from hil.control.controllers.lqr import PAPER_K_DOUBLE, PAPER_K_SINGLE
from hil.control.controllers.pidnnc import Pidnnc
from hil.control.design import closed_loop_eigenvalues, design_matrices, lqr_design, pidnnc_config
from hil.rig.config import load_rig


def _flip_xdot(k: tuple[float, ...]) -> tuple[float, ...]:
    return (k[0], -k[1], k[2], k[3])


def _hand_char_poly(a: float, d: float, b: float, k: tuple[float, ...]) -> np.ndarray:
    """det(sI - (A - BK)) for x'' = u, theta'' = a theta + d theta' + b u, u = -K X.

    From s^2 X = U, (s^2 - d s - a) Theta = b U and U = -(k1 + k2 s) X - (k3 + k4 s) Theta:
    s^2 (s^2 - d s - a) + (k1 + k2 s)(s^2 - d s - a) + b s^2 (k3 + k4 s) = 0, i.e.
    s^4 + (k2 + b k4 - d) s^3 + (k1 + b k3 - a - d k2) s^2 - (a k2 + d k1) s - a k1.
    """
    k1, k2, k3, k4 = k
    return np.array([1.0, k2 + b * k4 - d, k1 + b * k3 - a - d * k2, -(a * k2 + d * k1), -a * k1])


def test_single_paper_k_as_printed_is_unstable_and_kxdot_flip_is_stable() -> None:
    rig = load_rig("single")
    printed = np.abs(closed_loop_eigenvalues(rig, PAPER_K_SINGLE))
    flipped = np.abs(closed_loop_eigenvalues(rig, _flip_xdot(PAPER_K_SINGLE)))
    assert printed.max() > 1.0
    assert flipped.max() < 1.0
    # The same verdict in the four loops of the analysis.
    checks = {c.variant.name: c for c in paper_gain_analysis(rig)}
    assert not checks["as printed"].stable
    assert checks["as printed"].max_real > 0
    assert checks["as printed"].radius_bd > 1.0 and checks["as printed"].radius_bd_lag > 1.0
    assert checks["k_xdot flipped"].stable
    assert checks["k_xdot flipped"].radius_bd_lag < 1.0


def test_single_characteristic_polynomial_by_hand() -> None:
    rig = load_rig("single")
    A, B = design_matrices(rig)
    a, d, b = A[3, 2], A[3, 3], B[3, 0]
    for k in (PAPER_K_SINGLE, _flip_xdot(PAPER_K_SINGLE)):
        kr = np.asarray(k).reshape(1, 4)
        np.testing.assert_allclose(np.poly(A - B @ kr), _hand_char_poly(a, d, b, k), rtol=1e-9)
        hand_roots = np.sort_complex(np.roots(_hand_char_poly(a, d, b, k)))
        cont = np.sort_complex(np.asarray(gain_eigenvalues(rig, k).continuous))
        np.testing.assert_allclose(hand_roots, cont, rtol=1e-7, atol=1e-9)
    # As printed, the s^1 coefficient -(a k2 + d k1) is negative: a coefficient of the
    # wrong sign is enough for instability (a necessary condition of Routh-Hurwitz fails).
    coeffs = _hand_char_poly(a, d, b, PAPER_K_SINGLE)
    assert coeffs[3] < 0
    assert max(r.real for r in np.roots(coeffs)) > 0
    # Flipped: all coefficients positive and the Routh-Hurwitz conditions of a quartic hold.
    c = _hand_char_poly(a, d, b, _flip_xdot(PAPER_K_SINGLE))
    assert np.all(c > 0)
    a1, a2, a3, a4 = c[1:]
    assert a1 * a2 > a3
    assert a1 * a2 * a3 > a3 * a3 + a1 * a1 * a4


def test_no_sign_convention_or_unit_rescues_the_printed_single_k() -> None:
    rig = load_rig("single")
    for check in paper_gain_analysis(rig):
        if "k_xdot flipped" in check.variant.name:
            continue
        # Every reading without the k_xdot sign change keeps k_x and k_xdot of opposite
        # signs, which the hand polynomial shows unstable for any upright pendulum.
        k = check.variant.K
        assert k[0] * k[1] < 0, check.variant.name
        assert not check.stable, check.variant.name


def test_double_paper_k_as_printed_is_stable_on_the_preset() -> None:
    rig = load_rig("double")
    assert np.abs(closed_loop_eigenvalues(rig, PAPER_K_DOUBLE)).max() < 1.0
    checks = {c.variant.name: c for c in paper_gain_analysis(rig)}
    assert checks["as printed"].stable
    assert not checks["all negated"].stable  # u = +KX adds an unstable real pole
    # The sign variants move eigenvalues across the imaginary axis.
    assert not checks["angles negated"].stable


def test_variant_transformations() -> None:
    single = {v.name: v.K for v in paper_gain_variants("single")}
    k = PAPER_K_SINGLE
    assert single["as printed"] == k
    assert single["all negated"] == tuple(-v for v in k)
    assert single["angles negated"] == (k[0], k[1], -k[2], -k[3])
    assert single["θ in degrees"][2] == pytest.approx(k[2] * 180 / np.pi)
    assert single["x in cm"][:2] == pytest.approx((k[0] * 100, k[1] * 100))
    double = {v.name: v.K for v in paper_gain_variants("double")}
    kd = PAPER_K_DOUBLE
    # theta2 relative to link 1: k3 (th1) + k5 (th2 - th1) = (k3 - k5) th1 + k5 th2.
    assert double["θ2 relative"] == (kd[0], kd[1], kd[2] - kd[4], kd[3] - kd[5], kd[4], kd[5])


@pytest.mark.parametrize(
    ("kind", "gains"),
    [("single", "paper"), ("single", "paper-flipped"), ("double", "designed")],
)
def test_backward_difference_radius_matches_the_pidnnc_at_eta_zero(kind: str, gains: str) -> None:
    """The 'BD' loop of the analysis is the implemented controller: drive the ZOH plant
    with the PIDNNC itself at eta = 0 and measure the growth rate of the state, which
    tends to the spectral radius of the closed loop."""
    rig = load_rig(kind)
    d = lqr_design(rig)
    K = {
        "paper": PAPER_K_SINGLE,
        "paper-flipped": _flip_xdot(PAPER_K_SINGLE),
        "designed": d.gains,
    }[gains]
    ad, bd = np.asarray(d.Ad), np.asarray(d.Bd).ravel()
    pid = Pidnnc(pidnnc_config(rig, K, eta=0.0, overrides={"history_init": "paper"}))
    n = ad.shape[0]
    z = np.zeros(n)
    z[2] = 0.01
    y_prev = np.zeros(rig.n_outputs)
    norms = []
    for k in range(1500):
        y = z[0::2].copy()
        out = pid.step(Measurement(k=k, t_s=k * rig.period_s, y=y, x_hat=np.zeros(n)))
        norms.append(float(np.linalg.norm(np.concatenate([z, y_prev]))))
        z = ad @ z + bd * out.u
        y_prev = y
    rate = (norms[1499] / norms[499]) ** (1.0 / 1000.0)
    radius = gain_eigenvalues(rig, K).radius_bd
    assert rate == pytest.approx(radius, abs=3e-3)
    assert (rate > 1.0) == (radius > 1.0)

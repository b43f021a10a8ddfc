"""LQR design and controller tests (expected values from first principles)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hil.control.controllers.base import Controller, Measurement
from hil.control.controllers.lqr import (
    PAPER_K_DOUBLE,
    PAPER_K_SINGLE,
    LqrController,
    design_lqr,
    pidnnc_initial_weights,
)
from hil.errors import ConfigError

T = 0.005

# The contract's single-rig linearisation: theta'' = 26.2 theta + 2.67 u, x'' = u.
A_SINGLE = np.array(
    [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 26.2, 0.0]]
)
B_SINGLE = np.array([[0.0], [1.0], [0.0], [2.67]])


def test_zoh_of_double_integrator() -> None:
    # x'' = u with ZOH: Ad = [[1, T], [0, 1]], Bd = [T^2/2, T].
    d = design_lqr([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], (1.0, 1.0), 1.0, T)
    assert d.Ad == pytest.approx(np.array([[1.0, T], [0.0, 1.0]]), abs=1e-15)
    assert d.Bd.ravel() == pytest.approx([T * T / 2, T], abs=1e-15)
    assert d.K.shape == (1, 2)
    assert np.all(d.K > 0)  # u = -K x pushes back towards the origin
    assert d.spectral_radius < 1.0
    closed = np.linalg.eigvals(d.Ad - d.Bd @ d.K)
    assert sorted(np.abs(closed)) == pytest.approx(sorted(np.abs(d.eigenvalues)), abs=1e-12)


def test_scalar_integrator_matches_riccati_by_hand() -> None:
    # x' = u, T = 0.5: a = 1, b = 0.5. DARE with q = r = 1:
    # P = P - b^2 P^2/(r + b^2 P) + q  ->  b^2 P^2 - q b^2 P - q r = 0
    # -> 0.25 P^2 - 0.25 P - 1 = 0 -> P = (1 + sqrt(17))/2
    # K = b P/(r + b^2 P); closed loop lambda = a - b K.
    p = (1.0 + math.sqrt(17.0)) / 2.0
    k = 0.5 * p / (1.0 + 0.25 * p)
    d = design_lqr([[0.0]], [[1.0]], (1.0,), 1.0, 0.5)
    assert d.gains == pytest.approx((k,), rel=1e-10)
    assert d.eigenvalues.real == pytest.approx([1.0 - 0.5 * k], rel=1e-10)


def test_single_pendulum_design_is_stable() -> None:
    d = design_lqr(A_SINGLE, B_SINGLE, (100.0, 1.0, 100.0, 1.0), 1.0, T)
    assert d.K.shape == (1, 4)
    assert np.all(np.abs(d.eigenvalues) < 1.0)
    # The pole is caught by moving the cart under it: u has the sign of -theta.
    assert d.gains[2] > 0 and d.gains[3] > 0
    # The continuous closed loop with the same K is stable too (T is small).
    assert np.all(np.linalg.eigvals(A_SINGLE - B_SINGLE @ d.K).real < 0)
    desc = LqrController(d.K, design=d).describe()
    assert json.loads(json.dumps(desc))["design"]["q_diag"] == [100.0, 1.0, 100.0, 1.0]


def test_paper_single_gains_as_printed_do_not_stabilise_contract_model() -> None:
    """Documents a finding: the paper's single K (k_x < 0 but k_xdot > 0) leaves
    the contract's linearised single rig unstable; see docs/pidnnc.md."""
    eig = np.linalg.eigvals(A_SINGLE - B_SINGLE @ np.array([PAPER_K_SINGLE]))
    assert np.max(eig.real) > 0


def test_design_rejects_bad_inputs() -> None:
    with pytest.raises(ConfigError):
        design_lqr(A_SINGLE, B_SINGLE, (1.0, 1.0), 1.0, T)
    with pytest.raises(ConfigError):
        design_lqr(A_SINGLE, B_SINGLE, (1.0, 1.0, 1.0, 1.0), 0.0, T)
    with pytest.raises(ConfigError):
        design_lqr(A_SINGLE, B_SINGLE, (1.0, 1.0, 1.0, 1.0), 1.0, -T)


def test_controller_is_minus_k_x() -> None:
    c = LqrController([1.0, 2.0, 3.0, 4.0])
    assert isinstance(c, Controller)
    x = np.array([0.5, -1.0, 2.0, 0.25])
    out = c.step(Measurement(k=0, t_s=0.0, y=x[0::2], x_hat=x))
    # -(1*0.5 + 2*(-1) + 3*2 + 4*0.25) = -(0.5 - 2 + 6 + 1) = -5.5
    assert out.u == pytest.approx(-5.5, abs=1e-15)
    assert out.internals["x_hat"] == [0.5, -1.0, 2.0, 0.25]
    with pytest.raises(ValueError):
        c.step(Measurement(k=0, t_s=0.0, y=x[:1], x_hat=x[:2]))
    rebuilt = LqrController.from_describe(json.loads(json.dumps(c.describe())))
    assert rebuilt.K == c.K


def test_paper_double_initial_weights() -> None:
    w = pidnnc_initial_weights(PAPER_K_DOUBLE, T)
    # Section V-B.2: w2j = k_pos, w3j = k_vel / T (T = 0.005 s)
    assert w["w2"] == pytest.approx((32.1522, 129.3426, -234.6127), abs=1e-12)
    assert w["w3"] == pytest.approx((5625.78, 381.74, -6684.42), abs=1e-9)
    assert w["w1"] == (0.0, 0.0, 0.0)


def test_initial_weights_integral_and_errors() -> None:
    # u = -k_int * integral(y dt) ~ k_int * T * sum(e): w1j = k_int_j * T
    w = pidnnc_initial_weights([1.0, 2.0, 3.0, 4.0], 0.01, integral_gains=[5.0, -6.0])
    assert w["w1"] == pytest.approx((0.05, -0.06), abs=1e-15)
    assert w["w2"] == (1.0, 3.0)
    assert w["w3"] == pytest.approx((200.0, 400.0), abs=1e-12)
    with pytest.raises(ConfigError):
        pidnnc_initial_weights([1.0, 2.0, 3.0], T)
    with pytest.raises(ConfigError):
        pidnnc_initial_weights([1.0, 2.0], T, integral_gains=[1.0, 2.0])

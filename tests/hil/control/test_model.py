"""Tests of hil.control.model (the analytic design model) and of the rig presets' LQR design."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import control
import numpy as np
import pytest

from hil.control.model import DesignLink, DesignParams, linear_model

RIGS = Path(__file__).resolve().parents[3] / "hil" / "rig" / "rigs"


def rig_doc(name: str) -> dict[str, Any]:
    with (RIGS / f"{name}.toml").open("rb") as f:
        return tomllib.load(f)


def test_single_preset_by_hand() -> None:
    a, b = linear_model(rig_doc("single")["plant"], "single")
    # By hand: D0 = I + m l^2 = 0.0034 + 0.109 * 0.0625 = 0.0102125 kg m^2
    #   A[3,2] = m g l / D0 = 0.109 * 9.81 * 0.25 / 0.0102125 = 26.176
    #   B[3]   = m l / D0   = 0.02725 / 0.0102125            = 2.6683
    #   A[3,3] = -b_joint / D0 = -0.0001 / 0.0102125         = -0.009792
    expected_a = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 26.176, -0.009792],
        ]
    )
    expected_b = np.array([[0.0], [1.0], [0.0], [2.6683]])
    assert a.shape == (4, 4) and b.shape == (4, 1)
    assert a.dtype == np.float64 and b.dtype == np.float64
    np.testing.assert_allclose(a, expected_a, rtol=2e-4, atol=1e-12)
    np.testing.assert_allclose(b, expected_b, rtol=2e-4, atol=1e-12)
    # the rounded "theta'' = 26 theta + 2.7 u"
    assert round(a[3, 2]) == 26 and round(b[3, 0], 1) == 2.7


def test_single_open_loop_poles() -> None:
    a, _ = linear_model(DesignParams(1.096, (DesignLink(0.109, 0.5, 0.25, 0.0034),)), kind="single")
    poles = np.sort(np.linalg.eigvals(a).real)
    lam = math.sqrt(0.109 * 9.81 * 0.25 / 0.0102125)
    np.testing.assert_allclose(poles, [-lam, 0.0, 0.0, lam], atol=1e-6)


def test_double_structure_and_values_by_hand() -> None:
    doc = rig_doc("double")
    a, b = linear_model(doc["plant"], "double")
    assert a.shape == (6, 6) and b.shape == (6, 1)
    # integrator rows and the cart row (xdd = u)
    for r, c in ((0, 1), (2, 3), (4, 5)):
        assert a[r, c] == 1.0
    assert not a[1].any() and b[1, 0] == 1.0
    assert not a[:, 0].any() and not a[1:, 1].any()  # x, xdot do not feed the links
    # independent hand computation: D0 thdd = G th - Bj thd + h u
    m1, len1, l1, i1, b1 = 0.248, 0.18, 0.1655, 0.00038, 0.0001
    m2, l2, i2, b2 = 0.132, 0.27, 0.00321, 0.0001
    g = 9.81
    h = np.array([m1 * l1 + m2 * len1, m2 * l2])
    d0 = np.array(
        [[i1 + m1 * l1**2 + m2 * len1**2, len1 * m2 * l2], [len1 * m2 * l2, i2 + m2 * l2**2]]
    )
    gmat = np.diag(g * h)
    bj = np.array([[b1 + b2, -b2], [-b2, b2]])
    np.testing.assert_allclose(a[np.ix_([3, 5], [2, 4])], np.linalg.solve(d0, gmat), rtol=1e-12)
    np.testing.assert_allclose(a[np.ix_([3, 5], [3, 5])], -np.linalg.solve(d0, bj), rtol=1e-12)
    np.testing.assert_allclose(b[[3, 5], 0], np.linalg.solve(d0, h), rtol=1e-12)
    # a double pendulum on a held cart has two unstable modes
    assert sum(ev.real > 0.1 for ev in np.linalg.eigvals(a)) == 2


def test_design_params_validation() -> None:
    plant = rig_doc("single")["plant"]
    with pytest.raises(ValueError, match="does not match"):
        linear_model(plant, "double")
    bad = copy.deepcopy(plant)
    del bad["links"][0]["inertia_kgm2"]
    with pytest.raises(ValueError, match="inertia_kgm2"):
        DesignParams.from_table(bad)
    bad = copy.deepcopy(plant)
    bad["links"] = []
    with pytest.raises(ValueError, match="links"):
        DesignParams.from_table(bad)
    bad = copy.deepcopy(plant)
    bad["links"][0]["mass_kg"] = "heavy"
    with pytest.raises(ValueError, match="mass_kg"):
        DesignParams.from_table(bad)


# --- the presets' LQR weights balance the simulated rig ----------------------------------


def lqr_gain(doc: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    a, b = linear_model(doc.get("model", doc["plant"]), doc["rig"]["kind"])
    n = a.shape[0]
    sysd = control.c2d(control.ss(a, b, np.eye(n), np.zeros((n, 1))), doc["rig"]["period_s"])
    q = np.diag(doc["lqr"]["q_diag"])
    k, _s, _e = control.dlqr(sysd.A, sysd.B, q, np.array([[doc["lqr"]["r"]]]))
    k = np.asarray(k).ravel()
    closed = np.linalg.eigvals(sysd.A - sysd.B @ k.reshape(1, n))
    return k, closed


@pytest.mark.parametrize(("name", "theta0"), [("single", 0.05), ("double", 0.05)])
def test_preset_lqr_balances_the_sim(name: str, theta0: float) -> None:
    from sim_backend.params import SimParams
    from sim_backend.physics import CartPendulum

    doc = rig_doc(name)
    k, closed = lqr_gain(doc)
    assert np.abs(closed).max() < 0.999
    params = SimParams.from_dict(doc)
    sim = CartPendulum.from_params(params)
    n = params.plant.n_links
    sim.set_state(0.0, 0.0, [theta0] * n, [0.0] * n)
    period = params.period_s
    u_max = doc["safety"]["u_max_mps2"]
    soft = doc["rail"]["soft_limit_m"]
    scale = np.array([e.counts_per_unit for e in params.encoders])
    prev = None
    sat_run = longest_sat = 0
    last_big = 0.0
    for _ in range(int(3.0 / period)):
        # what the host sees: quantised encoders, backward-difference velocities
        y = np.array(sim.encoder_counts()[: n + 1], dtype=float) / scale
        vel = np.zeros_like(y) if prev is None else (y - prev) / period
        prev = y
        x_hat = np.empty(2 * (n + 1))
        x_hat[0::2], x_hat[1::2] = y, vel
        u = float(-k @ x_hat)
        sat_run = sat_run + 1 if abs(u) > u_max else 0
        longest_sat = max(longest_sat, sat_run)
        u = max(-u_max, min(u_max, u))
        sim.step(period, u)
        tr = sim.truth()
        assert abs(tr.x_m) < soft
        if max(abs(t) for t in tr.theta_rad) >= 0.01:
            last_big = tr.t_s
    assert last_big < 3.0 - 0.5  # settled with margin before 3 s
    assert longest_sat * period < doc["safety"]["saturation_trip_s"] / 2

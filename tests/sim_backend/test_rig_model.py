"""Tests of the equations of motion (sim_backend.rig_model.RigModel): the linearisation
against the analytic design model, the hot path against the generic form, the impact and
the energy by hand.

Expected numbers come from first principles (hand formulas in the tests), not
from the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.control.model import linear_model
from sim_backend.rig_model import RigModel, pack_state
from tests.sim_backend.sim_fixtures import make_plant, rig_doc

# --- (1) linearisation matches the analytic design model ------------------------------


def numeric_jacobian(model: RigModel) -> tuple[np.ndarray, np.ndarray]:
    n = 2 + 2 * model.n_links
    eps = 1e-6
    a = np.zeros((n, n))
    for j in range(n):
        dp = [0.0] * n
        dm = [0.0] * n
        dp[j] = eps
        dm[j] = -eps
        fp = np.array(model.accel_driven_derivative(dp, 0.0))
        fm = np.array(model.accel_driven_derivative(dm, 0.0))
        a[:, j] = (fp - fm) / (2 * eps)
    zero = [0.0] * n
    b = (
        np.array(model.accel_driven_derivative(zero, eps))
        - np.array(model.accel_driven_derivative(zero, -eps))
    ) / (2 * eps)
    return a, b.reshape(n, 1)


def assert_close_1pct(numeric: np.ndarray, analytic: np.ndarray) -> None:
    scale = np.abs(analytic).max()
    # Element-wise 1 %, with an absolute floor for the structural zeros.
    np.testing.assert_allclose(numeric, analytic, rtol=0.01, atol=1e-6 * scale)


@pytest.mark.parametrize("name", ["single", "double"])
def test_jacobian_matches_design_model(name: str) -> None:
    doc = rig_doc(name)
    a_num, b_num = numeric_jacobian(RigModel(make_plant(name)))
    a_an, b_an = linear_model(doc["plant"], doc["rig"]["kind"])
    assert_close_1pct(a_num, a_an)
    assert_close_1pct(b_num, b_an)


def test_single_preset_first_principles() -> None:
    # theta'' = m g l / (I + m l^2) theta + m l / (I + m l^2) u, issue #2: "26 theta + 2.7 u"
    m, l_com, inertia, g = 0.109, 0.25, 0.0034, 9.81
    d0 = inertia + m * l_com**2
    assert m * g * l_com / d0 == pytest.approx(26.18, abs=0.01)
    assert m * l_com / d0 == pytest.approx(2.668, abs=0.001)
    a_num, b_num = numeric_jacobian(RigModel(make_plant("single")))
    assert a_num[3, 2] == pytest.approx(26.18, rel=2e-3)
    assert b_num[3, 0] == pytest.approx(2.668, rel=2e-3)
    assert b_num[1, 0] == pytest.approx(1.0)


@pytest.mark.parametrize("name", ["single", "double"])
def test_force_and_accel_driven_paths_agree(name: str) -> None:
    # Full dynamics with a force F give some xdd; prescribing that xdd to the
    # acceleration-driven equations must give the same link accelerations.
    model = RigModel(make_plant(name))
    n = model.n_links
    state = [0.1, 0.3, 0.4, -1.2] + ([-0.3, 2.0] if n == 2 else [])
    d_force = model.force_derivative(state, 7.0, ext_cart_force_N=0.5, ext_pole_force_N=0.2)
    d_acc = model.accel_driven_derivative(state, d_force[1], ext_pole_force_N=0.2)
    np.testing.assert_allclose(d_force, d_acc, rtol=1e-9, atol=1e-12)


def test_single_force_input_at_upright_by_hand() -> None:
    # Frictionless, upright at rest: (M+m) xdd - m l thdd = F ; -m l xdd + (I+m l^2) thdd = 0
    model = RigModel(make_plant("single", frictionless=True))
    big_m, m, l_com, inertia = 1.096, 0.109, 0.25, 0.0034
    d0 = inertia + m * l_com**2
    xdd = 1.0 / ((big_m + m) - (m * l_com) ** 2 / d0)
    d = model.force_derivative([0.0, 0.0, 0.0, 0.0], 1.0)
    assert d[1] == pytest.approx(xdd, rel=1e-12)
    assert d[3] == pytest.approx(m * l_com * xdd / d0, rel=1e-12)


# --- (2) the impact and the energy by hand ----------------------------------------------


def test_single_impact_rate_jump_by_hand() -> None:
    # The stop's impulse acts on x only, so p_theta = -m l cos(th) xdot + (I + m l^2) thd is
    # unchanged: with xdot+ = 0, d(thd) = -m l cos(th) xdot- / (I + m l^2).
    model = RigModel(make_plant("single"))
    m, l_com, inertia = 0.109, 0.25, 0.0034
    th, xd = 0.3, 0.5
    (jump,) = model.impact_rate_jump(0.4, xd, [th], [1.0])
    assert jump == pytest.approx(-m * l_com * math.cos(th) * xd / (inertia + m * l_com**2))


def test_energy_by_hand() -> None:
    # Single link on a track tilted by alpha: KE of the cart and of the link (COM speed and
    # spin), PE of the cart along the slope and of the COM against the tilted gravity.
    alpha = 0.05
    model = RigModel(make_plant("single", plant_changes={"track_tilt_rad": alpha}))
    big_m, m, l_com, inertia, g = 1.096, 0.109, 0.25, 0.0034, 9.81
    x, xd, th, w = 0.1, 0.2, 0.3, -0.5
    gx, gy = x - l_com * math.sin(th), l_com * math.cos(th)
    gvx, gvy = xd - l_com * math.cos(th) * w, -l_com * math.sin(th) * w
    ke = 0.5 * big_m * xd**2 + 0.5 * m * (gvx**2 + gvy**2) + 0.5 * inertia * w**2
    pe = -big_m * g * math.sin(alpha) * x + m * g * (math.cos(alpha) * gy - math.sin(alpha) * gx)
    assert model.energy_j(x, xd, [th], [w]) == pytest.approx(ke + pe, rel=1e-12)


def test_state_helpers_and_validation() -> None:
    model = RigModel(make_plant("double"))
    state = pack_state(0.1, 0.2, [0.3, 0.4], [0.5, 0.6])
    assert state == (0.1, 0.2, 0.3, 0.5, 0.4, 0.6)
    assert model.split_state(state) == (0.1, 0.2, [0.3, 0.4], [0.5, 0.6])
    with pytest.raises(ValueError, match="6 entries"):
        model.force_derivative([0.0] * 4, 0.0)

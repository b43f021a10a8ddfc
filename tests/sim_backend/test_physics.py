"""Tests of the simulated plant (sim_backend.physics.CartPendulum): energy, free fall,
servo, rail, encoders, parameter validation. The equations of motion alone are
tests/sim_backend/test_rig_model.py.

Expected numbers come from first principles (hand formulas in the tests), not
from the code under test.
"""

from __future__ import annotations

import copy
import math
import random
from typing import Any

import numpy as np
import pytest

from sim_backend.params import EncoderParams, PlantParams, SimParams
from sim_backend.physics import CartPendulum, wrap_int32
from tests.sim_backend.sim_fixtures import ACC, VEL, make_sim, rig_doc

# --- (2) energy -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "tilt"), [("single", 0.0), ("double", 0.0), ("single", 0.05), ("double", 0.05)]
)
def test_energy_conserved_frictionless_coasting(name: str, tilt: float) -> None:
    sim = make_sim(name, frictionless=True, wide_rail=True, plant_changes={"track_tilt_rad": tilt})
    n = sim.n_links
    sim.set_state(0.0, 0.2, [0.3] * n, [0.5] + [-0.4] * (n - 1))
    e0 = sim.energy_j()
    assert abs(e0) > 0.1  # a meaningful scale for the relative check
    worst = 0.0
    theta_span = 0.0
    for _ in range(2000):  # 10 s
        sim.step(0.005, 0.0, ACC, drive_enabled=False)
        worst = max(worst, abs(sim.energy_j() - e0))
        theta_span = max(theta_span, *(abs(t) for t in sim.truth().theta_rad))
    assert sim.t_s == pytest.approx(10.0)
    # the pendulum really fell and swung through hanging (pi), not a trivial rest
    assert theta_span > math.pi
    assert worst / abs(e0) < 1e-3
    assert sim.truth().cart_force_N == 0.0


def test_horizontal_momentum_conserved_single_level_track() -> None:
    # No horizontal external force: p_x = (M+m) xdot - m l cos(theta) thetadot is constant.
    sim = make_sim("single", frictionless=True, wide_rail=True)
    m, l_com, m_tot = 0.109, 0.25, 1.096 + 0.109

    def p_x() -> float:
        tr = sim.truth()
        return m_tot * tr.xdot_mps - m * l_com * math.cos(tr.theta_rad[0]) * tr.thetadot_radps[0]

    sim.set_state(0.0, 0.2, [0.3], [0.5])
    p0 = p_x()
    for _ in range(400):
        sim.step(0.005, 0.0, ACC, drive_enabled=False)
    assert p_x() == pytest.approx(p0, abs=1e-6)


# --- (3) free fall ------------------------------------------------------------------------


def test_free_fall_grows_at_the_linear_rate() -> None:
    # A very heavy cart stays put: theta(t) = theta0 cosh(sqrt(26.18) t) while small.
    sim = make_sim("single", frictionless=True, plant_changes={"cart_mass_kg": 1e7})
    lam = math.sqrt(0.109 * 9.81 * 0.25 / (0.0034 + 0.109 * 0.25**2))
    theta0 = 1e-4
    sim.set_state(0.0, 0.0, [theta0], [0.0])
    for _ in range(100):  # 0.5 s
        sim.step(0.005, 0.0, ACC, drive_enabled=False)
    th = sim.truth().theta_rad[0]
    assert th == pytest.approx(theta0 * math.cosh(lam * 0.5), rel=1e-3)
    t_fall = None
    for _ in range(400):
        sim.step(0.005, 0.0, ACC, drive_enabled=False)
        if sim.truth().theta_rad[0] > 1.0:
            t_fall = sim.t_s
            break
    assert t_fall is not None  # fell past 1 rad towards positive theta
    # linear prediction of the 1 rad crossing (nonlinearity only speeds up the last part)
    assert t_fall < math.acosh(1.0 / theta0) / lam + 0.05


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_free_fall_on_the_real_rig_direction(sign: float) -> None:
    sim = make_sim("single", wide_rail=True)
    sim.set_state(0.0, 0.0, [sign * 0.01], [0.0])
    for _ in range(300):
        sim.step(0.005, 0.0, ACC, drive_enabled=True)  # servo holds the cart
        if abs(sim.truth().theta_rad[0]) > 1.0:
            break
    th = sim.truth().theta_rad[0]
    assert abs(th) > 1.0
    assert math.copysign(1.0, th) == sign


def test_positive_cart_acceleration_tips_pole_to_positive_theta() -> None:
    sim = make_sim("single", wide_rail=True)
    sim.step(0.1, 2.0, ACC, drive_enabled=True)
    tr = sim.truth()
    assert tr.theta_rad[0] > 0.0
    assert tr.x_m > 0.0 and tr.xdot_mps > 0.0


# --- (4) servo ----------------------------------------------------------------------------


def hanging_sim(**kw: Any) -> CartPendulum:
    sim = make_sim("single", wide_rail=True, **kw)
    sim.set_state(0.0, 0.0, [math.pi], [0.0])  # hanging down: stays put while we drive
    return sim


def test_acceleration_step_first_order_lag() -> None:
    sim = hanging_sim()
    tau = 1.0 / (2 * math.pi * 25.0)
    sp = 2.0
    for k in range(1, 41):
        sim.step(0.001, sp, ACC, True)
        assert sim.truth().a_ref_mps2 == pytest.approx(sp * (1 - math.exp(-k * 1e-3 / tau)))
    # Finite bandwidth: after one tau only ~63 % of the step.
    # The cart follows: after 0.2 s its velocity is the lagged ramp sp*(t - tau(1-e^-t/tau)).
    sim2 = hanging_sim()
    sim2.step(0.2, sp, ACC, True)
    tr = sim2.truth()
    v_ideal = sp * (0.2 - tau * (1 - math.exp(-0.2 / tau)))
    assert tr.v_ref_mps == pytest.approx(v_ideal, rel=1e-9)
    assert tr.xdot_mps == pytest.approx(v_ideal, rel=0.03)
    assert tr.cart_force_N > 0.0


def test_acceleration_and_velocity_limits_hold() -> None:
    sim = hanging_sim()
    worst_a = 0.0
    for _ in range(400):  # 2 s at a demanded 100 m/s^2
        sim.step(0.005, 100.0, ACC, True)
        worst_a = max(worst_a, abs(sim.truth().a_ref_mps2))
    tr = sim.truth()
    assert worst_a <= 15.0 + 1e-12
    assert tr.v_ref_mps == pytest.approx(1.5)  # vel_max
    assert tr.a_ref_mps2 == 0.0  # a_ref -> 0 at the velocity limit
    assert tr.xdot_mps == pytest.approx(1.5, rel=0.02)


def test_force_saturation() -> None:
    sim = hanging_sim(servo_changes={"force_max_N": 3.0})
    for _ in range(20):
        sim.step(0.005, 15.0, ACC, True)
        assert abs(sim.truth().cart_force_N) <= 3.0
    assert sim.truth().cart_force_N == pytest.approx(3.0)
    # 3 N on ~1.2 kg cannot give more than ~2.5 m/s^2 (plus pendulum reaction)
    assert sim.truth().xdot_mps < 0.1 * 3.5


def test_velocity_mode_rate_limited() -> None:
    sim = hanging_sim()
    sim.step(0.02, 0.5, VEL, True)
    # rate limit 15 m/s^2: after 20 ms v_ref = 0.3, not 0.5
    assert sim.truth().v_ref_mps == pytest.approx(0.3)
    sim.step(0.28, 0.5, VEL, True)
    tr = sim.truth()
    assert tr.v_ref_mps == pytest.approx(0.5)
    assert tr.xdot_mps == pytest.approx(0.5, rel=0.02)
    sim.step(0.1, 5.0, VEL, True)
    assert sim.truth().v_ref_mps <= 1.5


def test_drive_disabled_coasts_with_friction() -> None:
    sim = hanging_sim()
    sim.step(0.3, 0.5, VEL, True)
    v_before = sim.truth().xdot_mps
    sim.step(0.2, 0.5, VEL, False)
    tr = sim.truth()
    assert tr.cart_force_N == 0.0
    assert not tr.drive_enabled
    assert 0.0 < tr.xdot_mps < v_before  # friction decelerates the coasting cart
    assert tr.v_ref_mps == tr.xdot_mps  # references track the cart (bumpless enable)


# --- (5) rail ------------------------------------------------------------------------------


def test_cart_driven_into_stop_stops_and_flags() -> None:
    sim = make_sim("single")
    sim.set_state(0.2, 0.0, [math.pi], [0.0])
    for _ in range(200):
        sim.step(0.005, 1.0, VEL, True)
    tr = sim.truth()
    assert tr.x_m == 0.40
    assert tr.xdot_mps == 0.0
    assert tr.at_stop == 1
    assert tr.limit_max and not tr.limit_min
    # pulled back it leaves the stop
    sim.step(0.2, -0.5, VEL, True)
    tr = sim.truth()
    assert tr.at_stop == 0 and tr.x_m < 0.40


def test_limit_min_and_stop_at_negative_end() -> None:
    sim = make_sim("single")
    sim.set_state(-0.37, 0.0, [math.pi], [0.0])
    assert sim.truth().limit_min and not sim.truth().limit_max
    sim.step(0.5, -1.0, VEL, True)
    tr = sim.truth()
    assert (tr.x_m, tr.xdot_mps, tr.at_stop) == (-0.40, 0.0, -1)


def test_impact_conserves_link_generalised_momentum() -> None:
    # The stop's impulse acts on x only, so p_theta = -m l cos(th) xdot + (I + m l^2) thd
    # is unchanged by the impact; with xdot+ = 0: thd+ = thd- - m l cos(th) xdot- / D0.
    sim = make_sim("single", frictionless=True)
    m, l_com, inertia = 0.109, 0.25, 0.0034
    d0 = inertia + m * l_com**2
    sim.set_state(0.40 - 1e-6, 0.5, [0.2], [0.0])
    # pre-impact state after one 1 ms RK4 sub-step of the free dynamics
    s = np.array(sim.state())
    h = 1e-3

    def f(v: np.ndarray) -> np.ndarray:
        return np.array(sim.force_derivative(list(v), 0.0))

    k1 = f(s)
    k2 = f(s + h / 2 * k1)
    k3 = f(s + h / 2 * k2)
    k4 = f(s + h * k3)
    pre = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    e_before = sim.energy_j()
    sim.step(0.001, 0.0, ACC, drive_enabled=False)
    tr = sim.truth()
    assert tr.x_m == 0.40 and tr.xdot_mps == 0.0 and tr.at_stop == 1
    expected = pre[3] - m * l_com * math.cos(pre[2]) * pre[1] / d0
    assert tr.thetadot_radps[0] == pytest.approx(expected, rel=1e-6)
    assert tr.thetadot_radps[0] < -1.0  # the pole keeps going: the tip moves to +x
    assert sim.energy_j() < e_before  # plastic impact dissipates


def test_double_impact_rate_jump_by_hand() -> None:
    # Upright at rest on a cart coasting at v is an equilibrium, so the pre-impact
    # state is the initial one. M dq = e_x lambda, xdot+ = 0 => D0 dthd = h v, i.e.
    # dthd = -v D0^-1 [h1, h2] with h1 = m1 l1 + m2 L1, h2 = m2 l2.
    sim = make_sim("double", frictionless=True)
    m1, len1, l1, i1 = 0.248, 0.18, 0.1655, 0.00038
    m2, l2, i2 = 0.132, 0.27, 0.00321
    h = np.array([m1 * l1 + m2 * len1, m2 * l2])
    d0 = np.array(
        [[i1 + m1 * l1**2 + m2 * len1**2, len1 * m2 * l2], [len1 * m2 * l2, i2 + m2 * l2**2]]
    )
    v = 0.5
    sim.set_state(0.40 - 1e-6, v, [0.0, 0.0], [0.0, 0.0])
    sim.step(0.001, 0.0, ACC, drive_enabled=False)
    tr = sim.truth()
    assert tr.xdot_mps == 0.0 and tr.at_stop == 1
    np.testing.assert_allclose(tr.thetadot_radps, -v * np.linalg.solve(d0, h), rtol=1e-6)


# --- (6) encoders --------------------------------------------------------------------------


def test_encoder_quantisation_floor_and_axes() -> None:
    sim = make_sim("single")
    cpm = 40000.0
    cpr = 10000.0 / (2 * math.pi)
    sim.set_state(4000.7 / cpm, 0.0, [795.4 / cpr], [0.0])
    assert sim.encoder_counts() == (4000, 795, 0, 0)
    sim.set_state(-4000.3 / cpm, 0.0, [-0.4 / cpr], [0.0])
    assert sim.encoder_counts() == (-4001, -1, 0, 0)
    # unwrapped: a full turn plus a bit keeps counting past 10000
    sim.set_state(0.0, 0.0, [2 * math.pi + 100.5 / cpr], [0.0])
    assert sim.encoder_counts()[1] == 10100


def test_encoder_double_axes_and_offsets() -> None:
    sim = make_sim("double")
    sim.encoders = (
        EncoderParams(40000.0, offset_counts=7),
        EncoderParams(1000.0, offset_counts=-3),
        EncoderParams(2000.0, offset_counts=5),
    )
    sim.set_state(0.001, 0.0, [0.0105, -0.0105], [0.0, 0.0])
    # floor(40.0)+7, floor(10.5)-3, floor(-21.0)+5 (-21.0 may be -20.99.. or -21.000..01)
    c = sim.encoder_counts()
    assert c[0] in (46, 47) and c[1] == 7 and c[2] in (-16, -17) and c[3] == 0


def test_encoder_int32_wrap() -> None:
    assert wrap_int32(2**31) == -(2**31)
    assert wrap_int32(2**31 - 1) == 2**31 - 1
    assert wrap_int32(-(2**31) - 1) == 2**31 - 1
    assert wrap_int32(2**32 + 5) == 5
    sim = make_sim("single")
    sim.encoders = (EncoderParams(1e10), EncoderParams(1000.0, offset_counts=2**31 - 1))
    sim.set_state(0.3, 0.0, [0.002], [0.0])
    c = sim.encoder_counts()
    assert c[0] == 3_000_000_000 - 2**32
    assert c[1] == (2 + 2**31 - 1) - 2**32
    assert all(-(2**31) <= v < 2**31 for v in c)


def test_encoder_noise_is_seeded_and_has_the_configured_spread() -> None:
    sim = make_sim("single")
    sim.encoders = (EncoderParams(40000.0, noise_counts=5.0), EncoderParams(1000.0))
    sim.set_state(0.1, 0.0, [0.0], [0.0])
    with pytest.raises(ValueError):
        sim.encoder_counts()
    a = [sim.encoder_counts(np.random.default_rng(42))[0] for _ in range(3)]
    assert len(set(a)) == 1  # same seed, same draw
    rng = np.random.default_rng(1)
    samples = np.array([sim.encoder_counts(rng)[0] for _ in range(4000)], dtype=float)
    assert samples.mean() == pytest.approx(4000 - 0.5, abs=0.3)  # floor shifts by 1/2
    assert samples.std() == pytest.approx(math.sqrt(25 + 1 / 12), rel=0.05)


# --- (7) the written-out integrators ------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "tilt"), [("single", 0.0), ("double", 0.0), ("single", 0.03), ("double", 0.03)]
)
def test_written_out_integrators_match_the_generic_loop_bit_for_bit(name: str, tilt: float) -> None:
    """CartPendulum's one- and two-link loops (RigModel.make_acc's expressions written out
    per RK4 stage) give exactly the floats of the generic loop that calls ``model.acc``:
    every servo mode, the drive on and off, external forces, the end stops and the limit
    switches included."""
    fast = make_sim(name, plant_changes={"track_tilt_rad": tilt})
    ref = make_sim(name, plant_changes={"track_tilt_rad": tilt})

    def generic(refs: Any, drive: bool, fext: float, fp: float, limit_m: float) -> int:
        return ref._integrate_with(ref.model.acc, refs, drive, fext, fp, limit_m)

    setattr(ref, "_integrate_1" if ref.n_links == 1 else "_integrate_2", generic)
    rnd = random.Random(5)
    n = fast.n_links
    for sim in (fast, ref):
        sim.set_state(0.0, 0.0, [0.05] * n, [0.0] * n)
    seen_stop = seen_limit_stop = seen_vel = 0
    stop = fast.rail.stop_m
    for i in range(1500):
        if i % 60 == 30:  # towards a stop at speed: an impact, then pressed against it
            side = 1.0 if i % 120 == 30 else -1.0
            for sim in (fast, ref):
                sim.set_state(side * (stop - 0.002), side * 0.8, [0.1] * n, [0.5] * n)
        mode = VEL if i % 7 == 3 else ACC
        args = (
            rnd.randint(0, 7),
            rnd.uniform(-30.0, 30.0) if mode == ACC else rnd.uniform(-2.0, 2.0),
            mode,
            rnd.random() < 0.85,
            rnd.choice([0.0, rnd.uniform(-6.0, 6.0)]),
            rnd.choice([0.0, rnd.uniform(-0.5, 0.5)]),
        )
        stop_at_limit = rnd.random() < 0.5
        done = [sim.step_substeps(*args, stop_at_limit=stop_at_limit) for sim in (fast, ref)]
        assert done[0] == done[1]
        assert repr(fast.state()) == repr(ref.state())
        assert repr(fast.truth()) == repr(ref.truth())
        seen_stop += fast.at_stop() != 0
        seen_limit_stop += stop_at_limit and done[0] < args[0]
        seen_vel += mode == VEL and args[3]
    assert seen_stop > 20 and seen_limit_stop > 20 and seen_vel > 20, (
        seen_stop,
        seen_limit_stop,
        seen_vel,
    )


# --- misc: truth, validation ---------------------------------------------------------------


def test_truth_to_dict_is_json_ready() -> None:
    import json

    sim = make_sim("double")
    sim.step(0.005, 0.0, ACC, True)
    d = sim.truth().to_dict()
    assert json.loads(json.dumps(d)) == d
    assert len(d["theta_rad"]) == 2 and d["t_s"] == pytest.approx(0.005)


def test_step_rejects_fractional_substeps() -> None:
    sim = make_sim("single")
    with pytest.raises(ValueError):
        sim.step(0.0025, 0.0, ACC, True)
    with pytest.raises(ValueError):
        sim.step(0.005, float("nan"), ACC, True)


def test_params_validation() -> None:
    doc = rig_doc("single")
    bad = copy.deepcopy(doc)
    bad["rail"]["soft_limit_m"] = 0.5
    with pytest.raises(ValueError, match="soft_limit_m"):
        SimParams.from_dict(bad)
    bad = copy.deepcopy(doc)
    bad["rig"]["kind"] = "double"
    with pytest.raises(ValueError, match="kind"):
        SimParams.from_dict(bad)
    bad = copy.deepcopy(doc)
    del bad["plant"]["links"][0]["mass_kg"]
    with pytest.raises(ValueError, match="mass_kg"):
        SimParams.from_dict(bad)
    bad = copy.deepcopy(doc)
    bad["sim"]["encoder_offset_counts"] = [0]
    with pytest.raises(ValueError, match="encoder_offset_counts"):
        SimParams.from_dict(bad)
    bad = copy.deepcopy(doc)
    bad["sim"]["rk4_hz"] = 1500  # 7.5 sub-steps per period
    with pytest.raises(ValueError, match="whole number"):
        SimParams.from_dict(bad)
    with pytest.raises(ValueError, match="cart_mass_kg"):
        PlantParams.from_dict({**doc["plant"], "cart_mass_kg": -1.0})
    ok = SimParams.from_dict(doc)
    assert ok.substeps_per_period == 5 and ok.plant.n_links == 1

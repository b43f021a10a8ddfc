"""The scripted operator of the simulated rig (sim_backend.operator): the hand's torques in
the equations of motion, the pole raised by hand, the cart pushed off a limit switch.

Expected numbers come from first principles (the power balance, hand formulas), not from
the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_protocol import messages as m
from sim_backend.firmware import CardFirmware
from sim_backend.operator import PoleRaise, ScriptedOperator, SwitchPushOff
from sim_backend.params import SimParams
from sim_backend.rig_model import RigModel
from tests.sim_backend.sim_fixtures import Host, make_plant, make_sim, rig_doc

# --- the torques in the equations of motion -------------------------------------------


def test_link_torque_at_upright_by_hand() -> None:
    # Frictionless, upright at rest, torque tau on the pole (reacting on the ground):
    # (M+m) xdd - m l thdd = 0 ; -m l xdd + (I + m l^2) thdd = tau.
    model = RigModel(make_plant("single", frictionless=True))
    big_m, mass, l_com, inertia, tau = 1.096, 0.109, 0.25, 0.0034, 0.3
    d0 = inertia + mass * l_com**2
    thdd = tau / (d0 - (mass * l_com) ** 2 / (big_m + mass))
    xdd = mass * l_com * thdd / (big_m + mass)
    d = model.force_derivative([0.0, 0.0, 0.0, 0.0], 0.0, link_torques_Nm=[tau])
    assert d[3] == pytest.approx(thdd, rel=1e-12)
    assert d[1] == pytest.approx(xdd, rel=1e-12)


@pytest.mark.parametrize("name", ["single", "double"])
def test_link_torques_do_the_work_of_the_power_balance(name: str) -> None:
    # Frictionless: dE/dt = F xdot + sum_j tau_j thetadot_j, with E the model's own energy
    # (its derivative along the flow, by a central difference).
    model = RigModel(make_plant(name, frictionless=True))
    n = model.n_links
    state = [0.1, 0.3, 2.4, -1.2] + ([1.9, 2.0] if n == 2 else [])
    torques = [0.7, -0.4][:n]
    force = 3.0
    deriv = model.force_derivative(state, force, link_torques_Nm=torques)

    def energy(s: list[float]) -> float:
        return model.energy_j(s[0], s[1], s[2::2], s[3::2])

    eps = 1e-6
    plus = [v + eps * dv for v, dv in zip(state, deriv, strict=True)]
    minus = [v - eps * dv for v, dv in zip(state, deriv, strict=True)]
    de_dt = (energy(plus) - energy(minus)) / (2 * eps)
    power = force * state[1] + sum(t * w for t, w in zip(torques, state[3::2], strict=True))
    assert de_dt == pytest.approx(power, rel=1e-6)


@pytest.mark.parametrize("name", ["single", "double"])
def test_torque_variant_agrees_with_the_generic_form_and_the_stop(name: str) -> None:
    model = RigModel(make_plant(name))
    n = model.n_links
    th, thd = [2.0, 1.1][:n], [0.5, -0.8][:n]
    torques = [0.2, -0.1][:n]
    tq = [*torques, 0.0][:2]
    acc = model.make_acc(tq)
    th2, thd2 = (th[1], thd[1]) if n == 2 else (0.0, 0.0)
    # Generic form: M qdd = [f0, f + tau]; no cart friction at xdot = 0 (tanh(0) = 0).
    f0, b, f, dflat = model.rhs(0.0, 0.0, th, thd, 1.5, 0.0, torques)
    mass = np.zeros((n + 1, n + 1))
    mass[0, 0] = model.plant.total_mass_kg
    mass[0, 1:] = mass[1:, 0] = b
    mass[1:, 1:] = np.reshape(dflat, (n, n))
    qdd = np.linalg.solve(mass, [f0, *f])
    got = acc(0.0, th[0], thd[0], th2, thd2, 1.5, 0.0, 0)
    np.testing.assert_allclose(got[: n + 1], qdd, rtol=1e-12, atol=1e-12)
    # Pressed against the + stop and pushed into it: xdd = 0, the links obey D thdd = f + tau.
    side = 1 if qdd[0] > 0 else -1
    held = acc(0.0, th[0], thd[0], th2, thd2, 1.5, 0.0, side)
    assert held[0] == 0.0
    np.testing.assert_allclose(
        held[1 : n + 1], model.solve_d(dflat, list(f)), rtol=1e-12, atol=1e-12
    )


def test_physics_without_torques_is_unchanged_and_zero_torques_match() -> None:
    a, b, c = (make_sim("single") for _ in range(3))
    for sim in (a, b, c):
        sim.set_state(0.0, 0.0, [0.3], [0.0])
    a.step_substeps(50, 2.0)
    b.step_substeps(50, 2.0, link_torques_Nm=[0.0])
    c.step_substeps(50, 2.0, link_torques_Nm=[0.05])
    assert a.state() == b.state()
    assert c.state()[2] != a.state()[2]
    with pytest.raises(ValueError, match="link torque"):
        a.step_substeps(1, 0.0, link_torques_Nm=[0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        a.step(0.001, 0.0, link_torques_Nm=[math.nan])


# --- the operator on the card -------------------------------------------------------------


def _run(fw: CardFirmware, seconds: float) -> Host:
    host = Host(fw)
    for _ in range(round(seconds / 0.005)):
        host.sync()
    return host


@pytest.mark.parametrize("name", ["single", "double"])
def test_the_operator_raises_the_hanging_pole_holds_it_and_lets_go(name: str) -> None:
    params = SimParams.from_dict(rig_doc(name))
    hand = PoleRaise(t_start_s=0.5, raise_s=2.0, hold_s=1.0, target_rad=0.02)
    fw = CardFirmware(params, initial_angle_rad=math.pi, operator=ScriptedOperator(pole_raise=hand))
    _run(fw, 0.5)
    assert all(th == pytest.approx(math.pi, abs=1e-9) for th in fw.truth().theta_rad)
    _run(fw, 2.5)  # the raise is over and the hand holds the pole
    held = fw.truth()
    assert all(abs(th - 0.02) < 0.01 for th in held.theta_rad), held
    assert all(abs(w) < 0.01 for w in held.thetadot_radps)
    _run(fw, 1.5)  # let go at 3.5 s: upright is unstable, it falls
    assert max(abs(th) for th in fw.truth().theta_rad) > 0.1
    kinds = [(round(e.t_s, 3), e.kind) for e in fw.events]
    assert kinds == [(0.5, "operator"), (3.5, "operator")]
    assert "lets go" in fw.events[-1].message


def test_the_operator_pushes_the_cart_off_a_limit_switch() -> None:
    params = SimParams.from_dict(rig_doc("single"))
    push = SwitchPushOff(delay_s=0.5, force_N=0.6, clear_m=0.02)
    fw = CardFirmware(
        params,
        initial_state=(0.38, 0.0, [math.pi], [0.0]),
        operator=ScriptedOperator(switch_push_off=push),
    )
    _run(fw, 0.45)
    assert fw.truth().x_m == pytest.approx(0.38)  # waiting
    _run(fw, 3.0)
    truth = fw.truth()
    assert not truth.limit_max and truth.x_m < 0.36 - 0.02
    assert abs(truth.xdot_mps) < 0.01
    messages = [e.message for e in fw.events if e.kind == "operator"]
    assert len(messages) == 2
    assert "pushes the cart off the max limit switch" in messages[0]


def test_no_push_while_the_drive_is_enabled() -> None:
    # With the drive on the card trips on the switch (LIMIT_MAX) and disables it; only
    # then, with the cart at rest, does the person push.
    params = SimParams.from_dict(rig_doc("single"))
    fw = CardFirmware(
        params,
        initial_state=(0.34, 0.0, [math.pi], [0.0]),
        operator=ScriptedOperator(switch_push_off=SwitchPushOff(delay_s=0.2)),
    )
    host = Host(fw)
    assert host.enable() == m.Ack(0x22, m.AckResult.OK, 1)
    for _ in range(200):
        host.sync()
        host.command(0.05, m.CommandMode.VELOCITY)
    assert fw.faults[0] is m.FaultCode.LIMIT_MAX
    assert fw.truth().x_m < 0.36  # pushed back off it after the trip
    kinds = [e.kind for e in fw.events]
    assert kinds.index("limit_max") < kinds.index("operator")


def test_operator_validation() -> None:
    with pytest.raises(ValueError, match="raise_s"):
        PoleRaise(raise_s=0.0)
    with pytest.raises(ValueError, match="target_rad"):
        PoleRaise(target_rad=1.0)
    with pytest.raises(ValueError, match="force_N"):
        SwitchPushOff(force_N=-1.0)
    assert PoleRaise(t_start_s=1.0, raise_s=2.0, hold_s=0.5).t_release_s == 3.5
    # The raise takes the shortest way to the upright: from -pi to -2 pi + target.
    assert PoleRaise(target_rad=0.02).target_for(-math.pi) == pytest.approx(0.02 - math.tau)

"""PIDNNC tests. Expected numbers are worked out by hand from the paper's
equations (1)-(4), (7), (13), (14)-(16) and (28) in the comments, not by
running the code."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import pytest

from hil.control.controllers.base import Controller, Measurement
from hil.control.controllers.lqr import (
    PAPER_K_DOUBLE,
    PAPER_K_SINGLE,
    LqrController,
    pidnnc_initial_weights,
)
from hil.control.controllers.pidnnc import Pidnnc, PidnncConfig
from hil.control.controllers.presets import paper_double_config, paper_single_config
from hil.control.estimator import BackwardDifference
from hil.errors import ConfigError, SafetyStop

T = 0.005


def meas(y: Sequence[float] | npt.NDArray[np.float64], k: int = 0) -> Measurement:
    arr = np.asarray(y, dtype=np.float64)
    return Measurement(k=k, t_s=k * T, y=arr, x_hat=np.zeros(2 * arr.shape[0]))


class _Near:
    """Equality to within 1e-12 for scalars and (nested) sequences of floats."""

    def __init__(self, v: object) -> None:
        self.v = np.asarray(v, dtype=np.float64)

    def __eq__(self, other: object) -> bool:
        o = np.asarray(other, dtype=np.float64)
        return o.shape == self.v.shape and bool(np.all(np.abs(o - self.v) <= 1e-12))

    def __repr__(self) -> str:
        return f"approx({self.v.tolist()})"


def approx(v: float | Sequence[float] | Sequence[Sequence[float]]) -> object:
    return _Near(v)


# --------------------------------------------------------------------------
# Hand-computed sequence, s = 2, PID, fixed eta = 0.5, paper history
# (u(-1) = 0, a1(-1) = 0, e(-1) = 0, w3(-1) = 0, y(-1) = 0).
# --------------------------------------------------------------------------


def test_hand_sequence_pid_s2_fixed_eta() -> None:
    cfg = PidnncConfig(
        period_s=T,
        nodes="PID",
        w1=(1.0, 2.0),
        w2=(3.0, 4.0),
        w3=(5.0, 6.0),
        eta=0.5,
    )
    c = Pidnnc(cfg)

    # k = 0: y = (-1, 1) -> e = (1, -1)
    #   a1 = 1*1 + 2*(-1) + 0 = -1
    #   a2 = 3*1 + 4*(-1)     = -1
    #   a3 = 5*1 + 6*(-1) - 0 = -1        (w3(-1) e(-1) = 0)
    #   u = -3; du = -3 - 0 -> sgn -1
    #   dy = (-1, 1) -> sgn(dy)*sgn(du) = (+1, -1)
    #   p = 1*1 + (-1)(-1) = 2; dw_j = 0.5*2*e_j = (1, -1)
    #   w(1): w1 = (2, 1), w2 = (4, 3), w3 = (6, 5)
    out = c.step(meas([-1.0, 1.0], 0))
    i = out.internals
    assert out.u == approx(-3.0)
    assert i["e"] == approx([1.0, -1.0])
    assert i["a"] == approx([-1.0, -1.0, -1.0])
    assert i["sgn"] == [1.0, -1.0]
    assert i["p"] == approx(2.0)
    assert i["eta"] == 0.5
    assert i["w"] == approx([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    assert i["w_next"] == approx([[2.0, 1.0], [4.0, 3.0], [6.0, 5.0]])

    # k = 1: y = (0, 2) -> e = (0, -2)
    #   a1 = 2*0 + 1*(-2) + a1(0) = -2 - 1 = -3
    #   a2 = 4*0 + 3*(-2)         = -6
    #   a3 = (6*0 + 5*(-2)) - (w3(0).e(0) = 5*1 + 6*(-1) = -1) = -10 + 1 = -9
    #        (with the *current* weights it would be -10 - (6 - 5) = -11)
    #   u = -18; du = -18 - (-3) = -15 -> -1
    #   dy = (1, 1) -> (-1, -1); p = 0*(-1) + (-2)(-1) = 2
    #   dw_j = 0.5*2*e_j = (0, -2)
    #   w(2): w1 = (2, -1), w2 = (4, 1), w3 = (6, 3)
    out = c.step(meas([0.0, 2.0], 1))
    i = out.internals
    assert i["a"] == approx([-3.0, -6.0, -9.0])
    assert out.u == approx(-18.0)
    assert i["sgn"] == [-1.0, -1.0]
    assert i["p"] == approx(2.0)
    assert i["w_next"] == approx([[2.0, -1.0], [4.0, 1.0], [6.0, 3.0]])

    # k = 2: y = (1, 3) -> e = (-1, -3)
    #   a1 = 2*(-1) + (-1)(-3) + a1(1) = -2 + 3 - 3 = -2
    #   a2 = 4*(-1) + 1*(-3)            = -7
    #   a3 = (6*(-1) + 3*(-3)) - (w3(1).e(1) = 6*0 + 5*(-2) = -10) = -15 + 10 = -5
    #   u = -14; du = -14 - (-18) = 4 -> +1
    #   dy = (1, 1) -> (+1, +1); p = -1 - 3 = -4
    #   dw_j = 0.5*(-4)*e_j = -2 e_j = (2, 6)
    #   w(3): w1 = (4, 5), w2 = (6, 7), w3 = (8, 9)
    out = c.step(meas([1.0, 3.0], 2))
    i = out.internals
    assert i["a"] == approx([-2.0, -7.0, -5.0])
    assert out.u == approx(-14.0)
    assert i["sgn"] == [1.0, 1.0]
    assert i["p"] == approx(-4.0)
    assert i["w_next"] == approx([[4.0, 5.0], [6.0, 7.0], [8.0, 9.0]])

    # k = 3: y = (-1, 0) -> e = (1, 0)
    #   a1 = 4*1 + 5*0 + a1(2) = 4 - 2 = 2
    #   a2 = 6*1 + 7*0         = 6
    #   a3 = (8*1 + 9*0) - (w3(2).e(2) = 6*(-1) + 3*(-3) = -15) = 23
    #   u = 31; du = 31 - (-14) = 45 -> +1
    #   dy = (-2, -3) -> (-1, -1); p = 1*(-1) + 0*(-1) = -1
    #   dw_j = 0.5*(-1)*e_j = (-0.5, 0)
    #   w(4): w1 = (3.5, 5), w2 = (5.5, 7), w3 = (7.5, 9)
    out = c.step(meas([-1.0, 0.0], 3))
    i = out.internals
    assert i["a"] == approx([2.0, 6.0, 23.0])
    assert out.u == approx(31.0)
    assert i["p"] == approx(-1.0)
    assert i["w_next"] == approx([[3.5, 5.0], [5.5, 7.0], [7.5, 9.0]])
    assert c.weights == approx(((3.5, 5.0), (5.5, 7.0), (7.5, 9.0)))
    assert c.cycles == 4


def test_reset_and_describe_rebuild_identically() -> None:
    cfg = PidnncConfig(period_s=T, nodes="PID", w1=(1, 2), w2=(3, 4), w3=(5, 6), eta=0.5)
    c = Pidnnc(cfg)
    ys = [[-1.0, 1.0], [0.0, 2.0], [1.0, 3.0], [-1.0, 0.0]]
    first = [c.step(meas(y, k)) for k, y in enumerate(ys)]
    c.reset()
    again = [c.step(meas(y, k)) for k, y in enumerate(ys)]
    rebuilt = Pidnnc.from_describe(json.loads(json.dumps(c.describe())))
    third = [rebuilt.step(meas(y, k)) for k, y in enumerate(ys)]
    for a, b, d in zip(first, again, third, strict=True):
        assert a.u == b.u == d.u
        assert a.internals == b.internals == d.internals
        json.dumps(a.internals, allow_nan=False)  # JSON-serialisable, no NaN/inf
    assert isinstance(c, Controller)
    assert rebuilt.config == cfg


# --------------------------------------------------------------------------
# eta = 0 is exactly the LQR that taught the initial weights.
# --------------------------------------------------------------------------


@pytest.mark.parametrize("gains", [PAPER_K_SINGLE, PAPER_K_DOUBLE], ids=["single", "double"])
@pytest.mark.parametrize(
    ("pidnnc_init", "estimator_init"), [("paper", "zero"), ("first-sample", "first-sample")]
)
def test_eta_zero_equals_lqr(gains: Sequence[float], pidnnc_init: str, estimator_init: str) -> None:
    s = len(gains) // 2
    cfg = PidnncConfig(
        period_s=T,
        nodes="PD",
        eta=0.0,
        history_init=pidnnc_init,  # type: ignore[arg-type]
        **pidnnc_initial_weights(gains, T),
    )
    pid = Pidnnc(cfg)
    lqr = LqrController(gains)
    est = BackwardDifference(T, s, history_init=estimator_init)  # type: ignore[arg-type]
    rng = np.random.default_rng(20240601 + s)
    t = np.arange(1000) * T
    ys = 0.05 * np.sin(2 * np.pi * 0.7 * t)[:, None] + 0.01 * rng.standard_normal((1000, s))
    ys[0] = 0.02  # non-zero start, so the paper's k = 0 derivative kick is exercised
    w0 = pid.weights
    for k in range(1000):
        y = ys[k]
        m = Measurement(k=k, t_s=k * T, y=y, x_hat=est.update(y))
        u_lqr = lqr.step(m).u
        u_pid = pid.step(m).u
        assert u_pid == pytest.approx(u_lqr, abs=1e-9), f"cycle {k}"
    assert pid.weights == w0


# --------------------------------------------------------------------------
# Structures. w1 = (0.25, 0.5), w2 = (1, 2), w3 = (10, 20), constant y = (-1, -2)
# so e = (1, 2): sum w1 e = 1.25, a2 = 5, w3.e = 50. eta = 0 (weights fixed).
#   I: a1(k) = 1.25 (k + 1)          (integrates linearly)
#   P: a2 = 5
#   D: a3(0) = 50 - 0 (paper kick), a3(k >= 1) = 50 - 50 = 0
# --------------------------------------------------------------------------


@pytest.mark.parametrize("nodes", ["I", "P", "D", "PI", "PD", "ID", "PID"])
def test_structures_constant_error(nodes: str) -> None:
    cfg = PidnncConfig(period_s=T, nodes=nodes, w1=(0.25, 0.5), w2=(1, 2), w3=(10, 20))
    c = Pidnnc(cfg)
    for k in range(10):
        out = c.step(meas([-1.0, -2.0], k))
        a1 = 1.25 * (k + 1) if "I" in nodes else 0.0
        a2 = 5.0 if "P" in nodes else 0.0
        a3 = (50.0 if k == 0 else 0.0) if "D" in nodes else 0.0
        assert out.internals["a"] == approx([a1, a2, a3])
        assert out.u == approx(a1 + a2 + a3)
    # Inactive nodes' weights are ignored and reported as 0.
    for row, node in zip(out.internals["w"], "IPD", strict=True):
        if node not in nodes:
            assert row == [0.0, 0.0]


def test_inactive_weights_do_not_contribute_or_learn() -> None:
    # P only, with huge I and D weights configured: they must play no part.
    cfg = PidnncConfig(period_s=T, nodes="P", w1=(7e3, 7e3), w2=(1, 2), w3=(9e3, 9e3), eta=0.25)
    assert cfg.w1 == (0.0, 0.0) and cfg.w3 == (0.0, 0.0)
    c = Pidnnc(cfg)
    # k = 0: e = (1, 1): u = 1 + 2 = 3; du = 3 -> +; dy = (-1, -1) -> sgn (-1, -1)
    #   p = -2; dw = 0.25*(-2)*e = (-0.5, -0.5) -> w2 = (0.5, 1.5); w1, w3 stay 0
    out = c.step(meas([-1.0, -1.0]))
    assert out.u == approx(3.0)
    assert out.internals["w_next"] == approx([[0.0, 0.0], [0.5, 1.5], [0.0, 0.0]])


def test_first_sample_history_is_bumpless() -> None:
    # first-sample: e(-1) = e(0), w3(-1) = w3(0), y(-1) = y(0), u(-1) = u(0)
    # -> a3(0) = 0, du = dy = 0 -> sgn = 0, p = 0, no update even with eta != 0.
    cfg = PidnncConfig(
        period_s=T, nodes="PD", w2=(1, 2), w3=(10, 20), eta=3.0, history_init="first-sample"
    )
    c = Pidnnc(cfg)
    out = c.step(meas([-1.0, -2.0]))
    assert out.u == approx(5.0)
    assert out.internals["a"] == approx([0.0, 5.0, 0.0])
    assert out.internals["sgn"] == [0.0, 0.0]
    assert out.internals["p"] == 0.0
    assert out.internals["w_next"] == out.internals["w"]
    assert "eta_bound" not in out.internals and out.internals["eta_bound_defined"] is False


# --------------------------------------------------------------------------
# sgn rule: sgn(dy_j/du) = sgn(dy_j) * sgn(du), 0 if either is 0.
# P only, w2 = (1, 1), paper history, eta = 0.25.
# --------------------------------------------------------------------------


def test_zero_du_and_zero_dy_give_zero_sign() -> None:
    c = Pidnnc(PidnncConfig(period_s=T, nodes="P", w2=(1, 1), eta=0.25))
    # k = 0: y = (-1, -1), e = (1, 1), u = 2, du = 2 (+), dy = (-1, -1) -> (-1, -1)
    #   p = -2, dw = 0.25*(-2)*(1, 1) = (-0.5, -0.5) -> w2 = (0.5, 0.5)
    out = c.step(meas([-1.0, -1.0], 0))
    assert out.internals["w_next"][1] == approx([0.5, 0.5])
    # k = 1: y = (-1, -2), e = (1, 2), u = 0.5 + 1 = 1.5, du = -0.5 (-)
    #   dy = (0, -1): sgn = (0 * -1, -1 * -1) = (0, 1); p = 0*1 + 1*2 = 2
    #   dw = 0.25*2*(1, 2) = (0.5, 1) -> w2 = (1, 1.5)
    out = c.step(meas([-1.0, -2.0], 1))
    assert out.u == approx(1.5)
    assert out.internals["sgn"] == [0.0, 1.0]
    assert out.internals["p"] == approx(2.0)
    assert out.internals["w_next"][1] == approx([1.0, 1.5])
    # k = 2: y = (-1.5, 0), e = (1.5, 0), u = 1*1.5 + 1.5*0 = 1.5, du = 0
    #   dy = (-0.5, 2) != 0, but du = 0 -> sgn = (0, 0), p = 0, q = 0: no update,
    #   Theorem-1 bound undefined (null).
    out = c.step(meas([-1.5, 0.0], 2))
    i = out.internals
    assert out.u == approx(1.5)
    assert i["sgn"] == [0.0, 0.0]
    assert i["p"] == 0.0 and i["q"] == 0.0
    assert i["w_next"] == i["w"] == approx([[0.0, 0.0], [1.0, 1.5], [0.0, 0.0]])
    assert "eta_bound" not in i and "eta_branch" not in i
    assert i["eta_in_bound"] is True  # (28) predicts dV = 0 for any eta when q = 0


def test_negative_eta_updates_the_other_way() -> None:
    # Same k = 0 as above: p = -2, e = (1, 1). eta = -0.25: dw = -0.25*(-2)*1 = +0.5
    # -> w2 = (1.5, 1.5), i.e. the opposite of eta = +0.25's (0.5, 0.5).
    pos = Pidnnc(PidnncConfig(period_s=T, nodes="P", w2=(1, 1), eta=0.25))
    neg = Pidnnc(PidnncConfig(period_s=T, nodes="P", w2=(1, 1), eta=-0.25))
    wp = pos.step(meas([-1.0, -1.0])).internals["w_next"][1]
    wn = neg.step(meas([-1.0, -1.0])).internals["w_next"][1]
    assert wn == approx([1.5, 1.5])
    assert [b - 1.0 for b in wn] == approx([-(a - 1.0) for a in wp])


# --------------------------------------------------------------------------
# Theorem 1. PD, w2 = w3 = (2, 4), paper history:
#   c_j = sum_i 1/w_ij: c1 = 1/2 + 1/2 = 1, c2 = 1/4 + 1/4 = 0.5, D = 1 + 0.25 = 1.25
# --------------------------------------------------------------------------


def _adaptive(fraction: float = 0.5, eta_max: float = 10.0, **kw: object) -> Pidnnc:
    cfg = PidnncConfig(
        period_s=T,
        nodes="PD",
        w2=(2, 4),
        w3=(2, 4),
        eta_mode="adaptive",
        adaptive_fraction=fraction,
        eta_max=eta_max,
        **kw,  # type: ignore[arg-type]
    )
    return Pidnnc(cfg)


def _dv28(big_s: float, big_d: float, q: float, eta: float) -> float:
    return big_s * q * eta + 0.5 * big_d * q * q * eta * eta


def test_theorem1_branch_14() -> None:
    # y(0) = (-1, -1): e = (1, 1); u = (2 + 4) + (2 + 4 - 0) = 12; du = +12 -> +
    # dy = (-1, -1) -> sgn (-1, -1); p = -2; sum e^2 = 2; q = -4
    # S = 1*1 + 1*0.5 = 1.5; S q = -6 < 0 -> (14): 0 < eta <= -2*1.5/(1.25*(-4)) = 0.6
    # adaptive, fraction 0.5: eta = 0.3; dV(28) = -6*0.3 + 0.5*1.25*16*0.09 = -0.9
    # dw = 0.3*(-2)*1 = -0.6 -> w2 = w3 = (1.4, 3.4)
    c = _adaptive()
    i = c.step(meas([-1.0, -1.0])).internals
    assert (i["p"], i["q"], i["S"], i["D"]) == approx((-2.0, -4.0, 1.5, 1.25))
    assert i["eta_branch"] == "14"
    assert i["eta_bound"] == approx([0.0, 0.6])
    assert i["eta"] == approx(0.3)
    assert 0.0 < i["eta"] <= 0.6 and i["eta_in_bound"] is True
    assert i["dV_pred"] == approx(-0.9)
    assert _dv28(1.5, 1.25, -4.0, i["eta"]) <= 0.0
    assert i["w_next"] == approx([[0.0, 0.0], [1.4, 3.4], [1.4, 3.4]])
    # At the bound itself dV = -6*0.6 + 0.5*1.25*16*0.36 = 0 (the theorem's edge).
    assert _dv28(1.5, 1.25, -4.0, 0.6) == approx(0.0)


def test_theorem1_branch_15() -> None:
    # y(0) = (-1, 1): e = (1, -1); u = (2 - 4) + (2 - 4) = -4; du = -4 -> -
    # dy = (-1, 1) -> sgn (+1, -1); p = 1 + 1 = 2; q = 2*2 = 4
    # S = 1*1 + (-1)*0.5 = 0.5; S q = 2 >= 0 -> (15): -2*0.5/(1.25*4) = -0.2 <= eta <= 0
    # adaptive: eta = -0.1; dV(28) = 2*(-0.1) + 0.5*1.25*16*0.01 = -0.1
    # dw = -0.1*2*(1, -1) = (-0.2, 0.2) -> w2 = w3 = (1.8, 4.2)
    c = _adaptive()
    i = c.step(meas([-1.0, 1.0])).internals
    assert (i["p"], i["q"], i["S"], i["D"]) == approx((2.0, 4.0, 0.5, 1.25))
    assert i["eta_branch"] == "15"
    assert i["eta_bound"] == approx([-0.2, 0.0])
    assert i["eta"] == approx(-0.1)
    assert -0.2 <= i["eta"] <= 0.0 and i["eta_in_bound"] is True
    assert i["dV_pred"] == approx(-0.1)
    assert _dv28(0.5, 1.25, 4.0, i["eta"]) <= 0.0
    assert i["w_next"] == approx([[0.0, 0.0], [1.8, 4.2], [1.8, 4.2]])


def test_adaptive_eta_is_capped() -> None:
    # Branch (14) case above with eta_max = 0.1: 0.5*0.6 = 0.3 is capped to 0.1.
    i = _adaptive(eta_max=0.1).step(meas([-1.0, -1.0])).internals
    assert i["eta"] == approx(0.1)
    assert i["eta_in_bound"] is True
    # fraction 1.0 uses the bound itself: eta = 0.6.
    assert _adaptive(fraction=1.0).step(meas([-1.0, -1.0])).internals["eta"] == approx(0.6)


@pytest.mark.parametrize(("eta", "inside"), [(0.7, False), (0.6, True), (0.2, True), (0.0, False)])
def test_fixed_eta_logs_bound_and_flag(eta: float, inside: bool) -> None:
    # Branch (14) case, bound (0, 0.6]; eta = 0 is outside (14)'s open lower end.
    c = Pidnnc(PidnncConfig(period_s=T, nodes="PD", w2=(2, 4), w3=(2, 4), eta=eta))
    i = c.step(meas([-1.0, -1.0])).internals
    assert i["eta"] == eta
    assert i["eta_bound"] == approx([0.0, 0.6])
    assert i["eta_in_bound"] is inside


def test_small_weights_left_out_of_reciprocals() -> None:
    # w3 = (0, 4): w31 = 0 < w_eps is skipped. c1 = 1/2, c2 = 1/4 + 1/4 = 0.5
    # y = (-1, -1): e = (1, 1); u = 6 + 4 = 10 (+); sgn (-1, -1); p = -2; q = -4
    # S = 0.5 + 0.5 = 1, D = 0.25 + 0.25 = 0.5; bound = -2*1/(0.5*(-4)) = 1 -> [0, 1]
    c = Pidnnc(PidnncConfig(period_s=T, nodes="PD", w2=(2, 4), w3=(0, 4), eta=0.0))
    i = c.step(meas([-1.0, -1.0])).internals
    assert (i["S"], i["D"]) == approx((1.0, 0.5))
    assert i["eta_bound"] == approx([0.0, 1.0])


def test_adaptive_eta_stays_in_bound_over_a_run() -> None:
    cfg = PidnncConfig(
        period_s=T,
        eta_mode="adaptive",
        eta_max=50.0,
        **pidnnc_initial_weights(PAPER_K_DOUBLE, T),
    )
    c = Pidnnc(cfg)
    rng = np.random.default_rng(7)
    defined = 0
    for k in range(300):
        i = c.step(meas(0.02 * rng.standard_normal(3), k)).internals
        json.dumps(i, allow_nan=False)
        assert i["eta_in_bound"] is True
        assert abs(i["eta"]) <= 50.0
        assert i["dV_pred"] <= 1e-12
        if "eta_bound" in i:
            defined += 1
            lo, hi = i["eta_bound"]
            assert lo <= i["eta"] <= hi
    assert defined > 200  # the bound is defined on almost every cycle of a noisy run


# --------------------------------------------------------------------------
# Weight clamp
# --------------------------------------------------------------------------


def test_weight_clamp_trips() -> None:
    # P, w2 = (1, 1), eta = -0.25, y = (-1, -1): dw = +0.5 -> w21 = 1.5 > 1.2
    c = Pidnnc(PidnncConfig(period_s=T, nodes="P", w2=(1, 1), eta=-0.25, weight_clamp=1.2))
    with pytest.raises(SafetyStop) as info:
        c.step(meas([-1.0, -1.0]))
    assert info.value.kind == "weight_clamp"
    assert "w21" in info.value.message and "1.2" in info.value.message
    assert c.weights[1] == (1.0, 1.0) and c.cycles == 0  # nothing committed


def test_non_finite_measurement_trips_weight_clamp() -> None:
    c = Pidnnc(PidnncConfig(period_s=T, nodes="P", w2=(1, 1), eta=0.0))
    with pytest.raises(SafetyStop) as info:
        c.step(meas([math.nan, 0.0]))
    assert info.value.kind == "weight_clamp"


def test_initial_weight_beyond_clamp_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="w32"):
        PidnncConfig(period_s=T, w2=(1, 1), w3=(1, 5), weight_clamp=2.0)


# --------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------


def test_config_normalisation_and_errors() -> None:
    cfg = PidnncConfig(period_s=T, nodes="dp", w2=[1, 2])  # type: ignore[arg-type]
    assert cfg.nodes == ("P", "D")
    assert cfg.w1 == (0.0, 0.0) and cfg.w3 == (0.0, 0.0) and cfg.w2 == (1.0, 2.0)
    assert cfg.reference == (0.0, 0.0)
    assert cfg.output_names == ("x", "theta") and cfg.output_units == ("m", "rad")
    for bad in (
        {"nodes": ""},
        {"nodes": "PX"},
        {"w3": (1.0,)},
        {"eta_mode": "adaptive"},  # no eta_max
        {"adaptive_fraction": 0.0},
        {"reference": (0.0,)},
        {"period_s": 0.0},
    ):
        with pytest.raises(ConfigError):
            PidnncConfig(**({"period_s": T, "w2": (1.0, 2.0)} | bad))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="unknown"):
        PidnncConfig.from_dict({"period_s": T, "w2": [1, 2], "gain": 3})


def test_reference_shifts_the_error() -> None:
    # r = (0.5, 0), y = (1, 0): e = (-0.5, 0); P with w2 = (2, 3): u = -1
    c = Pidnnc(PidnncConfig(period_s=T, nodes="P", w2=(2, 3), reference=(0.5, 0.0)))
    assert c.step(meas([1.0, 0.0])).u == approx(-1.0)


def test_paper_presets() -> None:
    single = paper_single_config()
    assert single.eta == 0.001 and single.nodes == ("P", "D")
    assert single.w2 == approx((-21.49, 54.74))
    assert single.w3 == approx((14.79 / T, 9.00 / T))
    double = paper_double_config(eta=-0.002)
    assert double.eta == -0.002
    assert double.w3 == pytest.approx((5625.78, 381.74, -6684.42), abs=1e-9)

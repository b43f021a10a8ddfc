"""The PIDNNC's D node on a velocity estimate, and the adaptive cap's bookkeeping."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from hil.control.controllers.base import Measurement
from hil.control.controllers.lqr import (
    PAPER_K_DOUBLE,
    PAPER_K_SINGLE,
    LqrController,
    pidnnc_initial_weights,
)
from hil.control.controllers.pidnnc import Pidnnc, PidnncConfig
from hil.control.estimator import BackwardDifference, FilteredDerivative, StateEstimator
from hil.errors import ConfigError

T = 0.005


def _signal(s: int, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * T
    ys = 0.05 * np.sin(2 * np.pi * 0.7 * t)[:, None] + 0.01 * rng.standard_normal((n, s))
    ys[0] = 0.02
    return ys


def _gap(k: int) -> float:
    """Card intervals of a loaded real-time run: a skipped slot, a late Sync, a short one."""
    return 2 if k % 50 == 7 else (1.8 if k % 50 == 19 else (0.5 if k % 50 == 31 else 1))


@pytest.mark.parametrize("gains", [PAPER_K_SINGLE, PAPER_K_DOUBLE], ids=["single", "double"])
@pytest.mark.parametrize("nodes", ["PD", "PID"])
@pytest.mark.parametrize(
    ("pidnnc_init", "est_init"), [("paper", "zero"), ("first-sample", "first-sample")]
)
@pytest.mark.parametrize("gaps", [False, True], ids=["on-time", "gaps"])
def test_d_node_on_a_backward_difference_is_equation_3(
    gains: Sequence[float], nodes: str, pidnnc_init: str, est_init: str, gaps: bool
) -> None:
    # With a one-period backward difference, -T v_j = e_j(k) - e_j(k-1), so the rewritten
    # (3) of d_input = "velocity_estimate" is (3) itself, learning included (eta != 0);
    # across an interval of p periods, -T v_j = (e_j(k) - e_j(k-1)) / p, and both are
    # (3) over p.
    s = len(gains) // 2
    common = dict(
        period_s=T,
        nodes=nodes,
        eta=-50.0,
        history_init=pidnnc_init,
        **pidnnc_initial_weights(gains, T, integral_gains=(0.5,) * s),
    )
    ref = Pidnnc(PidnncConfig(**common))  # type: ignore[arg-type]
    est_mode = Pidnnc(PidnncConfig(d_input="velocity_estimate", **common))  # type: ignore[arg-type]
    est = BackwardDifference(T, s, history_init=est_init)  # type: ignore[arg-type]
    for k, y in enumerate(_signal(s, 1000, 11 + s)):
        periods = _gap(k) if gaps and k > 0 else 1
        m = Measurement(k=k, t_s=k * T, y=y, x_hat=est.update(y, periods), periods=periods)
        a, b = ref.step(m), est_mode.step(m)
        assert b.u == pytest.approx(a.u, abs=1e-9), f"cycle {k}"
    for row_a, row_b in zip(ref.weights, est_mode.weights, strict=True):
        assert row_b == pytest.approx(row_a, abs=1e-9)
    assert ref.weights != Pidnnc(PidnncConfig(**common)).weights  # type: ignore[arg-type]  # it learnt


@pytest.mark.parametrize("gains", [PAPER_K_SINGLE, PAPER_K_DOUBLE], ids=["single", "double"])
@pytest.mark.parametrize(
    "make",
    [lambda s: BackwardDifference(T, s), lambda s: FilteredDerivative(T, s, cutoff_hz=15.0)],
    ids=["backward", "filtered"],
)
def test_eta_zero_on_an_estimate_is_the_lqr_on_that_estimate(
    gains: Sequence[float], make: object
) -> None:
    # eta = 0: u = sum w2j e_j + sum w3j (-T v_j) = -sum k_pos y_j - sum k_vel v_j = -K x_hat,
    # with gaps (periods 2, 0.5) that only the estimate sees.
    s = len(gains) // 2
    est: StateEstimator = make(s)  # type: ignore[operator]
    cfg = PidnncConfig(
        period_s=T,
        nodes="PD",
        eta=0.0,
        d_input="velocity_estimate",
        **pidnnc_initial_weights(gains, T),
    )
    pid, lqr = Pidnnc(cfg), LqrController(gains)
    for k, y in enumerate(_signal(s, 600, 5)):
        periods = 2 if k % 50 == 7 else (0.5 if k % 50 == 31 else 1)
        m = Measurement(k=k, t_s=k * T, y=y, x_hat=est.update(y, periods))
        assert pid.step(m).u == pytest.approx(lqr.step(m).u, abs=1e-9), f"cycle {k}"


@pytest.mark.parametrize("gains", [PAPER_K_SINGLE, PAPER_K_DOUBLE], ids=["single", "double"])
@pytest.mark.parametrize(
    ("pidnnc_init", "est_init"), [("paper", "zero"), ("first-sample", "first-sample")]
)
def test_eta_zero_on_the_errors_is_the_lqr_on_a_backward_difference_across_gaps(
    gains: Sequence[float], pidnnc_init: str, est_init: str
) -> None:
    # (3) over the card's interval: w3j (e_j(k) - e_j(k-1)) / p = -k_vel_j (y_j(k) -
    # y_j(k-1)) / (p T), the backward difference's velocity: w3 = k_vel / T keeps its
    # meaning across a late or skipped sample (d_input = "error_difference").
    s = len(gains) // 2
    est = BackwardDifference(T, s, history_init=est_init)  # type: ignore[arg-type]
    cfg = PidnncConfig(
        period_s=T,
        nodes="PD",
        eta=0.0,
        history_init=pidnnc_init,  # type: ignore[arg-type]
        **pidnnc_initial_weights(gains, T),
    )
    pid, lqr = Pidnnc(cfg), LqrController(gains)
    for k, y in enumerate(_signal(s, 600, 5)):
        periods = _gap(k) if k > 0 else 1
        m = Measurement(k=k, t_s=k * T, y=y, x_hat=est.update(y, periods), periods=periods)
        assert pid.step(m).u == pytest.approx(lqr.step(m).u, abs=1e-9), f"cycle {k}"


def _ramp(s: int, k: int) -> np.ndarray:
    """Outputs moving at a constant speed: their derivative is the same over any interval."""
    return np.array([0.01 + 0.02 * (j + 1) * k * T for j in range(s)])


def test_across_a_skipped_slot_the_i_and_d_nodes_use_the_interval() -> None:
    # One step with periods = 2 against the two steps of on-time samples (eta = 0, so
    # the weights stay): the D node is the derivative of net3 over the interval, the
    # I node adds net1 over both periods.
    cfg = PidnncConfig(
        period_s=T, nodes="PID", w1=(0.3, -0.7), w2=(2.0, 5.0), w3=(400.0, 900.0), eta=0.0
    )
    on_time, skipped = Pidnnc(cfg), Pidnnc(cfg)
    y0, y1, y2 = (_ramp(2, k) for k in range(3))
    z = np.zeros(4)
    for k, y in enumerate((y0, y1, y2)):
        a_on = on_time.step(Measurement(k=k, t_s=k * T, y=y, x_hat=z)).internals["a"]
    skipped.step(Measurement(k=0, t_s=0.0, y=y0, x_hat=z))
    a_sk = skipped.step(Measurement(k=2, t_s=2 * T, y=y2, x_hat=z, periods=2)).internals["a"]
    assert a_sk[2] == pytest.approx(a_on[2], rel=1e-12)  # D: the ramp's slope either way
    assert a_sk[1] == a_on[1]  # P: the same sample
    net1 = [-(0.3 * y[0] - 0.7 * y[1]) for y in (y0, y1, y2)]
    assert a_on[0] == pytest.approx(net1[0] + net1[1] + net1[2], rel=1e-12)
    assert a_sk[0] == pytest.approx(net1[0] + 2 * net1[2], rel=1e-12)  # over both periods
    # What the paper's T across that gap would have done: twice the D term.
    assumed = Pidnnc(cfg)
    assumed.step(Measurement(k=0, t_s=0.0, y=y0, x_hat=z))
    a_as = assumed.step(Measurement(k=2, t_s=2 * T, y=y2, x_hat=z)).internals["a"]
    assert a_as[2] == pytest.approx(2 * a_on[2], rel=1e-12)


def test_on_time_the_interval_changes_no_bit() -> None:
    # periods = 1 (int, as sample_periods gives it) and 1.0: the paper's arithmetic.
    cfg = PidnncConfig(
        period_s=T, nodes="PID", w1=(0.3, -0.7), w2=(2.0, 5.0), w3=(400.0, 900.0), eta=-3.0
    )
    ctls = [Pidnnc(cfg), Pidnnc(cfg), Pidnnc(cfg)]
    for k, y in enumerate(_signal(2, 300, 3)):
        outs = [
            c.step(Measurement(k=k, t_s=k * T, y=y, x_hat=np.zeros(4), **kw))
            for c, kw in zip(ctls, ({}, {"periods": 1}, {"periods": 1.0}), strict=True)
        ]
        assert outs[0].u == outs[1].u == outs[2].u and outs[0].internals == outs[2].internals


def test_velocity_estimate_needs_the_state_estimate() -> None:
    cfg = PidnncConfig(period_s=T, w2=(1.0, 2.0), w3=(3.0, 4.0), d_input="velocity_estimate")
    m = Measurement(k=0, t_s=0.0, y=np.zeros(2), x_hat=np.zeros(3))
    with pytest.raises(ValueError, match="x_hat has 3 entries"):
        Pidnnc(cfg).step(m)
    with pytest.raises(ConfigError, match="d_input"):
        PidnncConfig(period_s=T, w2=(1.0,), d_input="observer")  # type: ignore[arg-type]
    assert PidnncConfig.from_dict(cfg.to_dict()) == cfg


def _meas(y: Sequence[float]) -> Measurement:
    arr = np.asarray(y, dtype=np.float64)
    return Measurement(k=0, t_s=0.0, y=arr, x_hat=np.zeros(2 * arr.shape[0]))


def test_the_cap_is_logged_with_the_uncapped_eta() -> None:
    # Branch (14) case of test_pidnnc.py: w2 = w3 = (2, 4), y = (-1, -1), bound (0, 0.6],
    # fraction 0.5 asks for 0.3. eta_max 0.1 binds; eta_max 1 does not.
    def first(**kw: float) -> dict[str, object]:
        cfg = PidnncConfig(period_s=T, nodes="PD", w2=(2, 4), w3=(2, 4), eta_mode="adaptive", **kw)
        return Pidnnc(cfg).step(_meas([-1.0, -1.0])).internals

    capped = first(eta_max=0.1)
    assert capped["eta"] == pytest.approx(0.1) and capped["eta_uncapped"] == pytest.approx(0.3)
    assert capped["eta_capped"] is True
    free = first(eta_max=1.0)
    assert free["eta"] == free["eta_uncapped"] == pytest.approx(0.3)
    assert free["eta_capped"] is False
    # Branch (15) (y = (-1, 1), bound [-0.2, 0]): asks -0.1; a cap of 0.05 gives -0.05.
    cfg = PidnncConfig(
        period_s=T, nodes="PD", w2=(2, 4), w3=(2, 4), eta_mode="adaptive", eta_max=0.05
    )
    i = Pidnnc(cfg).step(_meas([-1.0, 1.0])).internals
    assert (i["eta"], i["eta_uncapped"], i["eta_capped"]) == (
        pytest.approx(-0.05),
        pytest.approx(-0.1),
        True,
    )
    # Fixed mode: never capped, eta_uncapped is eta.
    fixed = Pidnnc(PidnncConfig(period_s=T, w2=(2, 4), w3=(2, 4), eta=7.0)).step(
        _meas([-1.0, -1.0])
    )
    assert fixed.internals["eta_uncapped"] == 7.0 and fixed.internals["eta_capped"] is False


def test_an_undefined_bound_is_not_capped() -> None:
    # y = 0: e = 0, q = 0, the bound is undefined; adaptive eta = 0, not a cap.
    cfg = PidnncConfig(period_s=T, w2=(2, 4), w3=(2, 4), eta_mode="adaptive", eta_max=1e-6)
    i = Pidnnc(cfg).step(_meas([0.0, 0.0])).internals
    assert "eta_bound" not in i
    assert (i["eta"], i["eta_uncapped"], i["eta_capped"]) == (0.0, 0.0, False)


def test_a_description_logged_before_the_interval_replays_as_it_ran() -> None:
    cfg = PidnncConfig(period_s=T, nodes="PID", w1=(0.3,), w2=(2.0,), w3=(400.0,))
    ctl = Pidnnc(cfg)
    desc = ctl.describe()
    assert desc["sample_interval"] == "card" and not ctl.fixed_period
    assert Pidnnc.from_describe(desc).describe() == desc
    old = {k: v for k, v in desc.items() if k != "sample_interval"}
    rebuilt = Pidnnc.from_describe(old)  # an older log: one T a sample, declared
    assert rebuilt.sample_interval == "period" and rebuilt.fixed_period
    y0, y2 = _ramp(1, 0), _ramp(1, 2)
    z = np.zeros(2)
    for c in (rebuilt, Pidnnc(cfg)):
        c.step(Measurement(k=0, t_s=0.0, y=y0, x_hat=z))
    a_old = rebuilt.step(Measurement(k=2, t_s=2 * T, y=y2, x_hat=z, periods=2)).internals["a"]
    a_t = Pidnnc(cfg, sample_interval="period")
    a_t.step(Measurement(k=0, t_s=0.0, y=y0, x_hat=z))
    assert a_t.step(Measurement(k=1, t_s=2 * T, y=y2, x_hat=z)).internals["a"] == a_old
    with pytest.raises(ConfigError, match="sample_interval"):
        Pidnnc.from_describe({**desc, "sample_interval": "wall"})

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


@pytest.mark.parametrize("gains", [PAPER_K_SINGLE, PAPER_K_DOUBLE], ids=["single", "double"])
@pytest.mark.parametrize("nodes", ["PD", "PID"])
@pytest.mark.parametrize(
    ("pidnnc_init", "est_init"), [("paper", "zero"), ("first-sample", "first-sample")]
)
def test_d_node_on_a_backward_difference_is_equation_3(
    gains: Sequence[float], nodes: str, pidnnc_init: str, est_init: str
) -> None:
    # With a one-period backward difference, -T v_j = e_j(k) - e_j(k-1), so the rewritten
    # (3) of d_input = "velocity_estimate" is (3) itself, learning included (eta != 0).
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
        m = Measurement(k=k, t_s=k * T, y=y, x_hat=est.update(y))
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
    assert i["eta_bound"] is None
    assert (i["eta"], i["eta_uncapped"], i["eta_capped"]) == (0.0, 0.0, False)

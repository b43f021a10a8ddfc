"""The design model's steady-state Kalman observer (hil.control.observer)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.control.controllers.base import FloatArray
from hil.control.design import design_matrices, lqr_design
from hil.control.estimator import BackwardDifference, StateEstimator, estimator_for_rig
from hil.control.observer import KalmanObserver, observer_gain
from hil.errors import ConfigError
from hil.rig.config import load_rig

T = 0.005


def _observer(kind: str = "single", **table: object) -> tuple[KalmanObserver, FloatArray]:
    rig = load_rig(kind)
    est = estimator_for_rig(rig, {"kind": "observer", **table})
    assert isinstance(est, KalmanObserver)
    return est, np.asarray(lqr_design(rig).K, dtype=np.float64)


def _trajectory(
    obs: KalmanObserver, K: FloatArray, n: int, x0: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """States and inputs of the discretised design model itself under u = -K X + a chirp."""
    xs = np.zeros((n, x0.shape[0]))
    us = np.zeros(n)
    x = x0.copy()
    for k in range(n):
        xs[k] = x
        us[k] = float(-(K @ x)[0]) + 0.5 * math.sin(2 * math.pi * 1.3 * k * T)
        x = obs.Ad @ x + obs.Bd[:, 0] * us[k]
    return xs, us


@pytest.mark.parametrize("kind", ["single", "double"])
def test_the_observer_converges_on_its_own_model(kind: str) -> None:
    obs, K = _observer(kind)
    n_states = obs.Ad.shape[0]
    x0 = np.zeros(n_states)
    x0[0::2] = 0.01
    x0[1::2] = 0.05  # velocities the first-sample prior (0) does not know
    xs, us = _trajectory(obs, K, 600, x0)
    err = []
    for k in range(600):
        x_hat = obs.update(xs[k, 0::2])
        obs.command_applied(us[k])
        err.append(np.max(np.abs(x_hat[1::2] - xs[k, 1::2])))
        assert x_hat[0::2].tolist() == xs[k, 0::2].tolist()  # measured positions pass through
    assert err[0] == pytest.approx(0.05)
    # The error decays with the observer's poles (slowest ~12 Hz): gone after 2 s.
    assert max(err[400:]) < 1e-9
    assert all(abs(z) < 1 for z in obs.eigenvalues)


def test_the_observer_filters_quantisation_better_than_a_difference() -> None:
    # The same model trajectory read through the preset's encoders (40000 counts/m,
    # 1591.55 counts/rad): the observer's angle-rate error is a fraction of the
    # difference's. The cart's counts are fine (25 um) against its process noise, so there
    # the observer follows the encoder about as closely as the difference does.
    rig = load_rig("single")
    obs, K = _observer("single")
    x0 = np.array([0.02, 0.0, 0.01, 0.0])
    xs, us = _trajectory(obs, K, 1000, x0)
    counts = np.array([e.counts_per_unit for e in rig.encoders[:2]])
    bd = BackwardDifference(T, 2)
    e_obs, e_bd = [], []
    for k in range(1000):
        y = np.round(xs[k, 0::2] * counts) / counts
        v_obs = obs.update(y)[1::2]
        obs.command_applied(us[k])
        v_bd = bd.update(y)[1::2]
        if k >= 100:
            e_obs.append(v_obs - xs[k, 1::2])
            e_bd.append(v_bd - xs[k, 1::2])
    rms_obs = np.sqrt(np.mean(np.square(e_obs), axis=0))
    rms_bd = np.sqrt(np.mean(np.square(e_bd), axis=0))
    assert rms_obs[1] < 0.2 * rms_bd[1], (rms_obs, rms_bd)
    assert rms_obs[0] < rms_bd[0], (rms_obs, rms_bd)


def test_a_cart_step_gives_the_gain_times_the_step() -> None:
    # At rest with u = 0, a cart step D: the prior is 0, the innovation D, so the
    # velocity estimate is M[1, 0] D at once; the model (xdd = u = 0) then holds the cart
    # still at D, so the velocity returns to 0 (within 1e-9 D/T after 0.5 s).
    obs, _ = _observer("single")
    d_m = 0.001
    for _ in range(5):
        obs.update(np.zeros(2))
    v = [obs.update(np.array([d_m, 0.0]))[1] for _ in range(100)]
    assert v[0] == pytest.approx(obs.M[1, 0] * d_m, rel=1e-12)
    assert v[0] > 0
    assert abs(v[-1]) < 1e-9 * d_m / T
    state = obs.state
    assert state is not None and state[0] == pytest.approx(d_m, abs=1e-12)


def test_a_gap_predicts_over_the_time_that_passed() -> None:
    # periods = 2: the prior is Ad(2T) X + Bd(2T) u with Ad(2T) = Ad^2, Bd(2T) = (Ad + I) Bd.
    obs, _ = _observer("single")
    obs.update(np.array([0.0, 0.0]))
    obs.update(np.array([0.001, 0.002]))
    obs.command_applied(0.7)
    x = obs.state
    assert x is not None
    a2 = obs.Ad @ obs.Ad
    b2 = (obs.Ad + np.eye(4)) @ obs.Bd[:, 0]
    prior = a2 @ x + b2 * 0.7
    y = np.array([0.003, 0.004])
    expected = prior + obs.M @ (y - prior[0::2])
    got = obs.update(y, periods=2)
    assert got[1::2] == pytest.approx(expected[1::2], abs=1e-12)
    # A fractional interval (a late Sync) is a matrix exponential over that time.
    assert obs.update(y, periods=0.5)[1] != obs.update(y, periods=1)[1]


def test_describe_and_history() -> None:
    obs, _ = _observer("double")
    assert isinstance(obs, StateEstimator)
    d = obs.describe()
    assert d["kind"] == "observer" and d["history_init"] == "first-sample"
    assert len(d["gain"]) == 6 and len(d["gain"][0]) == 3
    assert len(d["poles_hz"]) == 6 and all(p > 0 for p in d["poles_hz"])
    # measurement noise defaults to the quantisation, q / sqrt(12)
    rig = load_rig("double")
    q = [1.0 / e.counts_per_unit / math.sqrt(12.0) for e in rig.encoders[:3]]
    assert d["measurement_noise"] == pytest.approx(q)
    assert d["input_noise"] == 1.0 and d["accel_noise"] == [0.1, 1.0, 1.0]
    zero = estimator_for_rig(rig, {"kind": "observer", "history_init": "zero"})
    x = zero.update(np.array([0.01, 0.0, 0.0]))
    assert x[1] > 0  # the prior was 0: the first sample reads as motion


def test_observer_gain_errors() -> None:
    A, B = design_matrices(load_rig("single"))
    with pytest.raises(ConfigError, match="2 entries"):
        observer_gain(A, B, T, [1.0], [1e-4, 1e-4])
    with pytest.raises(ConfigError, match="> 0"):
        observer_gain(A, B, T, [1.0, -1.0], [1e-4, 1e-4])
    with pytest.raises(ConfigError, match="input_noise"):
        observer_gain(A, B, T, [1.0, 1.0], [1e-4, 1e-4], input_noise=math.nan)
    with pytest.raises(ConfigError, match="period_s"):
        observer_gain(A, B, 0.0, [1.0, 1.0], [1e-4, 1e-4])
    with pytest.raises(ConfigError, match="history_init"):
        KalmanObserver(A, B, T, [1.0, 1.0], [1e-4, 1e-4], history_init="paper")

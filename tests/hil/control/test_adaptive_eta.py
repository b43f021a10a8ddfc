"""The cap's derivation (weight margin, drift exposure) and Theorem 1's run statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.control.adaptive_eta import (
    derive_cap,
    derived_eta_max,
    drift_exposure,
    eta_statistics,
    round_down_125,
    weight_margin,
)
from hil.control.design import lqr_design
from hil.errors import ConfigError
from hil.rig.config import load_rig

T = 0.005


def test_margin_of_a_double_integrator_by_jury() -> None:
    # xdd = u, ZOH at T: Ad = [[1, T], [0, 1]], Bd = [T^2/2, T]; u = -(k1 x + k2 xdot).
    # Characteristic polynomial z^2 + a1 z + a0 with a1 = T^2 k1/2 + T k2 - 2,
    # a0 = 1 - T k2 + T^2 k1/2. Jury: k1 > 0, k2 < 2/T, k2 > T k1/2,
    # 2 - T k2 + T^2 k1/2 > 0. Drift d adds (d, T d) to (k1, k2), so with k1 = 10, k2 = 5:
    #   d > -k1 = -10,  d > k1 - 2 k2/T = -1990,  d < (2/T - k2)/T = 79000,
    #   d < 2 (2 - T k2 + T^2 k1/2)/T^2 = 158010:  the interval is (-10, 79000).
    ad = np.array([[1.0, T], [0.0, 1.0]])
    bd = np.array([[T * T / 2], [T]])
    m = weight_margin(ad, bd, [10.0, 5.0], T)
    ((lo, hi),) = m.column_intervals
    assert lo == pytest.approx(-10.0, rel=1e-5)
    assert hi == pytest.approx(79000.0, rel=1e-5)
    assert m.box_radius == pytest.approx(10.0, rel=1e-5)
    assert m.spectral_radius < 1.0
    # Nothing found up to the limit reads as infinite.
    assert weight_margin(ad, bd, [10.0, 5.0], T, limit=1000.0).column_intervals[0][1] == math.inf


def test_margin_of_the_presets_bounds_every_column() -> None:
    for kind in ("single", "double"):
        d = lqr_design(load_rig(kind))
        m = weight_margin(d.Ad, d.Bd, d.gains, T)
        assert len(m.column_intervals) == len(d.gains) // 2
        assert 0 < m.box_radius <= min(min(-lo, hi) for lo, hi in m.column_intervals)
        # Just inside the box is stable; the bound of the tightest column is not.
        j = int(np.argmin([min(-lo, hi) for lo, hi in m.column_intervals]))
        lo, hi = m.column_intervals[j]
        edge = hi if hi < -lo else lo
        k = np.array(d.gains)
        k[2 * j] += 1.001 * edge
        k[2 * j + 1] += 1.001 * edge * T
        assert np.max(np.abs(np.linalg.eigvals(d.Ad - d.Bd @ k[None, :]))) > 1.0


def test_an_unstable_loop_has_no_margin() -> None:
    ad = np.array([[1.0, T], [0.0, 1.0]])
    bd = np.array([[T * T / 2], [T]])
    with pytest.raises(ConfigError, match="unstable without drift"):
        weight_margin(ad, bd, [-1.0, 5.0], T)
    with pytest.raises(ConfigError, match="do not fit"):
        weight_margin(ad, bd, [1.0, 2.0, 3.0], T)


def test_drift_exposure_and_the_derived_cap() -> None:
    # e = [[1, -2], [0.5, 0]]: ||e||_1 = (3, 0.5); X = (3*1 + 0.5*0.5, 3*2 + 0.5*0) = (3.25, 6).
    x = drift_exposure([[1.0, -2.0], [0.5, 0.0]])
    assert x.tolist() == pytest.approx([3.25, 6.0])
    ad = np.array([[1.0, T], [0.0, 1.0]])
    bd = np.array([[T * T / 2], [T]])
    m = weight_margin(ad, bd, [10.0, 5.0], T)
    # epsilon r_box / max X = 0.1 * 10 / 6
    assert derived_eta_max(m, x) == pytest.approx(1.0 / 6.0, rel=1e-5)
    assert derived_eta_max(m, x, epsilon=1.0) == pytest.approx(10.0 / 6.0, rel=1e-5)
    cap = derive_cap(ad, bd, [10.0, 5.0], T, [[1.0, -2.0], [0.5, 0.0]])
    assert cap.eta_max == pytest.approx(1.0 / 6.0, rel=1e-5)
    assert cap.rounded == pytest.approx(0.1) and cap.cycles == 2
    assert cap.exposure == pytest.approx((3.25, 6.0))
    with pytest.raises(ConfigError, match="epsilon"):
        derived_eta_max(m, x, epsilon=0.0)
    with pytest.raises(ConfigError, match="all zero"):
        derived_eta_max(m, [0.0, 0.0])


@pytest.mark.parametrize(
    ("value", "rounded"),
    [(0.77, 0.5), (0.034, 0.02), (1.0, 1.0), (9.99, 5.0), (2.0, 2.0), (123.0, 100.0), (0.1, 0.1)],
)
def test_round_down_125(value: float, rounded: float) -> None:
    assert round_down_125(value) == pytest.approx(rounded)


def test_round_down_125_rejects_nonsense() -> None:
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError):
            round_down_125(bad)


def test_eta_statistics_counts_cycles() -> None:
    msgs = [
        {"k": 0, "x_hat": [0.0]},  # an LQR message: not counted
        {"eta": 1.0, "eta_bound_defined": False, "eta_capped": False},
        {
            "eta": 1.0,
            "eta_uncapped": 500.0,
            "eta_bound_defined": True,
            "eta_capped": True,
            "eta_in_bound": True,
            "eta_branch": "14",
            "eta_bound": [0.0, 1000.0],
        },
        {
            "eta": -1.0,
            "eta_uncapped": -30.0,
            "eta_bound": [-60.0, 0.0],
            "eta_bound_defined": True,
            "eta_capped": True,
            "eta_in_bound": True,
            "eta_branch": "15",
        },
        {
            "eta": -0.2,
            "eta_uncapped": -0.2,
            "eta_bound_defined": True,
            "eta_capped": False,
            "eta_in_bound": True,
            "eta_branch": "15",
        },
        # a log from before eta_capped: never capped, |eta| as the uncapped value
        {"eta": 0.5, "eta_bound_defined": True, "eta_in_bound": False, "eta_branch": "15"},
    ]
    st = eta_statistics(msgs)
    assert st is not None
    assert (st.cycles, st.bound_defined, st.capped, st.in_bound) == (5, 4, 2, 3)
    assert (st.branch_14, st.branch_15) == (1, 3)
    assert st.median_abs_uncapped == pytest.approx(np.median([500.0, 30.0, 0.2, 0.5]))
    assert st.median_abs_bound == pytest.approx(530.0)  # of 1000 and 60
    assert st.capped_fraction == pytest.approx(0.5)
    assert st.in_bound_fraction == pytest.approx(0.75)
    assert eta_statistics([{"x_hat": []}]) is None
    none_defined = eta_statistics([{"eta": 0.0, "eta_bound_defined": False}])
    assert none_defined is not None and none_defined.capped_fraction is None

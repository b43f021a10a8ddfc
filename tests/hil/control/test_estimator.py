"""Backward-difference state estimate."""

from __future__ import annotations

import numpy as np
import pytest

from hil.control.estimator import BackwardDifference


def test_velocity_by_backward_difference_and_history_init() -> None:
    est = BackwardDifference(0.005, 2)
    assert est.update(np.array([0.1, 0.2])).tolist() == [0.1, 0.0, 0.2, 0.0]  # first-sample
    x = est.update(np.array([0.11, 0.19]))
    assert x[1] == pytest.approx(0.01 / 0.005) and x[3] == pytest.approx(-0.01 / 0.005)
    zero = BackwardDifference(0.005, 1, history_init="zero")
    assert zero.update(np.array([0.05]))[1] == pytest.approx(0.05 / 0.005)


def test_a_gap_divides_by_the_time_that_passed() -> None:
    est = BackwardDifference(0.005, 1)
    est.update(np.array([0.0]))
    # two periods since the previous sample (one was missed): 0.02 m in 10 ms = 2 m/s
    assert est.update(np.array([0.02]), periods=2)[1] == pytest.approx(2.0)

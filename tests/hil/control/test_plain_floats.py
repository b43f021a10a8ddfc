"""The numpy-free paths of a PIDNNC run give the numpy paths' values bit for bit (issue
#24: a run whose controller takes floats imports no numpy): the design model's rows, the
committed design's gains, the estimators' ``update_floats`` and the loop's choice."""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pytest

from hil.control import design_data
from hil.control.controllers.lqr import LqrController, pidnnc_initial_weights
from hil.control.controllers.pidnnc import Pidnnc
from hil.control.design import (
    build_controller,
    design_matrices,
    design_rows,
    designed_gains,
    lqr_design,
)
from hil.control.estimator import (
    BackwardDifference,
    FilteredDerivative,
    outputs_and_estimate,
)
from hil.control.model import linear_model, linear_model_rows
from hil.rig.config import load_rig, with_assignments


def _bits(values: Any) -> list[bytes]:
    return [struct.pack("<d", float(v)) for v in np.asarray(values, dtype=np.float64).ravel()]


@pytest.mark.parametrize("name", ["single", "double"])
def test_the_design_rows_are_the_arrays_doubles(name: str) -> None:
    rig = load_rig(name)
    a, b = design_matrices(rig)
    ra, rb = design_rows(rig)
    assert _bits(a) == _bits(ra) and _bits(b) == _bits(rb)
    assert np.asarray(ra).shape == a.shape and np.asarray(rb).shape == b.shape
    assert all(v.__class__ is float for row in ra + rb for v in row)


def test_the_model_rows_keep_a_negative_zero() -> None:
    table = dict(load_rig("single").design_table())
    links = [dict(link, joint_viscous_Nms_per_rad=0.0) for link in table["links"]]
    a, _ = linear_model({**table, "links": links})
    ra, _ = linear_model_rows({**table, "links": links})
    assert math.copysign(1.0, ra[3][3]) == math.copysign(1.0, float(a[3, 3]))


@pytest.mark.parametrize("name", ["single", "double"])
def test_the_committed_gains_without_numpy_are_the_designs(name: str) -> None:
    rig = load_rig(name)
    a, b = design_rows(rig)
    assert design_data.lqr(a, b, rig.lqr.q_diag, rig.lqr.r, rig.period_s) is not None
    assert _bits(designed_gains(rig)) == _bits(lqr_design(rig).gains)


def test_a_design_that_is_not_committed_comes_from_lqr_design() -> None:
    rig = with_assignments(load_rig("single"), [("lqr.r", 2.0)])
    a, b = design_rows(rig)
    assert design_data.lqr(a, b, rig.lqr.q_diag, rig.lqr.r, rig.period_s) is None
    assert designed_gains(rig) == lqr_design(rig).gains


def test_initial_weights_of_a_tuple_and_of_an_array_are_the_same() -> None:
    k = lqr_design(load_rig("double")).gains
    flat = pidnnc_initial_weights(k, 0.005)
    arr = pidnnc_initial_weights(np.asarray(k).reshape(1, -1), 0.005)
    assert {n: _bits(v) for n, v in flat.items()} == {n: _bits(v) for n, v in arr.items()}


@pytest.mark.parametrize(
    "make",
    [
        lambda: BackwardDifference(0.005, 3),
        lambda: BackwardDifference(0.005, 2, history_init="zero"),
        lambda: FilteredDerivative(0.005, 3, cutoff_hz=20.0),
    ],
)
def test_update_floats_is_update_bit_for_bit(make: Any) -> None:
    arrays, floats = make(), make()
    rng = np.random.default_rng(7)
    samples = rng.normal(size=(50, arrays.n_outputs)).tolist()
    periods = [1, 1, 2, 1.37, 1, 0.5, 1, 3] * 7
    for y, p in zip(samples, periods, strict=False):
        got = floats.update_floats(list(y), p)
        want = arrays.update(np.asarray(y, dtype=np.float64), p)
        assert got.__class__ is list and _bits(got) == _bits(want)


def test_the_loop_takes_floats_only_where_both_sides_can() -> None:
    est = BackwardDifference(0.005, 2)
    as_y, update = outputs_and_estimate(est, True)
    assert as_y((1, 2.5)) == [1.0, 2.5] and update == est.update_floats
    as_y, update = outputs_and_estimate(est, False)
    assert isinstance(as_y((1.0, 2.0)), np.ndarray) and update == est.update

    class OwnUpdate(BackwardDifference):  # overrides update() alone: it is called
        def update(self, y: Any, periods: float = 1) -> Any:
            return super().update(y, periods)

    own = OwnUpdate(0.005, 2)
    assert outputs_and_estimate(own, True)[1] == own.update


def test_the_builtin_controllers_take_floats_and_give_the_same_step() -> None:
    from hil.control.controllers.base import Measurement

    rig = load_rig("single")
    for name in ("pidnnc", "lqr"):
        a, b = build_controller(name, rig), build_controller(name, rig)
        assert isinstance(a, Pidnnc | LqrController) and a.takes_floats is True
        est_a, est_b = BackwardDifference(0.005, 2), BackwardDifference(0.005, 2)
        for k in range(20):
            y = [0.01 * math.sin(k / 3), 0.05 * math.cos(k / 5)]
            ya = np.asarray(y, dtype=np.float64)
            out_a = a.step(Measurement(k, k * 0.005, ya, est_a.update(ya)))
            out_b = b.step(Measurement(k, k * 0.005, list(y), est_b.update_floats(list(y))))
            assert _bits([out_a.u]) == _bits([out_b.u])
            assert out_a.internals == out_b.internals


def test_update_floats_keeps_its_own_copy_of_the_sample() -> None:
    # the loop hands the same list to the controller: what it does to it changes nothing
    ours, ref = BackwardDifference(0.005, 2), BackwardDifference(0.005, 2)
    y = [0.1, 0.2]
    ours.update_floats(y)
    ref.update_floats([0.1, 0.2])
    y[0] = 99.0
    assert ours.update_floats([0.3, 0.4]) == ref.update_floats([0.3, 0.4])


def test_update_floats_keeps_a_tuple_as_it_is_and_gives_the_same_values() -> None:
    # the loop hands the card's Feedback.y (a tuple): remembered without a copy
    by_tuple, by_list = BackwardDifference(0.005, 2), BackwardDifference(0.005, 2)
    for y, p in (((0.1, 0.2), 1), ((0.15, 0.1), 1), ((0.3, -0.4), 2), ((0.31, -0.41), 1.5)):
        assert _bits(by_tuple.update_floats(y, p)) == _bits(by_list.update_floats(list(y), p))
    assert by_tuple._prev is y  # the very tuple (nothing can change it)
    filt_t = FilteredDerivative(0.005, 2, cutoff_hz=20.0)
    filt_l = FilteredDerivative(0.005, 2, cutoff_hz=20.0)
    for y in ((0.1, 0.2), (0.12, 0.19), (0.2, 0.0)):
        assert _bits(filt_t.update_floats(y)) == _bits(filt_l.update_floats(list(y)))


def test_the_controllers_take_the_loops_lists_as_they_are() -> None:
    # a direct caller of step: a list is used (and kept) as it is, any other sequence or
    # an array gives the same step
    from hil.control.controllers.base import Measurement

    rig = load_rig("single")
    for name in ("pidnnc", "lqr"):
        by_list, by_tuple, by_array = (build_controller(name, rig) for _ in range(3))
        est = BackwardDifference(0.005, 2)
        for k in range(20):
            y = (0.01 * math.sin(k / 3), 0.05 * math.cos(k / 5))
            x_hat = est.update_floats(y)
            y_list, x_list = list(y), list(x_hat)
            out_l = by_list.step(Measurement(k, k * 0.005, y_list, x_list))
            out_t = by_tuple.step(Measurement(k, k * 0.005, y, tuple(x_hat)))
            ya, xa = np.asarray(y, dtype=np.float64), np.asarray(x_hat, dtype=np.float64)
            out_a = by_array.step(Measurement(k, k * 0.005, ya, xa))
            assert _bits([out_l.u]) == _bits([out_t.u]) == _bits([out_a.u])
            assert out_l.internals == out_t.internals == out_a.internals
            assert y_list == list(y) and x_list == list(x_hat)  # not changed by the step

"""State estimates: backward difference, filtered derivative, the [estimator] table.

Expected velocities are worked out from the estimators' defining equations (docstrings of
hil.control.estimator) in the comments, not by running the code.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.control.estimator import (
    BackwardDifference,
    EstimatorConfig,
    FilteredDerivative,
    StateEstimator,
    estimator_for_rig,
    estimator_from_description,
    make_estimator,
)
from hil.errors import ConfigError
from hil.rig.config import load_rig, with_assignments

T = 0.005


def test_velocity_by_backward_difference_and_history_init() -> None:
    est = BackwardDifference(0.005, 2)
    assert est.update(np.array([0.1, 0.2])).tolist() == [0.1, 0.0, 0.2, 0.0]  # first-sample
    x = est.update(np.array([0.11, 0.19]))
    assert x[1] == pytest.approx(0.01 / 0.005) and x[3] == pytest.approx(-0.01 / 0.005)
    zero = BackwardDifference(0.005, 1, history_init="zero")
    assert zero.update(np.array([0.05]))[1] == pytest.approx(0.05 / 0.005)
    assert isinstance(est, StateEstimator)
    assert est.describe() == {"kind": "backward_difference", "history_init": "first-sample"}


def test_a_gap_divides_by_the_time_that_passed() -> None:
    est = BackwardDifference(0.005, 1)
    est.update(np.array([0.0]))
    # two periods since the previous sample (one was missed): 0.02 m in 10 ms = 2 m/s
    assert est.update(np.array([0.02]), periods=2)[1] == pytest.approx(2.0)


def test_backward_difference_of_a_position_step() -> None:
    # A step of D = 1 mm at k = 3: D/T = 0.2 m/s at k = 3, 0 before and after.
    est = BackwardDifference(T, 1)
    v = [est.update(np.array([0.001 if k >= 3 else 0.0]))[1] for k in range(8)]
    assert v == pytest.approx([0, 0, 0, 0.2, 0, 0, 0, 0], abs=1e-12)


def test_filtered_derivative_of_a_position_step() -> None:
    # f_c = 20 Hz: a = exp(-2 pi 20 T) = exp(-0.2 pi) = 0.533488. A step D = 1 mm at k = 3
    # gives v(3) = (1 - a) D / T = 0.466512 * 0.2 = 0.0933025 m/s, then v(k) = a v(k-1).
    a = math.exp(-2 * math.pi * 20 * T)
    assert a == pytest.approx(0.533488, abs=1e-6)
    est = FilteredDerivative(T, 1, cutoff_hz=20.0)
    v = [est.update(np.array([0.001 if k >= 3 else 0.0]))[1] for k in range(10)]
    expected = [0.0] * 3 + [0.0933025 * a ** (k - 3) for k in range(3, 10)]
    assert v == pytest.approx(expected, rel=1e-5, abs=1e-12)
    # The area under the velocity is the step (the filter has unit DC gain): sum(v) T -> D.
    est.reset()
    total = sum(est.update(np.array([0.001 if k >= 3 else 0.0]))[1] for k in range(200)) * T
    assert total == pytest.approx(0.001, rel=1e-9)


def test_filtered_derivative_settles_on_a_constant_velocity_and_uses_the_card_interval() -> None:
    # y = V t with V = 0.3 m/s: every difference quotient is V, so v -> V geometrically
    # (after 60 periods the residual is a^60 V ~ 4e-17 V). One sample missing (periods = 2)
    # leaves it at V: the difference is divided by 2 T and the pole by exp(-w 2T).
    v_mps = 0.3
    est = FilteredDerivative(T, 1, cutoff_hz=20.0)
    for k in range(60):
        x = est.update(np.array([v_mps * k * T]))
    assert x[1] == pytest.approx(v_mps, rel=1e-9)
    x = est.update(np.array([v_mps * 61 * T]), periods=2)
    assert x[1] == pytest.approx(v_mps, rel=1e-9)
    assert x[0] == pytest.approx(v_mps * 61 * T)
    # After a jump of the interval the pole is exp(-w dt): a half-period sliver
    # (MIN_SAMPLE_PERIODS) weights the new quotient by 1 - exp(-w T/2).
    est.reset()
    est.update(np.array([0.0]))
    x = est.update(np.array([0.001]), periods=0.5)
    a_half = math.exp(-2 * math.pi * 20 * T * 0.5)
    assert x[1] == pytest.approx((1 - a_half) * 0.001 / (0.5 * T))


def test_filtered_derivative_history_init_zero_and_describe() -> None:
    est = FilteredDerivative(T, 1, cutoff_hz=20.0, history_init="zero")
    a = math.exp(-2 * math.pi * 20 * T)
    assert est.update(np.array([0.01]))[1] == pytest.approx((1 - a) * 0.01 / T)
    assert est.describe() == {
        "kind": "filtered_derivative",
        "history_init": "zero",
        "cutoff_hz": 20.0,
    }
    with pytest.raises(ValueError, match="cutoff_hz"):
        FilteredDerivative(T, 1, cutoff_hz=0.0)


def test_estimator_config_validation() -> None:
    assert EstimatorConfig.from_table({}) == EstimatorConfig()
    assert (
        EstimatorConfig.from_table({"kind": "filtered_derivative", "cutoff_hz": 25}).cutoff_hz
        == 25.0
    )
    bad = [
        ({"kind": "kalman"}, "kind must be one of"),
        ({"kind": "filtered_derivative"}, "needs cutoff_hz"),
        ({"kind": "filtered_derivative", "cutoff_hz": -1.0}, "cutoff_hz must be finite"),
        ({"kind": "filtered_derivative", "cutoff_hz": math.nan}, "cutoff_hz must be finite"),
        ({"cutoff_hz": 20.0}, "does not apply"),
        ({"kind": "filtered_derivative", "cutoff_hz": 20.0, "accel_noise": 1.0}, "does not apply"),
        ({"history_init": "paper"}, "history_init"),
        ({"input_noise": 1.0}, "does not apply"),
        ({"kind": "observer", "cuttoff_hz": 3.0}, "unknown key"),
    ]
    for table, match in bad:
        with pytest.raises(ConfigError, match=match):
            EstimatorConfig.from_table(table)
    with pytest.raises(ConfigError, match="design model"):
        make_estimator(EstimatorConfig(kind="observer"), T, 2)
    rig = load_rig("single")
    with pytest.raises(ConfigError, match="accel_noise must have 2"):
        estimator_for_rig(rig, {"kind": "observer", "accel_noise": [1.0, 2.0, 3.0]})
    with pytest.raises(ConfigError, match="> 0"):
        estimator_for_rig(rig, {"kind": "observer", "measurement_noise": 0.0})
    with pytest.raises(ConfigError, match="input_noise"):
        estimator_for_rig(rig, {"kind": "observer", "input_noise": -1.0})


@pytest.mark.parametrize(
    "table",
    [
        {},
        {"kind": "filtered_derivative", "cutoff_hz": 30.0, "history_init": "zero"},
        {"kind": "observer"},
        {"kind": "observer", "accel_noise": [0.5, 4.0], "measurement_noise": 1e-4},
        {"kind": "observer", "input_noise": 0.0},
    ],
    ids=["default", "filtered", "observer", "observer-tuned", "observer-no-input-noise"],
)
def test_rig_estimators_rebuild_from_their_description(table: dict[str, object]) -> None:
    rig = load_rig("single")
    est = estimator_for_rig(rig, table)
    assert est.kind == table.get("kind", "backward_difference")
    rebuilt = estimator_from_description(est.describe(), rig)
    assert rebuilt.describe() == est.describe()
    rng = np.random.default_rng(3)
    for k in range(50):
        y = np.round(0.01 * rng.standard_normal(2) * 1600) / 1600
        xa, xb = est.update(y, 1 + (k % 7 == 3)), rebuilt.update(y, 1 + (k % 7 == 3))
        assert xa.tolist() == xb.tolist()
        est.command_applied(float(k % 5))
        rebuilt.command_applied(float(k % 5))


def test_an_absent_table_is_the_paper_backward_difference() -> None:
    est = estimator_for_rig(load_rig("double"))
    assert isinstance(est, BackwardDifference)
    assert est.history_init == "first-sample" and est.n_outputs == 3


@pytest.mark.parametrize(
    ("assignments", "match"),
    [
        ([("estimator.kind", "kalman")], "must be one of"),
        ([("estimator.kind", "filtered_derivative")], "cutoff_hz is required"),
        ([("estimator.cutoff_hz", 20.0)], "does not apply to kind = 'backward_difference'"),
        (
            [("estimator.kind", "filtered_derivative"), ("estimator.cutoff_hz", 0.0)],
            r"must be in \(0, 10000\] Hz",
        ),
        ([("estimator.kind", "observer"), ("estimator.accel_noise", [1.0, 2.0, 3.0])], "1 or 2"),
        ([("estimator.kind", "observer"), ("estimator.input_noise", -1.0)], "must be in"),
        ([("estimator.kind", "observer"), ("estimator.cutof_hz", 1.0)], "did you mean"),
        ([("pidnnc.d_input", "estimate")], "must be one of"),
    ],
)
def test_the_rig_file_checks_the_estimator_table(
    assignments: list[tuple[str, object]], match: str
) -> None:
    with pytest.raises(ConfigError, match=match):
        with_assignments(load_rig("single"), assignments)


def test_a_valid_estimator_table_is_accepted() -> None:
    rig = with_assignments(
        load_rig("double"),
        [
            ("estimator.kind", "observer"),
            ("estimator.accel_noise", [0.2]),
            ("estimator.measurement_noise", [1e-5, 1e-4, 1e-4]),
        ],
    )
    est = estimator_for_rig(rig)
    assert est.describe()["accel_noise"] == [0.2, 0.2, 0.2]
    assert est.describe()["measurement_noise"] == [1e-5, 1e-4, 1e-4]


def _numpy_backward_difference(ys: list[np.ndarray], periods: list[float]) -> list[np.ndarray]:
    """The backward difference as array expressions (what the estimator computed with
    numpy before it used Python floats): the estimates must be the same floats."""
    out, prev = [], None
    for y, p in zip(ys, periods, strict=True):
        prev = y if prev is None else prev
        vel = (y - prev) / (T * (p if p > 0 else 1))
        prev = y.copy()
        x = np.empty(2 * y.shape[0])
        x[0::2], x[1::2] = y, vel
        out.append(x)
    return out


def test_the_estimates_are_the_same_floats_as_the_array_expressions() -> None:
    rng = np.random.default_rng(7)
    ys = [rng.normal(0.0, 0.1, 3) for _ in range(200)]
    periods = [float(p) for p in rng.choice([1, 1, 2, 0.5, 1.37, 0], size=200)]
    expected = _numpy_backward_difference(ys, periods)
    est = BackwardDifference(T, 3)
    got = [est.update(y, p) for y, p in zip(ys, periods, strict=True)]
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        assert g.dtype == np.float64 and g.tobytes() == e.tobytes()
    # The filtered derivative: v = a v_prev + (1 - a) raw, elementwise, per interval.
    fd = FilteredDerivative(T, 3, 20.0)
    v = None
    for y, p, e in zip(ys, periods, expected, strict=True):
        x = fd.update(y, p)
        a = math.exp(-2.0 * math.pi * 20.0 * T * (p if p > 0 else 1))
        raw = e[1::2]
        v = (1.0 - a) * raw if v is None else a * v + (1.0 - a) * raw
        assert x[0::2].tobytes() == e[0::2].tobytes() and x[1::2].tobytes() == v.tobytes()


def test_a_sample_of_another_length_is_refused() -> None:
    est = BackwardDifference(T, 2)
    est.update(np.array([0.0, 0.0]))
    with pytest.raises(ValueError, match="entries"):
        est.update(np.array([0.0, 0.0, 0.0]))


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_backward_difference_every_length_is_the_elementwise_quotient(n: int) -> None:
    # s = 2 and 3 are written out, other lengths loop: each velocity is (y - y_prev) / dt.
    rng = np.random.default_rng(n)
    est = BackwardDifference(T, n, history_init="zero")
    prev = [0.0] * n
    for periods in (1, 2, 1.5, 1):
        y = rng.standard_normal(n)
        x_hat = est.update(y, periods)
        assert x_hat.dtype == np.float64 and x_hat.shape == (2 * n,)
        want = []
        for j in range(n):
            want += [float(y[j]), (float(y[j]) - prev[j]) / (T * periods)]
        assert x_hat.tobytes() == np.array(want).tobytes()
        prev = y.tolist()

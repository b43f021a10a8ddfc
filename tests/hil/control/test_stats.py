"""The run summary's median and percentiles equal numpy's, without importing numpy.ma."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from hil.control.stats import median, percentile

values = st.lists(
    st.floats(min_value=0.0, max_value=1e7, allow_nan=False), min_size=1, max_size=300
)


@given(values, st.floats(min_value=0.0, max_value=100.0))
def test_percentile_is_numpys_linear_percentile(v: list[float], q: float) -> None:
    ordered = sorted(v)
    assert percentile(ordered, q) == float(np.percentile(np.asarray(ordered), q))
    assert percentile(ordered, 99.0) == float(np.percentile(np.asarray(ordered), 99.0))


@given(values)
def test_median_is_numpys_median(v: list[float]) -> None:
    ordered = sorted(v)
    assert median(ordered) == float(np.median(np.asarray(ordered)))

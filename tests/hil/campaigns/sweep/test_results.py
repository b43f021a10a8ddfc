"""hil.campaigns.sweep.results: the optional-dependency hint and the results table."""

from __future__ import annotations

import pytest

from hil.campaigns.sweep.results import require, results_table
from hil.errors import HilError
from tests.hil.campaigns.sweep.common import random_campaign

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")


def test_missing_optional_dependency_names_the_extra() -> None:
    with pytest.raises(HilError, match=r"pip install 'hil\[sweep\]'"):
        require("hil_no_such_module_xyz", "this feature")


def test_results_table_rejects_duplicates() -> None:
    c = random_campaign("", runs=2)
    with pytest.raises(ValueError, match="twice"):
        results_table(c, [{"run_id": 1, "stable": True}, {"run_id": 1, "stable": False}])

"""hil.campaigns.sweep.results: the optional-dependency hint and the results table."""

from __future__ import annotations

import json

import pytest

from hil.campaigns.sweep.results import param_column, param_name, require, results_table
from hil.campaigns.sweep.sampling import check_column_name
from hil.errors import ConfigError, HilError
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


@pytest.mark.parametrize(
    ("name", "column"),
    [
        ("controller.eta", "controller__eta"),
        ("plant.links.0.mass_kg", "plant__links__0__mass_kg"),
        ("disturbance.force_N", "disturbance__force_N"),
        ("initial_angle_rad", "initial_angle_rad"),
    ],
)
def test_parameter_columns_are_identifiers_that_map_back(name: str, column: str) -> None:
    check_column_name(name, "test")
    assert param_column(name) == column
    assert column.isidentifier()
    assert param_name(column) == name
    assert param_name(column, {column: name}) == name


@pytest.mark.parametrize("name", ["plant.cart-mass", "plant.x_.y", "plant.a__b", "0.x", "a b"])
def test_names_without_a_reversible_column_are_refused(name: str) -> None:
    with pytest.raises(ConfigError, match="cannot name a results column"):
        check_column_name(name, "test")


def test_results_schema_names_parameter_columns_and_maps_them_back() -> None:
    c = random_campaign(
        '[[parameter]]\nname = "controller.eta"\nvalues = [0.0, 1.0]\n'
        '[[parameter]]\nname = "plant.cart_mass_kg"\ndistribution = "uniform"\n'
        "low = 1.0\nhigh = 2.0\n",
        runs=1,
    )
    table = results_table(c, [{"run_id": 0, "controller__eta": 1.0, "stable": True}])
    assert table.column_names[:4] == ["run_id", "seed", "controller__eta", "plant__cart_mass_kg"]
    meta = json.loads(table.schema.metadata[b"hil.campaigns.sweep"])
    assert meta["parameter_columns"] == {
        "controller__eta": "controller.eta",
        "plant__cart_mass_kg": "plant.cart_mass_kg",
    }

"""hil.campaigns.sweep.summary: stable fractions per parameter bin, counted by hand."""

from __future__ import annotations

import pytest

from hil.campaigns.sweep.results import results_table
from hil.campaigns.sweep.summary import stability_summary
from tests.hil.campaigns.sweep.common import random_campaign

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")


def test_stability_summary_counts_by_hand() -> None:
    c = random_campaign(
        """
[[parameter]]
name = "controller.eta"
distribution = "choice"
values = [0.0, 10.0]
[[parameter]]
name = "plant.cart_mass_kg"
distribution = "uniform"
low = 1.0
high = 2.0
""",
        runs=10,
    )
    eta = [0.0, 0.0, 0.0, 10.0, 10.0, 10.0, 10.0, 0.0, 10.0, 0.0]
    mass = [1.05, 1.15, 1.25, 1.35, 1.45, 1.55, 1.65, 1.75, 1.85, 1.95]
    stable = [True, True, False, False, True, False, False, True, False, True]
    rows = [
        {"run_id": i, "controller__eta": e, "plant__cart_mass_kg": m, "stable": s}
        for i, (e, m, s) in enumerate(zip(eta, mass, stable, strict=True))
    ]
    out = stability_summary(c, results_table(c, rows), n_bins=5)
    assert (out[0].runs, out[0].stable) == (10, 5)
    by = {(r.parameter, r.label): (r.runs, r.stable) for r in out[1:]}
    assert by[("controller.eta", "0")] == (5, 4)
    assert by[("controller.eta", "10")] == (5, 1)
    # Bins of width (1.95 - 1.05) / 5 = 0.18 from 1.05: two masses in each.
    mass_bins = [v for (p, _), v in by.items() if p == "plant.cart_mass_kg"]
    assert mass_bins == [(2, 2), (2, 0), (2, 1), (2, 1), (2, 1)]

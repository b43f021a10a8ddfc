"""``hil identify``'s intervals with encoder noise on, in lockstep (two seeds; the 20-run
coverage campaign of both rigs is ``tools/identify_coverage.py``, its output in
docs/lab.md): every interval is one of a quantity the data fix, with a true value to
check; the values that only carry a combination get none; no estimate is biased by more
than a few of its standard deviations (a fixed noisy start had put three 6 to 13 off); on the
simulated rig, whose model is exact and whose noise is white, the HAC sandwich agrees
with the independent-residual covariance for the physical parameters."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from hil.identify.estimate import identify_model
from hil.identify.excitation import Chirp
from hil.identify.experiment import run_experiments
from hil.identify.fit import Z95
from hil.identify.report import build_report
from hil.identify.setup import model_space, sim_operator
from hil.rig.config import load_rig
from tests.hil.identify.rigs import perturbed_rig, true_values

pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module", params=[0, 1])
def noisy(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Any:
    path = tmp_path_factory.mktemp("noisy") / "rig.toml"
    true = true_values(perturbed_rig("single", path, noise_counts=2.0))
    rig = load_rig(str(path))
    u_max = rig.safety.u_max_mps2
    exps = run_experiments(
        "vcan",
        rig,
        chirp=Chirp(accel_mps2=0.3 * u_max, u_limit_mps2=u_max),
        lockstep=True,
        seed=request.param,
        sim_options={"operator": sim_operator(("swing=1.5",))},
    )
    space = model_space(rig)
    ident = identify_model(space, exps.swing, exps.excitation)
    return true, ident, build_report(rig, space, ident), (space, exps)


def test_every_interval_is_of_a_quantity_the_data_fix(noisy: Any) -> None:
    true, ident = noisy[0], noisy[1]
    with_ci = {k for k, e in ident.estimates.items() if e.has_interval}
    assert with_ci == set(true)
    # the parameters that carry the combinations, with the values kept at the preset
    for key in ("links.0.inertia_kgm2", "links.0.mass_kg", "cart_mass_kg"):
        assert not ident.estimates[key].has_interval
        assert not ident.estimates[key].covers(ident.estimates[key].value)


def test_no_estimate_is_far_outside_its_interval(noisy: Any) -> None:
    true, ident = noisy[0], noisy[1]
    z = {}
    for key, value in true.items():
        e = ident.estimates[key]
        z[key] = (e.value - value) / ((e.high - e.low) / (2 * Z95))
    assert max(abs(v) for v in z.values()) < 4.0, z


def test_the_sandwich_is_the_usual_covariance_for_white_residuals(noisy: Any) -> None:
    ident = noisy[1]
    cov = ident.final.covariance
    physical = [
        i
        for i, p in enumerate(ident.final.free)
        if not p.name.startswith(("swing.", "excitation."))
    ]
    assert cov is not None and all(lag <= 8 for lag in cov.lags)
    assert np.all((cov.inflation[physical] > 0.7) & (cov.inflation[physical] < 1.4)), cov.inflation


def test_the_report_says_how_and_claims_no_interval_for_a_carrier(noisy: Any) -> None:
    report = noisy[2]
    out = json.loads(json.dumps(report.to_dict(), allow_nan=False))
    assert "HAC (Newey-West" in out["interval_method"]
    assert out["estimates"]["cart_mass_kg"]["low"] is None
    assert out["estimates"]["total_mass_kg"]["low"] < out["estimates"]["total_mass_kg"]["high"]


def test_without_the_excitation_only_a_and_b_get_an_interval(noisy: Any) -> None:
    """The swing alone leaves the cart's friction at the rig file's, and the damping
    carries its error: no interval is claimed for it."""
    space, exps = noisy[3]
    ident = identify_model(space, exps.swing, None)
    with_ci = {k for k, e in ident.estimates.items() if e.has_interval}
    assert with_ci == {"a11", "b1"}
    assert ident.estimates["c11"].value < 0

"""hil.campaigns.sweep.sampling: the draws of random parameters (support, mean, integer
rounding) and the per-run streams that depend on (seed, run id, name) only."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.campaigns.sweep.sampling import ParameterSpec, run_seed
from hil.errors import ConfigError
from tests.hil.campaigns.sweep.common import BASE, parse_text, random_campaign


def test_encoder_offset_is_an_integer_parameter() -> None:
    c = random_campaign(
        '[[parameter]]\nname = "sim.encoder_offset_counts.1"\n'
        'distribution = "uniform"\nlow = -20\nhigh = 20\n',
        runs=50,
    )
    assert c.parameters[0].dtype == "int"
    values = [c.run_spec(i).value_map()["sim.encoder_offset_counts.1"] for i in range(50)]
    assert all(isinstance(v, int) and -20 <= v <= 20 for v in values)
    doc = c.run_doc(c.run_spec(3))
    assert doc["sim"]["encoder_offset_counts"] == [0, values[3]]
    assert c.rig_doc()["sim"]["encoder_offset_counts"] == [0, 0]  # base untouched


def test_distributions_stay_in_their_support_and_have_the_right_mean() -> None:
    n = 4000
    c = random_campaign(
        """
[[parameter]]
name = "plant.cart_mass_kg"
distribution = "uniform"
low = 1.0
high = 2.0
[[parameter]]
name = "plant.links.0.mass_kg"
distribution = "normal"
mean = 0.1
std = 0.05
low = 0.05
high = 0.2
[[parameter]]
name = "controller.eta"
distribution = "loguniform"
low = 1.0
high = 10000.0
[[parameter]]
name = "controller.gains"
distribution = "choice"
values = ["designed", "paper"]
weights = [1.0, 0.0]
""",
        runs=n,
    )
    specs = [c.run_spec(i).value_map() for i in range(n)]
    mass = np.array([s["plant.cart_mass_kg"] for s in specs])
    link = np.array([s["plant.links.0.mass_kg"] for s in specs])
    eta = np.array([s["controller.eta"] for s in specs])
    assert mass.min() >= 1.0 and mass.max() <= 2.0
    # Mean of U(1, 2) is 1.5, standard error 1/sqrt(12 n) = 0.0046: 5 sigma.
    assert abs(mass.mean() - 1.5) < 0.023
    assert link.min() >= 0.05 and link.max() <= 0.2  # truncated, not clipped:
    assert np.count_nonzero(link == 0.05) == 0
    # log10 of a loguniform on [1, 1e4] is U(0, 4): mean 2, standard error 4/sqrt(12 n).
    assert eta.min() >= 1.0 and eta.max() <= 1e4
    assert abs(np.log10(eta).mean() - 2.0) < 5 * 4 / math.sqrt(12 * n)
    assert {s["controller.gains"] for s in specs} == {"designed"}  # weight 0 is never drawn


def test_sampling_depends_only_on_seed_run_id_and_name() -> None:
    a = """
[[parameter]]
name = "plant.cart_mass_kg"
distribution = "uniform"
low = 1.0
high = 2.0
"""
    b = """
[[parameter]]
name = "initial_angle_rad"
distribution = "normal"
mean = 0.0
std = 0.01
"""
    c1 = random_campaign(a + b, runs=30)
    c2 = random_campaign(b + a, runs=30)  # parameters listed the other way round
    forward = [c1.run_spec(i) for i in range(30)]
    backward = [c1.run_spec(i) for i in reversed(range(30))][::-1]
    assert forward == backward  # no shared stream: order of evaluation does not matter
    for i in range(30):
        assert c1.run_spec(i).value_map() == c2.run_spec(i).value_map()
        assert c1.run_spec(i).seed == run_seed(11, i)
    assert len({s.seed for s in forward}) == 30
    other_seed = parse_text(BASE.format(campaign="runs = 30").replace("seed = 11", "seed = 12") + a)
    assert other_seed.run_spec(0).value_map() != c1.run_spec(0).value_map()


def test_an_integer_normal_is_truncated_to_the_integer_range() -> None:
    spec = ParameterSpec(
        name="n", kind="random", dtype="int", distribution="normal", mean=0.0, std=1.0
    )
    assert spec.normal_bounds() == (-(2.0**53), 2.0**53)
    as_float = ParameterSpec(
        name="n", kind="random", dtype="float", distribution="normal", mean=0.0, std=1.0, low=-1.0
    )
    assert as_float.normal_bounds() == (-1.0, math.inf)


def test_a_normal_that_keeps_missing_is_a_config_error() -> None:
    # The parser refuses this (mass ~1e-88 in the bounds); built by hand, the draw gives up.
    spec = ParameterSpec(
        name="n", kind="random", distribution="normal", mean=0.0, std=1.0, low=20.0, high=21.0
    )
    with pytest.raises(ConfigError, match="normal draws keep missing"):
        spec.sample(np.random.default_rng(0))

"""hil.campaigns.sweep.parsing: grids from low/high/num, and the ConfigErrors of bad campaigns."""

from __future__ import annotations

import pytest

from hil.errors import ConfigError
from tests.hil.campaigns.sweep.common import BASE, parse_text


def test_linear_and_log_grids() -> None:
    c = parse_text(
        BASE.format(campaign="")
        + """
[[parameter]]
name = "plant.cart_mass_kg"
low = 1.0
high = 2.0
num = 5
[[parameter]]
name = "controller.eta"
low = 1.0
high = 100.0
num = 3
spacing = "log"
"""
    )
    assert c.parameters[0].values == (1.0, 1.25, 1.5, 1.75, 2.0)
    assert c.parameters[1].values == pytest.approx((1.0, 10.0, 100.0))
    assert c.parameters[1].log_scale
    assert c.n_runs == 15  # runs defaults to 1 per grid point


def test_random_campaign_needs_runs() -> None:
    with pytest.raises(ConfigError, match="runs"):
        parse_text(
            BASE.format(campaign="")
            + '[[parameter]]\nname = "plant.cart_mass_kg"\n'
            + 'distribution = "uniform"\nlow = 1.0\nhigh = 1.2\n'
        )


@pytest.mark.parametrize(
    ("param", "match"),
    [
        ('name = "plant.cart_mas_kg"\nvalues = [1.0]', "no plant.cart_mas_kg"),
        ('name = "plant.links.3.mass_kg"\nvalues = [1.0]', "not an element"),
        ('name = "plant.links"\nvalues = [1.0]', "table or array"),
        ('name = "controller.weight_clamp"\nvalues = [1.0]', "rig paths"),
        ('name = "disturbance.force_N"\nvalues = [1.0]', "no \\[disturbance\\]"),
        ('name = "controller.eta_mode"\nvalues = ["fast"]', "not one of"),
        ('name = "controller.eta"\ndistribution = "gamma"\nlow = 0\nhigh = 1', "distribution"),
        ('name = "controller.eta"\ndistribution = "uniform"\nlow = 1\nhigh = 1', "low < high"),
        ('name = "controller.eta"\ndistribution = "loguniform"\nlow = 0\nhigh = 1', "low > 0"),
        ('name = "controller.eta"\nvalues = [1.0]\nmean = 3', "unknown key"),
        ('name = "plant.cart-mass"\nvalues = [1.0]', "cannot name a results column"),
        ('name = "plant.cart_mass_kg_.x"\nvalues = [1.0]', "cannot name a results column"),
        ('name = "plant.cart__mass_kg"\nvalues = [1.0]', "cannot name a results column"),
    ],
)
def test_bad_parameters_are_config_errors(param: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_text(BASE.format(campaign="runs = 2") + "[[parameter]]\n" + param + "\n")


def test_unknown_tables_and_keys() -> None:
    with pytest.raises(ConfigError, match="unknown key"):
        parse_text(BASE.format(campaign="runs = 1") + "[parameters]\n")
    with pytest.raises(ConfigError, match="unknown key"):
        parse_text(BASE.format(campaign="runs = 1\nsed = 3"))


def test_first_run_is_configured_up_front() -> None:
    # A negative cart mass is only rejected by the sim's parameter check: the dry run of
    # run 0 must find it at parse time rather than on every worker.
    with pytest.raises(ConfigError, match="run 0"):
        parse_text(BASE.format(campaign="runs = 1") + "[set]\nplant.cart_mass_kg = -1.0\n")


def test_a_values_list_is_bounded_like_a_grid_axis() -> None:
    many = ", ".join(["1.0"] * 10_001)
    with pytest.raises(ConfigError, match=r"values: 10,001 values, more than the 10,000"):
        parse_text(
            BASE.format(campaign="")
            + f'[[parameter]]\nname = "plant.cart_mass_kg"\nvalues = [{many}]\n'
        )


def test_the_bounds_themselves_are_accepted() -> None:
    # 10 x 10,000 grid points x 1 run = 100,000 runs: exactly the limit, and a 300 s run
    # of 60,000 cycles at 200 Hz. Parsing plans nothing, so this is cheap.
    c = parse_text(
        BASE.format(campaign="").replace("duration_s = 1.0", "duration_s = 300.0")
        + '[[parameter]]\nname = "controller.eta"\nlow = 0.0\nhigh = 1.0\nnum = 10\n'
        + '[[parameter]]\nname = "plant.cart_mass_kg"\nlow = 1.0\nhigh = 1.2\nnum = 10000\n'
    )
    assert c.n_runs == 100_000
    offset = parse_text(
        BASE.format(campaign="runs = 2")
        + '[[parameter]]\nname = "sim.encoder_offset_counts.1"\n'
        + f"distribution = 'uniform'\nlow = {-(2**53)}\nhigh = {2**53}\n"
    )
    assert offset.parameters[0].dtype == "int"

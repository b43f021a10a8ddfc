"""hil.campaigns.sweep.checks: the "did you mean" hint, the walk over every number of a
campaign, and the truncated-normal mass against tabulated values."""

from __future__ import annotations

import math

import pytest

from hil.campaigns.sweep import checks
from hil.errors import ConfigError


def test_unknown_keys_get_the_closest_known_key() -> None:
    allowed = ("name", "distribution", "low", "high")
    checks.check_keys({"name": 1, "low": 2}, allowed, "w")  # all known: no error
    with pytest.raises(ConfigError) as err:
        checks.check_keys({"distribtion": 1, "zzz": 2, "hihg": 3}, allowed, "w")
    assert str(err.value) == (
        "w: unknown keys 'distribtion' (did you mean 'distribution'?), "
        "'hihg' (did you mean 'high'?), 'zzz'"
    )


def test_every_number_is_finite_and_every_integer_64_bit() -> None:
    ok = {"campaign": {"seed": 2**63 - 1}, "set": {"a": {"b": [-(2**63), 1.5, True, "x"]}}}
    checks.check_numbers(ok, "c.toml")
    with pytest.raises(ConfigError, match=r"^c\.toml \[set\]\.a\.b\[1\]: .*got -inf$"):
        checks.check_numbers({"set": {"a": {"b": [0.0, -math.inf]}}}, "c.toml")
    with pytest.raises(ConfigError, match=r"^c\.toml \[campaign\]\.seed: integer out of"):
        checks.check_numbers({"campaign": {"seed": 2**63}}, "c.toml")
    with pytest.raises(ConfigError, match=r"^c\.toml \[\[parameter\]\] #1 \(eta\)\.low: "):
        checks.check_numbers({"parameter": [{}, {"name": "eta", "low": math.nan}]}, "c.toml")


@pytest.mark.parametrize(
    ("low", "high", "expected"),
    [
        # Phi(1) - Phi(-1), and the upper tails 1 - Phi(3), 1 - Phi(5) of the standard normal.
        (-1.0, 1.0, 0.6826894921370859),
        (-math.inf, math.inf, 1.0),
        (3.0, math.inf, 1.3498980316300946e-3),
        (5.0, math.inf, 2.866515718791939e-7),
        (-math.inf, -5.0, 2.866515718791939e-7),
        (40.0, 41.0, 0.0),  # 1 - Phi(40) ~ 3.7e-350 is below the smallest double
    ],
)
def test_normal_mass(low: float, high: float, expected: float) -> None:
    # Standard normal, and the same interval for mean 10, std 2.
    assert checks.normal_mass(0.0, 1.0, low, high) == pytest.approx(expected, rel=1e-12)
    assert checks.normal_mass(10.0, 2.0, 10 + 2 * low, 10 + 2 * high) == pytest.approx(
        expected, rel=1e-12
    )


def test_integer_bounds_message() -> None:
    with pytest.raises(ConfigError, match=r"^w\.num: expected an integer from 1 to 10,000, got 0$"):
        checks.integer({"num": 0}, "num", "w", 0, 1, checks.MAX_GRID_POINTS)
    assert checks.integer({}, "runs", "w", 1, 1, checks.MAX_RUNS) == 1
    assert checks.integer({"runs": checks.MAX_RUNS}, "runs", "w", 1, 1, checks.MAX_RUNS) == (
        checks.MAX_RUNS
    )

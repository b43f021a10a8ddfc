"""Fuzzers of the files a user hands ``hil`` (issue #19): rig files mangled as text, and
campaign files with any value replaced. Either the file is refused in one line with
exit 2 (never a traceback), or what it says is in the documented ranges.

Parsing only (``hil config show``, :func:`hil.campaigns.sweep.parsing.load_campaign`, and
``hil sweep`` on the refused ones, which stops before any run): a few seconds each.
tests/hil/cli/test_config_property.py runs mutated rig files through ``hil run``.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import pytest
import tomlkit
from click.testing import CliRunner
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hil.campaigns.sweep.checks import RANGES
from hil.campaigns.sweep.parsing import load_campaign
from hil.cli.app import cli
from hil.errors import ConfigError
from tests.hil.campaigns.sweep.common import CAMPAIGN_20
from tests.hil.cli.test_cli_numbers import assert_one_line_error

PRESET = (Path(__file__).resolve().parents[3] / "hil" / "rig" / "rigs" / "single.toml").read_text()
FUZZ = settings(
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


@FUZZ
@given(
    cut=st.integers(0, len(PRESET)),
    insert=st.one_of(
        st.text(max_size=8),
        st.sampled_from(["nan", "inf", "1e300", "²", "\x00", "[", "]]", '"', "=", "\n[rig]\n"]),
    ),
    drop=st.integers(0, 6),
)
@example(cut=PRESET.index("0.005"), insert="1e300", drop=5)
@example(cut=PRESET.index("[plant]"), insert="[plant]\n", drop=0)
def test_fuzz_rig_file_text(tmp_path: Path, cut: int, insert: str, drop: int) -> None:
    """The preset with text inserted (and some dropped) at any place: shown, or refused
    in one line with exit 2."""
    path = tmp_path / "rig.toml"
    path.write_text(PRESET[:cut] + insert + PRESET[cut + drop :], encoding="utf-8")
    res = CliRunner().invoke(cli, ["config", "show", "--rig", str(path)])
    if res.exit_code == 0:
        assert res.exception is None
        return
    assert_one_line_error(res)


CAMPAIGN = tomllib.loads(CAMPAIGN_20)


def _leaves(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out: list[tuple[Any, ...]] = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc)
    for key, value in items:
        if isinstance(value, dict | list):
            out += _leaves(value, (*prefix, key))
        out.append((*prefix, key))
    return out


LEAVES = _leaves(CAMPAIGN)
VALUES = st.one_of(
    st.sampled_from([math.nan, math.inf, 1e300, -1e300, 0, -1, 2**63 - 1, "x", True, [], {}]),
    st.floats(allow_nan=False, allow_infinity=False),
    st.integers(-(2**63), 2**63 - 1),
)


@settings(FUZZ, max_examples=50)  # each accepted campaign is designed once (its dry run)
@given(path=st.sampled_from(LEAVES), value=VALUES, drop=st.booleans())
@example(path=("base", "initial_angle_rad"), value=1e300, drop=False)
@example(path=("disturbance", "force_N"), value=1e300, drop=False)
def test_fuzz_campaign_file(tmp_path: Path, path: tuple[Any, ...], value: Any, drop: bool) -> None:
    """A campaign with one value replaced or dropped: refused in one line (exit 2 from
    ``hil sweep``, before any run), or every value it sets outside the rig is in range."""
    import copy

    doc = copy.deepcopy(CAMPAIGN)
    node = doc
    for part in path[:-1]:
        node = node[part]
    if drop:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    try:
        text = tomlkit.dumps(doc)
    except (TypeError, ValueError):
        return  # not TOML (nan is: tomlkit writes it)
    file = tmp_path / "c.toml"
    file.write_text(text, encoding="utf-8")
    try:
        campaign = load_campaign(file)
    except ConfigError as err:
        assert "\n" not in str(err)
        res = CliRunner().invoke(cli, ["sweep", str(file), "--out", str(tmp_path / "o.parquet")])
        assert_one_line_error(res)
        assert not (tmp_path / "o.parquet").exists()
        return
    assert RANGES["initial_angle_rad"].problem(campaign.initial_angle_rad) is None
    assert RANGES["duration_s"].problem(campaign.duration_s) is None
    if campaign.pulse is not None:
        for key in ("t_start_s", "width_s", "force_N"):
            value = getattr(campaign.pulse, key)
            assert RANGES[f"disturbance.{key}"].problem(value) is None
    for p in campaign.parameters:
        for v in p.values:
            if p.name in RANGES and isinstance(v, float):
                assert RANGES[p.name].problem(v) is None


@pytest.mark.parametrize(
    ("path", "value"),
    [(("base", "initial_angle_rad"), 1e300), (("disturbance", "force_N"), 1e300)],
)
def test_the_reported_campaign_values_are_refused(
    tmp_path: Path, path: tuple[str, str], value: float
) -> None:
    """Accepted before: runs marked stable with max|θ| = 0.0, or all failed with exit 0."""
    doc = tomllib.loads(CAMPAIGN_20)
    doc[path[0]][path[1]] = value
    file = tmp_path / "c.toml"
    file.write_text(tomlkit.dumps(doc), encoding="utf-8")
    res = CliRunner().invoke(cli, ["sweep", str(file), "--out", str(tmp_path / "o.parquet")])
    assert_one_line_error(res)
    assert f"{path[1]} must be in" in res.output

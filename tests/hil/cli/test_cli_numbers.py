"""Every numeric option of the CLI is finite and in its documented range, checked in one
place (:mod:`hil.cli.params`); ``--set`` paths never crash; ``hil --help`` lists every exit
code (issue #19, "Tracebacks and silent acceptance").

The fuzzers are bounded (a few seconds each on a 2-core machine) and seeded with the
cases the issue reported (``@example``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import click
import pytest
from click.testing import CliRunner, Result
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hil.cli.app import cli
from hil.cli.common import usage_error_line
from hil.cli.params import CLI_NUMBERS, Number
from hil.errors import ExitCode

DOCUMENTED = {int(c) for c in ExitCode}
FUZZ = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


def _invoke(args: list[str]) -> Result:
    return CliRunner().invoke(cli, args, catch_exceptions=True)


def assert_one_line_error(result: Result, code: int = ExitCode.USAGE) -> None:
    """Exit ``code``, a ``SystemExit`` (no other exception), ``hil: error:`` on one line,
    no traceback."""
    assert result.exit_code == code, (result.exit_code, result.output, result.exception)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(
        result.exception
    )
    assert "Traceback" not in result.output
    lines = [ln for ln in result.output.splitlines() if ln.startswith("hil: error:")]
    assert len(lines) == 1, result.output


# -- the cases of the issue: each one a traceback or silently accepted before -------------

TRACEBACKS_AND_SILENT = [
    ["config", "show", "--set", "plant.links.²=1"],
    ["run", "--lockstep", "--set", "plant.links.²=1"],
    ["zero", "--lockstep", "--set", "plant.links.²=1"],
    ["zero", "--lockstep", "--duration", "nan"],
    ["home", "--lockstep", "--speed", "5e-324"],
    ["home", "--lockstep", "--seed", "-1"],
    ["jog", "0.01", "--lockstep", "--seed", "-1"],
    ["home", "--lockstep", "--tolerance", "nan"],
    ["plot", "RUN", "--from", "nan"],
    ["plot", "RUN", "--to", "-1"],
    ["replay", "RUN", "--to", "vcan", "--speed", "5e-324"],
    ["replay", "RUN", "--to", "vcan", "--speed", "1e308"],
]


@pytest.fixture(scope="module")
def run_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real 0.5 s lockstep run (what plot and replay read before their options)."""
    from hil.run.runner import RunOptions, run_once

    path = tmp_path_factory.mktemp("numbers") / "run.mcap"
    res = run_once(RunOptions(backend="vcan", lockstep=True, duration_s=0.5, log_path=path))
    assert res.error is None, res.error
    return path


@pytest.mark.parametrize("args", TRACEBACKS_AND_SILENT, ids=" ".join)
def test_reported_cases_are_one_line_exit_2(args: list[str], run_log: Path) -> None:
    result = _invoke([str(run_log) if a == "RUN" else a for a in args])
    assert_one_line_error(result)
    assert not run_log.with_suffix(".png").exists()  # plot --to -1 wrote an empty one


def test_a_bad_baud_is_one_line_exit_3() -> None:
    """``serial:PATH@²``: ``int('²')`` raised a ValueError; a bad URI is exit 3."""
    result = _invoke(["run", "--backend", "serial:/dev/null@²", "--duration", "0.01"])
    assert_one_line_error(result, ExitCode.BACKEND_UNAVAILABLE)


def test_the_errors_name_the_option_and_its_range() -> None:
    result = _invoke(["home", "--speed", "5e-324"])
    assert "--speed must be in" in result.output and "[0.005, 0.2] m/s" in result.output
    result = _invoke(["replay", "x.mcap", "--to", "vcan", "--speed", "1e308"])
    assert "[0.001, 1000] or 0" in result.output


def test_jog_takes_a_negative_distance() -> None:
    """``hil jog -0.05`` was refused as an unknown option '-0' (exit 2)."""
    result = _invoke(["jog", "-0.05", "--lockstep"])
    assert result.exit_code == 0, result.output
    assert "asked -0.0500 m" in result.output
    assert_one_line_error(_invoke(["jog", "0.05", "--lockstpe"]))


def test_replay_speed_0_still_means_no_waiting() -> None:
    assert Number(CLI_NUMBERS["replay --speed"], also=(0.0,)).convert("0", None, None) == 0.0


# -- every numeric option is of the one checked type --------------------------------------


def _commands(group: click.Group, prefix: str = "") -> Iterator[tuple[str, click.Command]]:
    ctx = click.Context(group)
    for name in group.list_commands(ctx):  # the lazily loaded commands too
        command = group.get_command(ctx, name)
        assert command is not None, name
        path = f"{prefix}{name}"
        if isinstance(command, click.Group):
            yield from _commands(command, f"{path} ")
        else:
            yield path, command


NUMERIC = (click.types.FloatParamType, click.types.IntParamType)


def _numeric_params() -> list[tuple[str, str, click.Command, click.Parameter]]:
    out = []
    for path, command in _commands(cli):
        for param in command.params:
            if isinstance(param.type, (Number, *NUMERIC)):
                name = (
                    param.opts[0] if isinstance(param, click.Option) else param.human_readable_name
                )
                out.append((path, name, command, param))
    return out


def test_every_numeric_option_is_a_checked_number() -> None:
    """A plain click float or int (which take nan, inf, 5e-324) is nowhere left."""
    params = _numeric_params()
    assert len(params) >= 20
    plain = [f"{p} {n}" for p, n, _c, param in params if not isinstance(param.type, Number)]
    assert not plain, plain


# -- fuzzers --------------------------------------------------------------------------------

PARAMS = _numeric_params()

number_text = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-(2**70), max_value=2**70).map(str),
    st.sampled_from(["nan", "-inf", "5e-324", "1e308", "-0.0", "0x10", "1_000", "²", " 1 ", ""]),
    st.text(max_size=12),
)


@FUZZ
@given(index=st.integers(0, len(PARAMS) - 1), text=number_text)
@example(index=0, text="nan")
def test_fuzz_every_numeric_option(index: int, text: str) -> None:
    """Parsed, every value is finite and in its range; refused, it is one line and exit 2
    (through the whole CLI: refused before anything is opened)."""
    path, name, command, param = PARAMS[index]
    assert isinstance(param.type, Number)
    try:
        value = param.type.convert(text, param, None)
    except click.BadParameter as err:
        assert "\n" not in usage_error_line(err)
        args = [*path.split(), *(["RUN"] if command.params[0].name in ("run", "runs") else [])]
        if name.startswith("-"):
            args += [name, text]
        else:
            args += ["--", text]  # an argument: even one that reads like an option
        assert_one_line_error(_invoke(args))
        return
    assert isinstance(value, int | float) and math.isfinite(value)
    spec = param.type.spec
    assert spec.problem(value) is None or value in param.type.also


# -- --set ------------------------------------------------------------------------------------

SET_PATHS = [
    "plant.links.0.mass_kg",
    "plant.links.²",
    "plant.links.1",
    "safety.u_max_mps2",
    "rig.period_s",
    "plant",
    "encoders.0.zero_count",
    "sim.encoder_offset_counts.0",
]


@FUZZ
@given(
    path=st.one_of(
        st.sampled_from(SET_PATHS),
        st.lists(
            st.one_of(st.sampled_from(["plant", "links", "0", "safety"]), st.text(max_size=4)),
            min_size=1,
            max_size=4,
        ).map(".".join),
    ),
    value=st.one_of(
        st.sampled_from(
            ["1", "nan", "inf", "1e300", "-1", "[1, 2]", '"x"', "{a = 1}", "", "²", "true"]
        ),
        st.text(max_size=8),
    ),
)
@example(path="plant.links.²", value="1")
@example(path="plant.links.0.mass_kg", value="nan")
def test_fuzz_set(path: str, value: str) -> None:
    """``hil config show --set PATH=VALUE``: exit 0 or one line and exit 2."""
    result = _invoke(["config", "show", "--set", f"{path}={value}"])
    if result.exit_code == 0:
        assert result.exception is None
        return
    assert_one_line_error(result)


# -- hil --help and the exit codes -----------------------------------------------------------


def test_help_lists_every_exit_code() -> None:
    """Generated from ExitCode: 8 (left out before) and every other."""
    text = " ".join(_invoke(["--help"]).output.split())
    listed = text.split("Exit codes:", 1)[1]
    for code in ExitCode:
        assert f" {int(code)} " in f" {listed}", (code, listed)


def test_docs_cli_carries_the_ranges_table() -> None:
    """docs/cli.md's table of the numeric options is :func:`ranges_markdown` (the code's)."""
    from hil.cli.params import ranges_markdown

    text = (Path(__file__).resolve().parents[3] / "docs" / "cli.md").read_text(encoding="utf-8")
    assert ranges_markdown() in text

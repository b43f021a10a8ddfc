"""Bad settings on the command line (issue #9 items 3, 5, 7, 11): one line on stderr,
exit 2, never a traceback; `hil run` and `hil sim` check alike."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli.app import cli
from hil.errors import ExitCode
from hil.runlog.mcap_read import read_run

HIL = [sys.executable, "-m", "hil.cli"]


def _hil(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*HIL, *args], capture_output=True, text=True, timeout=timeout, check=False
    )


def _invoke(*args: str) -> subprocess.CompletedProcess[str]:
    """``hil ARGS`` in this process (fast), as a CompletedProcess; an exception that
    escaped the command (a traceback) fails the test."""
    res = CliRunner().invoke(cli, list(args))
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        raise AssertionError(f"traceback for {args}") from res.exception
    return subprocess.CompletedProcess(list(args), res.exit_code, res.stdout, res.stderr)


def _one_line_usage_error(res: subprocess.CompletedProcess[str]) -> str:
    assert res.returncode == ExitCode.USAGE, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("hil: error: "), lines[0]
    return lines[0]


# item 3: the command drove 601 cycles blind and exited 0
def test_blind_driving_beyond_the_watchdog_is_refused(tmp_path: Path) -> None:
    log = tmp_path / "x.mcap"
    res = _hil(
        "run",
        "--backend",
        "vcan:virtual",
        "--lockstep",
        "--duration",
        "4",
        "--fault",
        "mute:t=1",
        "--set",
        "safety.feedback_timeout_periods=100000000",
        "--log",
        str(log),
        "--no-live",
    )
    line = _one_line_usage_error(res)
    assert "feedback_timeout_periods = 100000000" in line and "watchdog_ms = 50" in line
    assert not log.exists()


BAD_RUN_ARGS = [
    (["--set", "plnt.cart_mass_kg=1.3"], "did you mean [plant]"),
    (["--set", "safety.watchdog=200"], "did you mean 'watchdog_ms'"),
    (["--set", "safety.max_step_m=nan"], "max_step_m must be a finite number"),
    (["--set", 'safety.max_step_m="big"'], "max_step_m must be a number"),
    (["--set", "safety.theta_max_rad=1e9"], "theta_max_rad must be in"),
    (["--set", "safety.u_max_mps2=1e6"], "u_max_mps2 must be in"),
    (["--set", "sim.rk4_hz=1e8"], "rk4_hz must be in"),
    (["--duration", "nan"], "--duration must be a finite number, got nan"),
    (["--duration", "inf"], "--duration must be a finite number, got inf"),
    (["--duration", "1e9"], "--duration must be in (0, 86400] s"),
    (["--initial-angle", "nan"], "--initial-angle must be a finite number"),
    (["--initial-angle", "inf"], "--initial-angle must be a finite number"),
    (["--seed", "-1"], "--seed must be in [0, 4294967295], got -1"),
    (["--eta", "nan"], "--eta must be a finite number"),
    (["--pulse", "0.1,0.1,1e300"], "force_N must be in [-1000, 1000] N"),
    (["--pulse", "0.1,nan,1"], "width_s must be a finite number"),
]


@pytest.mark.parametrize(("args", "needle"), BAD_RUN_ARGS)
def test_run_refuses_bad_settings_in_one_line(tmp_path: Path, args: list[str], needle: str) -> None:
    log = tmp_path / "x.mcap"
    res = _invoke("run", "--backend", "vcan:virtual", "--lockstep", "--log", str(log), *args)
    assert needle in _one_line_usage_error(res)
    assert not log.exists()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--set", "safety.watchdog=200"], "did you mean 'watchdog_ms'"),
        (["--set", "safety.feedback_timeout_periods=10"], "watchdog_ms = 50 ms"),
        (["--duration", "nan"], "--duration must be a finite number"),
        (["--initial-angle", "inf"], "--initial-angle must be a finite number"),
        (["--seed", "-1"], "--seed must be in"),
    ],
)
def test_sim_checks_like_run(tmp_path: Path, args: list[str], needle: str) -> None:
    res = _invoke("sim", "--lockstep", "--log", str(tmp_path / "s.mcap"), *args)
    assert needle in _one_line_usage_error(res)


# item 11: click's usage errors were three lines
@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (
            ["run", "--bogus"],
            ["No such option '--bogus'", "Did you mean '--log'?", "hil run --help"],
        ),
        (["nope"], ["No such command 'nope'"]),
        # a controller is a name, FILE.py:Class or module:Class (docs/controllers.md)
        (["run", "--controller", "pid"], ["--controller", "did you mean 'pidnnc'", "lqr"]),
        (["run", "--duration", "abc"], ["--duration must be a number, got 'abc'"]),
        (["sim", "--transport", "pty0"], ["'--transport'"]),
    ],
)
def test_usage_errors_are_one_line(args: list[str], needles: list[str]) -> None:
    line = _one_line_usage_error(_invoke(*args))
    for needle in needles:
        assert _unquoted(needle) in _unquoted(line), line


def _unquoted(text: str) -> str:
    """``text`` without click's quoting, which changed in 8.4 ("No such option: --bogus"
    before, "No such option '--bogus'" after; pyproject allows both)."""
    return text.replace("'", "").replace(": ", " ")


def test_usage_errors_are_one_line_from_the_console_script() -> None:
    line = _unquoted(_one_line_usage_error(_hil("run", "--bogus")))
    assert "Did you mean --log?" in line and "(see hil run --help)" in line
    res = _hil()  # `hil` alone still prints its help
    assert res.returncode == ExitCode.USAGE and "Commands:" in res.stdout + res.stderr


# item 7: the default PIDNNC history jolted the cart at enable (u_raw(0) = -122 m/s^2)
@pytest.mark.parametrize("rig", ["single", "double"])
def test_default_run_starts_bumpless(tmp_path: Path, rig: str) -> None:
    def first_command(*extra: str) -> dict[str, float]:
        log = tmp_path / f"{rig}-{len(extra)}.mcap"
        res = CliRunner().invoke(
            cli,
            [
                "run",
                "--backend",
                "vcan:virtual",
                "--lockstep",
                "--rig",
                rig,
                "--duration",
                "0.05",
                "--log",
                str(log),
                "--no-live",
                *extra,
            ],
        )
        assert res.exit_code == 0, res.output
        return read_run(log).topic("/command")[0]

    default = first_command()
    assert not default["saturated"] and abs(default["u_raw"]) < 10.0
    paper = first_command("--set", "pidnnc.history_init=paper")
    assert paper["saturated"] and abs(paper["u_raw"]) > 100.0


@pytest.mark.parametrize("command", [["design"], ["doctor"], ["config", "show"]])
def test_a_bad_fault_table_stops_every_command_that_reads_the_rig(
    tmp_path: Path, command: list[str]
) -> None:
    preset = Path(__file__).resolve().parents[3] / "hil" / "rig" / "rigs" / "single.toml"
    rig = tmp_path / "bad-fault.toml"
    rig.write_text(preset.read_text() + '\n[[fault]]\nkind = "mute"\nt = 1.0\nbogus = 1\n')
    line = _one_line_usage_error(_invoke(*command, "--rig", str(rig)))
    assert "[[fault]] #0: mute: unknown key(s) bogus" in line

"""hil run against the C card firmware (``--firmware c``): the same run as with the
Python firmware, byte for byte."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from hil.cli.app import cli
from hil.errors import ExitCode
from hil.rig.config import load_rig
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run


@pytest.fixture
def c_firmware_env(monkeypatch: pytest.MonkeyPatch, c_library: Path) -> None:
    """Point the runs at the session's C library (built warning-free in a tmp dir)."""
    monkeypatch.setenv("HIL_CFIRMWARE_LIB", str(c_library))


def _commands(path: Path) -> list[bytes]:
    with open(path, "rb") as f:
        return [m.data for _s, c, m in make_reader(f).iter_messages() if c.topic == "/command"]


def _run(tmp_path: Path, name: str, firmware: str, **kw: Any) -> Any:
    opts = RunOptions(
        backend="vcan",
        lockstep=True,
        log_path=tmp_path / name,
        sim_options={"firmware": firmware, "sim": "python"},
        **kw,
    )
    return run_once(opts)


@pytest.mark.usefixtures("c_firmware_env")
def test_c_firmware_balances_with_the_python_firmwares_commands(tmp_path: Path) -> None:
    kw = {"duration_s": 30.0, "initial_angle_rad": 0.05, "seed": 7, "controller": "lqr"}
    c = _run(tmp_path, "c.mcap", "c", **kw)
    py = _run(tmp_path, "py.mcap", "python", **kw)
    assert c.error is None and py.error is None
    fb = read_run(tmp_path / "c.mcap").topic("/feedback")
    assert len(fb) == 6000
    rig = load_rig("single")
    assert all(abs(m["y"][0]) < rig.rail.soft_limit_m for m in fb)
    assert max(abs(m["y"][1]) for m in fb if m["t"] >= 3.0) < 0.01
    commands_c, commands_py = _commands(tmp_path / "c.mcap"), _commands(tmp_path / "py.mcap")
    assert len(commands_c) == 6000 and commands_c == commands_py


@pytest.mark.usefixtures("c_firmware_env")
def test_cli_firmware_option(tmp_path: Path) -> None:
    log = tmp_path / "out.mcap"
    args = ["run", "--backend", "vcan", "--firmware", "c", "--lockstep", "--duration", "1"]
    result = CliRunner().invoke(cli, [*args, "--initial-angle", "0.05", "--log", str(log)])
    assert result.exit_code == 0, result.output
    assert len(_commands(log)) == 200


def test_cli_firmware_c_without_a_compiler(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("HIL_CFIRMWARE_LIB", raising=False)
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path / "cache"))
    args = ["run", "--backend", "vcan", "--firmware", "c", "--lockstep", "--duration", "1"]
    result = CliRunner().invoke(cli, [*args, "--log", str(tmp_path / "x.mcap")])
    assert result.exit_code == int(ExitCode.BACKEND_UNAVAILABLE), result.output
    lines = result.output.strip().splitlines()
    assert lines == [
        "hil: error: --firmware c needs a C compiler (none of $CC, cc, gcc, clang found on PATH)"
    ]
    assert not (tmp_path / "x.mcap").exists()


def test_firmware_c_needs_a_simulated_backend(tmp_path: Path) -> None:
    args = ["run", "--backend", "virtual:x", "--firmware", "c", "--duration", "1"]
    result = CliRunner().invoke(cli, [*args, "--log", str(tmp_path / "x.mcap")])
    assert result.exit_code == int(ExitCode.USAGE), result.output
    assert "--firmware needs a simulated backend" in result.output

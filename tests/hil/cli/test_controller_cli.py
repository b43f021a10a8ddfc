"""Controllers on the command line (issue #23): ``hil controller new``, the installed
names in ``hil run --help``, ``hil design`` and ``hil controller list`` (entry points of
the ``hil.controllers`` group, an installed distribution's among them), and the built-in
ones registered the same way."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from hil.cli.app import cli
from hil.control.controllers.registry import BUILTIN, GROUP, installed
from hil.errors import ExitCode
from hil.runlog.mcap_read import read_run

REPO = Path(__file__).resolve().parents[3]
HIL = [sys.executable, "-m", "hil.cli"]


def _hil(*args: str) -> Any:
    res = CliRunner().invoke(cli, list(args))
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        raise AssertionError(f"traceback for {args}") from res.exception
    return res


def test_the_builtins_are_entry_points_as_pyproject_registers_them() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert project["entry-points"][GROUP] == BUILTIN
    names = installed()
    assert {"lqr", "pidnnc"} <= set(names)
    assert names["lqr"].ref == BUILTIN["lqr"] and names["lqr"].origin == "hil"


def test_controller_new_writes_a_file_that_balances_and_verifies(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    res = _hil("controller", "new", "my-law")
    assert res.exit_code == 0, res.output
    path = tmp_path / "my_law.py"
    text = path.read_text()
    assert "class MyLaw:" in text and 'name = "my_law"' in text
    for part in ("def reset(self)", "def step(self, meas", "def describe(self)", "settings"):
        assert part in text
    res = _hil(
        "run", "--lockstep", "--duration", "4", "--controller", "my_law.py:MyLaw",
        "--set", "controller.my_law.gain_scale=1.2", "--log", "m.mcap", "--no-live",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    log = read_run(tmp_path / "m.mcap")
    assert all(abs(m["y"][1]) < 0.01 for m in log.topic("/feedback") if m["t"] >= 2.0)
    assert log.run_config()["controller"]["gain_scale"] == 1.2
    assert _hil("replay", "m.mcap", "--verify").exit_code == 0
    # an existing file is kept unless --force
    res = _hil("controller", "new", "my-law")
    assert res.exit_code == ExitCode.USAGE and "exists" in res.stderr
    assert _hil("controller", "new", "my-law", "--force").exit_code == 0
    res = _hil("controller", "new", "9lives")
    assert res.exit_code == ExitCode.USAGE and len(res.stderr.strip().splitlines()) == 1


def _fake_distribution(site: Path) -> None:
    """An installed distribution ``userpkg`` registering ``mine_ep`` (what ``pip
    install`` of a package with ``[project.entry-points."hil.controllers"]`` leaves)."""
    pkg = site / "userpkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "ctl.py").write_text((REPO / "docs" / "examples" / "pole_placement.py").read_text())
    dist = site / "userpkg-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: userpkg\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{GROUP}]\nmine_ep = userpkg.ctl:PolePlacement\n")


def test_an_installed_package_is_listed_by_name_and_runs(tmp_path: Path) -> None:
    site = tmp_path / "site"
    _fake_distribution(site)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(REPO)])}

    def hil(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [*HIL, *args], capture_output=True, text=True, timeout=180, check=False,
            env=env, cwd=tmp_path,
        )  # fmt: skip

    helped = hil("run", "--help")
    assert helped.returncode == 0, helped.stderr
    assert "Installed: lqr, pidnnc, mine_ep" in " ".join(helped.stdout.split())
    listed = hil("controller", "list")
    assert "mine_ep" in listed.stdout and "userpkg" in listed.stdout
    designed = hil("design", "--json")
    assert designed.returncode == 0, designed.stderr
    assert '"mine_ep"' in designed.stdout
    ran = hil(
        "run", "--lockstep", "--duration", "2", "--controller", "mine_ep", "--log", "ep.mcap",
        "--no-live",
    )  # fmt: skip
    assert ran.returncode == 0, ran.stderr
    desc = read_run(tmp_path / "ep.mcap").run_config()["controller"]
    assert desc["type"] == "pole_placement" and desc["plugin"]["ref"] == "userpkg.ctl:PolePlacement"
    verified = hil("replay", "ep.mcap", "--verify")
    assert verified.returncode == 0, verified.stdout + verified.stderr


def test_run_help_and_design_list_the_builtins() -> None:
    res = _hil("run", "--help")
    assert res.exit_code == 0
    assert "Installed: lqr, pidnnc" in " ".join(res.output.split())
    res = _hil("design")
    assert res.exit_code == 0 and "controllers installed: lqr, pidnnc" in res.output

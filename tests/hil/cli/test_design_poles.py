"""``hil design`` shows the closed-loop poles its model predicts, as s = ln(z) / T."""

from __future__ import annotations

import cmath

from click.testing import CliRunner

from hil.cli.app import cli
from hil.cli.ui import closed_loop_poles_line
from hil.control.design import design_report
from hil.rig.config import load_rig


def test_hil_design_prints_the_poles_of_its_eigenvalues() -> None:
    report = design_report(load_rig("single"))
    line = closed_loop_poles_line(report["eigenvalues"], report["period_s"])
    for re, im in report["eigenvalues"]:
        s = cmath.log(complex(re, im)) / report["period_s"]
        assert f"{s.real:.3f}" in line and f"{abs(s.imag):.3f}j" in line
    result = CliRunner().invoke(cli, ["design", "--rig", "single"], env={"COLUMNS": "200"})
    assert result.exit_code == 0 and line in result.output

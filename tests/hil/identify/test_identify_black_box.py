"""The rig is a black box to ``hil identify``: ``hil sim`` runs the perturbed rig file as a
process of its own (lockstep, on a pty), ``hil identify --backend serial:PTY`` is given
only a copy of the preset, and knows the rig through the encoders alone."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import pytest

from hil.identify.estimate import linear_coefficients
from hil.rig.config import load_rig
from tests.hil.identify.rigs import PRESETS, perturbed_rig, relative_error
from tests.hil.sim.test_sim_process import HIL, RELAXED_SAFETY, REPO, _kill, start_sim

pytestmark = pytest.mark.timeout(900)


def test_identify_against_hil_sim_as_its_own_process(tmp_path: Path) -> None:
    truth_path = tmp_path / "truth.toml"
    truth = perturbed_rig("single", truth_path)
    mine = tmp_path / "mine.toml"  # what the lab has: the preset
    shutil.copy(PRESETS / "single.toml", mine)
    relaxed = [a for s in RELAXED_SAFETY for a in ("--set", s)]
    sim = None
    try:
        sim, pty = start_sim(
            "--rig", str(truth_path), "--lockstep", "--operator", "swing=1.5",
            "--initial-angle", repr(math.pi),
            "--log", str(tmp_path / "sim.mcap"), *relaxed,
        )  # fmt: skip
        args = ["identify", "--backend", f"serial:{pty}", "--rig", str(mine), "--yes"]
        args += ["--write", "--json", "--log", str(tmp_path / "identify.mcap"), *relaxed]
        host = subprocess.run(
            [*HIL, *args],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=800,
        )
    finally:
        _kill(sim)
    assert host.returncode == 0, host.stderr
    out = json.loads(host.stdout[host.stdout.index("{") :])
    true = linear_coefficients(truth["plant"])
    written = linear_coefficients(load_rig(str(mine)).design_table())
    for key in ("a11", "b1"):
        assert relative_error(true[key], written[key]) < 0.03, (key, true[key], written[key])
    bw = out["estimates"]["servo.bandwidth_hz"]["value"]
    assert relative_error(truth["servo"]["bandwidth_hz"], bw) < 0.05
    assert "give the pendulum a small swing" in host.stderr + host.stdout

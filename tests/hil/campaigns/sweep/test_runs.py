"""hil.campaigns.sweep.runs: the rig document as TOML, and the metrics of a run computed by hand."""

from __future__ import annotations

import tomllib
from types import SimpleNamespace

import pytest

from hil.campaigns.sweep.runs import _run_metrics, toml_dumps
from hil.rig.config import load_rig
from tests.hil.campaigns.sweep.common import BASE, parse_text


@pytest.mark.parametrize("preset", ["single", "double"])
def test_toml_dumps_round_trips_the_presets(preset: str) -> None:
    doc = load_rig(preset).to_dict()["tables"]
    assert tomllib.loads(toml_dumps(doc)) == doc


def test_toml_dumps_scalars() -> None:
    doc = {"a": {"s": 'q"\\x\n', "f": 0.1, "i": -3, "b": True, "l": [1.5, 2], "k.y": 1}}
    assert tomllib.loads(toml_dumps(doc)) == doc


def test_recovery_time_and_stability_by_hand() -> None:
    c = parse_text(
        BASE.format(campaign="runs = 1")
        + "[disturbance]\nt_start_s = 0.2\nwidth_s = 0.05\nforce_N = 1.0\n"
    )
    period = 0.005
    n = 200  # 1.0 s
    feedback = []
    for k in range(n):
        t = k * period
        theta = 0.1 if 0.2 <= t < 0.4 - 1e-9 else 0.001
        feedback.append({"t": t, "y": [0.0, theta]})
    summary = SimpleNamespace(
        cycles=n,
        max_abs_x_m=0.0,
        final_x_m=0.0,
        rms_theta_rad=(0.0,),
        saturated_cycles=0,
    )
    m = _run_metrics(c, c.run_spec(0), summary, None, feedback, None)
    # Final-window mean 0.001 rad; the last sample outside the 0.02 rad band is at
    # t = 0.395 s, so the angle stays in the band from 0.400 s: 0.400 - 0.2 = 0.2 s.
    assert m["stable"] is True
    assert m["recovery_time_s"] == pytest.approx(0.2)
    assert m["max_abs_theta_rad"] == pytest.approx(0.1)
    assert m["w2_theta"] is None  # no /controller message: no weights
    tripped = _run_metrics(c, c.run_spec(0), summary, "fallen", feedback, None)
    assert tripped["stable"] is False and tripped["recovery_time_s"] is None
    short = SimpleNamespace(**{**vars(summary), "cycles": n - 1})
    assert _run_metrics(c, c.run_spec(0), short, None, feedback, None)["stable"] is False

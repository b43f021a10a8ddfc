"""hil.campaigns.sweep.runs: the rig document as TOML, the metrics of a run computed by
hand, the same rows whether the metrics read the log or the run's messages, and the run's
rig document as its file would read back."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest

from hil.campaigns.sweep.parsing import load_campaign
from hil.campaigns.sweep.runs import _run_metrics, run_batch, run_rig_doc, toml_dumps
from hil.campaigns.sweep.sampling import RunSpec
from hil.rig.config import load_rig
from tests.hil.campaigns.sweep.common import BASE, CAMPAIGN_20, REPO, parse_text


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


def _bits(row: dict[str, object]) -> list[tuple[str, str]]:
    # repr of a float round-trips: equal reprs are equal bits (and nan equals nan).
    return [(k, f"{type(v).__name__}:{v!r}") for k, v in row.items()]


def test_rows_are_the_same_bit_for_bit_with_and_without_the_logs(tmp_path: Path) -> None:
    # Without keep_mcap no log is written and the metrics come from the messages as the
    # run made them; with it, from the log read back. A stable run, a fallen one, the
    # PIDNNC's learnt weights and a pulse's recovery time are all compared.
    c = parse_text(CAMPAIGN_20.replace("duration_s = 1.5", "duration_s = 1.0"))
    ids = [0, 5, 10, 15]  # (eta, force) = (0, 0), (0, 3), (30, 0), (30, 3)
    from_messages = run_batch(c, ids)
    from_logs = run_batch(c, ids, keep_mcap=str(tmp_path / "logs"))
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == [
        f"run_{i:06d}.mcap" for i in ids
    ]
    assert [_bits(r) for r in from_messages] == [_bits(r) for r in from_logs]
    assert [r["stable"] for r in from_logs] == [True, False, True, False]
    assert all(r["w2_theta"] is not None for r in from_logs)
    assert from_logs[2]["recovery_time_s"] is not None


def test_metrics_read_a_payload_as_they_read_the_log() -> None:
    # What the log cannot hold: a non-finite angle is null in its array (NaN here), a None
    # weight matrix is left out of its object (so w stands in for w_next).
    c = parse_text(BASE.format(campaign="runs = 1"))
    summary = SimpleNamespace(
        cycles=200, max_abs_x_m=0.0, final_x_m=0.0, rms_theta_rad=(0.0,), saturated_cycles=0
    )
    w = [[1.0, 2.0], [3.0, math.inf], [5.0, 6.0]]

    def metrics(theta: float | None, last: dict[str, object]) -> list[tuple[str, str]]:
        feedback = [{"t": k * 0.005, "y": [0.0, theta if k == 7 else 0.01]} for k in range(200)]
        return _bits(_run_metrics(c, c.run_spec(0), summary, None, feedback, last))

    logged = metrics(None, {"w": [[1.0, 2.0], [3.0, None], [5.0, 6.0]]})
    assert metrics(math.inf, {"w": w, "w_next": None}) == logged
    assert metrics(math.nan, {"w": w}) == logged
    assert dict(logged)["w2_theta"] == "NoneType:None"
    assert dict(logged)["w3_theta"] == "float:6.0"


@pytest.mark.parametrize("source", ["eta_single", "adaptive_eta_single", "double"])
def test_run_rig_doc_is_the_run_file_read_back(source: str) -> None:
    # repr tells 1 from 1.0 from True and shows the key order: equal reprs, same document.
    if source == "double":
        c = parse_text(
            BASE.replace('rig = "single"', 'rig = "double"').format(campaign="runs = 6")
            + '[set]\n"plant.links.1.mass_kg" = 0.2\n'
            + '[[parameter]]\nname = "plant.links.1.length_m"\nlow = 0.5\nhigh = 0.7\n'
            + 'distribution = "uniform"\n'
            + '[[parameter]]\nname = "sim.rk4_hz"\nvalues = [1000, 2000]\n'
        )
    else:
        c = load_campaign(REPO / "docs" / "campaigns" / f"{source}.toml")
    specs = [c.run_spec(i) for i in range(0, c.n_runs, max(1, c.n_runs // 7))]
    # A value that is not a scalar takes the round trip itself.
    specs.append(RunSpec(0, 1, (("lqr.q_diag", [1, 2.0, 3, 4.0]),)))  # type: ignore[arg-type]
    for spec in specs:
        expected = tomllib.loads(toml_dumps(c.run_doc(spec)))
        assert repr(run_rig_doc(c, spec)) == repr(expected), spec

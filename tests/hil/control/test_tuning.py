"""Live tuning's checks and its application between cycles (hil.control.tuning)."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest

from hil.control.controllers.base import measurement
from hil.control.controllers.lqr import LqrController
from hil.control.controllers.pidnnc import Pidnnc, PidnncConfig
from hil.control.design import build_controller, lqr_design
from hil.control.safety import SafetyMonitor
from hil.control.tuning import TUNABLES, AppliedChange, Tuner, applied_changes, parse_tune
from hil.errors import ConfigError
from hil.rig.config import load_rig, with_assignments


class Log:
    """What the loop hands apply_pending: its /events writer and the run log."""

    def __init__(self) -> None:
        self.events: list[tuple[int, str, str]] = []
        self.records: list[dict[str, Any]] = []

    def event(self, k: int, t_s: float, kind: str, message: str) -> None:
        self.events.append((k, kind, message))

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None:
        assert topic == "/tuning"
        self.records.append(payload)


def _pidnnc_run() -> tuple[Tuner, Any, SafetyMonitor]:
    rig = load_rig("single")
    ctl = build_controller("pidnnc", rig)
    return Tuner(rig, ctl), ctl, SafetyMonitor(rig)


def _apply(tuner: Tuner, ctl: Any, safety: SafetyMonitor, k: int, log: Log) -> None:
    tuner.apply_pending(k, k * 0.005, k * 5_000_000, ctl, safety, log.event, log)


def test_the_tunables_are_rig_file_keys_with_their_schema() -> None:
    from hil.rig.schema import spec_at

    for name in TUNABLES:
        assert spec_at(name.split(".")) is not None, name


@pytest.mark.parametrize(
    ("name", "value", "why"),
    [
        ("pidnnc.eta", "fast", "[pidnnc] eta must be a number, got 'fast'"),
        ("pidnnc.eta", True, "[pidnnc] eta must be a number"),
        ("pidnnc.eta", 2.0e6, "[pidnnc] eta must be in [-1000000, 1000000]"),
        ("pidnnc.eta", float("nan"), "[pidnnc] eta must be a finite number"),
        ("pidnnc.eta_mode", "wild", "[pidnnc] eta_mode must be one of"),
        ("pidnnc.adaptive_fraction", 0.0, "[pidnnc] adaptive_fraction must be in (0, 1]"),
        ("pidnnc.eta_max", -1.0, "[pidnnc] eta_max must be in (0, 1000000]"),
        ("safety.u_max_mps2", 12.0, "can only be lowered: 12 is above the rig file's 10"),
        ("safety.u_max_mps2", 0.0, "[safety] u_max_mps2 must be in (0"),
        ("safety.u_max_mps2", [1.0], "[safety] u_max_mps2 must be a number, got an array"),
        ("lqr.r", 2.0, "lqr.r does not apply to the pidnnc controller of this run"),
        ("pidnnc.etta", 0.1, "no tunable setting 'pidnnc.etta'"),
        ("safety.theta_max_rad", 0.1, "no tunable setting 'safety.theta_max_rad'"),
    ],
)
def test_a_refused_change_changes_nothing_and_is_logged(name: str, value: Any, why: str) -> None:
    tuner, ctl, safety = _pidnnc_run()
    before = tuner.values()
    verdict = tuner.request(name, value, source="test")
    assert not verdict.accepted and why in str(verdict.reason)
    assert verdict.value == before.get(name)  # what Foxglove is answered: the old value
    assert tuner.values() == before
    log = Log()
    _apply(tuner, ctl, safety, 7, log)
    assert [(k, kind) for k, kind, _m in log.events] == [(7, "tune_refused")]
    assert why in log.events[0][2] and "nothing changed" in log.events[0][2]
    assert log.records[0]["status"] == "refused" and log.records[0]["name"] == name
    assert ctl.config.eta == 0.001 and safety.u_max_mps2 == 10.0
    assert not tuner.pending and applied_changes(log.records) == []


def test_adaptive_mode_needs_eta_max_as_the_pidnnc_config_says() -> None:
    rig = load_rig("single")
    ctl = Pidnnc(PidnncConfig(period_s=0.005, w2=(1.0, 2.0), w3=(3.0, 4.0), eta=0.001))
    tuner = Tuner(rig, ctl)
    refused = tuner.request("pidnnc.eta_mode", "adaptive")
    assert "eta_max (cap on |eta|) is required in adaptive mode" in str(refused.reason)
    # given a cap first, the mode is taken
    assert tuner.request("pidnnc.eta_max", 0.2).accepted
    assert tuner.request("pidnnc.eta_mode", "adaptive").accepted
    log = Log()
    tuner.apply_pending(3, 0.015, 0, ctl, SafetyMonitor(rig), log.event, log)
    assert [kind for _k, kind, _m in log.events] == ["tune_refused", "tune", "tune"]
    assert ctl.config.eta_mode == "adaptive" and ctl.config.eta_max == 0.2


def test_an_accepted_change_waits_for_the_cycle_boundary_and_keeps_the_weights() -> None:
    tuner, ctl, safety = _pidnnc_run()
    y = np.array([0.01, -0.02])
    for k in range(5):
        ctl.step(measurement(k, k * 0.005, y + 0.001 * k, np.zeros(4)))
    w_before = ctl.weights
    verdict = tuner.schedule(9, "pidnnc.eta", 0.004)
    assert verdict.accepted and verdict.value == 0.004
    assert tuner.values()["pidnnc.eta"] == 0.004  # as answered
    log = Log()
    _apply(tuner, ctl, safety, 8, log)  # not due yet
    assert ctl.config.eta == 0.001 and not log.events
    _apply(tuner, ctl, safety, 9, log)
    assert ctl.config.eta == 0.004 and ctl.weights == w_before
    assert log.events == [
        (9, "tune", "pidnnc.eta: 0.001 -> 0.004 (by script), in force from cycle k=9")
    ]
    assert log.records == [
        {
            "k": 9,
            "t": 0.045,
            "name": "pidnnc.eta",
            "source": "script",
            "status": "applied",
            "old": "0.001",
            "new": "0.004",
        }
    ]
    assert applied_changes(log.records) == [AppliedChange(9, "pidnnc.eta", 0.004)]
    out = ctl.step(measurement(5, 0.025, y, np.zeros(4)))
    assert out.internals["eta"] == 0.004


def test_u_max_is_lowered_and_raised_back_no_higher_than_the_rig_file() -> None:
    tuner, ctl, safety = _pidnnc_run()
    assert tuner.request("safety.u_max_mps2", 4).accepted  # an integer is a number
    assert tuner.request("safety.u_max_mps2", 10.0).accepted
    assert not tuner.request("safety.u_max_mps2", 10.5).accepted
    log = Log()
    _apply(tuner, ctl, safety, 1, log)
    assert [kind for _k, kind, _m in log.events] == ["tune", "tune", "tune_refused"]
    assert log.events[0][2].startswith("safety.u_max_mps2: 10 -> 4,")
    assert safety.u_max_mps2 == 10.0
    assert safety.limit(11.0).u == 10.0


def test_the_lqr_is_re_designed_when_asked_not_at_the_boundary(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rig = load_rig("single")
    ctl = build_controller("lqr", rig)
    tuner = Tuner(rig, ctl)
    assert set(tuner.names) == {"lqr.q_diag", "lqr.r", "safety.u_max_mps2"}
    k_before = ctl.K
    assert tuner.request("lqr.r", 3.0).accepted
    expected = lqr_design(with_assignments(rig, [("lqr.r", 3.0)]))
    # the boundary does not design: a design there would fail the test
    import hil.control.design as design

    def no_design(*_a: Any) -> Any:
        raise AssertionError("designed on the loop's thread")

    monkeypatch.setattr(design, "lqr_design", no_design)
    log = Log()
    safety = SafetyMonitor(rig)
    tuner.apply_pending(4, 0.02, 0, ctl, safety, log.event, log)
    assert ctl.K == expected.gains != k_before
    assert log.records[0]["K"] == list(expected.gains)
    assert log.events[0][1] == "tune" and "lqr.r: 1 -> 3 (K = [" in log.events[0][2]
    # the replay's change, from the record, sets the same gains
    ctl2 = LqrController(k_before)
    from hil.control.tuning import apply_change

    apply_change(applied_changes(log.records)[0], ctl2, safety)
    assert ctl2.K == ctl.K


def test_a_failed_re_design_leaves_the_old_controller_in_place(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rig = load_rig("single")
    ctl = build_controller("lqr", rig)
    tuner = Tuner(rig, ctl)
    import hil.control.design as design

    def broken(_rig: Any) -> Any:
        raise np.linalg.LinAlgError("singular matrix")

    monkeypatch.setattr(design, "lqr_design", broken)
    verdict = tuner.request("lqr.q_diag", [1.0, 0.0, 1.0, 0.0])
    assert verdict.value == [500.0, 0.0, 100.0, 0.0]
    assert "the LQR re-design failed: LinAlgError: singular matrix" in str(verdict.reason)
    log = Log()
    k_before = ctl.K
    tuner.apply_pending(4, 0.02, 0, ctl, SafetyMonitor(rig), log.event, log)
    assert ctl.K == k_before
    assert [kind for _k, kind, _m in log.events] == ["tune_failed"]
    assert log.records[0]["status"] == "failed"
    assert tuner.values()["lqr.q_diag"] == [500.0, 0.0, 100.0, 0.0]


def test_the_boundary_never_waits_for_a_request_in_progress() -> None:
    tuner, ctl, safety = _pidnnc_run()
    assert tuner.request("pidnnc.eta", 0.002).accepted
    log = Log()
    with tuner._request_lock:  # a request (a re-design, say) under way on another thread
        worker = threading.Thread(target=_apply, args=(tuner, ctl, safety, 1, log))
        worker.start()
        worker.join(10)
        assert not worker.is_alive()
    assert ctl.config.eta == 0.002


def test_parse_tune() -> None:
    assert parse_tune("400:pidnnc.eta=0.002") == (400, "pidnnc.eta", 0.002)
    assert parse_tune("0:lqr.q_diag=[1, 0, 2, 0]") == (0, "lqr.q_diag", [1, 0, 2, 0])
    assert parse_tune("5:pidnnc.eta_mode=adaptive") == (5, "pidnnc.eta_mode", "adaptive")
    for bad in ("pidnnc.eta=1", "-1:pidnnc.eta=1", "x:pidnnc.eta=1", "3:pidnnc.eta"):
        with pytest.raises(ConfigError, match="--tune expects K:NAME=VALUE"):
            parse_tune(bad)
    with pytest.raises(ConfigError, match=r"did you mean 'pidnnc\.eta'"):
        parse_tune("3:pidnnc.etaa=1")


def test_the_designer_process_designs_the_same_k_and_ends() -> None:
    from hil.control.lqr_designer import LqrDesigner, _answer

    rig = with_assignments(load_rig("single"), [("lqr.r", 2.5)])
    designer = LqrDesigner()
    try:
        design = designer.design(rig)
        assert design.gains == lqr_design(rig).gains  # the same bits as in this process
        assert design.spectral_radius == lqr_design(rig).spectral_radius
    finally:
        designer.close()
        designer.close()
    assert designer._proc.returncode == 0
    bad = {"A": [[0.0]], "B": [[1.0]], "q_diag": [1.0, 2.0], "r": 1.0, "period_s": 0.005}
    assert "q_diag must be 1 finite numbers" in _answer(bad)["error"]


def test_the_docs_table_is_the_schemas() -> None:
    from pathlib import Path

    from hil.control.tuning import tunables_markdown

    page = Path(__file__).resolve().parents[3] / "docs" / "live-tuning.md"
    assert tunables_markdown() in page.read_text(encoding="utf-8")


def test_the_papers_k_has_no_weights_to_tune() -> None:
    rig = load_rig("single")
    tuner = Tuner(rig, build_controller("lqr", rig, gains="paper"))
    assert tuner.names == ("safety.u_max_mps2",)
    assert "--gains paper): there is nothing to re-design" in str(tuner.request("lqr.r", 2).reason)
    assert "does not apply to the lqr controller" in str(tuner.request("pidnnc.eta", 2).reason)

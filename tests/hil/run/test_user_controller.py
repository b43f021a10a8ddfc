"""Issue #23: a controller of one's own, written outside hil's source (in the test's
temporary directory), on the simulated rig with every guarantee of the built-in ones.

Done means: it balances in lockstep through ``--controller file.py:Class``, ``hil replay
--verify`` reproduces it bit for bit, a counterfactual replay swaps it in against a
logged run, a two-point sweep varies its setting; each failure ends with the drive off
and the reason logged. The docs' worked example (docs/examples/pole_placement.py) is
run here too.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from hil.cli.app import cli
from hil.errors import ExitCode
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run

REPO = Path(__file__).resolve().parents[3]
EXAMPLE = REPO / "docs" / "examples" / "pole_placement.py"

#: A user's controller: state feedback from the rig's LQR, with one setting, its
#: internals declared, and switches that make it misbehave on purpose.
USER_CONTROLLER = """
from hil.control.controllers import Choice, ControlOutput, Num
import numpy as np


class Mine:
    name = "mine"
    settings = {
        "gain_scale": Num(0.0, 10.0, default=1.0, doc="times the LQR gain"),
        "misbehave": Choice(
            (
                "no", "raise", "nan_u", "saturate", "run_away", "not_output", "slow",
                "bad_internals", "reset_later",
            ),
            default="no",
        ),
        "after_k": Num(0, 100000, integer=True, default=100),
    }
    internals_schema = {
        "x_hat": {"type": "array", "items": {"type": "number"}},
        "u_lqr": {"type": "number", "description": "m/s^2"},
        "mode": {"type": "string"},
    }
    step_budget_s = 0.001

    def __init__(self, model, settings):
        self.K = np.asarray(model.lqr().K, dtype=np.float64).ravel() * settings["gain_scale"]
        self.settings = dict(settings)
        self.mode = settings["misbehave"]
        self.after_k = settings["after_k"]

    def reset(self):
        self.resets = getattr(self, "resets", 0) + 1
        if self.mode == "reset_later" and self.resets >= 3:  # build, run, handover
            raise KeyError("no history")

    def step(self, meas):
        u = -float(self.K @ meas.x_hat)
        if meas.k >= self.after_k:
            if self.mode == "raise":
                return ControlOutput(1.0 / (meas.k - meas.k), {})
            if self.mode == "nan_u":
                u = float("nan")
            if self.mode == "saturate":
                u = 1.0e3 if meas.k % 2 else -1.0e3
            if self.mode == "run_away":  # balance, and walk the cart at 0.2 m/s
                ref = np.zeros_like(meas.x_hat)
                ref[0], ref[1] = 0.2 * (meas.k - self.after_k) * 0.005, 0.2
                u = -float(self.K @ (meas.x_hat - ref))
            if self.mode == "not_output":
                return u
            if self.mode == "slow":
                import time
                t_end = time.perf_counter() + 0.002
                while time.perf_counter() < t_end:
                    pass
            if self.mode == "bad_internals":
                return ControlOutput(u, {"x_hat": object()})
        return ControlOutput(u, {"x_hat": meas.x_hat.tolist(), "u_lqr": u, "mode": self.mode})

    def describe(self):
        return {"type": self.name, "K": self.K, **self.settings}  # numpy: logged as a list
"""


@pytest.fixture()
def user_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A directory outside hil's source holding the user's controller; the current one."""
    (tmp_path / "mine.py").write_text(USER_CONTROLLER)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _hil(*args: str) -> Any:
    res = CliRunner().invoke(cli, list(args))
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        raise AssertionError(f"traceback for {args}") from res.exception
    return res


def _run(tmp: Path, name: str, *sets: str, duration: float = 3.0, **kw: Any) -> Any:
    from hil.rig.config import parse_assignment

    opts = RunOptions(
        backend="vcan",
        lockstep=True,
        controller="mine.py:Mine",
        duration_s=duration,
        log_path=tmp / name,
        assignments=tuple(parse_assignment(s) for s in sets),
        **kw,
    )
    return run_once(opts)


def _balanced(log: Any, after_s: float = 2.0) -> None:
    fb = log.topic("/feedback")
    assert fb and all(abs(m["y"][1]) < 0.01 for m in fb if m["t"] >= after_s)
    assert all(abs(m["y"][0]) < 0.2 for m in fb)


def test_done_a_user_controller_balances_verifies_and_sweeps(user_dir: Path) -> None:
    # balances in lockstep through --controller file.py:Class
    res = _hil(
        "run", "--lockstep", "--duration", "5", "--controller", "mine.py:Mine",
        "--log", "mine.mcap", "--no-live",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    log = read_run(user_dir / "mine.mcap")
    _balanced(log)
    assert len(log.topic("/feedback")) == 1000
    desc = log.run_config()["controller"]
    assert desc["type"] == "mine" and desc["plugin"]["ref"] == f"{user_dir / 'mine.py'}:Mine"
    assert desc["plugin"]["settings"]["gain_scale"] == 1.0
    assert {e["kind"] for e in log.topic("/events")} == {"handshake", "enabled", "disabled"}
    # bit for bit
    res = _hil("replay", "mine.mcap", "--verify")
    assert res.exit_code == 0, res.output
    assert "1000 cycles, every command (u, u_raw, saturated) reproduced bit for bit" in res.output
    # a counterfactual: swapped in against a logged LQR run, and itself verifiable
    res = _hil("run", "--lockstep", "--duration", "2", "--controller", "lqr", "--log", "l.mcap")
    assert res.exit_code == 0, res.output
    res = _hil("replay", "l.mcap", "--controller", "mine.py:Mine", "-o", "cf.mcap")
    assert res.exit_code == 0, res.output
    cf = read_run(user_dir / "cf.mcap")
    assert cf.run_config()["controller"]["type"] == "mine"
    assert len(cf.topic("/command")) == 400
    # the same gains as the LQR, so the same commands to the last bits that matter
    for a, b in zip(cf.topic("/command"), cf.topic("/original/command"), strict=True):
        assert math.isclose(a["u"], b["u"], rel_tol=1e-9, abs_tol=1e-12)
    assert _hil("replay", "cf.mcap", "--verify").exit_code == 0


def test_done_a_two_point_sweep_varies_its_setting(user_dir: Path) -> None:
    pytest.importorskip("pyarrow")
    pytest.importorskip("dask")
    (user_dir / "camp.toml").write_text(
        textwrap.dedent(
            """
            [campaign]
            name = "mine"
            seed = 3
            [base]
            rig = "single"
            controller = "mine.py:Mine"
            duration_s = 1.0
            [[parameter]]
            name = "controller.mine.gain_scale"
            values = [0.8, 1.25]
            """
        )
    )
    res = _hil("sweep", "camp.toml", "--workers", "1", "--out", "r.parquet", "--keep-mcap", "runs")
    assert res.exit_code == 0, res.output
    import pyarrow.parquet as pq

    table = pq.read_table(user_dir / "r.parquet").to_pydict()
    assert sorted(table["controller__mine__gain_scale"]) == [0.8, 1.25]
    ks = []
    for path in sorted((user_dir / "runs").glob("*.mcap")):
        desc = read_run(path).run_config()["controller"]
        ks.append((desc["gain_scale"], desc["K"][2]))
    assert len(ks) == 2
    (s1, k1), (s2, k2) = sorted(ks)
    assert (s1, s2) == (0.8, 1.25) and math.isclose(k2 / k1, 1.25 / 0.8)


def test_the_rig_file_names_the_controller_and_its_settings(user_dir: Path) -> None:
    from hil.rig.config import load_rig

    base = (REPO / "hil" / "rig" / "rigs" / "single.toml").read_text()
    sub = user_dir / "lab"
    sub.mkdir()
    (sub / "ctl").mkdir()
    (sub / "ctl" / "mine.py").write_text(USER_CONTROLLER)
    rig_file = sub / "rig.toml"
    rig_file.write_text(
        base + '\n[controller]\nname = "ctl/mine.py:Mine"\n\n[controller.mine]\ngain_scale = 1.1\n'
    )
    assert load_rig(str(rig_file)).table("controller")["name"] == "ctl/mine.py:Mine"
    res = run_once(
        RunOptions(
            backend="vcan", lockstep=True, controller=None, rig=str(rig_file),
            duration_s=2.0, log_path=user_dir / "rig.mcap",
        )
    )  # fmt: skip
    assert res.error is None
    desc = read_run(user_dir / "rig.mcap").run_config()["controller"]
    assert desc["plugin"]["ref"] == f"{sub / 'ctl' / 'mine.py'}:Mine"
    assert desc["gain_scale"] == 1.1


@pytest.mark.parametrize(
    ("sets", "needle"),
    [
        (["controller.mine.gain_scal=2"], "[controller.mine] has no key 'gain_scal' (did you mean"),
        (["controller.mine.gain_scale=20"], "[controller.mine] gain_scale must be in [0, 10]"),
        (["controller.mine.gain_scale=nan"], "gain_scale must be a finite number"),
        (["controller.mine.misbehave=loud"], "misbehave must be one of"),
        (["controller.mine.after_k=1.5"], "after_k must be an integer"),
    ],
)
def test_its_settings_are_checked_like_every_other(
    user_dir: Path, sets: list[str], needle: str
) -> None:
    args = ["run", "--lockstep", "--controller", "mine.py:Mine", "--log", "x.mcap"]
    for s in sets:
        args += ["--set", s]
    res = _hil(*args)
    assert res.exit_code == ExitCode.USAGE, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines
    assert not (user_dir / "x.mcap").exists()


@pytest.mark.parametrize(
    ("source", "ref", "needle"),
    [
        ("def broken(:\n", "bad.py:Mine", "cannot import"),
        ("raise RuntimeError('no licence')\n", "bad.py:Mine", "RuntimeError: no licence"),
        ("import no_such_module_xyz\n", "bad.py:Mine", "No module named 'no_such_module_xyz'"),
        (
            "class Mine:\n    name = 'mine'\n    def __init__(self, model, settings):\n"
            "        pass\n",
            "bad.py:Mine",
            "built a Mine, which is not a Controller (missing: reset, step, describe)",
        ),
        ("class Mine:\n    name = 'mine'\n", "bad.py:Mine", "Mine(model, settings) failed"),
        ("class Other:\n    pass\n", "bad.py:Mine", "has no 'Mine'"),
        ("", "nofile.py:Mine", "no such file"),
        ("", "no_such_package_xyz.module:Mine", "cannot import no_such_package_xyz"),
        (
            "class Mine:\n    name = 'mine'\n    def __init__(self, m, s):\n        1 / 0\n",
            "bad.py:Mine",
            "ZeroDivisionError",
        ),
        (
            "class Mine:\n    name = 'mine'\n    def __init__(self, m, s):\n        pass\n"
            "    def reset(self):\n        pass\n    def step(self, meas):\n        pass\n"
            "    def describe(self):\n        return {'f': open}\n",
            "bad.py:Mine",
            "describe() is not JSON",
        ),
        (
            "class Mine:\n    name = 'mine'\n    def __init__(self, m, s):\n        pass\n"
            "    def reset(self):\n        raise OSError('no')\n    def step(self, meas):\n"
            "        pass\n    def describe(self):\n        return {}\n",
            "bad.py:Mine",
            "mine: reset() raised: OSError: no (bad.py:6 in reset)",
        ),
        (
            "class Mine:\n    name = 'mine'\n    internals_schema = {'w': {'type': 'array',"
            " 'items': {'type': 'array'}}}\n",
            "bad.py:Mine",
            "internals_schema",
        ),
    ],
)
def test_a_plugin_that_does_not_load_is_one_line_exit_2(
    user_dir: Path, source: str, ref: str, needle: str
) -> None:
    (user_dir / "bad.py").write_text(source)
    res = _hil("run", "--lockstep", "--controller", ref, "--log", "x.mcap")
    assert res.exit_code == ExitCode.USAGE, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines
    assert "Traceback" not in res.output
    assert not (user_dir / "x.mcap").exists()  # nothing ran, nothing was enabled


@pytest.mark.parametrize(
    ("mode", "kind", "needle"),
    [
        (
            "raise",
            "controller_error",
            "ZeroDivisionError: float division by zero (mine.py:",
        ),
        ("not_output", "controller_error", "returned float, not a ControlOutput"),
        ("bad_internals", "controller_error", "internals at k=100 are not JSON"),
        ("nan_u", "non_finite", ""),
        ("saturate", "saturation", ""),
        ("run_away", "soft_limit", ""),
    ],
)
def test_each_failure_ends_with_the_drive_off_and_the_reason_logged(
    user_dir: Path, mode: str, kind: str, needle: str
) -> None:
    res = _hil(
        "run", "--lockstep", "--duration", "10", "--controller", "mine.py:Mine",
        "--set", f"controller.mine.misbehave={mode}", "--log", "f.mcap", "--no-live",
    )  # fmt: skip
    assert res.exit_code == ExitCode.SAFETY_STOP, res.output
    assert f"hil: error: {kind}" in res.stderr or kind in res.stderr, res.stderr
    log = read_run(user_dir / "f.mcap")
    events = log.topic("/events")
    trips = [e for e in events if e["kind"] not in ("handshake", "enabled", "disabled")]
    assert trips and trips[0]["kind"] == kind, events
    assert needle in trips[0]["message"]
    if mode == "raise":  # where in the user's file it was raised
        assert trips[0]["message"].endswith(" in step)")
    assert events[-1]["kind"] == "disabled"  # the drive is off, and the log says so
    truth = log.topic("/sim/truth")
    assert truth[-1]["drive_enabled"] is False or any(
        e["kind"] == "disable" for e in log.topic("/sim/events")
    )
    # the replay meets the same trip at the same cycle
    res = _hil("replay", "f.mcap", "--verify")
    assert res.exit_code == 0, res.output
    assert kind in res.output


def test_the_exception_trip_from_the_console_script_is_exit_7(user_dir: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable, "-m", "hil.cli", "run", "--lockstep", "--duration", "2",
            "--controller", "mine.py:Mine", "--set", "controller.mine.misbehave=raise",
            "--set", "controller.mine.after_k=10", "--log", "e.mcap", "--no-live",
        ],
        capture_output=True, text=True, timeout=120, check=False, cwd=user_dir,
    )  # fmt: skip
    assert proc.returncode == ExitCode.SAFETY_STOP, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("hil: error: ")
    ev = [
        e for e in read_run(user_dir / "e.mcap").topic("/events") if e["kind"] == "controller_error"
    ]
    assert "step() raised at k=10: ZeroDivisionError: float division by zero" in ev[0]["message"]


def test_a_slow_step_is_counted_in_the_summary_and_the_log(user_dir: Path) -> None:
    res = _run(user_dir, "slow.mcap", "controller.mine.misbehave=slow", duration=1.0)
    assert res.error is None
    # every cycle from k = 100 spins 2 ms against a budget of 1 ms
    assert res.summary.step_overruns >= 100
    assert res.summary.step_max_us >= 2000.0
    timing = read_run(user_dir / "slow.mcap").metadata["controller_timing"]
    assert json.loads(timing["step_overruns"]) == res.summary.step_overruns
    assert json.loads(timing["step_budget_us"]) == 1000.0


def test_its_internals_schema_passes_foxglove_parser(user_dir: Path) -> None:
    from mcap.reader import make_reader

    from tests.hil.runlog.test_foxglove import foxglove_schema_errors

    jsonschema = pytest.importorskip("jsonschema")
    assert _run(user_dir, "fx.mcap", duration=1.0).error is None
    with open(user_dir / "fx.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channel = next(c for c in summary.channels.values() if c.topic == "/controller")
        schema_rec = summary.schemas[channel.schema_id]
    schema = json.loads(schema_rec.data)
    assert schema_rec.name == "hil.Controller.mine" and schema_rec.encoding == "jsonschema"
    assert foxglove_schema_errors(schema) == []
    assert {"k", "t", "x_hat", "u_lqr", "mode"} <= set(schema["properties"])
    for msg in read_run(user_dir / "fx.mcap").topic("/controller")[:50]:
        msg.pop("log_time_ns", None)
        jsonschema.validate(msg, schema)


def test_the_docs_example_balances_both_rigs_and_verifies(tmp_path: Path) -> None:
    from hil.runlog.verify import verify

    for rig in ("single", "double"):
        path = tmp_path / f"pp-{rig}.mcap"
        res = run_once(
            RunOptions(
                backend="vcan", lockstep=True, rig=rig, duration_s=6.0, log_path=path,
                controller=f"{EXAMPLE}:PolePlacement",
            )
        )  # fmt: skip
        assert res.error is None, res.error
        log = read_run(path)
        fb = log.topic("/feedback")
        assert all(abs(a) < 0.01 for m in fb if m["t"] >= 3.0 for a in m["y"][1:]), rig
        desc = log.run_config()["controller"]
        assert desc["type"] == "pole_placement" and desc["speed_radps"] == 3.0
        assert verify(log).ok


def test_the_docs_page_shows_the_example_file_as_it_is() -> None:
    page = (REPO / "docs" / "controllers.md").read_text()
    assert f"```python\n{EXAMPLE.read_text()}```" in page


def test_it_takes_over_a_caught_pendulum_like_the_builtins(user_dir: Path) -> None:
    """``--start catch``: the drive off until the scripted operator has raised the
    pendulum into the capture window, then the user's controller, reset, balances it."""
    res = _run(user_dir, "catch.mcap", duration=9.0, start="catch")
    assert res.error is None, res.error
    phases = [e for e in res.summary.events if e["kind"] == "phase"]
    assert [p["message"].split(":")[0] for p in phases] == ["waiting", "balance"]
    t_balance = phases[-1]["t"]
    log = read_run(user_dir / "catch.mcap")
    late = [m for m in log.topic("/feedback") if m["t"] >= t_balance + 2.0]
    assert late and all(abs(m["y"][1]) < 0.02 for m in late)


def test_foxglove_s_own_mcap_reader_opens_its_log(user_dir: Path) -> None:
    """Foxglove's TypeScript MCAP reader (tests/js) reads the run of a user's controller
    as the Python reader does, its ``/controller`` under the controller's schema."""
    from tests.hil.runlog import test_mcap_js as js

    if js.NODE is None or not (js.JS / "node_modules" / "@mcap" / "core").is_dir():
        pytest.skip("needs node and Foxglove's MCAP readers: npm ci --prefix tests/js")
    assert _run(user_dir, "js.mcap", duration=1.0).error is None
    got = js._read_js(user_dir / "js.mcap")
    assert got["mode"] == "indexed"
    assert got["topics"]["/controller"]["schema"] == "hil.Controller.mine"
    js._assert_same(got, js._read_python(user_dir / "js.mcap"))


def test_a_file_changed_since_the_run_is_said_and_the_replay_diverges(
    user_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    assert _run(user_dir, "v.mcap", duration=1.0).error is None
    path = user_dir / "mine.py"
    path.write_text(
        path.read_text().replace(
            "u = -float(self.K @ meas.x_hat)", "u = -1.01 * float(self.K @ meas.x_hat)"
        )
    )
    res = _hil("replay", "v.mcap", "--verify")
    assert res.exit_code == ExitCode.FAILURE, res.output
    assert "changed since the run" in caplog.text  # a warning on stderr from the CLI
    assert "cycle k=0: u logged" in res.output + res.stderr


def test_a_reset_that_raises_at_the_handover_is_the_controller_error_trip(
    user_dir: Path,
) -> None:
    res = _run(user_dir, "h.mcap", "controller.mine.misbehave=reset_later", duration=8.0,
               start="catch")  # fmt: skip
    assert res.error is not None and res.summary.stop_kind == "controller_error"
    assert "reset() raised: KeyError: 'no history' (mine.py:" in res.summary.stop_message
    events = read_run(user_dir / "h.mcap").topic("/events")
    kinds = [e["kind"] for e in events]
    assert kinds[-2:] == ["controller_error", "disabled"], kinds
    assert res.summary.drive_at_end == "disabled"

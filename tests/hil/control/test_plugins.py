"""The controller plug-in API's parts (issue #23): the registry, the settings check, the
guard, the internals-schema check (the closed-loop tests are in
tests/hil/run/test_user_controller.py)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.control.controllers import Array, ControlOutput, Num
from hil.control.controllers.base import measurement
from hil.control.controllers.plugin import (
    CONTROLLER_ERROR,
    DesignModel,
    GuardedController,
    Plugin,
    build,
    internals_schema_problems,
)
from hil.control.controllers.registry import resolve
from hil.errors import ConfigError, SafetyStop
from hil.rig.config import load_rig
from hil.rig.specs import RigFileError
from hil.rig.validate import check_settings
from tests.hil.runlog.test_foxglove import foxglove_schema_errors


def test_a_name_that_is_not_there_gets_a_did_you_mean() -> None:
    with pytest.raises(ConfigError, match=r"unknown controller 'pidn' \(did you mean 'pidnnc'"):
        resolve("pidn")
    with pytest.raises(ConfigError, match="has no 'Nope'"):
        resolve("hil.control.controllers.lqr:Nope")


def test_a_relative_file_is_relative_to_the_base_dir(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "c.py").write_text("def make(model, settings):\n    return None\n")
    res = resolve("sub/c.py:make", base_dir=tmp_path)
    assert res.ref == f"{tmp_path / 'sub' / 'c.py'}:make" and res.sha256 and not res.builtin
    assert resolve("lqr").builtin


def test_settings_are_checked_with_defaults_filled_in() -> None:
    specs: dict[str, Any] = {
        "gain": Num(0.0, 5.0, default=1.0),
        "poles": Array(Num(-50.0, 0.0, hi_open=True), 2, 6, default=(-1.0, -2.0)),
        "need": Num(0, 10, integer=True),
    }
    out = check_settings(specs, {"need": 3}, "[controller.x]", "rig.toml", ("controller", "x"))
    assert out == {"gain": 1.0, "poles": [-1.0, -2.0], "need": 3}
    cases = [
        ({"need": 3, "gian": 2.0}, r"has no key 'gian' \(did you mean 'gain'\?\)"),
        ({}, "is missing the key 'need'"),
        ({"need": 3, "gain": float("inf")}, "gain must be a finite number"),
        ({"need": 3, "poles": [-1.0, 0.0]}, r"poles\[1\] must be in"),
        ({"need": 3, "poles": [-1.0]}, "must have 2 to 6 entries"),
    ]
    for table, needle in cases:
        with pytest.raises(RigFileError) as err:
            check_settings(specs, table, "[controller.x]", "rig.toml", ("controller", "x"))
        assert str(err.value).startswith("rig.toml: [controller.x]")
        assert re.search(needle, str(err.value)), (needle, str(err.value))


class _Boom:
    name = "boom"

    def __init__(self, model: DesignModel, settings: dict[str, Any]) -> None:
        self.mode = "ok"

    def reset(self) -> None:
        if self.mode == "reset":
            raise KeyError("state")

    def step(self, meas: Any) -> Any:
        if self.mode == "raise":
            raise ValueError("bad state")
        if self.mode == "array_u":
            return ControlOutput(np.array([1.0]), {})  # type: ignore[arg-type]
        if self.mode == "reserved":
            return ControlOutput(0.0, {"k": 1})
        return ControlOutput(0.5, {"x": np.float64(1.0), "v": [1.0, 2]})

    def describe(self) -> dict[str, Any]:
        return {"type": "boom"}


def _guarded(monkeypatch: pytest.MonkeyPatch, mode: str) -> GuardedController:
    import hil.control.controllers.plugin as plugin

    real = plugin.resolve

    def fake(ref: str, **kw: Any) -> Any:
        res = real("lqr", **kw)
        return type(res)(_Boom, "tests:_Boom")

    monkeypatch.setattr(plugin, "resolve", fake)
    ctl = build("boom", load_rig("single"))
    assert isinstance(ctl.inner, _Boom)
    ctl.inner.mode = mode
    return ctl


@pytest.mark.parametrize(
    ("mode", "needle"),
    [
        ("raise", "boom: step() raised at k=7: ValueError: bad state (test_plugins.py:"),
        ("array_u", "returned u of type ndarray"),
        ("reserved", "may not use the key(s) k"),
    ],
)
def test_the_guard_turns_misbehaviour_into_the_controller_error_trip(
    monkeypatch: pytest.MonkeyPatch, mode: str, needle: str
) -> None:
    ctl = _guarded(monkeypatch, mode)
    x = np.zeros(4)
    with pytest.raises(SafetyStop) as err:
        ctl.step(measurement(7, 0.035, np.zeros(2), x))
    assert err.value.kind == CONTROLLER_ERROR and needle in err.value.message


def test_the_guard_passes_a_good_step_and_counts_overruns(monkeypatch: pytest.MonkeyPatch) -> None:
    ctl = _guarded(monkeypatch, "ok")
    ctl.budget_s = 0.0  # every step is over a budget of nothing
    seen: list[int] = []
    ctl.on_overrun = lambda k, dt: seen.append(k)
    for k in range(3):
        out = ctl.step(measurement(k, k * 0.005, np.zeros(2), np.zeros(4)))
        assert out.u == 0.5
    assert ctl.overruns == 3 and seen == [0, 1, 2] and ctl.max_step_s > 0.0
    assert ctl.describe()["plugin"]["ref"] == "tests:_Boom"
    ctl.inner.mode = "reset"
    with pytest.raises(SafetyStop, match=r"reset\(\) raised: KeyError"):
        ctl.reset()


@pytest.mark.parametrize(
    "props",
    [
        {"a": {"type": ["number", "null"]}},
        {"a": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}},
        {"a": {"description": "no type"}},
        {"o": {"type": "object", "properties": {"deep": {"type": "null"}}}},
    ],
)
def test_the_internals_check_refuses_what_foxglove_refuses(props: dict[str, Any]) -> None:
    schema = {"type": "object", "properties": props}
    assert foxglove_schema_errors(schema) and internals_schema_problems(props)


def test_the_internals_check_takes_what_foxglove_takes() -> None:
    props = {
        "a": {"type": "number"},
        "b": {"type": "array", "items": {"type": "number"}},
        "c": {"type": "object", "properties": {"d": {"type": "boolean"}}},
        "e": {
            "type": "array",
            "items": {"type": "object", "properties": {"f": {"type": "string"}}},
        },
    }
    assert foxglove_schema_errors({"type": "object", "properties": props}) == []
    assert internals_schema_problems(props) == []
    assert internals_schema_problems({"k": {"type": "number"}}) == [
        "k: reserved (the loop writes k and t)"
    ]


def test_the_design_model_is_the_rigs() -> None:
    from hil.control.design import design_matrices, lqr_design

    rig = load_rig("double")
    model = DesignModel.for_rig(rig)
    a, b = design_matrices(rig)
    assert np.array_equal(model.A, a) and np.array_equal(model.B, np.reshape(b, (6, 1)))
    assert model.period_s == rig.period_s and model.kind == "double"
    assert model.state_names[:2] == ("x", "xdot")
    assert model.lqr().gains == lqr_design(rig).gains
    ad, bd = model.discrete()
    assert ad.shape == (6, 6) and bd.shape == (6, 1)
    assert not model.A.flags.writeable


def test_a_plugin_name_must_make_a_table_and_a_column(tmp_path: Path) -> None:
    (tmp_path / "n.py").write_text("class C:\n    name = 'pole-placement'\n")
    with pytest.raises(ConfigError, match="letters, digits and '_'"):
        Plugin.load(f"{tmp_path / 'n.py'}:C", where="--controller")


def test_a_fixed_period_declaration_is_true_or_false(tmp_path: Path) -> None:
    body = "class C:\n    name = 'c'\n    fixed_period = {}\n"
    (tmp_path / "bad.py").write_text(body.format("'yes'"))
    with pytest.raises(ConfigError, match="fixed_period must be true or false"):
        Plugin.load("bad.py:C", base_dir=tmp_path, where="test")
    (tmp_path / "good.py").write_text(body.format("True"))
    Plugin.load("good.py:C", base_dir=tmp_path, where="test")

"""Property (issue #9): a mutated preset (a key or table dropped, renamed, retyped, made
NaN/inf or extreme), in the file or by ``--set``, makes ``hil run`` either refuse it in
one line with exit 2 or run and end with the drive disabled: never a traceback, never
a hang. Runs are lockstep on a private virtual bus and a few cycles long."""

from __future__ import annotations

import copy
import json
import math
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import pytest
import tomlkit
from click.testing import CliRunner
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from hil.cli.app import cli
from hil.errors import ExitCode
from hil.rig.schema import Num, spec_at
from hil.runlog.mcap_read import read_run

PRESET_DIR = Path(__file__).resolve().parents[3] / "hil" / "rig" / "rigs"
PRESETS = {n: tomllib.loads((PRESET_DIR / f"{n}.toml").read_text()) for n in ("single", "double")}

Path_ = tuple[str | int, ...]


def _paths(node: Any, prefix: Path_ = ()) -> list[Path_]:
    """Every table, array element and key below ``node``."""
    out: list[Path_] = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append((*prefix, k))
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append((*prefix, i))
            out += _paths(v, (*prefix, i))
    return out


def _parent(doc: Any, path: Path_) -> Any:
    node = doc
    for part in path[:-1]:
        node = node[part]
    return node


EXTREMES: list[Any] = [
    math.nan,
    math.inf,
    -math.inf,
    0,
    0.0,
    -1,
    -1e-300,
    1e-300,
    1e300,
    -1e300,
    2**63 - 1,
    -(2**63),
    1e9,
    "big",
    True,
    [1.0],
    {"x": 1},
    "",
]

values = st.one_of(
    st.sampled_from(EXTREMES),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**63), 2**63 - 1),
)


def _num_leaves(doc: Any) -> list[tuple[Path_, Num]]:
    out = []
    for path in _paths(doc):
        spec = spec_at([p for p in path if isinstance(p, str)])
        if isinstance(spec, Num) and not isinstance(path[-1], int):
            out.append((path, spec))
    return out


def _set_text(value: Any) -> str:
    """``value`` as the TOML text of ``--set``."""
    if isinstance(value, bool):
        return "true"
    if isinstance(value, dict):
        return "{x = 1}"
    if isinstance(value, list):
        return "[1.0]"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return repr(value)


@st.composite
def mutations(draw: st.DrawFn) -> tuple[dict[str, Any], list[str]]:
    """A preset document with a few mutations, and ``--set`` arguments.

    Half the cases are valid but extreme (numbers at the ends of their documented
    ranges, several at once): those must run and end disabled. The others break the
    file: a key or table dropped, renamed, retyped, NaN/inf/huge, an unknown key, a bad
    ``--set``: those must be refused in one line.
    """
    doc = copy.deepcopy(PRESETS[draw(st.sampled_from(sorted(PRESETS)))])
    sets: list[str] = []
    if draw(st.booleans()):
        leaves = _num_leaves(doc)
        for _ in range(draw(st.integers(1, 4))):
            path, spec = draw(st.sampled_from(leaves))
            lo = math.nextafter(spec.lo, math.inf) if spec.lo_open else spec.lo
            hi = math.nextafter(spec.hi, -math.inf) if spec.hi_open else spec.hi
            value: Any = draw(st.sampled_from([lo, hi]))
            value = round(value) if spec.integer else value
            if draw(st.booleans()):
                _parent(doc, path)[path[-1]] = value
            else:
                sets += ["--set", f"{'.'.join(map(str, path))}={_set_text(value)}"]
        return doc, sets
    for _ in range(draw(st.integers(1, 2))):
        path = draw(st.sampled_from(_paths(doc)))
        parent, last = _parent(doc, path), path[-1]
        how = draw(st.sampled_from(["drop", "rename", "value", "set", "extra"]))
        if how == "drop":
            del parent[last]
        elif how == "rename" and isinstance(last, str):
            parent[last + draw(st.sampled_from(["x", "_", "s"]))] = parent.pop(last)
        elif how == "extra" and isinstance(parent, dict):
            parent[draw(st.sampled_from(["watchdog", "rails", "cart_mass", "zzz"]))] = 1
        elif how == "set":
            name = ".".join(map(str, path))
            if draw(st.booleans()):  # a misspelled path
                name = name[:-1] if len(name) > 1 else name + "x"
            sets += ["--set", f"{name}={_set_text(draw(values))}"]
        else:
            parent[last] = draw(values)
    return doc, sets


@pytest.mark.timeout(600)
@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(case=mutations(), controller=st.sampled_from(["lqr", "pidnnc"]))
def test_a_mutated_preset_is_refused_in_one_line_or_runs_and_disables(
    case: tuple[dict[str, Any], list[str]], controller: str
) -> None:
    doc, sets = case
    with tempfile.TemporaryDirectory() as tmp:
        rig = Path(tmp) / "rig.toml"
        log = Path(tmp) / "run.mcap"
        try:
            rig.write_text(tomlkit.dumps(doc))
        except (TypeError, ValueError):
            event("not expressible in TOML")
            return  # tomlkit refuses it: it cannot be a rig file
        res = CliRunner().invoke(
            cli,
            [
                "run",
                "--backend",
                "vcan:virtual",
                "--lockstep",
                "--rig",
                str(rig),
                "--controller",
                controller,
                "--duration",
                "0.03",
                "--log",
                str(log),
                "--no-live",
                *sets,
            ],
        )
        if res.exception is not None and not isinstance(res.exception, SystemExit):
            raise AssertionError(f"traceback for {sets} {doc}") from res.exception
        assert "Traceback" not in res.output
        event(f"exit {res.exit_code}")
        if res.exit_code == ExitCode.USAGE:
            lines = res.stderr.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("hil: error: "), res.stderr
            return
        assert res.exit_code in (
            ExitCode.OK,
            ExitCode.CARD_TIMEOUT,
            ExitCode.CARD_FAULT,
            ExitCode.SAFETY_STOP,
        ), (res.exit_code, res.output)
        kinds = [e["kind"] for e in read_run(log).topic("/events")]
        assert kinds[-1] == "disabled", kinds

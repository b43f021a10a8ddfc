"""A simulated card imports only what its scenario uses (issue #24).

``hil run --backend vcan`` without a planned fault or a scripted operator (its usual run)
builds the compiled sim (or the Python one) on the in-process link: the fault plan and
injector (:mod:`sim_backend.fault_plan`, :mod:`sim_backend.faults`), the scripted operator
(:mod:`sim_backend.operator`) and, on the compiled sim, the Python card and the
:class:`sim_backend.truth.Truth` dataclass are not imported (each frozen dataclass costs
~4-7 M instructions to make). Each card runs in a fresh interpreter, answers a few
cycles, and its ``sys.modules`` is looked at after; with a fault or an operator the same
script imports their modules (the check can fail).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

_CARD = r"""
import json, sys, tomllib
from pathlib import Path
from drivers.local_bus import local_bus_pair
from firmware_protocol import encode
from firmware_protocol import messages as m
from sim_backend.params import SimParams
from sim_backend.link_node import SimLinkNode

sim, faults, operator = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3] == "operator"
with (Path(sys.argv[4]) / "hil" / "rig" / "rigs" / "single.toml").open("rb") as f:
    params = SimParams.from_dict(tomllib.load(f))
if sim == "c":
    from sim_backend.c_sim import CSim as Card
else:
    from sim_backend.firmware import CardFirmware as Card
kw = {}
if operator:
    from sim_backend.operator import parse_operator
    kw["operator"] = parse_operator(["raise-at=0.02"])
card = Card(params, lockstep=True, seed=0, initial_angle_rad=0.05, faults=faults or None, **kw)
card_end, host_end = local_bus_pair()
node = SimLinkNode(card_end, card, owns_link=True)
answers = 0
for frame in [encode(m.Hello(*m.PROTOCOL_VERSION), 1), encode(m.AxisEnable(0x1, 1), 1)] + [
    encode(m.Sync(k), 1) for k in range(10)
]:
    host_end.send(*frame)
    node.poll()
    answers += host_end.pending
    while host_end.recv(0.0) is not None:
        pass
node.close()
print(json.dumps({"answers": answers, "modules": sorted(sys.modules)}))
"""

#: Never imported by a card without faults or operator: (module, what it is).
WITHOUT_FAULTS = (
    ("sim_backend.fault_plan", "the fault specifications (ten frozen dataclasses)"),
    ("sim_backend.faults", "the fault injector"),
    ("sim_backend.operator", "the scripted operator (four frozen dataclasses)"),
)
#: Never imported by the compiled sim besides: its plant is in C.
NOT_BY_THE_COMPILED_SIM = (
    ("sim_backend.firmware", "the Python card"),
    ("sim_backend.firmware_core", "the Python card's state"),
    ("sim_backend.truth", "Truth: the log takes truth_record_for's dicts"),
    ("sim_backend.can_node", "python-can's node: the link's is link_node"),
    ("can", "python-can"),
    ("sim_backend.card_stats", "FirmwareStats: a snapshot made when a card is asked for one"),
    ("sim_backend.physics", "the Python plant: the compiled sim's is a PlantState, moved in C"),
    ("sim_backend.integration", "the Python plant's RK4 loops"),
    ("sim_backend.c_hal", "the C card's HAL of Python callbacks: the compiled sim's is in C"),
)


def _compiled_sim_available() -> bool:
    from firmware_protocol.c_build import CCompilerUnavailable
    from sim_backend.c_bindings import build_sim_library

    try:
        build_sim_library()  # into the session's cache: the child finds it built
    except CCompilerUnavailable:
        return False
    return True


def _run_card(sim: str, faults: tuple[str, ...] = (), operator: bool = False) -> set[str]:
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            _CARD,
            sim,
            json.dumps(list(faults)),
            "operator" if operator else "-",
            str(ROOT),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["answers"] >= 10 * 5  # the card ran: each Sync answered (feedback, time)
    return set(report["modules"])


@pytest.mark.parametrize("sim", ["c", "python"])
def test_a_card_without_faults_or_operator_imports_neither(sim: str) -> None:
    if sim == "c" and not _compiled_sim_available():
        pytest.skip("no C compiler: the compiled sim cannot be built")
    modules = _run_card(sim)
    unwanted = WITHOUT_FAULTS + (NOT_BY_THE_COMPILED_SIM if sim == "c" else ())
    for name, what in unwanted:
        assert name not in modules, f"{name} imported by a plain {sim} sim ({what})"
    assert "sim_backend.link_node" in modules and "sim_backend.card_setup" in modules
    if sim == "c":
        assert "sim_backend.c_sim" in modules
    else:
        assert {"sim_backend.firmware", "sim_backend.truth"} <= modules


@pytest.mark.parametrize("sim", ["c", "python"])
def test_a_fault_or_an_operator_brings_its_module(sim: str) -> None:
    if sim == "c" and not _compiled_sim_available():
        pytest.skip("no C compiler: the compiled sim cannot be built")
    modules = _run_card(sim, faults=("drop:p=0.01",))
    assert {"sim_backend.fault_plan", "sim_backend.faults"} <= modules
    assert "sim_backend.operator" not in modules
    modules = _run_card(sim, operator=True)
    assert "sim_backend.operator" in modules
    assert "sim_backend.faults" not in modules


def test_every_name_of_the_package_is_there_on_first_use() -> None:
    code = (
        "import json, sys, sim_backend\n"
        "before = sorted(m for m in sys.modules if m.startswith('sim_backend.'))\n"
        "from sim_backend import *\n"
        "names = {n: getattr(sim_backend, n).__module__ for n in sim_backend.__all__}\n"
        "print(json.dumps({'before': before, 'names': names, 'dir': dir(sim_backend)}))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["before"] == []  # importing the package imports none of its modules
    import sim_backend

    assert set(report["names"]) == set(sim_backend.__all__)
    for name, module in report["names"].items():
        assert module.startswith("sim_backend."), name
    assert set(sim_backend.__all__) <= set(report["dir"])
    with pytest.raises(AttributeError):
        sim_backend.NoSuchName  # noqa: B018

"""A lockstep run's process imports only what it uses (issue #24).

``hil run --lockstep`` writes its log with foxglove-sdk and reads none: mcap-python (its
reader's records, its writer) and hil's log reader are imported by the commands that read
logs, and ctypes.util (which runs ``ldconfig`` to find libc) only by ``--rt``. python-can
(its io loggers, asyncio and ssl with them) is imported where a python-can bus is opened:
the simulated card on the in-process link (``vcan`` without a kernel vcan0, as here) needs
none of it. The run is
made in a fresh interpreter, as a user starts it, and its ``sys.modules`` is looked at
once it has ended; the log it wrote is read here, so the run did run.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from drivers.registry import socketcan_up
from hil.runlog.mcap_read import read_run

#: Modules a lockstep run must not import: (name, why it is not needed, needs the link:
#: True where ``vcan`` takes a kernel vcan0 that is up instead of the in-process link).
NOT_IMPORTED = (
    ("mcap", "mcap-python: the run writes with foxglove-sdk and reads no log", False),
    ("hil.runlog.mcap_read", "hil's log reader: for info, replay, export, plot", False),
    ("ctypes.util", "only hil run --rt locks memory (mlockall through ctypes)", False),
    ("can", "python-can: the in-process link carries tuples (drivers.local_bus)", True),
    ("asyncio", "python-can's notifier and io modules are what brought it in", True),
    ("sim_backend.can_node", "the sim's python-can node: the link's is link_node", True),
    ("drivers.can_card", "the host's python-can card: the link's is local_card", True),
    # the PIDNNC takes plain floats, its design is committed, the sim draws no noise
    ("numpy", "the default controller, estimator, design and sim need no array", False),
    ("control", "python-control: the design is committed (hil/control/designs.json)", False),
    ("scipy", "SciPy: python-control's, and nothing of the run's", False),
    # the other commands' modules: the hil group loads a command when it is asked for
    ("hil.cli.logs", "info, replay, plot, export, recover", False),
    ("hil.cli.sweep", "hil sweep", False),
    ("hil.cli.identify", "hil identify", False),
    ("hil.cli.lab", "zero, home, jog, config", False),
    ("hil.run.realtime", "hil run --rt's scheduling, memory lock and collector", False),
    ("hil.control.controllers.swingup", "--start swing-up's controller", False),
    ("rich.live", "the live display: --no-live (the summary table needs none of it)", False),
    ("rich._emoji_codes", "the run's console reads no emoji codes (hil.cli.ui.run_console)", False),
    ("importlib.metadata", "the versions and entry points: stored by an earlier run", False),
    ("email", "importlib.metadata's reader of the distributions' METADATA", False),
    ("importlib.resources", "hil's data files are read by pkgutil.get_data", False),
    ("zipfile", "importlib.resources' and importlib.metadata's", False),
    ("difflib", "the rig checks' 'did you mean' hint, for a bad name only", False),
    ("tomllib", "the preset's document is stored by an earlier run (hil.rig.doc_store)", False),
    # the sim's modules of what the run does not plan (tests/sim_backend/test_lazy_imports.py)
    ("sim_backend.fault_plan", "no [[fault]] and no --fault: the card gets no fault plan", False),
    ("sim_backend.faults", "the fault injector: only for a planned fault", False),
    ("sim_backend.operator", "the scripted operator: only for --operator or --start catch", False),
)

#: Not imported by a lockstep run on the compiled sim (where a C compiler builds it): its
#: plant and HAL are in C (tests/sim_backend/test_lazy_imports.py, card by card).
NOT_ON_THE_COMPILED_SIM = (
    ("sim_backend.physics", "the Python plant: the compiled sim's is a PlantState, moved in C"),
    ("sim_backend.integration", "the Python plant's RK4 loops"),
    ("sim_backend.c_hal", "the C card's HAL of Python callbacks"),
    ("sim_backend.card_stats", "FirmwareStats: made when a card is asked for its counters"),
)

_RUN = r"""
import json, runpy, sys
sys.argv = ["hil", "run", "--lockstep", "--duration", "0.05", "--no-live", "--log", sys.argv[1]]
code = 0
try:
    runpy.run_module("hil.cli", run_name="__main__", alter_sys=True)
except SystemExit as stop:
    code = stop.code or 0
print(json.dumps({"exit": code, "modules": sorted(sys.modules)}))
"""


def test_a_lockstep_run_imports_no_log_reader_nor_mcap_python(tmp_path: Path) -> None:
    from firmware_protocol.c_build import CCompilerUnavailable
    from sim_backend.c_bindings import build_sim_library

    try:
        build_sim_library()  # into the session's cache, the run's: it finds it built
        compiled = True
    except CCompilerUnavailable:
        compiled = False
    log = tmp_path / "run.mcap"
    for _ in range(2):  # the first stores importlib.metadata's answers (hil.provenance)
        proc = subprocess.run(
            [sys.executable, "-c", _RUN, str(log)],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=tmp_path,
        )
        assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["exit"] == 0, proc.stdout + proc.stderr
    assert len(read_run(log).topic("/feedback")) == 10  # the run ran: 10 cycles logged
    if compiled:  # the compiled sim, its library built: no build's command line, no tempfile
        assert "compiled sim" in read_run(log).metadata["run"]["backend_description"]
        assert "shlex" not in report["modules"]
        for name, why in NOT_ON_THE_COMPILED_SIM:
            assert name not in report["modules"], f"{name} imported on the compiled sim ({why})"
    modules = set(report["modules"])
    on_the_link = not socketcan_up("vcan0")
    for name, why, needs_the_link in NOT_IMPORTED:
        if needs_the_link and not on_the_link:
            continue
        found = sorted(m for m in modules if m == name or m.startswith(name + "."))
        assert not found, f"{name} imported by a lockstep run ({why}): {found}"
    # and what it does use was imported in that process (the check can fail)
    assert {"hil.runlog.recording", "foxglove", "hil.control.loop"} <= modules
    if on_the_link:
        assert {"drivers.local_card", "sim_backend.link_node"} <= modules


def test_vcan_still_takes_a_kernel_vcan0_that_is_up(monkeypatch: pytest.MonkeyPatch) -> None:
    # The check is sysfs's (drivers.registry.socketcan_up), not python-can's: where vcan0
    # is up the simulated card goes on it through python-can, else on the in-process link.
    from hil.errors import BackendUnavailable
    from hil.rig import backends
    from hil.rig.config import load_rig

    asked: list[tuple[str, str]] = []

    def bus_pair(interface: str, channel: str) -> Any:
        asked.append((interface, channel))
        raise BackendUnavailable("no kernel CAN here")

    monkeypatch.setattr(backends, "_bus_pair", bus_pair)
    monkeypatch.setattr(backends, "socketcan_up", lambda name: name == "vcan0")
    with pytest.raises(BackendUnavailable, match="no kernel CAN"):
        backends.open_backend("vcan", load_rig("single"), lockstep=True)
    assert asked == [("socketcan", "vcan0")]
    monkeypatch.setattr(backends, "socketcan_up", lambda name: False)
    backend = backends.open_backend("vcan", load_rig("single"), lockstep=True)
    try:
        assert "in-process bus" in backend.description and asked == [("socketcan", "vcan0")]
    finally:
        backend.close()

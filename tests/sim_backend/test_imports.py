"""The import rules of sim_backend, read from the source (every import statement, also
those under TYPE_CHECKING and inside functions): it depends on firmware_protocol only
(never on hil or drivers), its modules import each other without a cycle, and the fault
modules never reach the firmware (the injector meets it through faults.FaultTarget)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "sim_backend"


def module_name(path: Path) -> str:
    return "sim_backend" if path.stem == "__init__" else f"sim_backend.{path.stem}"


def imports_of(path: Path) -> set[str]:
    """Every module ``path`` imports (absolute names; sim_backend uses no relative imports)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path.name}: relative import"
            assert node.module is not None
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
    return out


GRAPH = {module_name(p): imports_of(p) for p in sorted(PACKAGE.glob("*.py"))}
"""Each sim_backend module: the modules it imports."""


def internal(module: str) -> set[str]:
    """The sim_backend modules ``module`` imports (the package itself left out)."""
    return {d for d in GRAPH[module] if d.startswith("sim_backend.")}


def reachable(module: str) -> set[str]:
    seen: set[str] = set()
    todo = [module]
    while todo:
        for dep in internal(todo.pop()):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return seen


def test_the_graph_is_read() -> None:
    assert {"sim_backend.firmware", "sim_backend.faults", "sim_backend.physics"} <= set(GRAPH)
    assert "sim_backend.fault_plan" in internal("sim_backend.faults")
    assert all(dep in GRAPH for m in GRAPH for dep in internal(m)), "import of a missing module"


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_no_hil_or_drivers(module: str) -> None:
    assert not {d for d in GRAPH[module] if d.split(".")[0] in ("hil", "drivers", "tests")}


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_no_import_cycle(module: str) -> None:
    assert module not in reachable(module)


@pytest.mark.parametrize("module", ["sim_backend.faults", "sim_backend.fault_plan"])
def test_fault_modules_never_reach_the_firmware(module: str) -> None:
    assert not {d for d in reachable(module) if d.startswith("sim_backend.firmware")}

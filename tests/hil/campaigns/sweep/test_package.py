"""hil.campaigns.sweep as a package: its modules import each other in one direction only."""

from __future__ import annotations

import ast
from pathlib import Path

import hil.campaigns.sweep as sweep

# The order of the package docstring: a module may import only the ones before it.
ORDER = (
    "sampling",
    "checks",
    "campaign",
    "parsing",
    "runs",
    "results",
    "resume",
    "execution",
    "summary",
)


def _sweep_imports(path: Path) -> set[str]:
    """Modules of the package that ``path`` imports (at any level, lazily or not)."""
    prefix = "hil.campaigns.sweep."
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        names: list[str] = []
        if isinstance(node, ast.ImportFrom) and node.module == prefix[:-1]:
            names = [prefix + a.name for a in node.names]  # from hil.campaigns.sweep import x
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        found |= {n[len(prefix) :].split(".")[0] for n in names if n.startswith(prefix)}
    return found


def test_modules_import_only_earlier_modules() -> None:
    root = Path(sweep.__file__).parent
    modules = {p.stem for p in root.glob("*.py")} - {"__init__"}
    assert modules == set(ORDER)
    for i, name in enumerate(ORDER):
        imported = _sweep_imports(root / f"{name}.py")
        later = imported - set(ORDER[:i])
        assert not later, f"{name} imports {sorted(later)}, which come after it"


def test_package_reexports_the_public_names() -> None:
    for name in sweep.__all__:
        assert getattr(sweep, name) is not None
    assert sweep.run_campaign.__module__ == "hil.campaigns.sweep.execution"

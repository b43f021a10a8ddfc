"""The layout of hil.campaigns.experiments: no module imports one listed after it in the
package docstring (so there is no import circle), and the package re-exports its API."""

from __future__ import annotations

import ast
from importlib import resources

import hil.campaigns.experiments as experiments

#: The order of the package docstring; each module may import only those before it.
ORDER = (
    "settings",
    "metrics",
    "formatting",
    "progress",
    "scenarios",
    "studies",
    "gains",
    "figures",
    "discussion",
    "report",
    "paper",
)
PREFIX = "hil.campaigns.experiments."


def _sibling_imports(name: str) -> set[str]:
    source = (resources.files(experiments) / f"{name}.py").read_text(encoding="utf-8")
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(PREFIX):
            found.add((node.module or "")[len(PREFIX) :].split(".")[0])
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith(PREFIX):
                    found.add(alias.name[len(PREFIX) :].split(".")[0])
    return found


def test_every_module_is_in_the_order() -> None:
    folder = resources.files(experiments)
    modules = {p.name[:-3] for p in folder.iterdir() if p.name.endswith(".py")}
    assert modules - {"__init__"} == set(ORDER)
    for name in ORDER:
        assert f":mod:`~hil.campaigns.experiments.{name}`" in (experiments.__doc__ or "")


def test_modules_import_only_earlier_modules() -> None:
    for i, name in enumerate(ORDER):
        later = _sibling_imports(name) - set(ORDER[:i])
        assert not later, f"{name} imports {sorted(later)}, listed after it"


def test_the_public_names_are_re_exported() -> None:
    for name in experiments.__all__:
        value = getattr(experiments, name)
        assert name.isupper() or value.__module__.startswith(PREFIX), name

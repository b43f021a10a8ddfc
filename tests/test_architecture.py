"""The import rules of docs/architecture.md, checked on the modules' own imports.

The graph is built from every ``import`` statement in the source (module level and
inside functions alike, ``TYPE_CHECKING`` blocks included), so a lazy import cannot
hide an arrow that the rules forbid.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware_protocol", "drivers", "sim_backend", "hil")

#: The rooms of ``hil`` in layer order: a room may import the rooms before it, never after.
HIL_ROOMS = ("rig", "control", "runlog", "run", "sim", "identify", "campaigns", "cli")
#: ``hil`` modules that every room shares; they import no room.
HIL_SHARED = frozenset({"hil", "hil.errors", "hil.provenance"})

#: What each top-level package may import of the project's own packages.
PACKAGE_DEPS = {
    "firmware_protocol": frozenset(),
    "drivers": frozenset({"firmware_protocol"}),
    "sim_backend": frozenset({"firmware_protocol"}),
    "hil": frozenset({"firmware_protocol", "drivers", "sim_backend"}),
}
#: The rooms of ``hil`` that may reach ``sim_backend``: only to start a simulated card
#: (``--backend vcan`` in hil.rig, ``hil sim`` in hil.sim), and ``hil identify``, whose fit
#: simulates the project's own model (``sim_backend.physics``) to compare it with the
#: encoders (hil.identify). Not hil.run: the host's procedures know no stand-in for a
#: person at the rig (issue #26).
SIM_USERS = frozenset({"rig", "sim", "identify"})
#: Rooms that may not import one another although the layer order would allow it.
APART = {("sim", "run")}
MAX_MODULE_LINES = 600


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def source_modules() -> dict[str, Path]:
    found: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            found[module_name(path)] = path
    return found


MODULES = source_modules()


def imports_of(name: str, path: Path) -> Iterator[tuple[int, str]]:
    """Every project module that ``name`` imports, with the line of the statement."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                prefix = ".".join([*base, node.module] if node.module else base)
            else:
                prefix = node.module or ""
            # ``from pkg import mod`` imports the module pkg.mod where there is one.
            targets = [
                f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in MODULES else prefix
                for a in node.names
            ]
        else:
            continue
        for target in targets:
            if target.split(".")[0] in PACKAGES:
                yield node.lineno, resolve(target)


def resolve(target: str) -> str:
    """The longest known module that ``target`` names (``a.b.Name`` -> ``a.b``)."""
    parts = target.split(".")
    while parts and ".".join(parts) not in MODULES:
        parts.pop()
    return ".".join(parts) or target


def graph() -> dict[str, set[tuple[int, str]]]:
    return {name: set(imports_of(name, path)) for name, path in MODULES.items()}


GRAPH = graph()


def room_of(module: str) -> str | None:
    """The room of a ``hil`` module (None for the shared modules)."""
    if module in HIL_SHARED:
        return None
    return module.split(".")[1]


def test_every_hil_module_lives_in_a_room() -> None:
    stray = [
        m
        for m in MODULES
        if m.startswith("hil.") and m not in HIL_SHARED and room_of(m) not in HIL_ROOMS
    ]
    assert not stray, f"hil modules outside the rooms of docs/architecture.md: {stray}"


def test_every_room_has_a_docstring_that_says_what_it_may_import() -> None:
    for room in HIL_ROOMS:
        doc = ast.get_docstring(ast.parse((REPO / "hil" / room / "__init__.py").read_text()))
        assert doc and "May import" in doc, f"hil/{room}/__init__.py: docstring"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_follow_the_layers(module: str) -> None:
    pkg = module.split(".")[0]
    bad = []
    for line, target in sorted(GRAPH[module]):
        tpkg = target.split(".")[0]
        if tpkg == pkg:
            if pkg != "hil":
                continue
            src_room, dst_room = room_of(module), room_of(target)
            if dst_room is None or src_room == dst_room:
                continue
            if src_room is None:
                bad.append((line, target, "a shared hil module imports a room"))
            elif HIL_ROOMS.index(dst_room) > HIL_ROOMS.index(src_room):
                bad.append((line, target, f"room {src_room} imports the later room {dst_room}"))
            elif (src_room, dst_room) in APART:
                bad.append((line, target, f"room {src_room} may not import {dst_room}"))
        elif tpkg not in PACKAGE_DEPS[pkg]:
            bad.append((line, target, f"{pkg} may not import {tpkg}"))
        elif tpkg == "sim_backend" and room_of(module) not in SIM_USERS:
            bad.append(
                (line, target, "only hil.rig, hil.sim and hil.identify may use the simulated rig")
            )
    assert not bad, "\n".join(f"{MODULES[module]}:{ln}: {t}: {why}" for ln, t, why in bad)


def test_no_import_circles() -> None:
    """No strongly connected component of more than one module (Tarjan's algorithm)."""
    edges = {m: {t for _, t in GRAPH[m] if t in MODULES and t != m} for m in MODULES}
    # A package's __init__ that re-exports its own submodules is not a circle with them.
    for m in edges:
        edges[m] = {t for t in edges[m] if not t.startswith(m + ".")}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert not circles, f"import circles: {circles}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_module_over_the_line_limit(module: str) -> None:
    lines = MODULES[module].read_text(encoding="utf-8").count("\n")
    assert lines <= MAX_MODULE_LINES, f"{MODULES[module]}: {lines} lines"


def test_the_checker_sees_a_forbidden_arrow(tmp_path: Path) -> None:
    """The rules bite: a control module that imports the CLI is reported."""
    assert room_of("hil.control.loop") == "control"
    assert HIL_ROOMS.index("cli") > HIL_ROOMS.index("control")
    fake = tmp_path / "fake.py"
    fake.write_text("def f():\n    from hil.cli.app import cli\n    import sim_backend.physics\n")
    found = set(imports_of("hil.control.fake", fake))
    assert (2, "hil.cli.app") in found and (3, "sim_backend.physics") in found


def test_every_dataclass_has_a_docstring_of_its_own() -> None:
    """Without one, ``dataclass`` makes one from ``inspect.signature`` of the class when
    it is created, at import: ~0.3 M instructions each at every start (issue #24)."""
    missing = []
    for name, path in sorted(MODULES.items()):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.ClassDef) or ast.get_docstring(node) is not None:
                continue
            for deco in node.decorator_list:
                target = deco.func if isinstance(deco, ast.Call) else deco
                if ast.unparse(target).rpartition(".")[2] == "dataclass":
                    missing.append(f"{name}.{node.name}")
    assert not missing, f"dataclasses without a docstring: {missing}"

"""Where controllers come from: names, ``FILE.py:Class`` and ``package.module:Class``.

A controller is named on ``hil run --controller``, ``hil replay --controller``, a
campaign's ``[base] controller`` or the rig file's ``[controller] name`` in one of three
ways (:func:`resolve`):

* a **name**: an entry point of the group :data:`GROUP` (``hil.controllers``) of any
  installed distribution, hil's own built-in ``lqr`` and ``pidnnc`` among them
  (pyproject.toml registers them; :data:`BUILTIN` holds the same two, so that a source
  tree whose package metadata is stale still has them);
* ``FILE.py:Class``: a Python file, loaded from its path (relative to the directory of
  what named it: the current directory, the rig file's, the campaign file's);
* ``package.module:Class``: an importable module.

``Class`` is the *factory*: a class (or function) called as ``factory(model, settings)``
(:mod:`hil.control.controllers.plugin`). A file or module that fails to import, or a
name that is not there, is a :class:`~hil.errors.ConfigError` of one line (exit 2).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from hil.errors import ConfigError
from hil.provenance import entry_points
from hil.rig.specs import suggest

__all__ = ["BUILTIN", "GROUP", "Entry", "Resolved", "installed", "resolve"]

log = logging.getLogger(__name__)

#: The entry-point group of controllers.
GROUP: Final = "hil.controllers"

#: hil's own controllers, as pyproject.toml's ``[project.entry-points."hil.controllers"]``
#: registers them (tests/hil/control/test_plugins.py keeps the two equal).
BUILTIN: Final = {
    "lqr": "hil.control.controllers.builtin:lqr",
    "pidnnc": "hil.control.controllers.builtin:pidnnc",
}


@dataclass(frozen=True)
class Entry:
    """A controller installed under a name.

    Attributes:
        name: the entry point's name (what ``--controller`` takes).
        ref: ``package.module:attr``.
        origin: the distribution that registers it (``hil`` for the built-ins).
    """

    name: str
    ref: str
    origin: str


@dataclass(frozen=True)
class Resolved:
    """A controller reference, loaded.

    Attributes:
        factory: the class or function named.
        ref: how to find it again, absolute (a file's resolved path), as logged.
        name: the registered name, if it was named by one (else None).
        sha256: a file's SHA-256 (hex), for a ``FILE.py`` reference (else None).
        builtin: one of :data:`BUILTIN`.
    """

    factory: Any
    ref: str
    name: str | None = None
    sha256: str | None = None
    builtin: bool = False


def installed() -> dict[str, Entry]:
    """Every controller installed under a name, by name (the built-ins first)."""
    out = {name: Entry(name, ref, "hil") for name, ref in BUILTIN.items()}
    try:
        eps = entry_points(GROUP)  # importlib.metadata's, kept while the path is unchanged
    except Exception as err:  # a broken distribution must not stop hil: say so, go on
        log.warning("reading the %s entry points: %s", GROUP, err)
        return out
    for name, value, origin in eps:
        if name in out and out[name].ref != value:
            log.warning(
                "controller %r: %s (%s) replaces %s (%s)",
                name,
                value,
                origin,
                out[name].ref,
                out[name].origin,
            )
        out[name] = Entry(name, value, "hil" if name in BUILTIN else origin)
    return out


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    lineno = getattr(err, "lineno", None)
    where = f" (line {lineno})" if isinstance(err, SyntaxError) and lineno else ""
    return f"{type(err).__name__}: {text}{where}" if text else type(err).__name__


def _attr(obj: Any, dotted: str, label: str, where: str) -> Any:
    for part in dotted.split("."):
        if not hasattr(obj, part):
            names = [n for n in dir(obj) if not n.startswith("_")]
            raise ConfigError(f"{where}: {label} has no {part!r}{suggest(part, names)}")
        obj = getattr(obj, part)
    return obj


def _load_file(path: Path, attr: str, where: str) -> Resolved:
    if not path.is_file():
        raise ConfigError(f"{where}: no such file {path}")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"{where}: cannot read {path}: {err.strerror}") from err
    sha = hashlib.sha256(data).hexdigest()
    # One module per file and content: a dataclass in it needs its module in sys.modules,
    # and a changed file (a replay after an edit) is a new module, not the old one.
    mod_name = f"hil_controller_{path.stem.replace('-', '_')}_{sha[:12]}"
    module = sys.modules.get(mod_name)
    if module is None:
        spec = importlib.util.spec_from_file_location(mod_name, path)
        if spec is None or spec.loader is None:
            raise ConfigError(f"{where}: cannot load {path} as a Python module")
        module = importlib.util.module_from_spec(spec)
        sys.modules[mod_name] = module
        try:
            spec.loader.exec_module(module)
        except Exception as err:  # whatever the user's file raises: one line, exit 2
            del sys.modules[mod_name]
            raise ConfigError(f"{where}: cannot import {path}: {_one_line(err)}") from err
    factory = _attr(module, attr, str(path), where)
    return Resolved(factory, f"{path}:{attr}", sha256=sha)


def _load_module(module_name: str, attr: str, where: str, name: str | None) -> Resolved:
    try:
        module = importlib.import_module(module_name)
    except Exception as err:  # ImportError, or what the module raises while importing
        raise ConfigError(f"{where}: cannot import {module_name}: {_one_line(err)}") from err
    factory = _attr(module, attr, module_name, where)
    ref = f"{module_name}:{attr}"
    builtin = name is not None and BUILTIN.get(name) == ref
    return Resolved(factory, ref, name=name, builtin=builtin)


def resolve(ref: str, *, base_dir: Path | None = None, where: str = "--controller") -> Resolved:
    """Load the controller factory that ``ref`` names (module docstring).

    Args:
        ref: a name, ``FILE.py:Class`` or ``package.module:Class``.
        base_dir: what a relative ``FILE.py`` is relative to (default: the current
            directory).
        where: what named it, for the message (``--controller``, ``[controller] name``).

    Raises:
        ConfigError: unknown name, no such file, a file or module that fails to import,
            or no such attribute in it.
    """
    text = ref.strip()
    if not text:
        raise ConfigError(f"{where}: empty controller name")
    entries = installed()
    if text in entries:
        module_name, _, attr = entries[text].ref.partition(":")
        return _load_module(module_name, attr or text, where, text)
    left, sep, attr = text.rpartition(":")
    if not sep or not left or not attr:
        raise ConfigError(
            f"{where}: unknown controller {text!r}{suggest(text, entries)}; choose one of "
            f"{', '.join(entries)}, or give FILE.py:Class or package.module:Class"
        )
    if left.endswith(".py") or "/" in left or "\\" in left:
        path = Path(left).expanduser()
        if not path.is_absolute():
            path = (base_dir or Path.cwd()) / path
        return _load_file(path.resolve(), attr, where)
    return _load_module(left, attr, where, None)

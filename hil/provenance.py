"""Where a run came from: library versions and the git revision (for log metadata).

Kept free of heavy imports so that ``hil sim`` starts fast. The library versions and the
controllers' entry points are importlib.metadata's answers, kept twice:

* for the process, while the path's directories keep their mtimes (:func:`_path_key`):
  a campaign asks every run;
* on disk, for the next process on the same path (``provenance-*.json`` in hil's cache
  directory, :func:`firmware_protocol.c_build.cache_dir`: ``$HIL_CACHE_DIR``, else
  ``$XDG_CACHE_HOME/hil``, else ``~/.cache/hil``; ``HIL_CACHE_DIR=off``: not kept),
  while the distributions on the path are the same (:func:`_distributions_key`: each
  ``*.dist-info`` and ``*.egg-info`` by name and mtime). importlib.metadata's import
  (email, zipfile, tempfile, csv) and its scan of every installed distribution are
  ~70 M of the ~960 M instructions of a 1-cycle ``hil run`` (docs/benchmark.md).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from firmware_protocol import c_build

DISTRIBUTIONS = ("hil", "python-can", "pyserial", "mcap", "numpy", "control", "click")

#: What importlib.metadata answered, by the path it looked along (see :func:`_path_key`).
_CACHE: dict[tuple[str, tuple[tuple[str, int], ...]], Any] = {}
#: Bump when the stored file's layout changes.
_STORE_FORMAT = 1


def _path_key() -> tuple[tuple[str, int], ...]:
    """``sys.path`` with each entry's mtime: installing or removing a distribution adds
    or removes a ``*.dist-info`` directory, which changes its parent's mtime (the same
    test importlib.metadata makes before it lists a directory again)."""
    out = []
    for entry in sys.path:
        try:
            out.append((entry, os.stat(entry or ".").st_mtime_ns))
        except OSError:
            out.append((entry, -1))
    return tuple(out)


def _distributions_key() -> list[Any] | None:
    """What importlib.metadata's answers depend on: for each entry of ``sys.path``, the
    names and mtimes of its ``*.dist-info`` and ``*.egg-info`` entries (where it looks
    for distributions; installing, upgrading or removing one adds or removes such a
    directory, and writes its files, which changes its mtime), a file entry (a zip) by
    mtime and size. None when another finder than the path's answers for distributions
    (its answers could change with nothing of this): then nothing is stored."""
    from importlib.machinery import PathFinder

    for finder in sys.meta_path:
        if finder is not PathFinder and hasattr(finder, "find_distributions"):
            return None
    key: list[Any] = [sys.version]
    for entry in sys.path:
        where = entry or "."
        try:
            with os.scandir(where) as it:
                infos = sorted(  # lists, not tuples: the key is compared with its JSON
                    [e.name, e.stat().st_mtime_ns]
                    for e in it
                    if e.name.lower().endswith((".dist-info", "egg-info"))
                )
            key.append([entry, infos])
        except NotADirectoryError:
            st = os.stat(where)
            key.append([entry, st.st_mtime_ns, st.st_size])
        except OSError:
            key.append([entry, None])
    return key


def _kept_distributions_key() -> list[Any] | None:
    """:func:`_distributions_key`, made once while the path's directories keep their
    mtimes (:func:`_path_key`, the test the process's own answers make): the versions and
    the entry points ask for it one after the other, and each scan stats every
    ``*.dist-info`` on the path (~170 here)."""
    key = ("distributions", _path_key())
    if key not in _CACHE:
        _CACHE[key] = _distributions_key()
    kept: list[Any] | None = _CACHE[key]
    return kept


def _store_file() -> Path | None:
    """This path's file of stored answers, None when the cache is off."""
    where = c_build.cache_dir(off_ok=True)
    if where is None:
        return None
    name = hashlib.sha256(json.dumps([sys.executable, sys.path]).encode()).hexdigest()[:16]
    return where / f"provenance-{name}.json"


def _stored(name: str, ask: Callable[[], Any]) -> Any:
    """The stored answer ``name`` for these distributions, else ``ask()``'s (then stored).
    An unreadable, foreign or stale file is not an error (nor one that cannot be written):
    importlib.metadata is asked."""
    path = _store_file()
    key = _kept_distributions_key() if path is not None else None
    if path is None or key is None:
        return ask()
    doc: dict[str, Any] = {}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        pass
    if not isinstance(doc, dict) or doc.get("format") != _STORE_FORMAT or doc.get("key") != key:
        doc = {"format": _STORE_FORMAT, "key": key}
    if name in doc:
        return doc[name]
    doc[name] = answer = ask()
    c_build.replace_file(path, json.dumps(doc))
    return answer


def _ask_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for dist in DISTRIBUTIONS:
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "not installed"
    return out


def versions() -> dict[str, str]:
    """Versions of Python and of the libraries a run depends on (importlib.metadata's,
    kept for the process while the path's directories are unchanged, and on disk while
    the path's distributions are: see the module's docstring)."""
    key = ("versions", _path_key())
    cached = _CACHE.get(key)
    if cached is None:
        cached = dict(_stored("versions", _ask_versions))
        _CACHE[key] = cached
    return dict(cached)


def entry_points(group: str) -> list[tuple[str, str, str]]:
    """``(name, value, distribution name)`` of the installed entry points in ``group``,
    in importlib.metadata's order (its answer kept as :func:`versions` keeps its own: a
    campaign resolves its controller every run, ~17 ms a look-up on this VM).

    Raises:
        Exception: what importlib.metadata raises for a broken distribution.
    """
    key = (f"entry_points:{group}", _path_key())
    cached = _CACHE.get(key)
    if cached is None:

        def ask() -> list[list[str]]:
            from importlib import metadata

            return [
                [ep.name, ep.value, str(getattr(ep.dist, "name", "?"))]
                for ep in metadata.entry_points(group=group)
            ]

        cached = [(n, v, d) for n, v, d in _stored(f"entry_points:{group}", ask)]
        _CACHE[key] = cached
    return list(cached)


_DESCRIBE = ("--always", "--dirty", "--abbrev=40", "--exclude=*")


def git_revision(where: Path | None = None) -> str | None:
    """The git revision of the source tree hil runs from (or of ``where``), or None
    outside a checkout.

    The full commit hash, with ``-dirty`` appended when tracked files differ from that
    commit (``git describe --dirty``): a run of modified code must not claim a commit's
    name.

    hil's own tree (``where`` None) is asked once per process, at the first call, and
    that answer is kept, the ``-dirty`` flag with it: the code a process runs is the code
    it imported, which a later commit or edit of the files does not change (a module
    first imported after such an edit would not be described by it; a run imports its
    modules before it asks). So a campaign of many runs in one process starts ``git``
    once, not once a run (a fork and ~15-20 ms of wall time each). Another tree
    (``where`` given) is asked at every call.
    """
    return _describe(where) if where is not None else _own_revision()


@functools.cache
def _own_revision() -> str | None:
    """hil's own tree's revision, asked once per process (:func:`git_revision`)."""
    return _describe(Path(__file__).resolve().parent)


def _describe(here: Path) -> str | None:
    """``git describe`` of the tree at ``here``; None outside a checkout or without git."""
    try:
        res = subprocess.run(
            # --exclude='*': no tag names, the commit hash always (--abbrev=40: in full).
            ["git", "-C", str(here), "describe", *_DESCRIBE],
            capture_output=True,
            text=True,
            timeout=2,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    rev = res.stdout.strip()
    return rev if res.returncode == 0 and rev else None

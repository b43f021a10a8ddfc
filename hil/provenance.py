"""Where a run came from: library versions and the git revision (for log metadata).

Kept free of heavy imports so that ``hil sim`` starts fast.
"""

from __future__ import annotations

import os
import re
import stat
import subprocess
import sys
from collections.abc import Callable
from importlib.machinery import PathFinder
from pathlib import Path
from typing import Any

DISTRIBUTIONS = ("hil", "python-can", "pyserial", "mcap", "numpy", "control", "click")


def versions() -> dict[str, str]:
    """Versions of Python and of the libraries a run depends on."""
    out = {"python": sys.version.split()[0]}
    found = metadata_dirs()
    for dist in DISTRIBUTIONS:
        got = None if found is None else _version_in(found, dist)
        out[dist] = got if got is not None else _metadata_version(dist)
    return out


# importlib.metadata costs ~50 ms of imports (email, zipfile, csv), a tenth of a lockstep
# run's start-up (issue #24), for a few files that every installer writes alike: the
# distributions' ``*.dist-info`` / ``*.egg-info`` directories on sys.path. They are read
# here as importlib.metadata finds them (its MetadataPathFinder: the path's directories
# in order, a distribution's name from its directory's); wherever that could differ (a
# zip or an .egg on the path, another finder of distributions, a file missing) the
# answer is importlib.metadata's own. tests/hil/test_provenance.py compares both.


def _normalize(name: str) -> str:
    """A distribution's name as importlib.metadata compares it (``Prepared.normalize``)."""
    return re.sub(r"[-_.]+", "-", name).lower().replace("-", "_")


def metadata_dirs() -> list[tuple[str, str]] | None:
    """``(normalized name, directory)`` of every distribution's metadata on sys.path, in
    the order importlib.metadata finds them; None where only it can say (see above)."""
    if any(
        f is not PathFinder and getattr(f, "find_distributions", None) is not None
        for f in sys.meta_path
    ):
        return None
    out: list[tuple[str, str]] = []
    for entry in sys.path:
        listing = _listing(entry or ".")
        if listing is None:
            return None
        out += listing
    return out


#: A directory's listing of metadata directories, by the directory's mtime (as
#: importlib.metadata caches its look-ups): a campaign resolves its controller every run.
_LISTINGS: dict[str, tuple[int, list[tuple[str, str]]]] = {}
#: A metadata file's parse, by its mtime and size.
_FILES: dict[str, tuple[tuple[int, int], Any]] = {}


def _listing(root: str) -> list[tuple[str, str]] | None:
    try:
        st = os.stat(root)
    except OSError:
        return []  # a path that is not there (python311.zip, a path hook's name)
    if not stat.S_ISDIR(st.st_mode) or root.lower().endswith(".egg"):
        return None  # a zip or an egg: importlib.metadata reads inside it
    cached = _LISTINGS.get(root)
    if cached is not None and cached[0] == st.st_mtime_ns:
        return cached[1]
    try:
        children = os.listdir(root)
    except OSError:
        return None
    here: dict[str, list[str]] = {}  # a directory's, by name: importlib.metadata's order
    for child in children:
        low = child.lower()
        if low.endswith((".dist-info", ".egg-info")):
            name = low.rpartition(".")[0].partition("-")[0]
            here.setdefault(_normalize(name), []).append(os.path.join(root, child))
    listing = [(name, where) for name, wheres in here.items() for where in wheres]
    _LISTINGS[root] = (st.st_mtime_ns, listing)
    return listing


def _parsed(path: str, parse: Callable[[str], Any]) -> Any:
    """``parse(text)`` of the file at ``path`` (cached by its mtime and size); raises
    OSError as reading it does."""
    st = os.stat(path)
    key = (st.st_mtime_ns, st.st_size)
    cached = _FILES.get(path)
    if cached is not None and cached[0] == key:
        return cached[1]
    with open(path, encoding="utf-8") as f:
        value = parse(f.read())
    _FILES[path] = (key, value)
    return value


def _header_lines(text: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            break
        key, sep, value = line.partition(":")
        if sep and not line[0].isspace():
            out.setdefault(key.strip().lower(), value.strip())
    return out


def _headers(where: str) -> dict[str, str] | None:
    """The metadata's headers (the lines before the first empty one), lower-case keys;
    None: no METADATA / PKG-INFO file."""
    for name in ("METADATA", "PKG-INFO"):
        try:
            headers: dict[str, str] = _parsed(os.path.join(where, name), _header_lines)
        except OSError:
            continue
        return headers
    return None


def _version_in(found: list[tuple[str, str]], dist: str) -> str | None:
    """The version of ``dist`` from ``found``; "not installed" when it is not there; None
    when its metadata has no readable version (importlib.metadata then answers)."""
    want = _normalize(dist)
    for name, where in found:
        if name == want:
            headers = _headers(where)
            return None if headers is None else headers.get("version")
    return "not installed"


def _metadata_version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "not installed"


def entry_points(group: str) -> list[tuple[str, str, str]] | None:
    """``(name, value, distribution name)`` of the entry points in ``group`` of every
    installed distribution (the first of each name on the path), in importlib.metadata's
    order; None where only importlib.metadata can say."""
    found = metadata_dirs()
    if found is None:
        return None
    out: list[tuple[str, str, str]] = []
    seen: set[str] = set()
    for name, where in found:
        if name in seen:
            continue
        seen.add(name)
        try:
            sections = _parsed(os.path.join(where, "entry_points.txt"), _sections)
        except FileNotFoundError:
            continue
        except OSError:
            return None
        if sections is None:
            return None  # not the format importlib.metadata reads
        pairs = sections.get(group)
        if pairs:
            headers = _headers(where)
            if headers is None or "name" not in headers:
                return None
            out += [(key, value, headers["name"]) for key, value in pairs]
    return out


def _sections(text: str) -> dict[str, list[tuple[str, str]]] | None:
    """An entry_points.txt's ``{group: [(name, value), ...]}`` as importlib.metadata
    reads it (its ``Sectioned``: stripped lines, ``#`` comments), None: a line it fails on."""
    out: dict[str, list[tuple[str, str]]] = {}
    section = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line.strip("[]")
            continue
        if section is None:
            continue  # (before any section: importlib.metadata skips it)
        key, sep, value = line.partition("=")
        if not sep:
            return None
        out.setdefault(section, []).append((key.strip(), value.strip()))
    return out


_DESCRIBE = ("--always", "--dirty", "--abbrev=40", "--exclude=*")


def git_revision(where: Path | None = None) -> str | None:
    """The git revision of the source tree hil runs from (or of ``where``), or None
    outside a checkout.

    The full commit hash, with ``-dirty`` appended when tracked files differ from that
    commit (``git describe --dirty``): a run of modified code must not claim a commit's
    name.
    """
    here = where if where is not None else Path(__file__).resolve().parent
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

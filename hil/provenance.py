"""Where a run came from: library versions and the git revision (for log metadata).

Kept free of heavy imports so that ``hil sim`` starts fast.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

DISTRIBUTIONS = ("hil", "python-can", "pyserial", "mcap", "numpy", "control", "click")

#: What importlib.metadata answered, by the path it looked along (see :func:`_path_key`).
_CACHE: dict[tuple[str, tuple[tuple[str, int], ...]], Any] = {}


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


def versions() -> dict[str, str]:
    """Versions of Python and of the libraries a run depends on (importlib.metadata's,
    kept for the process while the path's directories are unchanged: a campaign asks
    every run)."""
    key = ("versions", _path_key())
    cached = _CACHE.get(key)
    if cached is None:
        from importlib.metadata import PackageNotFoundError, version

        cached = {"python": sys.version.split()[0]}
        for dist in DISTRIBUTIONS:
            try:
                cached[dist] = version(dist)
            except PackageNotFoundError:
                cached[dist] = "not installed"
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
        from importlib import metadata

        cached = [
            (ep.name, ep.value, str(getattr(ep.dist, "name", "?")))
            for ep in metadata.entry_points(group=group)
        ]
        _CACHE[key] = cached
    return list(cached)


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

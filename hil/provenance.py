"""Where a run came from: library versions and the git revision (for log metadata).

Kept free of heavy imports so that ``hil sim`` starts fast.
"""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

DISTRIBUTIONS = ("hil", "python-can", "pyserial", "mcap", "numpy", "control", "click")


def versions() -> dict[str, str]:
    """Versions of Python and of the libraries a run depends on."""
    out = {"python": sys.version.split()[0]}
    for dist in DISTRIBUTIONS:
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "not installed"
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

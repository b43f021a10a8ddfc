"""An on-disk cache of LQR designs, so that a run need not import python-control.

Importing python-control pulls in scipy.signal and matplotlib.pyplot (about 1 s of a
``hil run`` that otherwise starts in a few hundred ms), and a rig file's design is the
same every time. :func:`load` and :func:`store` keep each design computed by
:func:`hil.control.controllers.lqr.design_lqr` in one small JSON file, named by a SHA-256
of everything the result depends on: the exact inputs (A, B, Q, R, T as IEEE doubles)
and the versions of python-control, scipy and numpy.

A cached design is *checked* before it is used, with numpy alone:

* its recorded inputs equal the asked ones bit for bit;
* its ``Ad``, ``Bd`` are the zero-order hold of ``A``, ``B`` at ``T`` (a Taylor series
  of the matrix exponential, to a relative 1e-9);
* ``K`` and the Riccati solution ``S`` satisfy the discrete Riccati equation and
  ``K = (R + Bd' S Bd)^-1 Bd' S Ad``, and the eigenvalues are those of ``Ad - Bd K``
  (relative 1e-8).

An entry that fails any check, cannot be read or parsed, is ignored (and overwritten by
the fresh design): the cache can only save time, never change a result. The values used
are the stored ones, which are exactly what python-control computed (JSON keeps every
double exactly), so a cached run is bit-identical to an uncached one.

Where: ``$HIL_CACHE_DIR``, else ``$XDG_CACHE_HOME/hil``, else ``~/.cache/hil``;
``HIL_CACHE_DIR=off`` disables the cache. A directory that cannot be written is not an
error (the design is just not kept).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import struct
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from firmware_protocol import c_build

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

__all__ = ["CacheEntry", "cache_dir", "cache_key", "load", "store"]

log = logging.getLogger(__name__)

#: Bump when the entry format or the computation behind it changes.
FORMAT: Final = 1
_LIBRARIES: Final = ("control", "scipy", "numpy")
_ZOH_RTOL: Final = 1e-9
_RICCATI_RTOL: Final = 1e-8

CacheEntry = dict[str, Any]
"""A design as stored: ``K``, ``Ad``, ``Bd``, ``S`` (nested lists), ``eigenvalues``
(``[[re, im], ...]``)."""


def cache_dir() -> Path | None:
    """The cache directory (not created here), None when disabled by ``HIL_CACHE_DIR=off``
    (:func:`firmware_protocol.c_build.cache_dir`, where every cache of hil finds it)."""
    return c_build.cache_dir(off_ok=True)


@lru_cache(maxsize=1)
def _library_versions() -> dict[str, str]:
    # Asked once per process: each look-up scans the installed distributions (~3 ms).
    # (importlib.metadata, ~50 ms of imports, only for a design that is not committed.)
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for dist in _LIBRARIES:
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "missing"
    return out


def _inputs(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], q: tuple[float, ...], r: float, t: float
) -> dict[str, Any]:
    return {
        "A": a.tolist(),
        "B": b.tolist(),
        "q_diag": list(q),
        "r": r,
        "period_s": t,
    }


def cache_key(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], q: tuple[float, ...], r: float, t: float
) -> str:
    """SHA-256 (hex) of the inputs' exact doubles, their shapes and the library versions."""
    h = hashlib.sha256()
    h.update(f"hil-lqr-design/{FORMAT}/{a.shape}/{b.shape}/{len(q)}".encode())
    for value in (*a.ravel(), *b.ravel(), *q, r, t):
        h.update(struct.pack("<d", float(value)))
    h.update(json.dumps(_library_versions(), sort_keys=True).encode())
    return h.hexdigest()


def _path(key: str) -> Path | None:
    where = cache_dir()
    return None if where is None else where / f"lqr-{key[:40]}.json"


def _zoh(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], t: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Zero-order hold by the series of ``exp([[A, B], [0, 0]] T)``, scaled and squared."""
    import numpy as np

    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a * t
    big[:n, n:] = b * t
    norm = float(np.max(np.sum(np.abs(big), axis=1)))
    squarings = max(0, math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    x = big / 2.0**squarings
    term = np.eye(n + m)
    total = np.eye(n + m)
    for k in range(1, 30):
        term = term @ x / k
        total = total + term
    for _ in range(squarings):
        total = total @ total
    return total[:n, :n], total[:n, n:]


def _close(x: npt.ArrayLike, y: npt.ArrayLike, rtol: float) -> bool:
    import numpy as np

    xa, ya = np.asarray(x), np.asarray(y)
    if xa.shape != ya.shape or not (np.all(np.isfinite(xa)) and np.all(np.isfinite(ya))):
        return False
    scale = max(float(np.max(np.abs(ya), initial=0.0)), 1e-300)
    return float(np.max(np.abs(xa - ya), initial=0.0)) <= rtol * scale


def _check(
    entry: CacheEntry,
    a: npt.NDArray[np.float64],
    b: npt.NDArray[np.float64],
    q: tuple[float, ...],
    r: float,
    t: float,
) -> bool:
    """Whether ``entry`` is a design of exactly these inputs (see the module docstring)."""
    import numpy as np

    if entry.get("format") != FORMAT or entry.get("inputs") != _inputs(a, b, q, r, t):
        return False
    n = a.shape[0]
    k = np.asarray(entry["K"], dtype=np.float64)
    ad = np.asarray(entry["Ad"], dtype=np.float64)
    bd = np.asarray(entry["Bd"], dtype=np.float64)
    s = np.asarray(entry["S"], dtype=np.float64)
    eig = np.array([complex(re, im) for re, im in entry["eigenvalues"]])
    if k.shape != (1, n) or ad.shape != (n, n) or bd.shape != (n, 1) or s.shape != (n, n):
        return False
    zoh_a, zoh_b = _zoh(a, b, t)
    if not (_close(ad, zoh_a, _ZOH_RTOL) and _close(bd, zoh_b, _ZOH_RTOL)):
        return False
    qm = np.diag(q)
    gram = r + float((bd.T @ s @ bd)[0, 0])
    if not gram > 0.0:
        return False
    k_from_s = (bd.T @ s @ ad) / gram
    residual = ad.T @ s @ ad - s - (ad.T @ s @ bd) @ k_from_s + qm
    if not (_close(k, k_from_s, _RICCATI_RTOL) and _close(residual + s, s, _RICCATI_RTOL)):
        return False
    closed = np.sort_complex(np.linalg.eigvals(ad - bd @ k))
    return eig.shape == (n,) and _close(np.sort_complex(eig), closed, _RICCATI_RTOL)


def load(
    a: npt.NDArray[np.float64],
    b: npt.NDArray[np.float64],
    q: tuple[float, ...],
    r: float,
    t: float,
) -> CacheEntry | None:
    """The cached, checked design of these inputs, or None (absent, unreadable, stale)."""
    import numpy as np

    path = _path(cache_key(a, b, q, r, t))
    if path is None:
        return None
    try:
        entry = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as err:
        log.debug("LQR design cache %s unreadable: %s", path, err)
        return None
    try:
        ok = isinstance(entry, dict) and _check(entry, a, b, q, r, t)
    except (KeyError, TypeError, ValueError, np.linalg.LinAlgError) as err:
        log.debug("LQR design cache %s malformed: %s", path, err)
        ok = False
    if not ok:
        log.info("LQR design cache %s does not check out; designing afresh", path)
        return None
    log.debug("LQR design from the cache %s", path)
    return dict(entry)


def store(
    a: npt.NDArray[np.float64],
    b: npt.NDArray[np.float64],
    q: tuple[float, ...],
    r: float,
    t: float,
    entry: CacheEntry,
) -> Path | None:
    """Keep a freshly computed design (``K``, ``Ad``, ``Bd``, ``S``, ``eigenvalues``);
    returns the file written, None if the cache is off or not writable."""
    path = _path(cache_key(a, b, q, r, t))
    if path is None:
        return None
    record = {
        "format": FORMAT,
        "libraries": _library_versions(),
        "inputs": _inputs(a, b, q, r, t),
        **entry,
    }
    if not c_build.replace_file(path, json.dumps(record, indent=1) + "\n"):
        return None
    return path

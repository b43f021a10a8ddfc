"""Build the C card firmware (``firmware_protocol/c/``) as a host shared library.

The C sources are the card's side of the protocol for a microcontroller; on the host
they are compiled with the system C compiler into a shared library that ctypes loads
(:mod:`sim_backend.c_firmware`, the codec tests). Nothing in :mod:`firmware_protocol`
imports this module: the protocol package works without a compiler.

The library is compiled on first use into a cache directory and named by a hash of the
sources, the compiler and the flags, so an edit of a ``.c`` file (editable installs) is
picked up by the next run, and two processes building at once both end with a complete
file (each compiles to a temporary name, then renames it into place).

Stdlib only.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final, Literal, overload

__all__ = [
    "CACHE_OFF",
    "SOURCES",
    "STRICT_WARNINGS",
    "CBuildError",
    "CCompilerUnavailable",
    "build_shared",
    "cache_dir",
    "find_compiler",
    "replace_file",
    "source_dir",
]

_log = logging.getLogger(__name__)

SOURCES: Final = ("hil_protocol.c", "hil_card.c")
"""The C files of the firmware, in ``firmware_protocol/c/``."""

STRICT_WARNINGS: Final = (
    "-std=c99",
    "-pedantic",
    "-Wall",
    "-Wextra",
    "-Wconversion",
    "-Wsign-conversion",
    "-Wshadow",
    "-Wstrict-prototypes",
    "-Wmissing-prototypes",
)
"""Warnings the sources are kept clean of (CI builds them with ``-Werror``)."""

_COMPILERS: Final = ("cc", "gcc", "clang")


class CCompilerUnavailable(RuntimeError):
    """No C compiler on this machine: the C firmware cannot be built."""


class CBuildError(RuntimeError):
    """The C compiler failed; the message carries its output."""


def source_dir() -> Path:
    """The directory of the C sources (``firmware_protocol/c``)."""
    return Path(__file__).resolve().with_name("c")


def find_compiler() -> list[str] | None:
    """The C compiler command: ``$CC`` (may carry arguments) if set, else the first of
    ``cc``, ``gcc``, ``clang`` on PATH; None if there is none."""
    import shutil  # here, not at import: hil.provenance imports this module for cache_dir

    env = os.environ.get("CC", "").strip()
    if env:
        import shlex

        argv = shlex.split(env)
        path = shutil.which(argv[0])
        return [path, *argv[1:]] if path else None
    for name in _COMPILERS:
        path = shutil.which(name)
        if path:
            return [path]
    return None


#: ``HIL_CACHE_DIR`` values that turn hil's caches off (compared stripped, lower case).
CACHE_OFF: Final = ("", "off", "0", "none")


@overload
def cache_dir() -> Path: ...
@overload
def cache_dir(*, off_ok: Literal[False]) -> Path: ...
@overload
def cache_dir(*, off_ok: bool) -> Path | None: ...
def cache_dir(*, off_ok: bool = False) -> Path | None:
    """hil's cache directory (not created here), the one place every cache finds it:
    ``$HIL_CACHE_DIR``, else ``$XDG_CACHE_HOME/hil``, else ``~/.cache/hil``.

    ``HIL_CACHE_DIR=off`` (or empty, ``0``, ``none``: :data:`CACHE_OFF`) turns the caches
    off: ``off_ok`` callers, whose cache only saves time (the LQR designs, the provenance
    store), get None and keep nothing. The built libraries (the C firmware, the compiled
    sim, the PIL card) must be written somewhere to be loaded at all: without ``off_ok``
    the switch is not theirs, and they get the directory as if it were unset.
    """
    explicit = os.environ.get("HIL_CACHE_DIR")
    if explicit is not None and explicit.strip().lower() not in CACHE_OFF:
        return Path(explicit)
    if explicit is not None and off_ok:
        return None
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path(os.path.expanduser("~")) / ".cache"
    return base / "hil"


def replace_file(path: Path, text: str) -> bool:
    """Write ``text`` (UTF-8) to ``path`` whole or not at all: to a temporary file beside
    it, then :func:`os.replace`, so that a process reading ``path`` meanwhile sees the old
    file or the whole new one. The caches' one way to write their files (the LQR designs,
    the provenance store, the rig documents, the build memos); the parent directory is
    made if missing. Returns False, having left nothing behind, where it cannot be written
    (read-only, full, a regular file in the path): a cache only saves time.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as err:
        _log.debug("cache file %s not written: %s", path, err)
        with contextlib.suppress(OSError):  # none made, or not a directory
            tmp.unlink()
        return False
    return True


def _suffix() -> str:
    if sys.platform == "darwin":
        return ".dylib"
    if sys.platform == "win32":
        return ".dll"
    return ".so"


def build_shared(
    out_dir: Path | None = None,
    *,
    sources: Sequence[str] = SOURCES,
    extra_flags: Sequence[str] = (),
    werror: bool = False,
    extra_sources: Sequence[Path] = (),
    libraries: Sequence[str] = (),
    prefix: str = "libhilcard",
    what: str = "--firmware c",
) -> Path:
    """Compile the firmware into a shared library (or reuse an identical earlier build).

    Args:
        out_dir: where to put it; None: :func:`cache_dir` (a fresh temporary directory
            if that cannot be created).
        sources: the C files to compile, names in :func:`source_dir` (the codec alone is
            ``("hil_protocol.c",)``).
        extra_flags: more compiler flags (e.g. ``-DHIL_...``).
        werror: turn warnings into errors (the CI check; off for users, so that a new
            compiler's new warning does not stop a run).
        extra_sources: more C files, by path (the simulated card's own, which lives in
            ``sim_backend/c``); their directories and headers join the build and the hash.
        libraries: libraries to link (``-l``), e.g. ``("m",)``.
        prefix: the library's file name before the hash.
        what: what needs the compiler, for the error message.

    Returns:
        The library's path.

    Raises:
        CCompilerUnavailable: no C compiler (``--firmware c needs a C compiler``).
        CBuildError: the compiler failed.
    """
    # tempfile and shlex are imported below, where a library is built: a run whose
    # library is built already needs neither (tempfile brings random and its hashes)
    target_dir = out_dir if out_dir is not None else cache_dir()
    inputs = _inputs_key(target_dir, sources, extra_flags, werror, extra_sources, libraries)
    memo = _memo_file(target_dir, prefix)
    known = _memo_lookup(memo, inputs, target_dir)
    if known is not None:
        return known
    cc = find_compiler()
    if cc is None:
        raise CCompilerUnavailable(
            f"{what} needs a C compiler (none of $CC, cc, gcc, clang found on PATH)"
        )
    src = source_dir()
    flags = [*STRICT_WARNINGS, "-O2", "-fPIC", "-shared", *extra_flags]
    if werror:
        flags.append("-Werror")
    digest = hashlib.sha256()
    headers = sorted(p.name for p in src.glob("*.h"))
    for name in (*sources, *headers):
        digest.update(name.encode())
        digest.update((src / name).read_bytes())
    extra = [Path(p) for p in extra_sources]
    extra_dirs = sorted({str(p.parent) for p in extra})
    for path in (*extra, *sorted(q for d in extra_dirs for q in Path(d).glob("*.h"))):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    links = [f"-l{lib}" for lib in libraries]
    digest.update("\0".join([*cc, *flags, *links]).encode())
    name = f"{prefix}-{digest.hexdigest()[:16]}{_suffix()}"

    try:
        target_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        if out_dir is not None:
            raise
        _log.warning("cannot create %s (%s): building in a temporary directory", target_dir, err)
        import tempfile

        target_dir = Path(tempfile.mkdtemp(prefix="hil-cfirmware-"))
        memo = None  # a directory of this process only
    target = target_dir / name
    if target.is_file():
        _memo_store(memo, inputs, name)
        return target
    import shlex
    import tempfile

    fd, tmp_name = tempfile.mkstemp(prefix=f".{name}.", dir=target_dir)
    os.close(fd)
    tmp = Path(tmp_name)
    includes = ["-I", str(src)] + [arg for d in extra_dirs for arg in ("-I", d)]
    cmd = [
        *cc,
        *flags,
        *includes,
        *(str(src / s) for s in sources),
        *(str(p) for p in extra),
        "-o",
        str(tmp),
        *links,
    ]
    _log.info("building the C firmware: %s", shlex.join(cmd))
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise CBuildError(
                f"building the C firmware failed (exit {proc.returncode}): "
                f"{shlex.join(cmd)}\n{proc.stdout}{proc.stderr}".rstrip()
            )
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    _memo_store(memo, inputs, name)
    return target


# --- the last build's inputs, by stat, for the next process ----------------------------
#
# Finding the compiler (shutil, ~6 M instructions to import) and hashing the sources
# cost a process ~13 M instructions before it can load a library that is built already.
# hil's cache directory keeps, for each directory and prefix, what its last build was
# made from by name, size and mtime: the sources and headers, this module, the flags, the
# compiler's variables and the mtimes of PATH's directories (where a compiler appears or
# goes). While all of that is unchanged, the name that hashing would give is the one
# kept; anything else, or HIL_CACHE_DIR=off, hashes as before.

_MEMO_FORMAT: Final = 1


def _stat(path: Path | str) -> list[Any]:
    try:
        st = os.stat(path)
    except OSError:
        return [str(path), None]
    return [str(path), st.st_size, st.st_mtime_ns]


def _inputs_key(
    target_dir: Path,
    sources: Sequence[str],
    extra_flags: Sequence[str],
    werror: bool,
    extra_sources: Sequence[Path],
    libraries: Sequence[str],
) -> list[Any]:
    src = source_dir()
    dirs = [src, *sorted({Path(p).parent for p in extra_sources})]
    files = [src / name for name in sources] + [Path(p) for p in extra_sources]
    for where in dirs:
        try:
            with os.scandir(where) as it:
                files += sorted(Path(e.path) for e in it if e.name.endswith(".h"))
        except OSError:
            pass
    watched: list[Path | str] = [*dirs, *os.environ.get("PATH", "").split(os.pathsep)]
    cc = os.environ.get("CC", "").split()
    if cc and os.sep in cc[0]:
        watched.append(cc[0])  # a compiler named by its path, wherever it is
    env = [os.environ.get(v) for v in ("CC", "PATH", "HIL_CACHE_DIR", "XDG_CACHE_HOME")]
    return [
        _MEMO_FORMAT,
        sys.platform,
        str(target_dir),
        [*STRICT_WARNINGS, *extra_flags, "-Werror" if werror else ""],
        list(libraries),
        env,
        [_stat(d) for d in watched if d],
        [_stat(f) for f in (*files, Path(__file__))],
    ]


def _memo_file(target_dir: Path, prefix: str) -> Path | None:
    """Where the last build of ``prefix`` into ``target_dir`` is kept: in hil's cache
    directory (not beside the libraries: a directory given to build into holds only
    them), None when the caches are off."""
    root = cache_dir(off_ok=True)
    if root is None:
        return None
    where = hashlib.sha256(str(target_dir).encode()).hexdigest()[:16]
    return root / f"build-{prefix}-{where}.json"


def _memo_lookup(memo: Path | None, inputs: list[Any], target_dir: Path) -> Path | None:
    if memo is None:
        return None
    import json

    try:
        entry = json.loads(memo.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(entry, dict) or entry.get("inputs") != inputs:
        return None
    name = entry.get("library")
    if not isinstance(name, str) or "/" in name or os.sep in name:
        return None
    target = target_dir / name
    return target if target.is_file() else None


def _memo_store(memo: Path | None, inputs: list[Any], name: str) -> None:
    if memo is None:
        return
    import json

    replace_file(memo, json.dumps({"inputs": inputs, "library": name}))

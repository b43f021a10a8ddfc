"""hil.provenance: the git revision a log names, dirty trees included."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from hil.provenance import git_revision, versions

needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _git(repo: Path, *args: str) -> str:
    res = subprocess.run(
        ["git", "-C", str(repo), *args], capture_output=True, text=True, check=True
    )
    return res.stdout.strip()


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "config", "user.email", "t@example.org")
    _git(tmp_path, "config", "user.name", "t")
    (tmp_path / "a.txt").write_text("one\n")
    _git(tmp_path, "add", "a.txt")
    _git(tmp_path, "commit", "-q", "-m", "one")
    _git(tmp_path, "tag", "v1")  # a tag must not replace the hash
    return tmp_path


@needs_git
def test_a_clean_tree_is_named_by_its_full_commit_hash(repo: Path) -> None:
    assert git_revision(repo) == _git(repo, "rev-parse", "HEAD")


@needs_git
def test_a_modified_tracked_file_marks_the_revision_dirty(repo: Path) -> None:
    head = _git(repo, "rev-parse", "HEAD")
    (repo / "a.txt").write_text("two\n")
    assert git_revision(repo) == f"{head}-dirty"
    (repo / "a.txt").write_text("one\n")  # the same content again: clean
    assert git_revision(repo) == head


@needs_git
def test_an_untracked_file_leaves_the_revision_clean(repo: Path) -> None:
    (repo / "notes.txt").write_text("scratch\n")
    assert git_revision(repo) == _git(repo, "rev-parse", "HEAD")


def test_outside_a_checkout_there_is_no_revision(tmp_path: Path) -> None:
    assert git_revision(tmp_path) is None


def test_versions_name_python_and_every_library() -> None:
    out = versions()
    assert out["python"].count(".") == 2
    assert {"hil", "python-can", "numpy", "control", "mcap", "click"} <= out.keys()


# --- the dist-info read without importlib.metadata (issue #24's lazy start) ---------------

# In a fresh interpreter, as a run has it: in this test session other tests import
# importlib_metadata (the backport, which adds its own finder: hil.provenance then leaves
# everything to importlib.metadata) and change the path and the current directory, whose
# listings importlib.metadata caches.
_COMPARE = r"""
import json, sys
from importlib import metadata
from pathlib import Path
from hil import provenance
from hil.control.controllers.registry import installed

def theirs(group):
    return [(ep.name, ep.value, str(getattr(ep.dist, "name", "?")))
            for ep in metadata.entry_points(group=group)]

found = provenance.metadata_dirs()
assert found is not None, "this venv is read directly"
got = provenance.versions()
for dist in provenance.DISTRIBUTIONS:
    assert got[dist] == provenance._metadata_version(dist), dist
for dist in metadata.distributions():
    name = dist.metadata["Name"]
    for spelling in (name, name.upper(), name.replace("-", "_"), name.replace("_", ".")):
        assert provenance._version_in(found, spelling) == metadata.version(name), spelling
assert provenance._version_in(found, "no-such-distribution-here") == "not installed"
for group in ("hil.controllers", "console_scripts"):
    assert provenance.entry_points(group) == theirs(group), group

extra = Path(sys.argv[1])
info = extra / "Extra_Controllers-1.2.dist-info"
info.mkdir()
(info / "METADATA").write_text("Metadata-Version: 2.1\nName: extra-controllers\nVersion: 1.2\n")
(info / "entry_points.txt").write_text(
    "# a comment\n[hil.controllers]\nswing = extra.mod:Swing\n\n[other]\nx = y:z\n"
)
sys.path.insert(0, str(extra))
assert provenance.entry_points("hil.controllers") == theirs("hil.controllers")
entry = installed()["swing"]
assert (entry.ref, entry.origin) == ("extra.mod:Swing", "extra-controllers"), entry

archive = extra / "extra.zip"
archive.write_bytes(b"PK\x05\x06" + b"\0" * 18)  # an empty zip
sys.path.insert(0, str(archive))
assert provenance.metadata_dirs() is None and provenance.entry_points("hil.controllers") is None
assert provenance.versions()["hil"] not in ("", "not installed")
print("ok")
"""


def test_the_dist_info_read_is_importlib_metadatas(tmp_path: Path) -> None:
    import sys

    proc = subprocess.run(
        [sys.executable, "-c", _COMPARE, str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stdout + proc.stderr

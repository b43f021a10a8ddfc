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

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


# --- importlib.metadata's answers kept while the path is unchanged (issue #24) ---------


def test_entry_points_are_importlib_metadatas_and_see_a_new_distribution(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The kept answer is importlib.metadata's own; a distribution installed into a
    directory of the path afterwards (a new ``*.dist-info``) is seen at the next call."""
    from importlib import metadata

    from hil import provenance

    def theirs(group: str) -> list[tuple[str, str, str]]:
        return [
            (ep.name, ep.value, str(getattr(ep.dist, "name", "?")))
            for ep in metadata.entry_points(group=group)
        ]

    monkeypatch.syspath_prepend(str(tmp_path))
    for group in ("hil.controllers", "console_scripts"):
        assert provenance.entry_points(group) == theirs(group), group
    before = provenance.entry_points("hil.controllers")
    assert provenance.entry_points("hil.controllers") == before  # kept: no change
    info = tmp_path / "Extra_Controllers-1.2.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: extra-controllers\nVersion: 1.2\n")
    (info / "entry_points.txt").write_text("[hil.controllers]\nswing = extra.mod:Swing\n")
    after = provenance.entry_points("hil.controllers")
    assert ("swing", "extra.mod:Swing", "extra-controllers") in after
    assert after == theirs("hil.controllers")
    assert provenance.versions() == versions()

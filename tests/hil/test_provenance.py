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


def _their_entry_points(group: str) -> list[tuple[str, str, str]]:
    from importlib import metadata

    return [
        (ep.name, ep.value, str(getattr(ep.dist, "name", "?")))
        for ep in metadata.entry_points(group=group)
    ]


def test_versions_are_importlib_metadatas() -> None:
    from importlib import metadata

    from hil.provenance import DISTRIBUTIONS, _metadata_version, metadata_dirs

    assert metadata_dirs() is not None  # this venv is read directly
    got = versions()
    for dist in DISTRIBUTIONS:
        assert got[dist] == _metadata_version(dist), dist
    # and every installed distribution, by each spelling of its name
    from hil.provenance import _version_in

    found = metadata_dirs()
    assert found is not None
    for dist in metadata.distributions():
        name = dist.metadata["Name"]
        for spelling in (name, name.upper(), name.replace("-", "_"), name.replace("_", ".")):
            assert _version_in(found, spelling) == metadata.version(name), spelling
    assert _version_in(found, "no-such-distribution-here") == "not installed"


@pytest.mark.parametrize("group", ["hil.controllers", "console_scripts"])
def test_entry_points_are_importlib_metadatas(group: str) -> None:
    from hil.provenance import entry_points

    assert entry_points(group) == _their_entry_points(group)


def test_a_distribution_added_to_the_path_is_found(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from hil.control.controllers.registry import installed
    from hil.provenance import entry_points

    info = tmp_path / "Extra_Controllers-1.2.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: extra-controllers\nVersion: 1.2\n")
    (info / "entry_points.txt").write_text(
        "# a comment\n[hil.controllers]\nswing = extra.mod:Swing\n\n[other]\nx = y:z\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert entry_points("hil.controllers") == _their_entry_points("hil.controllers")
    entry = installed()["swing"]
    assert (entry.ref, entry.origin) == ("extra.mod:Swing", "extra-controllers")


def test_a_zip_on_the_path_leaves_it_to_importlib_metadata(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from hil.provenance import entry_points, metadata_dirs

    archive = tmp_path / "extra.zip"
    archive.write_bytes(b"PK\x05\x06" + b"\0" * 18)  # an empty zip
    monkeypatch.syspath_prepend(str(archive))
    assert metadata_dirs() is None and entry_points("hil.controllers") is None
    assert versions()["hil"] not in ("", "not installed")

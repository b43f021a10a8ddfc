"""hil.provenance: the git revision a log names, dirty trees included."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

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


# --- ... and on disk for the next process while the path's distributions are the same ---

_ASK = r"""
import json, sys
from hil import provenance
out = {
    "versions": provenance.versions(),
    "eps": provenance.entry_points("hil.controllers"),
    "asked": "importlib.metadata" in sys.modules,
}
from importlib import metadata
out["theirs"] = [
    [ep.name, ep.value, ep.dist.name] for ep in metadata.entry_points(group="hil.controllers")
]
out["their_versions"] = {d: metadata.version(d) for d in ("hil", "click")}
print(json.dumps(out))
"""


def _ask(tmp_path: Path, cache: str, pythonpath: Path | None = None) -> dict[str, Any]:
    env = {**os.environ, "HIL_CACHE_DIR": cache}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    proc = subprocess.run(
        [sys.executable, "-c", _ASK],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    out: dict[str, Any] = json.loads(proc.stdout)
    assert out["eps"] == out["theirs"]  # importlib.metadata's answers, whoever gave them
    for dist, version in out["their_versions"].items():
        assert out["versions"][dist] == version
    return out


def test_the_next_process_takes_the_stored_answers_without_importlib_metadata(
    tmp_path: Path,
) -> None:
    cache = str(tmp_path / "cache")
    first = _ask(tmp_path, cache)
    assert first["asked"] and list((tmp_path / "cache").glob("provenance-*.json"))
    second = _ask(tmp_path, cache)
    assert not second["asked"]  # the stored answers, importlib.metadata not even imported
    assert (second["versions"], second["eps"]) == (first["versions"], first["eps"])
    (tmp_path / "notes.txt").write_text("x")  # the directory changes, its distributions not
    assert not _ask(tmp_path, cache)["asked"]


def test_a_distribution_installed_on_the_path_is_seen_by_the_next_process(
    tmp_path: Path,
) -> None:
    cache, site = str(tmp_path / "cache"), tmp_path / "site"
    site.mkdir()
    assert _ask(tmp_path, cache, site)["asked"]
    before = _ask(tmp_path, cache, site)
    assert not before["asked"] and "swing" not in [name for name, _, _ in before["eps"]]
    info = site / "Extra_Controllers-1.2.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: extra-controllers\nVersion: 1.2\n")
    (info / "entry_points.txt").write_text("[hil.controllers]\nswing = extra.mod:Swing\n")
    after = _ask(tmp_path, cache, site)
    assert after["asked"] and ["swing", "extra.mod:Swing", "extra-controllers"] in after["eps"]
    (info / "entry_points.txt").unlink()  # uninstalled (its directory's mtime changes)
    gone = _ask(tmp_path, cache, site)
    assert gone["asked"] and "swing" not in [name for name, _, _ in gone["eps"]]


def test_a_broken_store_is_asked_again_and_off_stores_nothing(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    _ask(tmp_path, str(cache))
    (stored,) = cache.glob("provenance-*.json")
    stored.write_text("{not json")
    assert _ask(tmp_path, str(cache))["asked"]
    assert not _ask(tmp_path, str(cache))["asked"]  # rewritten whole
    off = _ask(tmp_path, "off")
    assert off["asked"] and _ask(tmp_path, "off")["asked"]


# --- hil's own revision: asked once per process (issue #24) ----------------------------


def test_hils_own_revision_is_asked_once_per_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """A campaign's runs in one process start ``git`` once: the first answer (the code the
    process imported) is kept; another tree is asked every time."""
    from hil import provenance

    asked: list[Path] = []

    def describe(here: Path) -> str:
        asked.append(here)
        return f"rev-{len(asked)}"

    monkeypatch.setattr(provenance, "_describe", describe)
    provenance._own_revision.cache_clear()
    try:
        first = git_revision()
        assert [git_revision() for _ in range(3)] == [first] * 3
        assert asked == [Path(provenance.__file__).resolve().parent]
        assert git_revision(Path("/elsewhere")) == "rev-2"
        assert git_revision(Path("/elsewhere")) == "rev-3"  # not kept
    finally:
        provenance._own_revision.cache_clear()


@needs_git
def test_hils_own_revision_is_gits_answer_for_its_tree() -> None:
    from hil import provenance

    here = Path(provenance.__file__).resolve().parent
    assert git_revision() == git_revision(here)

"""hil's cache directory, found in one place (firmware_protocol.c_build.cache_dir) by the
built libraries, the LQR design cache and the provenance store."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_protocol import c_build


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("HIL_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    return tmp_path / "home"


def _all() -> tuple[Path | None, Path | None, Path | None]:
    """(the libraries', the design cache's, the provenance store's directory)."""
    from hil import provenance
    from hil.control import design_cache

    store = provenance._store_file()
    assert store is None or store.name.startswith("provenance-")
    return c_build.cache_dir(), design_cache.cache_dir(), None if store is None else store.parent


def test_by_default_every_cache_is_under_the_home_directory(home: Path) -> None:
    assert _all() == (home / ".cache" / "hil",) * 3
    assert not (home / ".cache").exists()  # found, not created


def test_xdg_cache_home_moves_every_cache(home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(home / "xdg"))
    assert _all() == (home / "xdg" / "hil",) * 3


def test_hil_cache_dir_names_the_directory_itself(
    home: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(home / "xdg"))
    monkeypatch.setenv("HIL_CACHE_DIR", str(home / "mine"))
    assert _all() == (home / "mine",) * 3


@pytest.mark.parametrize("off", ["off", "OFF", " none ", "0", ""])
def test_off_keeps_no_design_nor_provenance_and_builds_where_unset(
    home: Path, monkeypatch: pytest.MonkeyPatch, off: str
) -> None:
    """The designs and the provenance only save time: off, they are not kept. The built
    libraries must be written to be loaded: off is not their switch (not a directory
    named "off" in the working directory, as it once was)."""
    monkeypatch.setenv("HIL_CACHE_DIR", off)
    assert _all() == (home / ".cache" / "hil", None, None)
    assert c_build.cache_dir(off_ok=True) is None
    monkeypatch.setenv("XDG_CACHE_HOME", str(home / "xdg"))
    assert c_build.cache_dir() == home / "xdg" / "hil"


def test_replace_file_writes_whole_and_replaces(tmp_path: Path) -> None:
    target = tmp_path / "made" / "entry.json"  # the parent is made
    assert c_build.replace_file(target, '{"a": 1}')
    assert target.read_text(encoding="utf-8") == '{"a": 1}'
    assert c_build.replace_file(target, '{"a": 2}')
    assert target.read_text(encoding="utf-8") == '{"a": 2}'
    assert sorted(p.name for p in target.parent.iterdir()) == ["entry.json"]  # no temporary


def test_replace_file_refused_leaves_nothing(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory", encoding="utf-8")
    assert not c_build.replace_file(blocker / "entry.json", "{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]
    assert blocker.read_text(encoding="utf-8") == "not a directory"

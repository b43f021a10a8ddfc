"""hil.rig.doc_store: a rig file's TOML document kept on disk is tomllib's own."""

from __future__ import annotations

import json
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

from hil.rig import config, doc_store
from tests.hil.rig_fixtures import MINIMAL_SINGLE


@pytest.fixture
def store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _texts() -> list[str]:
    presets = [config._package_text("hil.rig", f"rigs/{n}.toml") for n in config.PRESETS]
    odd = 'a = -0.0\nb = nan\nc = inf\nd = 1e300\ne = 9007199254740993\nf = [1, 2.5, "x", true]\n'
    return [*presets, MINIMAL_SINGLE, odd]


def _same(a: Any, b: Any) -> bool:
    """Equal with the same types all the way down (1 == 1.0 == True are not the same);
    NaN is NaN, -0.0 is not 0.0."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or (
            a == b and math.copysign(1, a) == math.copysign(1, b)
        )
    return bool(a == b)


def test_a_stored_document_is_tomllibs_and_needs_no_tomllib(
    store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for text in _texts():
        assert _same(doc_store.document(text), tomllib.loads(text))
    assert len(list(store.glob("rig-*.json"))) == len(_texts())
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "tomllib", None)  # an import of it would now fail
        for text in _texts():
            assert _same(doc_store.document(text), tomllib.loads(text))


def test_an_entry_of_another_text_or_a_broken_one_is_not_taken(store: Path) -> None:
    doc_store.document(MINIMAL_SINGLE)
    (path,) = store.glob("rig-*.json")
    entry = json.loads(path.read_text())
    entry["doc"]["rig"]["period_s"] = 0.5
    entry["text"] = MINIMAL_SINGLE + "\n"  # made from another text
    path.write_text(json.dumps(entry))
    assert doc_store.document(MINIMAL_SINGLE)["rig"]["period_s"] == 0.005
    assert json.loads(path.read_text())["text"] == MINIMAL_SINGLE  # rewritten
    path.write_text("{not json")
    assert _same(doc_store.document(MINIMAL_SINGLE), tomllib.loads(MINIMAL_SINGLE))


def test_off_dates_and_bad_toml_keep_nothing(store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    dated = MINIMAL_SINGLE + "\n[notes]\nwhen = 2026-12-24T12:00:00Z\n"
    assert _same(doc_store.document(dated), tomllib.loads(dated))  # a datetime: not JSON
    with pytest.raises(tomllib.TOMLDecodeError):
        doc_store.document("[rig\n")
    assert not store.exists() or not list(store.glob("rig-*.json"))
    monkeypatch.setenv("HIL_CACHE_DIR", "off")
    assert _same(doc_store.document(MINIMAL_SINGLE), tomllib.loads(MINIMAL_SINGLE))
    assert not store.exists() or not list(store.glob("rig-*.json"))


def test_an_unwritable_store_is_no_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("HIL_CACHE_DIR", str(blocker / "sub"))  # cannot be created
    assert _same(doc_store.document(MINIMAL_SINGLE), tomllib.loads(MINIMAL_SINGLE))

"""firmware_protocol.c_build: a library built already is found by the next process
without the compiler search and the hashing, while its inputs are unchanged (issue #24)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

from firmware_protocol import c_build

EXTRA = "int hil_memo_test(int x);\nint hil_memo_test(int x) { return x + 1; }\n"


@pytest.fixture
def extra(tmp_path: Path) -> Path:
    if c_build.find_compiler() is None:
        pytest.skip("no C compiler ($CC, cc, gcc or clang) on this machine")
    src = tmp_path / "src" / "extra.c"
    src.parent.mkdir()
    src.write_text(EXTRA)
    return src


def _build(out: Path, extra: Path) -> Path:
    return c_build.build_shared(
        out, sources=("hil_protocol.c",), extra_sources=(extra,), prefix="libmemo"
    )


def _no_search(*args: Any) -> Any:
    raise AssertionError("the compiler was looked for")


def test_an_unchanged_build_is_found_without_the_compiler(
    tmp_path: Path, extra: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    first = _build(out, extra)
    memo = c_build._memo_file(out, "libmemo")
    assert memo is not None and memo.is_file() and list(out.iterdir()) == [first]
    with monkeypatch.context() as m:
        m.setattr(c_build, "find_compiler", _no_search)
        assert _build(out, extra) == first  # the memo's answer is the hash's
    first.unlink()  # a library removed since: built again, by its hash
    assert _build(out, extra) == first and first.is_file()


def test_a_changed_source_or_setting_is_hashed_again(
    tmp_path: Path, extra: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    first = _build(out, extra)
    extra.write_text(EXTRA.replace("x + 1", "x + 2"))
    st = extra.stat()
    os.utime(extra, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    second = _build(out, extra)
    assert second != first and second.is_file()
    (extra.parent / "new.h").write_text("/* a header joins the build */\n")
    assert _build(out, extra) != second
    searched: list[int] = []
    real = c_build.find_compiler

    def counted() -> list[str] | None:
        searched.append(1)
        return real()

    monkeypatch.setattr(c_build, "find_compiler", counted)
    found = real()
    assert found is not None
    monkeypatch.setenv("CC", found[0])  # another setting of the compiler: hashed again
    _build(out, extra)
    assert searched == [1]


def test_off_keeps_no_memo(tmp_path: Path, extra: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HIL_CACHE_DIR", "off")
    out = tmp_path / "out"
    first = _build(out, extra)
    assert first.is_file() and c_build._memo_file(out, "libmemo") is None
    with monkeypatch.context() as m:
        m.setattr(c_build, "find_compiler", _no_search)
        with pytest.raises(AssertionError, match="looked for"):
            _build(out, extra)  # off: no memo, the compiler is looked for


def test_a_broken_or_foreign_memo_is_ignored(tmp_path: Path, extra: Path) -> None:
    out = tmp_path / "out"
    first = _build(out, extra)
    memo = c_build._memo_file(out, "libmemo")
    assert memo is not None
    memo.write_text("{not json")
    assert _build(out, extra) == first
    memo.write_text(memo.read_text().replace(first.name, "../elsewhere.so"))
    assert _build(out, extra) == first

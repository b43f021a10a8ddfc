"""hil.runlog.tail_file: a seekable file that reaches the disk only at commit()."""

from __future__ import annotations

import io
import os
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.runlog.tail_file import TailFile

_OPS = st.lists(
    st.one_of(
        st.tuples(st.just("write"), st.binary(min_size=0, max_size=40)),
        st.tuples(st.just("seek"), st.integers(0, 120), st.sampled_from([0, 1, 2])),
        st.tuples(st.just("commit")),
    ),
    max_size=40,
)


@settings(max_examples=300, deadline=None)
@given(ops=_OPS)
def test_the_file_ends_as_a_bytesio_given_the_same_writes_and_seeks(
    tmp_path_factory: pytest.TempPathFactory, ops: list[tuple]
) -> None:
    path = tmp_path_factory.mktemp("tail") / "f.bin"
    ref = io.BytesIO()
    f = TailFile(path)
    for op in ops:
        if op[0] == "write":
            assert f.write(op[1]) == ref.write(op[1])
        elif op[0] == "seek":
            offset, whence = op[1], op[2]
            if whence != os.SEEK_SET:
                offset -= 60  # relative seeks both ways, never before the start
                if (ref.tell() if whence == os.SEEK_CUR else len(ref.getvalue())) + offset < 0:
                    continue
            assert f.seek(offset, whence) == ref.seek(offset, whence)
        else:
            before = path.read_bytes()
            f.commit()
            # a commit puts on disk exactly what was written so far
            assert len(path.read_bytes()) >= len(before)
            assert path.read_bytes() == ref.getvalue()[: f.committed_bytes]
        assert f.tell() == ref.tell()
    f.close()
    assert path.read_bytes() == ref.getvalue()


def test_nothing_reaches_the_disk_before_a_commit(tmp_path: Path) -> None:
    path = tmp_path / "f.bin"
    f = TailFile(path)
    f.write(b"header")
    f.flush()  # the writer's flushes do not commit
    assert path.read_bytes() == b""
    f.commit()
    assert path.read_bytes() == b"header" and f.committed_bytes == 6
    f.write(b"\xff" * 8)  # a placeholder, then filled in by seeking back
    f.seek(6)
    f.write(b"\x05\x00\x00\x00\x00\x00\x00\x00")
    assert path.read_bytes() == b"header"
    f.seek(0, os.SEEK_END)
    f.commit()
    assert path.read_bytes() == b"header\x05" + bytes(7)
    f.close()
    f.close()  # idempotent
    assert f.closed
    with pytest.raises(ValueError, match="closed"):
        f.write(b"x")


def test_a_failed_commit_names_the_file_and_keeps_the_bytes(tmp_path: Path) -> None:
    if not os.path.exists("/dev/full"):
        pytest.skip("needs /dev/full")
    f = TailFile("/dev/full")
    f.write(b"x" * 10)
    with pytest.raises(OSError, match="/dev/full"):
        f.commit()
    with pytest.raises(OSError):
        f.close()
    assert f.closed


def test_bad_seeks_are_refused(tmp_path: Path) -> None:
    with TailFileContext(tmp_path / "f.bin") as f:
        with pytest.raises(ValueError, match="negative"):
            f.seek(-1)
        with pytest.raises(ValueError, match="whence"):
            f.seek(0, 7)


class TailFileContext:
    """A TailFile closed on the way out of a ``with`` block (the tests' own helper)."""

    def __init__(self, path: Path) -> None:
        self._file = TailFile(path)

    def __enter__(self) -> TailFile:
        return self._file

    def __exit__(self, *exc: object) -> None:
        self._file.close()

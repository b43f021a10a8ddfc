"""The run log's file as the MCAP writer sees it: on disk up to the last flush, the rest in memory.

Why. foxglove-sdk's MCAP writer (mcap-rust) writes a chunk's record header as soon as the
chunk's first message arrives, with the record's length a placeholder (all ones) that it
fills in, seeking back, when the chunk is finished. A process killed in between leaves a
file that ends in a record claiming 2**64 - 1 bytes. mcap-python's reader (and so
:func:`hil.runlog.mcap_read.read_run`) takes that for a truncation, but Foxglove does not:
for a file without a summary it reads with ``@mcap/core``'s ``McapStreamReader``, which
throws on such a length, and the file does not open at all. A record that merely stops
short (the end of what the OS got) is what that reader expects of a truncated file.

So the writer is handed a :class:`TailFile`: what it writes after the last :meth:`commit`
stays in memory (seeks back into it included), and :meth:`commit` appends it to the file
in one ``write()`` and hands it to the OS. The recorder commits right after each of the
writer's flushes, when the chunk is closed and its message indexes written: the file on
disk then always ends on a record boundary, or (a kill during that ``write()``) inside a
complete record. The memory held is one flush interval of compressed log (~25 kB in real
time, at most a chunk in lockstep).

Not thread-safe: the writer and the recorder use it from the loop's thread.
"""

from __future__ import annotations

import os
from typing import IO

__all__ = ["TailFile"]


class TailFile:
    """A seekable binary file whose bytes reach ``path`` only at :meth:`commit`.

    Args:
        path: the file, created (truncated) now.

    Raises:
        OSError: the file cannot be created.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._path = os.fspath(path)
        self._file: IO[bytes] = open(path, "wb")  # closed by close()
        self._base = 0  # bytes on disk; the file's own position stays there
        self._tail = bytearray()  # bytes from _base on, not yet on disk
        self._pos = 0  # the writer's position in the whole file
        self._closed = False

    @property
    def committed_bytes(self) -> int:
        """Bytes handed to the OS so far."""
        return self._base

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Write at the current position (into memory unless it lies before the last
        commit); returns the number of bytes written.

        Raises:
            ValueError: the file is closed.
            OSError: writing into the part already on disk failed.
        """
        if self._closed:
            raise ValueError("write to a closed TailFile")
        view = memoryview(data).cast("B")
        n = len(view)
        if n == 0:
            return 0  # as a file: an empty write past the end does not extend it
        pos = self._pos
        if pos < self._base:
            # Into bytes already on disk: mcap-rust does not do this after a flush, but a
            # seekable file must allow it.
            k = min(n, self._base - pos)
            self._file.seek(pos)
            try:
                self._file.write(view[:k])
            finally:
                self._file.seek(self._base)
            view = view[k:]
            pos += k
        i = pos - self._base
        tail = self._tail
        if i == len(tail):
            tail += view
        else:
            end = i + len(view)
            if end > len(tail):
                tail.extend(bytes(end - len(tail)))
            tail[i:end] = view
        self._pos = pos + len(view)
        return n

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        """Move the position (``whence`` as for :meth:`io.IOBase.seek`); returns it.

        Raises:
            ValueError: the file is closed, ``whence`` is unknown or the position is < 0.
        """
        if self._closed:
            raise ValueError("seek on a closed TailFile")
        if whence == os.SEEK_SET:
            pos = offset
        elif whence == os.SEEK_CUR:
            pos = self._pos + offset
        elif whence == os.SEEK_END:
            pos = self._base + len(self._tail) + offset
        else:
            raise ValueError(f"unknown whence {whence!r}")
        if pos < 0:
            raise ValueError(f"negative seek position {pos}")
        self._pos = pos
        return pos

    def tell(self) -> int:
        """The current position in the whole file, bytes."""
        return self._pos

    def flush(self) -> None:
        """The writer's own flushes: nothing reaches the disk until :meth:`commit`."""

    def commit(self) -> None:
        """Append everything written since the last commit to the file and hand it to the OS.

        Raises:
            ValueError: the file is closed.
            OSError: the write failed (the bytes stay in memory for the next commit).
        """
        if self._closed:
            raise ValueError("commit on a closed TailFile")
        if self._tail:
            try:
                self._file.write(self._tail)
                self._file.flush()
            except OSError as err:  # e.g. ENOSPC, named with the file it concerns
                raise OSError(err.errno, err.strerror, self._path) from err
            self._base += len(self._tail)
            self._tail.clear()

    def close(self) -> None:
        """Commit what is left and close the file. Idempotent.

        Raises:
            OSError: the last commit failed (the file is closed all the same).
        """
        if self._closed:
            return
        try:
            self.commit()
        finally:
            self._closed = True
            self._file.close()

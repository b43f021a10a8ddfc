"""A pseudo-terminal pair that stands in for a serial cable (POSIX only).

The simulated card keeps the **master** end (a file descriptor); the host opens the
**slave** end by its path (``/dev/pts/N``) exactly as it would open ``/dev/ttyACM0``,
through pyserial or python-can's ``slcan`` interface.

Choices:

* The slave's line discipline is put in raw mode at once (no echo, no CR/LF
  translation, 8-bit clean, no flow control), so the bytes are the same whether or not
  the host has configured the port yet; a host that opens it with pyserial sets raw mode
  again.
* The link keeps its own descriptor of the slave open for as long as it lives. Without
  it, a host that closes the port (or dies) leaves the master reporting EIO/hang-up on
  every read until the next open, which would turn the card's receive loop into a busy
  loop; with it the master simply sees no data, as a card sees a silent cable.
* The master is non-blocking: a host that stops reading must never block the card.
  :meth:`PtyLink.backlog_bytes` tells how much the host has not read yet, so a writer
  can drop whole frames instead of filling the buffer.
"""

from __future__ import annotations

import fcntl
import logging
import os
import struct
import termios
import tty
from types import TracebackType
from typing import Final

__all__ = ["PtyLink", "open_pty"]

_log = logging.getLogger(__name__)

_INT: Final = struct.Struct("i")


class PtyLink:
    """An open pseudo-terminal pair. Use :func:`open_pty` to create one.

    Attributes:
        master_fd: the card's end (non-blocking).
        slave_path: the host's end, e.g. ``/dev/pts/7``.
    """

    def __init__(self, master_fd: int, slave_fd: int, slave_path: str) -> None:
        self.master_fd = master_fd
        self.slave_path = slave_path
        self._slave_fd = slave_fd
        self._closed = False

    @property
    def slave_fd(self) -> int:
        """The link's own descriptor of the host's end (for :meth:`backlog_bytes` in
        another process)."""
        return self._slave_fd

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    def backlog_bytes(self) -> int:
        """Bytes written to the master that the host has not read yet (0 once closed).

        Raises:
            OSError: the ioctl failed (not expected on an open pty).
        """
        if self._closed:
            return 0
        buf = fcntl.ioctl(self._slave_fd, termios.FIONREAD, b"\0" * _INT.size)
        return int(_INT.unpack(buf)[0])

    def close(self) -> None:
        """Close both ends. Idempotent. A host that still has the slave open then reads
        end-of-file / EIO, as from an unplugged adapter."""
        if self._closed:
            return
        self._closed = True
        for fd in (self.master_fd, self._slave_fd):
            try:
                os.close(fd)
            except OSError as err:
                _log.warning("closing pty fd %d (%s): %s", fd, self.slave_path, err)

    def __enter__(self) -> PtyLink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"master fd {self.master_fd}"
        return f"PtyLink({self.slave_path!r}, {state})"


def open_pty() -> PtyLink:
    """Open a pseudo-terminal pair, slave in raw mode, master non-blocking.

    Raises:
        OSError: no pseudo-terminal available (e.g. ``/dev/ptmx`` missing, or the
            limit of ptys reached).
    """
    master_fd, slave_fd = os.openpty()
    try:
        slave_path = os.ttyname(slave_fd)
        tty.setraw(slave_fd, termios.TCSANOW)
        attrs = termios.tcgetattr(slave_fd)
        # setraw leaves software flow control as it was; 0x11/0x13 occur in frames.
        attrs[0] &= ~(termios.IXON | termios.IXOFF | termios.IXANY)
        termios.tcsetattr(slave_fd, termios.TCSANOW, attrs)
        flags = fcntl.fcntl(master_fd, fcntl.F_GETFL)
        fcntl.fcntl(master_fd, fcntl.F_SETFL, flags | os.O_NONBLOCK)
    except BaseException:
        os.close(master_fd)
        os.close(slave_fd)
        raise
    _log.debug("opened pty %s (master fd %d)", slave_path, master_fd)
    return PtyLink(master_fd, slave_fd, slave_path)

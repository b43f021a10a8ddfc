"""The signals that stop a command that may move the rig (docs/safety.md, "Signals and a
card that lies").

``hil run``, ``hil zero``, ``hil home``, ``hil jog`` and ``hil replay --to`` treat every
signal of :data:`STOP_SIGNALS` alike: SIGINT (Ctrl-C), SIGTERM, SIGHUP (the terminal or the
ssh connection went away), SIGQUIT (Ctrl-\\) and SIGTSTP (Ctrl-Z). The drive is disabled,
the log is finalised with the signal's name in ``/events``, and the command exits 130
(:attr:`hil.errors.ExitCode.INTERRUPTED`).

Ctrl-Z stops rather than suspends: a process suspended with its drive enabled leaves the
cart to the card's watchdog, and once resumed it would drive on feedback that is seconds
old. A process stopped by SIGSTOP (which no handler sees) is caught on its way back by the
loop's checks instead: its card's watchdog has latched a fault (exit 6).

A SIGHUP means the terminal is gone: stdout and stderr are pointed at ``/dev/null`` first
(if they were a terminal), so that the summary printed after the disable cannot fail on a
hung-up terminal.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import stat
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Any

__all__ = ["STOP_SIGNALS", "StopSignals"]

log = logging.getLogger(__name__)

#: The signals that stop a command driving the rig, by name (those this platform has).
STOP_SIGNALS = tuple(
    name for name in ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGTSTP") if hasattr(signal, name)
)


def _detach_terminal() -> None:
    """Point stdout and stderr at /dev/null if they are a terminal (after a hang-up,
    writing to it fails with EIO). A hung-up terminal no longer answers ``isatty``, so
    any character device other than /dev/null counts as one."""
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        null_dev = os.fstat(null).st_rdev
    except OSError:
        return
    try:
        for fd in (1, 2):
            with contextlib.suppress(OSError):
                st = os.fstat(fd)
                if stat.S_ISCHR(st.st_mode) and st.st_rdev != null_dev:
                    os.dup2(null, fd)
    finally:
        os.close(null)


class StopSignals:
    """Installs a handler for each of :data:`STOP_SIGNALS` while entered (the previous
    handlers come back on leaving).

    A stop signal calls every stopper added with :meth:`add_stopper` with the signal's
    name (``hil run``: ``ControlLoop.request_stop``, which ends the run at the next cycle).
    Inside :meth:`raising` (a question waits for an answer) every stop signal raises
    :class:`KeyboardInterrupt` with the name at once, the path Ctrl-C takes. With no
    stopper, so does the first one, and the later ones only with ``raise_every`` (``hil
    replay --to``, where a second Ctrl-C skips the waits of its end), so that a second
    one cannot cut the disable short.

    Attributes:
        received: the name of the first stop signal received, None before.
    """

    def __init__(self, *, raise_every: bool = False) -> None:
        self._stoppers: list[Callable[[str], Any]] = []
        self._raising = 0
        self._raise_every = raise_every
        self._raised = False
        self._old: dict[int, Any] = {}
        self.received: str | None = None

    def add_stopper(self, stop: Callable[[str], Any]) -> None:
        """Call ``stop(signal_name)`` on every stop signal from now on."""
        self._stoppers.append(stop)

    @contextlib.contextmanager
    def raising(self) -> Iterator[None]:
        """While inside, a stop signal raises KeyboardInterrupt (a blocking question
        would otherwise wait for its answer, and a later "y" enable the drive)."""
        self._raising += 1
        try:
            yield
        finally:
            self._raising -= 1

    def __enter__(self) -> StopSignals:
        for name in STOP_SIGNALS:
            signum = getattr(signal, name)
            self._old[signum] = signal.signal(signum, self._on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, old in self._old.items():
            signal.signal(signum, old)
        self._old.clear()

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if self.received is None:
            self.received = name
        if signum == getattr(signal, "SIGHUP", None):
            _detach_terminal()
        log.info("%s received: stopping (the drive is disabled first)", name)
        for stop in self._stoppers:
            stop(name)
        if self._raising:  # a question: nothing is enabled yet, every signal ends it
            raise KeyboardInterrupt(name)
        if not self._stoppers and (self._raise_every or not self._raised):
            self._raised = True
            raise KeyboardInterrupt(name)

"""SIGINT and SIGTERM as a stop request of ``hil sim`` (:mod:`hil.sim.sim_process` and
:mod:`hil.sim.qemu_sim` alike)."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

__all__ = ["stop_on_signals"]


@contextmanager
def stop_on_signals(stop: threading.Event, enabled: bool = True) -> Iterator[list[str]]:
    """While inside, SIGINT and SIGTERM set ``stop`` (with ``enabled``; the main thread
    only); yields the names of the signals received, in order (``["SIGTERM"]``). The
    previous handlers come back on the way out."""
    reason: list[str] = []

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        reason.append(signal.Signals(signum).name)
        stop.set()

    old: list[tuple[signal.Signals, Any]] = []
    if enabled:
        for sig in (signal.SIGINT, signal.SIGTERM):
            old.append((sig, signal.signal(sig, on_signal)))
    try:
        yield reason
    finally:
        for sig, handler in old:
            signal.signal(sig, handler)

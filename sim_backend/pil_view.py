"""The plant of a running :class:`sim_backend.pil_card.PilCard` as its parent process
sees it: :class:`PilPlantView`, a mirror of what the chain process
(:mod:`sim_backend.pil_chain`) reports, with :class:`sim_backend.pil_plant.PilPlant`'s
accessors."""

from __future__ import annotations

import logging
import os
import threading
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import Any, Final

from sim_backend import pil_chain
from sim_backend.card_types import CardEvent
from sim_backend.params import SimParams
from sim_backend.pil_chain import truth_from
from sim_backend.pil_plant import Inject
from sim_backend.truth import Truth

__all__ = ["FrameTap", "PilPlantView"]

FrameTap = Callable[[str, float, int, bytes], None]
_TRUTH_KEPT: Final = 1024
_EVENT_HISTORY: Final = 10_000


def _relog(level: int, name: str, message: str, pathname: str, lineno: int) -> None:
    """A log record of the chain process's, as if made here (its logger, file, line)."""
    logger = logging.getLogger(name)
    if logger.isEnabledFor(level):
        filename = os.path.basename(pathname)
        fields: dict[str, object] = {"name": name, "levelno": level, "msg": message}
        fields |= {"levelname": logging.getLevelName(level), "pathname": pathname}
        fields |= {"lineno": lineno, "filename": filename, "module": filename.rsplit(".")[0]}
        logger.handle(logging.makeLogRecord(fields))


class PilPlantView:
    """The plant of a running :class:`PilCard`, as this process sees it: a mirror of
    what the chain process reports (the plant itself, :class:`PilPlant`, runs there).
    Thread-safe. The latched truths and counts are those of the last 1024 Syncs; a
    lookup that misses, and :meth:`truth`, first wait for everything the chain has done
    so far to arrive (a barrier through the chain's control pipe, at most 2 s)."""

    def __init__(
        self,
        params: SimParams,
        initial: Truth,
        *,
        control: Callable[[int, int | None], int | None],
        alive: Callable[[], bool],
        failed: Callable[[str], None],
    ) -> None:
        self.params = params
        self._control = control
        self._alive = alive
        self._failed = failed
        self._reader: int | None = None  # the thread that applies the reports
        self._cond = threading.Condition(threading.RLock())
        self._truth: OrderedDict[int, Truth] = OrderedDict()
        self._counts: OrderedDict[int, tuple[int, int, int, int]] = OrderedDict()
        self._events: deque[CardEvent] = deque(maxlen=_EVENT_HISTORY)
        self._now = initial
        self._status: dict[str, Any] = {}
        self._synced = 0
        self.ready = False
        self.cost: dict[str, int] | None = None
        """The card's handler costs (SysTick counts) when asked (Inject.REPORT_COST)."""
        self.trace: dict[str, Any] | None = None
        """The chain's trace (PilCard's ``trace``), once it has ended."""

    def apply(self, records: list[tuple[Any, ...]], tap: FrameTap | None) -> None:
        """One batch of the chain's reports (in the thread that reads them), in order;
        ``tap`` is given its frames."""
        self._reader = threading.get_ident()
        with self._cond:
            for rec in records:
                kind = rec[0]
                if kind == pil_chain.R_FRAME:
                    if tap is not None:
                        tap(rec[1], rec[2], rec[3], rec[4])
                elif kind == pil_chain.R_TRUTH:
                    seq = rec[1]
                    self._truth[seq] = truth_from(rec[2])
                    self._counts[seq] = rec[3]
                    self._truth.move_to_end(seq)
                    self._counts.move_to_end(seq)
                    if len(self._truth) > _TRUTH_KEPT:
                        self._truth.popitem(last=False)
                        self._counts.popitem(last=False)
                elif kind == pil_chain.R_EVENT:
                    self._events.append(CardEvent(rec[1], rec[2], rec[3]))
                elif kind == pil_chain.R_STATUS:
                    self._status = rec[1]
                elif kind == pil_chain.R_COST:
                    self.cost = rec[1]
                elif kind == pil_chain.R_LOG:
                    _relog(*rec[1:])
                elif kind == pil_chain.R_SYNC:
                    self._synced = max(self._synced, rec[1])
                    self._now = truth_from(rec[2])
                elif kind == pil_chain.R_READY:
                    self.ready = True
                elif kind == pil_chain.R_ERROR:
                    self._failed(rec[1])
                elif kind == pil_chain.R_TRACE:
                    self.trace = rec[1]
            self._cond.notify_all()

    def wake(self) -> None:
        """Wake whoever waits for a report (the chain has gone)."""
        with self._cond:
            self._cond.notify_all()

    def wait(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``pred()`` (checked with each report) or the chain has gone, at most
        ``timeout_s``; ``pred()``'s last value."""
        with self._cond:
            self._cond.wait_for(lambda: pred() or not self._alive(), timeout_s)
            return pred()

    def sync(self) -> None:
        """Wait (at most 2 s) until what the chain did so far has been applied here (a
        barrier through its control pipe; at once where the chain has gone)."""
        self._barrier()

    def _barrier(self) -> None:
        """Wait (at most 2 s) until what the chain did so far has been applied here."""
        if threading.get_ident() == self._reader or not self._alive():
            return
        token = self._control(pil_chain.CTL_SYNC, None)
        if token is not None:
            self.wait(lambda: self._synced >= token, 2.0)

    def truth_for(self, seq: int) -> Truth | None:
        """Ground truth latched at the Sync ``seq`` (mod 65536), or None."""
        with self._cond:
            found = self._truth.get(seq & 0xFFFF)
        if found is None:
            self._barrier()
            with self._cond:
                found = self._truth.get(seq & 0xFFFF)
        return found

    def counts_for(self, seq: int) -> tuple[int, int, int, int] | None:
        """The encoder counts the plant answered the latch of Sync ``seq`` with, or None."""
        if self.truth_for(seq) is None:
            return None
        with self._cond:
            return self._counts.get(seq & 0xFFFF)

    def truth(self) -> Truth:
        """Ground truth now (the last one the chain reported, if it is gone)."""
        self._barrier()
        with self._cond:
            return self._now

    def inject(self, what: Inject) -> None:
        """Ask the card (in the plant's next answer) to fail in its port's own code."""
        self._control(pil_chain.CTL_INJECT, int(Inject(what)))

    @property
    def events(self) -> list[CardEvent]:
        """A copy of the card's events, oldest first (at most the last 10 000)."""
        with self._cond:
            return list(self._events)

    def _get(self, key: str, default: Any) -> Any:
        with self._cond:
            return self._status.get(key, default)

    @property
    def drive_enabled(self) -> bool:
        """True while the card has the cart's drive enabled."""
        return bool(self._get("drive_enabled", False))

    @property
    def time_s(self) -> float:
        """Plant time, s: whole sub-steps of the card's clock since its first boot."""
        return float(self._get("time_s", 0.0))

    @property
    def exchanges(self) -> int:
        """Plant requests served."""
        return int(self._get("exchanges", 0))

    @property
    def ticks_seen(self) -> int:
        """TICK requests: the card's 1 kHz tick runs (it has started)."""
        return int(self._get("ticks_seen", 0))

    @property
    def boots(self) -> int:
        """The card's boots seen by the plant."""
        return int(self._get("boots", 0))

    @property
    def fatal_reason(self) -> str | None:
        """The card's fatal fault (``FATAL_REASONS``), once it halted."""
        reason = self._get("fatal_reason", None)
        return None if reason is None else str(reason)

    @property
    def chain_status(self) -> dict[str, Any]:
        """The chain's last status (``tx_dropped``, ``log_dropped``, ``gc_runs``,
        ``gc_collected``, ``gc_max_ms``, and the plant's counters)."""
        with self._cond:
            return dict(self._status)

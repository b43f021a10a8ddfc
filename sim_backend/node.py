"""What a simulated card's node does whatever its transport: :class:`FirmwareNode`.

:class:`sim_backend.can_node.SimCanNode` (a python-can bus) and
:class:`sim_backend.stream_node.StreamNode` (a byte stream) put a card's firmware (any
:class:`sim_backend.firmware_api.Firmware`: the Python card
:class:`sim_backend.firmware.CardFirmware` or the C card
:class:`sim_backend.c_firmware.CFirmware`) on a link. Both guard the firmware with one
lock, run it either polled from the host's thread or in a real-time daemon thread, and
share the thread's start and stop, the thread-safe accessors and the context manager
here. The per-frame work (``poll``, ``_run`` and what they call) stays in the subclasses,
written out flat for speed.
"""

from __future__ import annotations

import abc
import logging
import threading
from collections.abc import Callable
from types import TracebackType
from typing import TYPE_CHECKING, Any, ClassVar, Final, Self

from firmware_protocol.messages import FaultCode
from sim_backend.card_types import CardEvent, Frame
from sim_backend.firmware_api import Firmware, has_firmware_members

if TYPE_CHECKING:
    from sim_backend.card_stats import FirmwareStats
    from sim_backend.truth import Truth

__all__ = ["FirmwareNode"]

_log = logging.getLogger(__name__)

_JOIN_TIMEOUT_S: Final = 5.0


class FirmwareNode(abc.ABC):
    """A card's :class:`Firmware` on some link, guarded by one lock (base of the card nodes).

    A subclass provides the real-time loop :meth:`_run` (run in the thread
    :meth:`start` starts, until ``self._stop_event`` is set; it stores an exception that
    ends it in ``self._error``), :meth:`_transmit` and :meth:`_release`, and names
    itself in :attr:`_KIND`, :attr:`_THREAD_PREFIX` and :attr:`_BAD_FIRMWARE`.

    Args:
        firmware: the simulated card.
        rx_timeout_s: real-time thread's longest wait for input, s.
        clock: monotonic clock in seconds.

    Raises:
        TypeError: ``firmware`` is not a :class:`Firmware`.
        ValueError: ``rx_timeout_s`` not positive.
    """

    _KIND: ClassVar[str]
    """The class name in error messages."""
    _THREAD_PREFIX: ClassVar[str]
    """The real-time thread is named ``f"{_THREAD_PREFIX}-{node_id}"``."""
    _BAD_FIRMWARE: ClassVar[str]
    """TypeError message for a wrong firmware, ``{}`` standing for its type's name."""

    def __init__(
        self, firmware: Firmware, *, rx_timeout_s: float, clock: Callable[[], float]
    ) -> None:
        if not has_firmware_members(firmware):
            raise TypeError(self._BAD_FIRMWARE.format(type(firmware).__name__))
        if not rx_timeout_s > 0.0:
            raise ValueError(f"rx_timeout_s must be > 0, got {rx_timeout_s!r}")
        self._fw = firmware
        self._rx_timeout_s = float(rx_timeout_s)
        self._clock = clock
        # The firmware's time origin on the clock: its current time is "now".
        self._t0 = clock() - firmware.time_s
        self._lock = threading.Lock()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._error: BaseException | None = None

    # --- for the subclass ---------------------------------------------------------

    @abc.abstractmethod
    def _run(self) -> None:
        """The real-time thread's loop (see the class docstring)."""

    @abc.abstractmethod
    def _transmit(self, frames: list[Frame]) -> None:
        """Send ``frames`` of the card to the host, from the caller's thread."""

    @abc.abstractmethod
    def _release(self) -> None:
        """Close what the node owns (called once, by :meth:`close`, after :meth:`stop`)."""

    # --- real-time mode -----------------------------------------------------------

    def start(self) -> None:
        """Run the card in its own daemon thread against the wall clock.

        Raises:
            RuntimeError: already running, or closed.
        """
        if self._closed:
            raise RuntimeError(f"{self._KIND} is closed")
        if self._thread is not None:
            raise RuntimeError(f"{self._KIND} already started")
        self._stop_event.clear()
        self._error = None
        with self._lock:
            self._t0 = self._clock() - self._fw.time_s
        self._thread = threading.Thread(
            target=self._run, name=f"{self._THREAD_PREFIX}-{self._fw.node_id}", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop the real-time thread and join it. Idempotent; a no-op if not started."""
        thread = self._thread
        if thread is None:
            return
        self._stop_event.set()
        thread.join(_JOIN_TIMEOUT_S)
        if thread.is_alive():
            _log.error("thread %s did not stop within %.1f s", thread.name, _JOIN_TIMEOUT_S)
            return
        self._thread = None

    # --- common -------------------------------------------------------------------

    def reboot(self) -> None:
        """Reboot the card (:meth:`Firmware.reboot`), thread-safely."""
        with self._lock:
            self._fw.reboot()

    def inject_fault(self, axis: int, fault: FaultCode, message: str = "injected") -> None:
        """Latch a fault (:meth:`Firmware.inject_fault`) and send its FaultEvent
        (from the caller's thread; a :class:`StreamNode`'s tap does not see it).

        Raises:
            ValueError: see :meth:`Firmware.inject_fault`.
        """
        with self._lock:
            out = self._fw.inject_fault(axis, fault, message)
        self._transmit(out)

    def truth_for(self, seq: int) -> Truth | None:
        """Ground truth latched at Sync ``seq`` (mod 65536), or None (thread-safe)."""
        with self._lock:
            return self._fw.truth_for(seq)

    def truth_dict_for(self, seq: int) -> dict[str, Any] | None:
        """``truth_for(seq).to_dict()``, or None (thread-safe; straight from the compiled
        sim's buffer where the firmware has ``truth_dict_for``, :mod:`sim_backend.c_sim`)."""
        fast = getattr(self._fw, "truth_dict_for", None)
        if fast is not None and self._thread is None:
            # Polled (no real-time thread): the card runs in the caller's thread only, as
            # in poll(), so the lock guards nothing (a lockstep run asks once a cycle).
            direct: dict[str, Any] | None = fast(seq)
            return direct
        with self._lock:
            if fast is not None:
                result: dict[str, Any] | None = fast(seq)
                return result
            truth = self._fw.truth_for(seq)
        return None if truth is None else truth.to_dict()

    def truth_record_for(self, k: int, t_s: float) -> dict[str, Any] | None:
        """``{"k": k, "t": t_s, **truth_dict_for(k)}``, or None (thread-safe; made in one
        go where the firmware has ``truth_record_for``, :mod:`sim_backend.c_sim`)."""
        fast = getattr(self._fw, "truth_record_for", None)
        if fast is not None and self._thread is None:  # polled: as in truth_dict_for
            direct: dict[str, Any] | None = fast(k, t_s)
            return direct
        with self._lock:
            if fast is not None:
                result: dict[str, Any] | None = fast(k, t_s)
                return result
            truth = self._fw.truth_for(k)
        return None if truth is None else {"k": k, "t": t_s, **truth.to_dict()}

    @property
    def events(self) -> list[CardEvent]:
        """A copy of the firmware's event log (thread-safe)."""
        with self._lock:
            return self._fw.events

    def events_since(self, count: int) -> tuple[int, list[CardEvent]]:
        """The events the card noted after its first ``count``, oldest first, and how
        many it has noted now (thread-safe): ``count, new = node.events_since(count)``
        takes each event once. The log is copied only when there is something new."""
        with self._lock:
            total = self._fw.event_count
            if total <= count:
                return total, []
            events = self._fw.events
        new = min(total - count, len(events))
        return total, events[len(events) - new :]

    @property
    def stats(self) -> FirmwareStats:
        """The firmware's counters (thread-safe snapshot)."""
        with self._lock:
            return self._fw.stats

    @property
    def firmware(self) -> Firmware:
        """The firmware itself; not thread-safe while the real-time thread runs."""
        return self._fw

    @property
    def running(self) -> bool:
        """True while the real-time thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def error(self) -> BaseException | None:
        """The exception that killed the real-time thread, if any."""
        return self._error

    def close(self) -> None:
        """Stop the thread and close what the node owns (see the subclass). Idempotent."""
        if self._closed:
            return
        self.stop()
        self._closed = True
        self._release()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

"""Put a simulated card on an in-process frame link: :class:`SimLinkNode`.

:class:`sim_backend.can_node.SimCanNode` runs a card on any python-can bus, one
:class:`can.Message` per frame. The host's in-process link (``drivers.local_bus``, what
``hil run --backend vcan`` uses without a kernel ``vcan0``) carries the card's own
:data:`sim_backend.card_types.Frame` tuples instead: the firmware's frames go out as the
firmware returns them (one ``send_many`` for a Sync's five answers), and what the host
sends comes in as ``(arb_id, data)``; no python-can is imported (issue #24). The
behaviour is SimCanNode's, frame for frame, in the same order: cooperative polling from
the host's thread (lockstep, or real time with stall skipping), a real-time thread, the
fault plan (an error frame is :data:`sim_backend.card_types.ERROR_FRAME` on the link too).

sim_backend never imports drivers: the link is any object with ``recv(timeout_s)``
(a frame or None), ``send_many(frames)`` and ``shutdown()`` (:class:`FrameLink`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, ClassVar, Final, Protocol

from firmware_protocol.messages import MessageId
from sim_backend.card_types import ERROR_FRAME, Frame
from sim_backend.firmware_api import Firmware
from sim_backend.node import FirmwareNode

if TYPE_CHECKING:  # a card without faults runs without the fault modules
    from firmware_protocol.messages import FaultCode
    from sim_backend.card_types import FirmwareStats
    from sim_backend.faults import FaultInjector, RxVerdict

__all__ = ["FrameLink", "SimLinkNode"]

_log = logging.getLogger(__name__)

_ERROR_ID: Final = ERROR_FRAME[0]


class FrameLink(Protocol):
    """The card's end of an in-process link of :data:`Frame` tuples.

    A link may also offer its receive queue as ``inbox`` (a :class:`collections.deque`
    of the frames sent to this end, oldest first, as ``drivers.local_bus.LocalBus``
    does): a lockstep card polled in the host's thread then takes its frames from there
    without a ``recv`` call each (two a frame: the one that finds it and the one that
    finds the queue empty)."""

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        """The next frame from the host, waiting up to ``timeout_s`` s; None if none."""

    def send_many(self, frames: Iterable[Frame]) -> None:
        """Hand ``frames`` to the host, in order (ConnectionError once shut down)."""

    def shutdown(self) -> None:
        """Close this end (idempotent)."""


class SimLinkNode(FirmwareNode):
    """A card's :class:`Firmware` on an in-process :class:`FrameLink` (see the module).

    Args:
        link: the card's end of the link.
        firmware: the simulated card.
        owns_link: shut the link down in :meth:`close`.
        rx_timeout_s: real-time thread's receive timeout, s.
        clock: monotonic clock in seconds (injectable for tests).
        skip_stalls_s: as for :class:`sim_backend.can_node.SimCanNode`.

    Raises:
        TypeError: ``firmware`` is not a :class:`Firmware`.
        ValueError: ``rx_timeout_s`` not positive, or the firmware's fault plan has a
            fault a CAN bus cannot carry (``corrupt``).
    """

    _KIND: ClassVar[str] = "SimLinkNode"
    _THREAD_PREFIX: ClassVar[str] = "sim-card"
    _BAD_FIRMWARE: ClassVar[str] = "SimLinkNode(link, firmware): got {} as firmware"

    def __init__(
        self,
        link: FrameLink,
        firmware: Firmware,
        *,
        owns_link: bool = False,
        rx_timeout_s: float = 0.0005,
        clock: Callable[[], float] = time.monotonic,
        skip_stalls_s: float | None = None,
    ) -> None:
        super().__init__(firmware, rx_timeout_s=rx_timeout_s, clock=clock)
        self._faults: FaultInjector | None = firmware.fault_injector
        if self._faults is not None:
            self._faults.plan.check_transport("can")
            from sim_backend.faults import RxVerdict  # loaded with the injector

            self._rx_drop: RxVerdict = RxVerdict.DROP
        self._link = link
        # Lockstep without a fault plan, on a link whose inbox is at hand: poll()'s short
        # way (the frames straight from the queue, the firmware's clock not read).
        inbox = getattr(link, "inbox", None)
        plain = firmware.lockstep and self._faults is None and inbox is not None
        self._plain_inbox = inbox if plain else None
        # A card that queues a lockstep Command until its next frame (QUEUES_COMMANDS,
        # sim_backend.c_sim) takes it as well from the link's queue with that frame: the
        # host's end need not poll the node for it (one poll a cycle, not two).
        queues = plain and getattr(firmware, "QUEUES_COMMANDS", False) is True
        #: the ids of the frames taken with the next one (drivers.types.Pollable's)
        self.deferred_ids: frozenset[int] = (
            frozenset({MessageId.COMMAND << 4 | firmware.node_id}) if queues else frozenset()
        )
        self._owns_link = owns_link
        self._skip_stalls_s = skip_stalls_s
        self.stalls_skipped = 0
        self.stall_time_skipped_s = 0.0
        self._last_poll: float | None = None
        self._skipped = 0
        self._tx_errors = 0

    # --- cooperative mode ---------------------------------------------------------

    def poll(self) -> None:
        """Take every pending frame, feed it to the firmware and send the answers
        (:meth:`sim_backend.can_node.SimCanNode.poll`'s rules).

        Raises:
            RuntimeError: the real-time thread is running (two readers on one link).
        """
        if self._closed:
            return
        if self._thread is not None:
            raise RuntimeError("SimLinkNode.poll() while its real-time thread is running")
        inbox = self._plain_inbox
        if inbox is not None:  # (twice a lockstep cycle: the Sync, the Command)
            handle = self._fw.handle
            while inbox:
                arb_id, data = inbox.popleft()
                if arb_id == _ERROR_ID:
                    self._skipped += 1
                    continue
                out = handle(arb_id, data, 0.0)
                if out:
                    try:  # _send() without its call (a Sync's answer)
                        self._link.send_many(out)
                    except ConnectionError as err:
                        self._send_failed(out, err)
            return
        fw = self._fw
        recv = self._link.recv
        faults = self._faults
        if fw.lockstep:
            now_s = 0.0  # neither the firmware nor the fault injector reads it
        else:
            skip_s = self._skip_stalls_s
            if skip_s is not None:
                wake = self._clock()
                last = self._last_poll
                self._last_poll = wake
                if last is not None and wake - last > skip_s:
                    self._skip_stall(wake - last - skip_s)
            now_s = self._clock() - self._t0
            out = fw.advance_to(now_s)
            if faults is not None:
                out = faults.tx(fw, out, now_s)
            if out:
                self._send(out)
        while (frame := recv(0.0)) is not None:
            arb_id, data = frame
            if arb_id == _ERROR_ID:
                self._skipped += 1
                continue
            if faults is None:
                out = fw.handle(arb_id, data, now_s)
            else:
                out = self._handle_faulty(faults, arb_id, data, now_s)
            if out:
                self._send(out)

    def _take_deferred(self) -> None:
        """The frames the host left for the next one (:attr:`deferred_ids`) handed to the
        card first, before anything reads its counters or changes it (the compiled card
        hands its own queued Commands on at those points)."""
        if self._plain_inbox and self.deferred_ids:
            self.poll()

    def reboot(self) -> None:
        """Reboot the card (:meth:`FirmwareNode.reboot`), the frames left for the next
        one taken first."""
        self._take_deferred()
        super().reboot()

    def inject_fault(self, axis: int, fault: FaultCode, message: str = "injected") -> None:
        """Latch a fault (:meth:`FirmwareNode.inject_fault`), the frames left for the
        next one taken first.

        Raises:
            ValueError: see :meth:`Firmware.inject_fault`.
        """
        self._take_deferred()
        super().inject_fault(axis, fault, message)

    @property
    def stats(self) -> FirmwareStats:
        """The firmware's counters (:attr:`FirmwareNode.stats`), the frames left for the
        next one counted."""
        self._take_deferred()
        return super().stats

    # --- real-time mode -----------------------------------------------------------

    def _run(self) -> None:
        fw = self._fw
        lock = self._lock
        recv = self._link.recv
        clock = self._clock
        stop = self._stop_event
        timeout = self._rx_timeout_s
        faults = self._faults
        skip_s = self._skip_stalls_s
        last = clock()
        try:
            while not stop.is_set():
                frame = recv(timeout)
                if skip_s is not None:
                    wake = clock()
                    gap = wake - last
                    if gap > skip_s:
                        self._skip_stall(gap - timeout)
                    last = wake
                while True:
                    now_s = clock() - self._t0
                    with lock:
                        out = fw.advance_to(now_s)
                        if faults is not None:
                            out = faults.tx(fw, out, now_s)
                        if frame is not None:
                            arb_id, data = frame
                            if arb_id == _ERROR_ID:
                                self._skipped += 1
                            elif faults is None:
                                out += fw.handle(arb_id, data, now_s)
                            else:
                                out += self._handle_faulty(faults, arb_id, data, now_s)
                    if out:
                        self._send(out)
                    if frame is None:
                        break
                    frame = recv(0.0)  # drain a burst without waiting between its frames
        except Exception as err:
            # A dead card must be visible: log it and keep the error for the owner.
            self._error = err
            _log.exception("sim card %d thread died", fw.node_id)

    def _skip_stall(self, lost_s: float) -> None:
        """The process was paused: hold the card's clock back by ``lost_s``
        (:meth:`sim_backend.can_node.SimCanNode._skip_stall`)."""
        with self._lock:
            self._t0 += lost_s
            self.stalls_skipped += 1
            self.stall_time_skipped_s += lost_s
            self._fw.note_event(
                "clock_stall", f"process paused {lost_s * 1e3:.1f} ms: the sim's clock skipped it"
            )

    # --- common -------------------------------------------------------------------

    def _handle_faulty(
        self, faults: FaultInjector, arb_id: int, data: bytes, now_s: float
    ) -> list[Frame]:
        """``firmware.handle`` through the fault injector (caller holds the lock)."""
        fw = self._fw
        verdict = faults.rx(fw, arb_id, data, now_s)
        if verdict is self._rx_drop:
            return faults.tx(fw, [], now_s)
        return faults.tx(fw, fw.handle(arb_id, data, now_s), now_s, verdict)

    def _send(self, frames: list[Frame]) -> None:
        try:
            self._link.send_many(frames)
        except ConnectionError as err:
            self._send_failed(frames, err)

    def _send_failed(self, frames: list[Frame], err: ConnectionError) -> None:
        self._tx_errors += len(frames)
        _log.warning(
            "sim card %d: send of %d frames failed: %s", self._fw.node_id, len(frames), err
        )

    def _transmit(self, frames: list[Frame]) -> None:
        self._send(frames)

    @property
    def link(self) -> FrameLink:
        """The link the card is on."""
        return self._link

    @property
    def skipped_frames(self) -> int:
        """Error frames received and dropped before the firmware."""
        return self._skipped

    @property
    def tx_errors(self) -> int:
        """Frames the link refused to send (it was shut down)."""
        return self._tx_errors

    def _release(self) -> None:
        """Shut the link down if the node owns it."""
        if self._owns_link:
            self._link.shutdown()

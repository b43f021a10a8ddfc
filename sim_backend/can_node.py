"""Put a simulated card (a :class:`sim_backend.firmware_api.Firmware`) on a python-can bus.

Two ways to run it:

* **Cooperative** (lockstep): the host's driver calls :meth:`SimCanNode.poll`
  from its own thread before it waits for frames (``CanCard(peer=node)``). poll()
  drains every pending frame, feeds the firmware and sends its answers. No
  thread switch is involved, so a lockstep run is deterministic.
* **Real time**: :meth:`SimCanNode.start` runs the same loop in a daemon thread
  against the wall clock (``time.monotonic``), advancing the plant between
  frames; :meth:`SimCanNode.stop` joins it.

Only 11-bit data frames reach the firmware; extended-id, remote and error frames
are counted in :attr:`SimCanNode.skipped_frames` and dropped.

A firmware built with a fault plan (``CardFirmware(..., faults=...)``,
:mod:`sim_backend.faults`) has its frames lost, delayed, muted, glitched or turned into
error frames (bus-off) here.

The firmware is guarded by one lock while the real-time thread runs, so the host may read
:meth:`truth_for`, :attr:`events` and :attr:`stats` from its own thread meanwhile; polled
(cooperative), everything happens in one thread and the lock is not taken.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar, Final

import can

from sim_backend.card_types import ERROR_FRAME, Frame
from sim_backend.firmware_api import Firmware
from sim_backend.node import FirmwareNode

if TYPE_CHECKING:  # a card without faults runs without the fault modules
    from sim_backend.faults import FaultInjector, RxVerdict

__all__ = ["DEFAULT_RX_TIMEOUT_S", "SimCanNode"]

_log = logging.getLogger(__name__)

DEFAULT_RX_TIMEOUT_S = 0.0005
"""Real-time thread: longest wait for a frame before the plant is advanced anyway, s."""

_ERROR_ID: Final = ERROR_FRAME[0]

# The attributes of a can.Message (its __slots__ less __weakref__) that _frame and
# _Frame.__deepcopy__ set directly; another python-can version with other slots gets the
# ordinary constructor and copy instead.
_MESSAGE_FIELDS: Final = frozenset(
    {
        "arbitration_id",
        "bitrate_switch",
        "channel",
        "data",
        "dlc",
        "error_state_indicator",
        "is_error_frame",
        "is_extended_id",
        "is_fd",
        "is_remote_frame",
        "is_rx",
        "timestamp",
    }
)
_DIRECT_SLOTS: Final = set(can.Message.__slots__) - {"__weakref__"} == _MESSAGE_FIELDS


class _Frame(can.Message):
    """A frame the card sends: a :class:`can.Message` whose deep copy is cheap.

    python-can's virtual bus deep-copies every message it sends (once per receiver), and
    ``Message.__deepcopy__`` deep-copies the bytearray payload through copyreg: about 8 µs
    a frame, five feedback frames a cycle. The payload is the only mutable field a receiver
    could share, so a new Message with a fresh bytearray is a complete deep copy (the
    channel is deep-copied only if it is not a str/int/None). The copy is a plain
    :class:`can.Message`, as the receiver would get without this class. (drivers.can_card
    has its own copy of this class: sim_backend never imports drivers.)
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        if not _DIRECT_SLOTS:
            return can.Message.__deepcopy__(self, memo)
        new = can.Message.__new__(can.Message)
        new.timestamp = self.timestamp
        new.arbitration_id = self.arbitration_id
        new.is_extended_id = self.is_extended_id
        new.is_remote_frame = self.is_remote_frame
        new.is_error_frame = self.is_error_frame
        channel = self.channel
        new.channel = (
            channel
            if channel is None or isinstance(channel, str | int)
            else copy.deepcopy(channel, memo)
        )
        new.dlc = self.dlc
        new.data = bytearray(self.data)
        new.is_fd = self.is_fd
        new.is_rx = self.is_rx
        new.bitrate_switch = self.bitrate_switch
        new.error_state_indicator = self.error_state_indicator
        return new


def _frame(arb_id: int, data: bytes) -> can.Message:
    """An 11-bit data frame, as ``can.Message(arbitration_id=arb_id, data=data,
    is_extended_id=False)`` builds it, without the keyword-argument constructor."""
    if not _DIRECT_SLOTS:
        return _Frame(arbitration_id=arb_id, data=data, is_extended_id=False)
    msg = _Frame.__new__(_Frame)
    msg.timestamp = 0.0
    msg.arbitration_id = arb_id
    msg.is_extended_id = False
    msg.is_remote_frame = False
    msg.is_error_frame = False
    msg.channel = None
    msg.dlc = len(data)
    msg.data = bytearray(data)
    msg.is_fd = False
    msg.is_rx = True
    msg.bitrate_switch = False
    msg.error_state_indicator = False
    return msg


def _error_frame() -> can.Message:
    """A CAN error frame (the fault injector's :data:`sim_backend.card_types.ERROR_FRAME`)."""
    return can.Message(is_error_frame=True, is_extended_id=False, dlc=0)


class SimCanNode(FirmwareNode):
    """A card's :class:`Firmware` attached to a python-can bus.

    Args:
        bus: any ``can.BusABC`` (tests use ``can.Bus(interface="virtual", channel=...)``).
        firmware: the simulated card.
        owns_bus: shut the bus down in :meth:`close`.
        rx_timeout_s: real-time thread's receive timeout, s (the plant's time
            resolution between frames is the larger of this and one RK4 sub-step).
        clock: monotonic clock in seconds (injectable for tests).
        skip_stalls_s: real time only: when the thread (or, polled cooperatively, the
            caller) was not scheduled for longer than this (s), the card's clock skips
            the pause (``clock_stall`` event, :attr:`stalls_skipped`); polled, the card
            still lives ``skip_stalls_s`` of it. For a card that shares the host's
            process, which pauses with it; None (default) keeps strict wall time.

    Raises:
        TypeError: ``firmware`` is not a :class:`Firmware` (e.g. swapped arguments).
        ValueError: ``rx_timeout_s`` not positive, or the firmware's fault plan has a
            fault a CAN bus cannot carry (``corrupt``).
    """

    _KIND: ClassVar[str] = "SimCanNode"
    _THREAD_PREFIX: ClassVar[str] = "sim-card"
    _BAD_FIRMWARE: ClassVar[str] = "SimCanNode(bus, firmware): got {} as firmware"

    def __init__(
        self,
        bus: can.BusABC,
        firmware: Firmware,
        *,
        owns_bus: bool = False,
        rx_timeout_s: float = DEFAULT_RX_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
        skip_stalls_s: float | None = None,
    ) -> None:
        super().__init__(firmware, rx_timeout_s=rx_timeout_s, clock=clock)
        self._faults: FaultInjector | None = firmware.fault_injector
        if self._faults is not None:
            self._faults.plan.check_transport("can")
            from sim_backend.faults import RxVerdict  # loaded with the injector

            self._rx_drop: RxVerdict = RxVerdict.DROP
        self._bus = bus
        self._owns_bus = owns_bus
        self._skip_stalls_s = skip_stalls_s
        self.stalls_skipped = 0
        self.stall_time_skipped_s = 0.0
        self._last_poll: float | None = None
        self._skipped = 0
        self._tx_errors = 0

    @classmethod
    def open(
        cls,
        firmware: Firmware,
        interface: str = "virtual",
        channel: str | int = "sim",
        **bus_kwargs: Any,
    ) -> SimCanNode:
        """Open a bus with ``can.Bus(interface=..., channel=..., **bus_kwargs)`` and
        attach ``firmware`` to it; the node owns (and will shut down) the bus.

        Raises:
            can.CanError: the bus cannot be opened (python-can's own errors).
        """
        bus = can.Bus(interface=interface, channel=channel, **bus_kwargs)
        return cls(bus, firmware, owns_bus=True)

    # --- cooperative mode ---------------------------------------------------------

    def poll(self) -> None:
        """Drain every pending frame, feed it to the firmware and send the answers.

        A no-op after :meth:`close`. With a real-time firmware the plant is first
        advanced to the clock (in lockstep the clock is irrelevant).

        Raises:
            RuntimeError: the real-time thread is running (two readers on one bus).
            can.CanError: the bus failed to receive.
        """
        if self._closed:
            return
        if self._thread is not None:
            raise RuntimeError("SimCanNode.poll() while its real-time thread is running")
        fw = self._fw
        recv = self._bus.recv
        faults = self._faults
        # No lock: polled, the card runs only in the caller's thread (the real-time thread,
        # the one other user of the lock, is refused above), and every reader of its state
        # (truth_for, events, stats) is that same thread.
        if fw.lockstep:
            # The card keeps its own time (Syncs move it): in lockstep neither the firmware
            # nor the fault injector reads now_s, so the clock is not read.
            now_s = 0.0
        else:
            skip_s = self._skip_stalls_s
            if skip_s is not None:
                wake = self._clock()
                last = self._last_poll
                self._last_poll = wake
                if last is not None and wake - last > skip_s:
                    # Polled from the host's thread: a gap this long means that thread
                    # (and with it this card) was paused; let the card live skip_s of it.
                    self._skip_stall(wake - last - skip_s)
            now_s = self._clock() - self._t0
            out = fw.advance_to(now_s)
            if faults is not None:
                out = faults.tx(fw, out, now_s)
            if out:
                self._send(out)
        while True:
            msg = recv(0.0)
            if msg is None:
                return
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
                self._skipped += 1
                continue
            if faults is None:
                out = fw.handle(msg.arbitration_id, msg.data, now_s)
            else:
                out = self._handle_faulty(faults, msg, now_s)
            if out:
                self._send(out)

    # --- real-time mode -----------------------------------------------------------

    def _run(self) -> None:
        fw = self._fw
        lock = self._lock
        bus = self._bus
        clock = self._clock
        stop = self._stop_event
        timeout = self._rx_timeout_s
        faults = self._faults
        skip_s = self._skip_stalls_s
        last = clock()
        try:
            while not stop.is_set():
                msg = bus.recv(timeout)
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
                        if msg is not None:
                            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
                                self._skipped += 1
                            elif faults is None:
                                out += fw.handle(msg.arbitration_id, msg.data, now_s)
                            else:
                                out += self._handle_faulty(faults, msg, now_s)
                    if out:
                        self._send(out)
                    if msg is None:
                        break
                    # Drain a burst without waiting between its frames.
                    msg = bus.recv(0.0)
        except Exception as err:
            # A dead card must be visible: log it and keep the error for the owner.
            self._error = err
            _log.exception("sim card %d thread died", fw.node_id)

    def _skip_stall(self, lost_s: float) -> None:
        """The whole process was paused (a VM deschedule, a long GC): hold the card's
        clock back by ``lost_s`` so the simulated world paused with it (only when
        built with ``skip_stalls_s``, for a card in the host's own process)."""
        with self._lock:
            self._t0 += lost_s
            self.stalls_skipped += 1
            self.stall_time_skipped_s += lost_s
            self._fw.note_event(
                "clock_stall", f"process paused {lost_s * 1e3:.1f} ms: the sim's clock skipped it"
            )

    # --- common -------------------------------------------------------------------

    def _handle_faulty(self, faults: FaultInjector, msg: can.Message, now_s: float) -> list[Frame]:
        """``firmware.handle`` through the fault injector (caller holds the lock)."""
        fw = self._fw
        verdict = faults.rx(fw, msg.arbitration_id, msg.data, now_s)
        if verdict is self._rx_drop:
            return faults.tx(fw, [], now_s)
        return faults.tx(fw, fw.handle(msg.arbitration_id, msg.data, now_s), now_s, verdict)

    def _send(self, frames: list[Frame]) -> None:
        send = self._bus.send
        for arb_id, data in frames:
            # A new Message per frame: some interfaces keep a reference (LocalBus hands
            # the very object over).
            msg = _error_frame() if arb_id == _ERROR_ID else _frame(arb_id, data)
            try:
                send(msg)
            except can.CanError as err:
                self._tx_errors += 1
                _log.warning("sim card %d: send 0x%03X failed: %s", self._fw.node_id, arb_id, err)

    def _transmit(self, frames: list[Frame]) -> None:
        self._send(frames)

    @property
    def bus(self) -> can.BusABC:
        """The bus the card is on."""
        return self._bus

    @property
    def skipped_frames(self) -> int:
        """Extended-id, remote and error frames dropped before the firmware."""
        return self._skipped

    @property
    def tx_errors(self) -> int:
        """Frames the bus refused to send."""
        return self._tx_errors

    def _release(self) -> None:
        """Shut the bus down if the node owns it."""
        if self._owns_bus:
            try:
                self._bus.shutdown()
            except can.CanError as err:
                _log.warning("sim card %d: bus shutdown failed: %s", self._fw.node_id, err)

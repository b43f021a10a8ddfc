"""The simulated motion card's firmware: a pure state machine (no threads, no I/O).

:class:`CardFirmware` speaks the wire protocol of ``firmware_protocol/PROTOCOL.md``
on behalf of one card and drives a :class:`sim_backend.physics.CartPendulum`.
Frames go in through :meth:`CardFirmware.handle` and the frames the card would
transmit come back as a list of ``(arbitration_id, data)`` pairs; putting them on
a bus is :mod:`sim_backend.can_node`'s job.

Two layers: :class:`sim_backend.firmware_core.FirmwareCore` is the card's state (its
clock and plant, drive, command watchdog, heartbeat, latched faults and reboot; the time
model is described there) and :class:`CardFirmware` adds the frames: the fast path of the
cyclic Sync and Command, the generic decoding and the handlers of every other request.
The values the card takes and gives are :mod:`sim_backend.card_types` (re-exported
here, as are the core's constants).

Choices where the brief and PROTOCOL.md leave room (see also the report):

* The sim boots instantly: the card is READY from construction, never in BOOT.
* Only axis 0 has a drive; enabling axes 1..3 is answered ``REJECTED`` with
  ``detail`` = the axes that have no drive.
* Limit switches latch only while the drive is enabled (§6.8). ``ClearFault`` of
  a limit fault while that switch is still pressed is refused (§6.5: ``REJECTED``,
  ``detail`` = the mask still faulted). The switch is the axis' own: only axis 0 has
  switches, so a limit fault latched on axes 1..3 (by a fault injection) is cleared
  whatever the cart's switches say, as the C card does.
* ``EStop`` always overwrites a latched fault (it is the most important cause).
* A malformed AxisEnable/ClearFault/SetWatchdog/EStop addressed to this card is
  dropped and answered ``Ack(fn, BAD_ARGUMENT, 0)``; an unknown function code
  addressed to this card is answered ``Ack(fn, REJECTED, 0)``; card-to-host
  frames carrying this node id are ignored (never answered, so two cards with
  the same id cannot ping-pong).
* :meth:`CardFirmware.reboot` does **not** latch ``FaultCode.REBOOT``
  (PROTOCOL.md §6.7: reserved in v1; the host detects the reboot from the
  changed ``boot_counter``).
* The first CardHeartbeat goes out at 100 ms of card time, then every 100 ms.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable
from typing import ClassVar

from firmware_protocol import codec
from firmware_protocol.errors import ProtocolError
from firmware_protocol.messages import (
    AXIS_COUNT,
    AXIS_MASK_ALL,
    SETPOINT_SCALE,
    Ack,
    AckResult,
    AxisEnable,
    AxisFeedback,
    CardState,
    ClearFault,
    Command,
    CommandMode,
    EStop,
    FaultCode,
    FeedbackTime,
    Hello,
    HelloReply,
    Homing,
    HostHeartbeat,
    Message,
    MessageId,
    SetWatchdog,
    StatusFlags,
    Sync,
)
from sim_backend.card_types import CardEvent, FirmwareStats, Frame, InitialState
from sim_backend.firmware_core import (
    DEFAULT_WATCHDOG_TIMEOUT_MS,
    HEARTBEAT_PERIOD_S,
    TRUTH_HISTORY,
    FirmwareCore,
)
from sim_backend.pulse import PulseDisturbance

__all__ = [
    "DEFAULT_WATCHDOG_TIMEOUT_MS",
    "HEARTBEAT_PERIOD_S",
    "TRUTH_HISTORY",
    "CardEvent",
    "CardFirmware",
    "FirmwareStats",
    "Frame",
    "InitialState",
    "PulseDisturbance",
]

_log = logging.getLogger(__name__)

_MALFORMED_LOG_FIRST = 20  # then only every _MALFORMED_LOG_EVERY-th one is logged
_MALFORMED_LOG_EVERY = 1000

_DRIVE_AXES_MASK = 0x01  # only axis 0 (the cart) has a drive
_ACKED_FUNCTIONS = frozenset(
    {
        int(MessageId.ESTOP),
        int(MessageId.AXIS_ENABLE),
        int(MessageId.CLEAR_FAULT),
        int(MessageId.SET_WATCHDOG),
        int(MessageId.HOMING),
    }
)
_KNOWN_FUNCTIONS = frozenset(int(m) for m in MessageId)

_STATUS_FOR_FAULT = {
    FaultCode.NONE: StatusFlags(0),
    FaultCode.WATCHDOG: StatusFlags.WATCHDOG | StatusFlags.FAULT,
    FaultCode.ESTOP: StatusFlags.ESTOP | StatusFlags.FAULT,
}
# The same as plain ints, for the hot path (IntFlag arithmetic costs ~1 µs an operation).
_STATUS_INT_FOR_FAULT: dict[FaultCode, int] = {f: int(v) for f, v in _STATUS_FOR_FAULT.items()}
_STATUS_FAULT = int(StatusFlags.FAULT)
_STATUS_ENABLED = int(StatusFlags.ENABLED)
_STATUS_LIMIT_MIN = int(StatusFlags.LIMIT_MIN)
_STATUS_LIMIT_MAX = int(StatusFlags.LIMIT_MAX)

# --- hot-path codecs ----------------------------------------------------------------
# A cycle's Sync and Command and the five feedback frames that answer the Sync skip the
# generic codec (a dataclass per frame and a range check per field): every field they
# pack is in range by construction. Anything the fast path does not accept goes through
# codec.decode, so malformed frames are handled exactly as before;
# _check_fast_codecs() proves at import that the layouts agree with the codec.
_SYNC_LAYOUT = struct.Struct("<H")  # PROTOCOL.md §3.2
_COMMAND_LAYOUT = struct.Struct("<HBBi")  # PROTOCOL.md §3.6
_AXIS_FEEDBACK_LAYOUT = struct.Struct("<iHBB")  # PROTOCOL.md §3.4
_FEEDBACK_TIME_LAYOUT = struct.Struct("<HIBB")  # PROTOCOL.md §3.5
_COMMAND_MODE_BY_CODE: dict[int, CommandMode] = {int(mode): mode for mode in CommandMode}


def _check_fast_codecs() -> None:
    """Fail at import if the hot-path layouts disagree with firmware_protocol.codec."""
    node = 5
    ok = codec.encode(Sync(0xBEEF), node) == (
        MessageId.SYNC << 4 | node,
        _SYNC_LAYOUT.pack(0xBEEF),
    )
    cmd = Command(0xA55A, 3, CommandMode.VELOCITY, -7_654_321)
    ok = ok and codec.encode(cmd, node) == (
        MessageId.COMMAND << 4 | node,
        _COMMAND_LAYOUT.pack(cmd.seq, cmd.axis, int(cmd.mode), cmd.setpoint_micro),
    )
    fb = AxisFeedback(2, -123_456, 0xCAFE, StatusFlags(0x29), FaultCode.DRIVE)
    ok = ok and codec.encode(fb, node) == (
        (MessageId.AXIS_FEEDBACK_0 + 2) << 4 | node,
        _AXIS_FEEDBACK_LAYOUT.pack(fb.count, fb.seq, int(fb.status), int(fb.fault)),
    )
    ft = FeedbackTime(0x1234, 0xDEAD_BEEF, 200, CardState.FAULT)
    ok = ok and codec.encode(ft, node) == (
        MessageId.FEEDBACK_TIME << 4 | node,
        _FEEDBACK_TIME_LAYOUT.pack(ft.seq, ft.card_time_us, ft.boot_counter, int(ft.state)),
    )
    if not ok or AXIS_COUNT != 4:
        raise RuntimeError(
            "sim_backend.firmware hot-path layouts disagree with the codec (or AXIS_COUNT != 4)"
        )


_check_fast_codecs()


class CardFirmware(FirmwareCore):
    """The simulated four-axis motion card (see the module docstring for the rules).

    The constructor is :class:`sim_backend.firmware_core.FirmwareCore`'s: the same
    arguments, the same errors.
    """

    # --- frames in, frames out ----------------------------------------------------

    def handle(self, arb_id: int, data: bytes | bytearray, now_s: float = 0.0) -> list[Frame]:
        """Process one received frame and return the frames the card transmits.

        Frames for other node ids are ignored; malformed frames are counted in
        :attr:`stats`, logged and dropped (some answered with an Ack, see the
        module docstring). Never raises for any frame content.

        Args:
            arb_id: 11-bit CAN id.
            data: payload.
            now_s: real-time mode only: seconds since the time origin; the plant is
                advanced to it first. Ignored in lockstep.

        Raises:
            ValueError: real-time mode and ``now_s`` not finite.
        """
        self._frames_rx += 1
        out: list[Frame] = [] if self.lockstep else self.advance_to(now_s)
        # Fast path for the cyclic frames; whatever it does not take is decoded in full.
        if type(data) is bytes or type(data) is bytearray:
            if arb_id == self._sync_id and len(data) == 2 and type(arb_id) is int:
                self._sync(data[0] | data[1] << 8, out)
                return out
            if arb_id == self._command_id and len(data) == 8 and type(arb_id) is int:
                _seq, axis, mode_code, setpoint_micro = _COMMAND_LAYOUT.unpack(data)
                mode = _COMMAND_MODE_BY_CODE.get(mode_code)
                if mode is not None and axis < AXIS_COUNT:
                    self._command(axis, mode, setpoint_micro)
                    return out
        if not isinstance(arb_id, int) or not 0 <= arb_id <= codec.MAX_ARBITRATION_ID:
            self._foreign += 1
            return out
        if arb_id & 0xF != self.node_id:
            self._foreign += 1
            return out
        try:
            _node, msg = codec.decode(arb_id, data)
        except ProtocolError as err:
            self._on_malformed(arb_id, err, out)
            return out
        handler = self._HANDLERS.get(type(msg))
        if handler is None:
            # A card-to-host message with our node id (another card, or an echo).
            self._ignored_frames += 1
            return out
        handler(self, msg, out)
        return out

    # --- message handlers ---------------------------------------------------------

    def _ack(self, function: int, result: AckResult, detail: int, out: list[Frame]) -> None:
        out.append(codec.encode(Ack(function, result, detail), self.node_id))

    def _on_malformed(self, arb_id: int, err: ProtocolError, out: list[Frame]) -> None:
        self._malformed += 1
        n = self._malformed
        if n <= _MALFORMED_LOG_FIRST or n % _MALFORMED_LOG_EVERY == 0:
            _log.warning(
                "card %d: malformed frame 0x%03X dropped (%s) [%d so far]",
                self.node_id,
                arb_id,
                err,
                n,
            )
        function = arb_id >> 4
        if function in _ACKED_FUNCTIONS:
            self._ack(function, AckResult.BAD_ARGUMENT, 0, out)
        elif function not in _KNOWN_FUNCTIONS:
            self._ack(function, AckResult.REJECTED, 0, out)

    def _on_sync(self, msg: Message, out: list[Frame]) -> None:
        assert isinstance(msg, Sync)
        self._sync(msg.seq, out)

    def _sync(self, seq: int, out: list[Frame]) -> None:
        if self.lockstep:
            if self._synced:
                self._advance(self._ticks_per_period, out)
            self._synced = True
        self._syncs += 1
        # One latch for all four axes, at the same instant (PROTOCOL.md §5).
        phys = self._phys
        counts = phys.encoder_counts(self._rng)
        truth = phys.truth()
        history = self._truth
        history[seq] = truth
        history.move_to_end(seq)
        if len(history) > TRUTH_HISTORY:
            history.popitem(last=False)

        faults = self._faults
        status_for = _STATUS_INT_FOR_FAULT
        f0 = faults[0]
        status0 = status_for.get(f0, _STATUS_FAULT)
        if self._enabled:
            status0 |= _STATUS_ENABLED
        if truth.limit_min:
            status0 |= _STATUS_LIMIT_MIN
        if truth.limit_max:
            status0 |= _STATUS_LIMIT_MAX
        ids = self._axis_feedback_ids
        pack = _AXIS_FEEDBACK_LAYOUT.pack
        f1, f2, f3 = faults[1], faults[2], faults[3]
        # The four axes written out (AXIS_COUNT is 4, checked at import): one extend.
        out += (
            (ids[0], pack(counts[0], seq, status0, f0)),
            (ids[1], pack(counts[1], seq, status_for.get(f1, _STATUS_FAULT), f1)),
            (ids[2], pack(counts[2], seq, status_for.get(f2, _STATUS_FAULT), f2)),
            (ids[3], pack(counts[3], seq, status_for.get(f3, _STATUS_FAULT), f3)),
            (
                self._feedback_time_id,
                _FEEDBACK_TIME_LAYOUT.pack(seq, self.card_time_us, self._boot, self.state),
            ),
        )

    def _on_command(self, msg: Message, out: list[Frame]) -> None:
        assert isinstance(msg, Command)
        self._command(msg.axis, msg.mode, msg.setpoint_micro)

    def _command(self, axis: int, mode: CommandMode, setpoint_micro: int) -> None:
        self._commands += 1
        # Any Command feeds the watchdog (PROTOCOL.md §6.6), applied or not.
        self._wd_deadline = self._ticks + self._wd_ticks
        if axis != 0 or not self._enabled:
            self._ignored_commands += 1
            return
        if self._homing:
            setpoint_micro = self._homing_setpoint(mode, setpoint_micro)
            mode = CommandMode.VELOCITY
        self._setpoint = setpoint_micro * SETPOINT_SCALE
        self._mode = mode

    def _on_hello(self, msg: Message, out: list[Frame]) -> None:
        assert isinstance(msg, Hello)
        pmaj, pmin = self._proto
        fmaj, fmin, fpat = self._fw
        reply = HelloReply(pmaj, pmin, fmaj, fmin, fpat, AXIS_COUNT, self._boot)
        out.append(codec.encode(reply, self.node_id))

    def _on_axis_enable(self, msg: Message, out: list[Frame]) -> None:
        assert isinstance(msg, AxisEnable)
        fn = int(MessageId.AXIS_ENABLE)
        mask = msg.axis_mask
        if not msg.enable:
            if mask & _DRIVE_AXES_MASK:
                self._homing = False  # the host's disable ends it (PROTOCOL.md §6.9)
            if mask & _DRIVE_AXES_MASK and self._enabled:
                self._enabled = False
                self._event("disable", "axis 0 drive disabled by the host")
                _log.info("card %d: axis 0 drive disabled", self.node_id)
            self._ack(fn, AckResult.OK, mask, out)
            return
        no_drive = mask & ~_DRIVE_AXES_MASK
        if no_drive:
            self._ack(fn, AckResult.REJECTED, no_drive, out)
            return
        faulted = mask & self.fault_mask
        if faulted & _DRIVE_AXES_MASK and self._backing_off(*self._phys.limit_switches()):
            faulted &= ~_DRIVE_AXES_MASK  # homing mode: it may drive off the switch (§6.9)
        if faulted:
            self._ack(fn, AckResult.FAULT_ACTIVE, faulted, out)
            return
        if mask & _DRIVE_AXES_MASK:
            if not self._enabled:
                # set_state resets the servo references to the current motion
                # (bumpless enable) even if no disabled sub-step ran since the
                # last disable.
                phys = self._phys
                truth = phys.truth()
                phys.set_state(truth.x_m, truth.xdot_mps, truth.theta_rad, truth.thetadot_radps)
                self._enabled = True
                self._event("enable", "axis 0 drive enabled")
                _log.info("card %d: axis 0 drive enabled", self.node_id)
            # A newly enabled axis holds zero setpoint until its first Command.
            self._setpoint = 0.0
            self._mode = CommandMode.VELOCITY if self._homing else CommandMode.ACCELERATION
            self._wd_deadline = self._ticks + self._wd_ticks
        self._ack(fn, AckResult.OK, mask, out)

    def _on_clear_fault(self, msg: Message, out: list[Frame]) -> None:
        assert isinstance(msg, ClearFault)
        lim_min, lim_max = self._phys.limit_switches()
        still = 0
        cleared: list[str] = []
        for axis in range(AXIS_COUNT):
            if not msg.axis_mask & (1 << axis):
                continue
            fault = self._faults[axis]
            # The cause is the axis' own switch (§6.5); only axis 0, the cart, has any.
            if axis == 0 and (
                (fault is FaultCode.LIMIT_MIN and lim_min)
                or (fault is FaultCode.LIMIT_MAX and lim_max)
            ):
                still |= 1 << axis
                continue
            if fault is not FaultCode.NONE:
                cleared.append(f"axis {axis} {fault.name}")
            self._faults[axis] = FaultCode.NONE
        if cleared:
            self._event("clear_fault", "cleared " + ", ".join(cleared))
        fn = int(MessageId.CLEAR_FAULT)
        if still:
            _log.info("card %d: ClearFault refused, mask 0x%X still faulted", self.node_id, still)
            self._ack(fn, AckResult.REJECTED, still, out)
        else:
            self._ack(fn, AckResult.OK, msg.axis_mask, out)

    def _on_set_watchdog(self, msg: Message, out: list[Frame]) -> None:
        assert isinstance(msg, SetWatchdog)
        self._wd_ms = msg.timeout_ms
        self._wd_ticks = self._ms_to_ticks(msg.timeout_ms)
        self._ack(int(MessageId.SET_WATCHDOG), AckResult.OK, 0, out)

    def _on_homing(self, msg: Message, out: list[Frame]) -> None:
        assert isinstance(msg, Homing)
        fn = int(MessageId.HOMING)
        if self._proto[0] == 1 and self._proto[1] < 1:
            self._ack(fn, AckResult.REJECTED, 0, out)  # a 1.0 card does not know it
            return
        no_drive = msg.axis_mask & ~_DRIVE_AXES_MASK
        if msg.on and no_drive:
            self._ack(fn, AckResult.REJECTED, no_drive, out)
            return
        if msg.axis_mask & _DRIVE_AXES_MASK:
            self._homing = bool(msg.on)
        self._event("homing", "homing mode on axis 0" if self._homing else "homing mode off")
        if self._homing:
            self._release_open_switch()
        self._ack(fn, AckResult.OK, msg.axis_mask, out)

    def _on_estop(self, msg: Message, out: list[Frame]) -> None:
        assert isinstance(msg, EStop)
        self._enabled = False
        self._homing = False
        for axis in range(AXIS_COUNT):
            self._latch_fault(axis, FaultCode.ESTOP, f"EStop received, reason={msg.reason}", out)
        self._ack(int(MessageId.ESTOP), AckResult.OK, AXIS_MASK_ALL, out)

    def _on_host_heartbeat(self, msg: Message, out: list[Frame]) -> None:
        assert isinstance(msg, HostHeartbeat)
        self._host_heartbeat = msg.counter

    # Dispatch by type: one dict lookup per frame on the generic path.
    _HANDLERS: ClassVar[dict[type, Callable[[CardFirmware, Message, list[Frame]], None]]] = {
        Sync: _on_sync,
        Command: _on_command,
        Hello: _on_hello,
        AxisEnable: _on_axis_enable,
        ClearFault: _on_clear_fault,
        SetWatchdog: _on_set_watchdog,
        Homing: _on_homing,
        EStop: _on_estop,
        HostHeartbeat: _on_host_heartbeat,
    }

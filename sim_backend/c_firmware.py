"""The C card firmware (``firmware_protocol/c/hil_card.c``) on the simulated rig.

:class:`CFirmware` is a drop-in for :class:`sim_backend.firmware.CardFirmware`: the same
constructor, ``handle``/``advance_to`` and accessors (both are a
:class:`sim_backend.firmware_api.Firmware`), but the card's state machine is the
portable C one that a real card runs, loaded as a shared library with ctypes
(:mod:`sim_backend.c_bindings`). Its hardware interface (``hil_hal_t``) is implemented
here on the project's own pendulum physics (:class:`sim_backend.physics.CartPendulum`):

* ``now_us``: the card clock, whole RK4 sub-steps since the last boot, in µs;
* ``latch_encoders``: :meth:`CartPendulum.encoder_counts` with the seeded noise
  generator (one draw per Sync, as the Python card does, so the same seed gives the
  same counts);
* ``read_limits``: :meth:`CartPendulum.limit_switches` (axis 0, the cart);
* ``drive_enable`` / ``drive_setpoint``: the servo of axis 0 (the only drive, as on
  the Python card), bumpless on enable;
* ``send``: appends to the frames that ``handle`` returns.

Time is simulated as in :mod:`sim_backend.firmware`: the plant is advanced in runs of
sub-steps that end where the C card has timed work (``hil_card_us_until_due``: the
heartbeat, the watchdog deadline), at a pulse disturbance's edges and at the first
sub-step that presses a limit switch; ``hil_card_poll`` runs after each run. In
lockstep each Sync after the first first advances exactly one period, then the C card
latches. So at the default 1 kHz sub-step rate the C card's clock, watchdog and
heartbeat fall on exactly the sub-steps of the Python card's.

The library is compiled on first use (:func:`sim_backend.c_bindings.load_library`, or
``$HIL_CFIRMWARE_LIB``); without a C compiler construction raises CFirmwareUnavailable.
"""

from __future__ import annotations

import ctypes
import logging
import math
from collections import OrderedDict, deque
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from firmware_protocol.messages import (
    AXIS_COUNT,
    PROTOCOL_VERSION,
    SETPOINT_SCALE,
    CardState,
    CommandMode,
    FaultCode,
    MessageId,
)
from sim_backend.c_bindings import (
    DECODE_ERROR_TEXT,
    LIBRARY_ENV,
    CConfig,
    CEvent,
    CFirmwareUnavailable,
    CFrame,
    CStats,
    EventKind,
    FaultCause,
    limit_bits,
    load_library,
)
from sim_backend.card_setup import card_setup, operator_hands
from sim_backend.card_types import (
    DEFAULT_WATCHDOG_TIMEOUT_MS,
    TRUTH_HISTORY,
    CardEvent,
    Frame,
    InitialState,
    latch_log_level,
    pulse_windows,
)
from sim_backend.params import SimParams

if TYPE_CHECKING:  # a card without faults or operator runs without their modules
    from sim_backend.card_stats import FirmwareStats
    from sim_backend.faults import Fault, FaultInjector, FaultPlan
    from sim_backend.operator import ScriptedOperator
    from sim_backend.physics import CartPendulum
    from sim_backend.pulse import PulseDisturbance
    from sim_backend.truth import Truth

# The library's loader is sim_backend.c_bindings'; re-exported for CFirmware's users.
__all__ = ["LIBRARY_ENV", "CFirmware", "CFirmwareUnavailable", "load_library"]

_log = logging.getLogger(__name__)

_EVENT_HISTORY: Final = 10_000
_MALFORMED_LOG_FIRST: Final = 20
_MALFORMED_LOG_EVERY: Final = 1000
_DRIVE_MASK: Final = 0x01  # only axis 0 (the cart) has a drive, as on the Python card


class CFirmware:
    """The C firmware on the simulated rig; the interface of
    :class:`sim_backend.firmware.CardFirmware` (see there for the arguments).

    Args:
        library: a prebuilt library to load (see :func:`load_library`).

    Raises:
        ValueError: as :class:`CardFirmware` (a bad node id, version, boot counter,
            initial state, watchdog timeout or fault).
        CFirmwareUnavailable: the C firmware cannot be built or loaded.
    """

    def __init__(
        self,
        params: SimParams,
        *,
        node_id: int | None = None,
        lockstep: bool = True,
        seed: int = 0,
        initial_state: InitialState | None = None,
        initial_angle_rad: float | None = None,
        protocol_version: tuple[int, int] = PROTOCOL_VERSION,
        fw_version: tuple[int, int, int] = (1, 1, 0),
        boot_counter: int = 1,
        disturbances: Sequence[PulseDisturbance] = (),
        watchdog_timeout_ms: int = DEFAULT_WATCHDOG_TIMEOUT_MS,
        faults: FaultPlan | Sequence[str | Fault] | None = None,
        library: str | Path | None = None,
        operator: ScriptedOperator | None = None,
    ) -> None:
        # here, not at import: the compiled sim (a CFirmware) has its plant and HAL in C
        from sim_backend import c_hal
        from sim_backend.physics import CartPendulum

        setup = card_setup(
            params,
            plant=CartPendulum,
            node_id=node_id,
            protocol_version=protocol_version,
            fw_version=fw_version,
            boot_counter=boot_counter,
            watchdog_timeout_ms=watchdog_timeout_ms,
            initial_state=initial_state,
            initial_angle_rad=initial_angle_rad,
            seed=seed,
            faults=faults,
        )
        node, boot = setup.node_id, setup.boot_counter
        self._proto = setup.protocol_version
        self._fw = setup.fw_version
        self._default_wd_ms = setup.watchdog_ms

        self.params = params
        self.node_id = node
        self.lockstep = bool(lockstep)
        self._phys = setup.physics
        self._rng = setup.rng
        self._fault_injector = setup.fault_injector
        self._lib = load_library(library)
        self._hands = operator_hands(operator, params, self._event)

        self._rk4_hz = params.rk4_hz
        self._h_s = 1.0 / params.rk4_hz
        self._us_per_tick = 1e6 / params.rk4_hz
        self._ticks_per_period = params.substeps_per_period
        self._pulses = pulse_windows(disturbances, params.rk4_hz)
        self._ticks = 0
        self._synced = False
        self._boot = boot
        self._boot_tick = 0
        # What the C card has told the drive of axis 0 (its HAL state).
        self._enabled = False
        self._setpoint = 0.0
        self._mode = CommandMode.ACCELERATION
        self._latched: Truth | None = None
        self._truth: OrderedDict[int, Truth] = OrderedDict()
        self._events: deque[CardEvent] = deque(maxlen=_EVENT_HISTORY)
        self._event_count = 0
        self._out: list[Frame] = []
        self._port_message = ""
        self._cleared_from: tuple[FaultCode, ...] = ()
        self._callback_error: BaseException | None = None
        self._malformed_logged = 0
        # what each axis has latched, as the events told (for latch_log_level)
        self._latched_faults = [FaultCode.NONE] * AXIS_COUNT

        self._sync_id = MessageId.SYNC << 4 | node
        self._clear_fault_id = MessageId.CLEAR_FAULT << 4 | node
        self._frame = CFrame()
        self._frame_data = ctypes.addressof(self._frame) + CFrame.data.offset
        self._stats_buf = CStats()
        # The C card counts since its boot, stats since construction (None: the first boot).
        self._stats_before_boot: FirmwareStats | None = None
        size = int(self._lib.hil_card_sizeof())
        self._card = (ctypes.c_uint64 * ((size + 7) // 8))()
        self._card_p = ctypes.cast(self._card, ctypes.c_void_p)
        # The callbacks must outlive the card: they are kept in the HAL struct here.
        self._hal = c_hal.CHal(
            None,
            c_hal.NowUsFn(self._cb_now_us),
            c_hal.LatchFn(self._cb_latch),
            c_hal.ReadLimitsFn(self._cb_read_limits),
            c_hal.DriveEnableFn(self._cb_drive_enable),
            c_hal.DriveSetpointFn(self._cb_drive_setpoint),
            c_hal.SendFn(self._cb_send),
            c_hal.EventFn(self._cb_event),
        )
        self._boot_card()

    # --- the HAL, as ctypes callbacks (an exception is kept and raised after the call) ---

    def _failed(self, err: BaseException) -> None:
        if self._callback_error is None:
            self._callback_error = err

    def _check_callbacks(self) -> None:
        err = self._callback_error
        if err is not None:
            self._callback_error = None
            raise err

    def _now_us(self) -> int:
        return round((self._ticks - self._boot_tick) * self._us_per_tick) & 0xFFFF_FFFF

    def _cb_now_us(self, _ctx: Any) -> int:
        return round((self._ticks - self._boot_tick) * self._us_per_tick) & 0xFFFF_FFFF

    def _cb_latch(self, _ctx: Any, counts: Any) -> None:
        try:
            c0, c1, c2, c3 = self._phys.encoder_counts(self._rng)
            counts[0], counts[1], counts[2], counts[3] = c0, c1, c2, c3
            self._latched = self._phys.truth()
        except BaseException as err:
            self._failed(err)

    def _cb_read_limits(self, _ctx: Any) -> int:
        lim_min, lim_max = self._phys.limit_switches()
        return limit_bits(0, lim_min, lim_max)

    def _cb_drive_enable(self, _ctx: Any, axis: int, enable: bool) -> None:
        try:
            if axis != 0:
                return
            if enable and not self._enabled:
                # Reset the servo references to the current motion (bumpless enable),
                # even if no disabled sub-step ran since the last disable.
                t = self._phys.truth()
                self._phys.set_state(t.x_m, t.xdot_mps, t.theta_rad, t.thetadot_radps)
            self._enabled = bool(enable)
        except BaseException as err:
            self._failed(err)

    def _cb_drive_setpoint(self, _ctx: Any, axis: int, mode: int, setpoint_micro: int) -> None:
        if axis == 0:
            self._setpoint = setpoint_micro * SETPOINT_SCALE
            self._mode = CommandMode.VELOCITY if mode == 1 else CommandMode.ACCELERATION

    def _cb_send(self, _ctx: Any, frame: Any) -> bool:
        f = frame.contents
        self._out.append((f.id, bytes(f.data)[: f.dlc]))
        return True

    def _cb_event(self, _ctx: Any, event: Any) -> None:
        try:
            x_m = self._phys.truth().x_m
            self._on_event(event.contents, self.time_s, x_m, self.watchdog_timeout_ms)
        except BaseException as err:
            self._failed(err)

    # --- events ---------------------------------------------------------------------

    def _event(self, kind: str, message: str, t_s: float | None = None) -> None:
        self._events.append(CardEvent(self.time_s if t_s is None else t_s, kind, message))
        self._event_count += 1

    @staticmethod
    def _axes(mask: int) -> str:
        axes = [str(a) for a in range(AXIS_COUNT) if mask >> a & 1]
        return ("axis " if len(axes) == 1 else "axes ") + ", ".join(axes)

    def _on_event(self, ev: CEvent, t_s: float, x_m: float, wd_ms: int) -> None:
        """Log and record one event of the C card, which happened at ``t_s`` (the cart at
        ``x_m``, the watchdog timeout ``wd_ms``)."""
        kind = ev.kind
        if kind == EventKind.FAULT:
            fault = FaultCode(ev.code)
            if ev.cause == FaultCause.WATCHDOG:
                why = f"command watchdog: no Command for {wd_ms} ms"
            elif ev.cause == FaultCause.LIMIT:
                side = "min" if fault is FaultCode.LIMIT_MIN else "max"
                why = f"{side} limit switch pressed at x={x_m:+.4f} m"
            elif ev.cause == FaultCause.ESTOP:
                why = f"EStop received, reason={ev.reason}"
            else:
                why = self._port_message
            text = f"axis {ev.axis}: {fault.name} latched, drive disabled ({why})"
            self._event(fault.name.lower(), text, t_s)
            previous = self._latched_faults[ev.axis]
            self._latched_faults[ev.axis] = fault
            level = latch_log_level(ev.axis, fault, previous)
            _log.log(level, "card %d at t=%.3f s: %s", self.node_id, t_s, text)
        elif kind == EventKind.ENABLE:
            self._event("enable", f"{self._axes(ev.mask)} drive enabled", t_s)
            _log.info("card %d: %s drive enabled", self.node_id, self._axes(ev.mask))
        elif kind == EventKind.DISABLE:
            self._event("disable", f"{self._axes(ev.mask)} drive disabled by the host", t_s)
            _log.info("card %d: %s drive disabled", self.node_id, self._axes(ev.mask))
        elif kind == EventKind.CLEAR:
            before = self._cleared_from
            cleared = [
                f"axis {a} {before[a].name}" if before else f"axis {a}"
                for a in range(AXIS_COUNT)
                if ev.mask >> a & 1
            ]
            self._event("clear_fault", "cleared " + ", ".join(cleared), t_s)
            for a in range(AXIS_COUNT):
                if ev.mask >> a & 1:
                    self._latched_faults[a] = FaultCode.NONE
        elif kind == EventKind.HOMING:
            mask = ev.mask
            now = f"homing mode on {self._axes(mask)}" if mask else "homing mode off"
            self._event("homing", now, t_s)
        elif kind == EventKind.RELEASE:
            self._event(
                "release", f"{self._axes(ev.mask)}: limit fault released, the switch is open", t_s
            )
            for a in range(AXIS_COUNT):
                if ev.mask >> a & 1:
                    self._latched_faults[a] = FaultCode.NONE
        elif kind == EventKind.MALFORMED:
            self._malformed_logged += 1
            n = self._malformed_logged
            if n <= _MALFORMED_LOG_FIRST or n % _MALFORMED_LOG_EVERY == 0:
                _log.warning(
                    "card %d: malformed frame 0x%03X dropped (%s) [%d so far]",
                    self.node_id,
                    ev.can_id,
                    DECODE_ERROR_TEXT.get(ev.code, f"error {ev.code}"),
                    n,
                )
        elif kind == EventKind.TX_FAILED:  # never: _cb_send always queues
            _log.error("card %d: frame 0x%03X not sent", self.node_id, ev.can_id)

    # --- booting ----------------------------------------------------------------------

    def _boot_card(self) -> None:
        config = CConfig(
            self.node_id,
            self._boot,
            _DRIVE_MASK,
            self._fw[0],
            self._fw[1],
            self._fw[2],
            self._proto[0],
            self._proto[1],
            self._default_wd_ms,
        )
        self._latched_faults = [FaultCode.NONE] * AXIS_COUNT  # a boot clears them
        rc = self._lib.hil_card_init(self._card_p, ctypes.byref(self._hal), ctypes.byref(config))
        self._check_callbacks()
        if rc != 0:
            raise RuntimeError(f"hil_card_init failed ({rc})")
        # The sim boots instantly: BOOT -> READY at once, as the Python card.
        self._lib.hil_card_start(self._card_p)

    # --- time -----------------------------------------------------------------------

    def _advance(self, n_ticks: int) -> None:
        """Advance the plant ``n_ticks`` sub-steps in runs, polling the C card after each
        (see the module docstring)."""
        phys = self._phys
        lib = self._lib
        card = self._card_p
        pulses = self._pulses
        step = phys.step_substeps
        us_per_tick = self._us_per_tick
        while n_ticks > 0:
            tick = self._ticks
            n = n_ticks
            due_us = lib.hil_card_us_until_due(card, self._now_us())
            to_due = max(1, math.ceil(due_us / us_per_tick - 1e-9))
            if to_due < n:
                n = to_due
            f_cart = f_pole = 0.0
            if pulses:
                for start, end, on_pole, force in pulses:
                    if start <= tick < end:
                        if on_pole:
                            f_pole += force
                        else:
                            f_cart += force
                        if end - tick < n:
                            n = end - tick
                    elif tick < start and start - tick < n:
                        n = start - tick
            enabled = self._enabled
            torques = None
            if self._hands is not None:
                torques, f_push, n = self._hands.apply(tick, n, phys, enabled)
                f_cart += f_push
            done = step(
                n,
                self._setpoint,
                self._mode,
                enabled,
                f_cart,
                f_pole,
                stop_at_limit=enabled,
                link_torques_Nm=torques,
            )
            self._ticks += done
            n_ticks -= done
            lib.hil_card_poll(card)
            self._check_callbacks()

    # --- public API (as CardFirmware) ---------------------------------------------------

    def handle(self, arb_id: int, data: bytes | bytearray, now_s: float = 0.0) -> list[Frame]:
        """Process one received frame and return the frames the card transmits (see
        :meth:`CardFirmware.handle`). Never raises for any frame content.

        Raises:
            ValueError: real-time mode and ``now_s`` not finite.
        """
        out: list[Frame] = [] if self.lockstep else self.advance_to(now_s)
        self._out = out
        valid_id = type(arb_id) is int and 0 <= arb_id <= 0x7FF
        is_bytes = isinstance(data, bytes | bytearray | memoryview)
        n = len(data) if is_bytes else 0xFF
        if self.lockstep and arb_id == self._sync_id and n == 2 and valid_id:
            # Lockstep (PROTOCOL.md §5): the Sync moves time one period, then latches.
            if self._synced:
                self._advance(self._ticks_per_period)
            self._synced = True
        if arb_id == self._clear_fault_id and valid_id:
            self._cleared_from = self.faults
        frame = self._frame
        frame.id = arb_id if valid_id else 0xFFFF  # the C card counts it as foreign
        frame.dlc = min(n, 0xFF)
        if is_bytes and n:
            payload = bytes(data[:8])
            ctypes.memmove(self._frame_data, payload, len(payload))
        self._latched = None
        self._lib.hil_card_rx(self._card_p, ctypes.byref(frame))
        self._check_callbacks()
        latched = self._latched
        if latched is not None and is_bytes:
            seq = data[0] | data[1] << 8
            history = self._truth
            history[seq] = latched
            history.move_to_end(seq)
            if len(history) > TRUTH_HISTORY:
                history.popitem(last=False)
        return out

    def advance_to(self, now_s: float) -> list[Frame]:
        """Real time: advance the plant to ``now_s`` (whole sub-steps) and return the
        frames produced meanwhile; a no-op returning ``[]`` in lockstep.

        Raises:
            ValueError: ``now_s`` not finite.
        """
        if not math.isfinite(now_s):
            raise ValueError(f"now_s must be finite, got {now_s!r}")
        out: list[Frame] = []
        if self.lockstep:
            return out
        target = math.floor(now_s * self._rk4_hz + 1e-9)
        if target > self._ticks:
            self._out = out
            self._advance(target - self._ticks)
        return out

    def truth_for(self, seq: int) -> Truth | None:
        """Ground truth latched at the Sync ``seq`` (mod 65536), or None."""
        return self._truth.get(seq & 0xFFFF)

    def truth(self) -> Truth:
        """Ground truth now."""
        return self._phys.truth()

    def reboot(self) -> None:
        """Simulate a card reset (as :meth:`CardFirmware.reboot`): the C card is
        initialised again with ``boot_counter`` + 1; the plant keeps moving."""
        self._boot = (self._boot + 1) & 0xFF
        self._boot_tick = self._ticks
        self._stats_before_boot = self.stats
        self._out = []  # hil_card_init transmits nothing
        self._boot_card()
        self._event("reboot", f"card rebooted, boot_counter={self._boot}, drive disabled")

    def inject_fault(self, axis: int, fault: FaultCode, message: str = "injected") -> list[Frame]:
        """Latch ``fault`` on ``axis`` as the port's ``hil_card_fault`` does (an
        amplifier fault, bus-off): drives disabled, a FaultEvent returned.

        Raises:
            ValueError: axis outside 0..3, or ``fault`` is NONE.
        """
        if not 0 <= axis < AXIS_COUNT:
            raise ValueError(f"axis must be 0..{AXIS_COUNT - 1}, got {axis!r}")
        fault = FaultCode(fault)
        if fault is FaultCode.NONE:
            raise ValueError("cannot inject FaultCode.NONE")
        out: list[Frame] = []
        self._out = out
        self._port_message = message
        rc = self._lib.hil_card_fault(self._card_p, axis, int(fault))
        self._check_callbacks()
        if rc != 0:
            raise ValueError(f"hil_card_fault refused axis {axis}, {fault.name} ({rc})")
        return out

    def note_event(self, kind: str, message: str) -> None:
        """Add an event to :attr:`events` at the current simulation time."""
        self._event(kind, message)

    @property
    def fault_injector(self) -> FaultInjector | None:
        """The injector of the faults given to the constructor (None without faults)."""
        return self._fault_injector

    @property
    def physics(self) -> CartPendulum:
        """The simulated plant (for test harnesses)."""
        return self._phys

    @property
    def events(self) -> list[CardEvent]:
        """A copy of the event log, oldest first (at most the last 10 000)."""
        return list(self._events)

    @property
    def event_count(self) -> int:
        """How many events the card has noted since it was built."""
        return self._event_count

    @property
    def stats(self) -> FirmwareStats:
        """A snapshot of the C card's frame counters, summed over its boots."""
        from sim_backend.card_stats import FirmwareStats  # made when a card is first asked

        s = self._stats_buf
        self._lib.hil_card_get_stats(self._card_p, ctypes.byref(s))
        return (self._stats_before_boot or FirmwareStats()).plus(s)

    @property
    def time_s(self) -> float:
        """Simulation time, s (whole sub-steps since construction)."""
        return self._ticks * self._h_s

    @property
    def card_time_us(self) -> int:
        """The card clock, µs since the last boot, wrapped to u32."""
        return self._now_us()

    @property
    def boot_counter(self) -> int:
        """Boot counter of the current boot, 0..255."""
        return self._boot

    @property
    def state(self) -> CardState:
        """The C card's state."""
        return CardState(self._lib.hil_card_state(self._card_p))

    @property
    def drive_enabled(self) -> bool:
        """True while the cart drive (axis 0) is enabled."""
        return self._enabled

    @property
    def faults(self) -> tuple[FaultCode, ...]:
        """The latched fault of each axis."""
        fault_of = self._lib.hil_card_fault_of
        return tuple(FaultCode(fault_of(self._card_p, a)) for a in range(AXIS_COUNT))

    @property
    def fault_mask(self) -> int:
        """Bit i set if axis i has a latched fault."""
        return int(self._lib.hil_card_fault_mask(self._card_p))

    @property
    def watchdog_timeout_ms(self) -> int:
        """Current command watchdog timeout, ms."""
        return int(self._lib.hil_card_watchdog_ms(self._card_p))

    @property
    def last_host_heartbeat(self) -> int | None:
        """Counter of the last HostHeartbeat since boot (the card does not act on it)."""
        counter = int(self._lib.hil_card_last_host_heartbeat(self._card_p))
        return None if counter < 0 else counter

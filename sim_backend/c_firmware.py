"""The C card firmware (``firmware_protocol/c/hil_card.c``) on the simulated rig.

:class:`CFirmware` is a drop-in for :class:`sim_backend.firmware.CardFirmware`: the same
constructor, ``handle``/``advance_to`` and accessors, but the card's state machine is the
portable C one that a real card runs, loaded as a shared library with ctypes. Its
hardware interface (``hil_hal_t``) is implemented here on the project's own pendulum
physics (:class:`sim_backend.physics.CartPendulum`):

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

The library is compiled on first use (:func:`firmware_protocol.c_build.build_shared`)
unless ``$HIL_CFIRMWARE_LIB`` names a prebuilt one; without a C compiler construction
raises :class:`CFirmwareUnavailable` ("--firmware c needs a C compiler ...").
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
import threading
from collections import OrderedDict, deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from firmware_protocol import c_build
from firmware_protocol.messages import (
    AXIS_COUNT,
    PROTOCOL_VERSION,
    SETPOINT_SCALE,
    CardState,
    CommandMode,
    FaultCode,
    MessageId,
)
from sim_backend.faults import Fault, FaultInjector, FaultPlan, as_plan
from sim_backend.firmware import (
    DEFAULT_WATCHDOG_TIMEOUT_MS,
    TRUTH_HISTORY,
    CardEvent,
    FirmwareStats,
    Frame,
    InitialState,
    PulseDisturbance,
    _check_u8_tuple,
    _split_initial_state,
)
from sim_backend.params import SimParams
from sim_backend.physics import CartPendulum, Truth

__all__ = ["LIBRARY_ENV", "CFirmware", "CFirmwareUnavailable", "load_library"]

_log = logging.getLogger(__name__)

LIBRARY_ENV: Final = "HIL_CFIRMWARE_LIB"
"""Environment variable naming a prebuilt library (skips the compiler)."""

_EVENT_HISTORY: Final = 10_000
_MALFORMED_LOG_FIRST: Final = 20
_MALFORMED_LOG_EVERY: Final = 1000
_DRIVE_MASK: Final = 0x01  # only axis 0 (the cart) has a drive, as on the Python card


class CFirmwareUnavailable(RuntimeError):
    """The C firmware cannot be built or loaded (no C compiler, a failed build)."""


# --- the C types (hil_protocol.h, hil_card.h) ---------------------------------------

_u8, _u16, _u32, _i32 = ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint32, ctypes.c_int32


class _Frame(ctypes.Structure):
    _fields_ = [("id", _u16), ("dlc", _u8), ("data", _u8 * 8)]


class _Event(ctypes.Structure):
    _fields_ = [
        ("kind", _u8),
        ("axis", _u8),
        ("code", _u8),
        ("mask", _u8),
        ("cause", _u8),
        ("reason", _u8),
        ("can_id", _u16),
        ("time_us", _u32),
    ]


_NOW_US = ctypes.CFUNCTYPE(_u32, ctypes.c_void_p)
_LATCH = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(_i32))
_READ_LIMITS = ctypes.CFUNCTYPE(_u8, ctypes.c_void_p)
_DRIVE_ENABLE = ctypes.CFUNCTYPE(None, ctypes.c_void_p, _u8, ctypes.c_bool)
_DRIVE_SETPOINT = ctypes.CFUNCTYPE(None, ctypes.c_void_p, _u8, _u8, _i32)
_SEND = ctypes.CFUNCTYPE(ctypes.c_bool, ctypes.c_void_p, ctypes.POINTER(_Frame))
_EVENT = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(_Event))


class _Hal(ctypes.Structure):
    _fields_ = [
        ("ctx", ctypes.c_void_p),
        ("now_us", _NOW_US),
        ("latch_encoders", _LATCH),
        ("read_limits", _READ_LIMITS),
        ("drive_enable", _DRIVE_ENABLE),
        ("drive_setpoint", _DRIVE_SETPOINT),
        ("send", _SEND),
        ("event", _EVENT),
    ]


class _Config(ctypes.Structure):
    _fields_ = [
        ("node_id", _u8),
        ("boot_counter", _u8),
        ("drive_mask", _u8),
        ("fw_major", _u8),
        ("fw_minor", _u8),
        ("fw_patch", _u8),
        ("proto_major", _u8),
        ("proto_minor", _u8),
        ("watchdog_ms", _u16),
    ]


class _Stats(ctypes.Structure):
    _fields_ = [
        (name, _u32)
        for name in (
            "frames_rx",
            "malformed",
            "foreign",
            "ignored_frames",
            "ignored_commands",
            "syncs",
            "commands",
            "faults_latched",
            "tx_failed",
        )
    ]


_EVENT_FAULT, _EVENT_ENABLE, _EVENT_DISABLE, _EVENT_CLEAR, _EVENT_MALFORMED = 1, 2, 3, 4, 5
_EVENT_TX_FAILED = 6
_CAUSE_WATCHDOG, _CAUSE_LIMIT, _CAUSE_ESTOP, _CAUSE_PORT = 1, 2, 3, 4
_ERROR_TEXT: Final = {
    1: "not an 11-bit id",
    2: "node id 0",
    3: "unknown function",
    4: "wrong length",
    5: "field out of range",
}
_LIMIT_MIN_AXIS0: Final = 0x01
_LIMIT_MAX_AXIS0: Final = 0x10

_LIB_LOCK = threading.Lock()
_LIBS: dict[str, ctypes.CDLL] = {}


def _declare(lib: ctypes.CDLL) -> None:
    p = ctypes.c_void_p
    signatures: dict[str, tuple[Any, list[Any]]] = {
        "hil_card_sizeof": (ctypes.c_size_t, []),
        "hil_card_init": (ctypes.c_int, [p, ctypes.POINTER(_Hal), ctypes.POINTER(_Config)]),
        "hil_card_start": (None, [p]),
        "hil_card_rx": (None, [p, ctypes.POINTER(_Frame)]),
        "hil_card_poll": (None, [p]),
        "hil_card_us_until_due": (_u32, [p, _u32]),
        "hil_card_fault": (ctypes.c_int, [p, _u8, _u8]),
        "hil_card_state": (_u8, [p]),
        "hil_card_fault_mask": (_u8, [p]),
        "hil_card_enabled_mask": (_u8, [p]),
        "hil_card_fault_of": (_u8, [p, _u8]),
        "hil_card_watchdog_ms": (_u16, [p]),
        "hil_card_last_host_heartbeat": (ctypes.c_int, [p]),
        "hil_card_get_stats": (None, [p, ctypes.POINTER(_Stats)]),
    }
    for name, (restype, argtypes) in signatures.items():
        fn = getattr(lib, name)
        fn.restype = restype
        fn.argtypes = argtypes


def load_library(path: str | Path | None = None) -> ctypes.CDLL:
    """The C firmware as a loaded library (built on first use, then cached).

    Args:
        path: a prebuilt library; None: ``$HIL_CFIRMWARE_LIB`` if set, else build
            (:func:`firmware_protocol.c_build.build_shared`, cached by source hash).

    Raises:
        CFirmwareUnavailable: no C compiler, the build failed, or the library cannot
            be loaded.
    """
    if path is None:
        env = os.environ.get(LIBRARY_ENV)
        path = Path(env) if env else None
    with _LIB_LOCK:
        try:
            built = Path(path) if path is not None else c_build.build_shared()
        except (c_build.CCompilerUnavailable, c_build.CBuildError, OSError) as err:
            raise CFirmwareUnavailable(str(err)) from err
        key = str(built)
        lib = _LIBS.get(key)
        if lib is None:
            try:
                lib = ctypes.CDLL(key)
                _declare(lib)
            except (OSError, AttributeError) as err:
                raise CFirmwareUnavailable(f"cannot load the C firmware {key}: {err}") from err
            _LIBS[key] = lib
        return lib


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
        fw_version: tuple[int, int, int] = (1, 0, 0),
        boot_counter: int = 1,
        disturbances: Sequence[PulseDisturbance] = (),
        watchdog_timeout_ms: int = DEFAULT_WATCHDOG_TIMEOUT_MS,
        faults: FaultPlan | Sequence[str | Fault] | None = None,
        library: str | Path | None = None,
    ) -> None:
        node = params.node_id if node_id is None else node_id
        if isinstance(node, bool) or not isinstance(node, int) or not 1 <= node <= 15:
            raise ValueError(f"node_id must be 1..15, got {node!r}")
        self._proto = _check_u8_tuple("protocol_version", protocol_version, 2)
        self._fw = _check_u8_tuple("fw_version", fw_version, 3)
        (boot,) = _check_u8_tuple("boot_counter", (boot_counter,), 1)
        if (
            isinstance(watchdog_timeout_ms, bool)
            or not isinstance(watchdog_timeout_ms, int)
            or not 10 <= watchdog_timeout_ms <= 60_000
        ):
            raise ValueError(f"watchdog_timeout_ms must be 10..60000, got {watchdog_timeout_ms!r}")
        self._default_wd_ms = watchdog_timeout_ms

        self.params = params
        self.node_id = node
        self.lockstep = bool(lockstep)
        self._phys = CartPendulum.from_params(params)
        if initial_state is not None and initial_angle_rad is not None:
            raise ValueError("give initial_state or initial_angle_rad, not both")
        if initial_state is None:
            initial_state = 0.0 if initial_angle_rad is None else float(initial_angle_rad)
        x, xd, ths, thds = _split_initial_state(initial_state, self._phys.n_links)
        self._phys.set_state(x, xd, ths, thds)
        self._rng = np.random.default_rng(seed)
        plan = as_plan(faults)
        self._fault_injector = (
            FaultInjector(plan, seed=seed, node_id=node, period_s=params.period_s) if plan else None
        )
        self._lib = load_library(library)

        self._rk4_hz = params.rk4_hz
        self._h_s = 1.0 / params.rk4_hz
        self._us_per_tick = 1e6 / params.rk4_hz
        self._ticks_per_period = params.substeps_per_period
        self._pulses = tuple(
            (
                round(d.t_start_s * params.rk4_hz),
                round((d.t_start_s + d.width_s) * params.rk4_hz),
                d.target == "pole",
                float(d.force_N),
            )
            for d in disturbances
        )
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
        self._out: list[Frame] = []
        self._port_message = ""
        self._cleared_from: tuple[FaultCode, ...] = ()
        self._callback_error: BaseException | None = None
        self._malformed_logged = 0

        self._sync_id = MessageId.SYNC << 4 | node
        self._clear_fault_id = MessageId.CLEAR_FAULT << 4 | node
        self._frame = _Frame()
        self._frame_data = ctypes.addressof(self._frame) + _Frame.data.offset
        self._stats_buf = _Stats()
        # The C card counts since its boot; these are since construction (as CardFirmware).
        self._stats_before_boot = FirmwareStats()
        size = int(self._lib.hil_card_sizeof())
        self._card = (ctypes.c_uint64 * ((size + 7) // 8))()
        self._card_p = ctypes.cast(self._card, ctypes.c_void_p)
        # The callbacks must outlive the card: they are kept in the HAL struct here.
        self._hal = _Hal(
            None,
            _NOW_US(self._cb_now_us),
            _LATCH(self._cb_latch),
            _READ_LIMITS(self._cb_read_limits),
            _DRIVE_ENABLE(self._cb_drive_enable),
            _DRIVE_SETPOINT(self._cb_drive_setpoint),
            _SEND(self._cb_send),
            _EVENT(self._cb_event),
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
        return (_LIMIT_MIN_AXIS0 if lim_min else 0) | (_LIMIT_MAX_AXIS0 if lim_max else 0)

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
            self._on_event(event.contents)
        except BaseException as err:
            self._failed(err)

    # --- events ---------------------------------------------------------------------

    def _event(self, kind: str, message: str) -> None:
        self._events.append(CardEvent(self.time_s, kind, message))

    @staticmethod
    def _axes(mask: int) -> str:
        axes = [str(a) for a in range(AXIS_COUNT) if mask >> a & 1]
        return ("axis " if len(axes) == 1 else "axes ") + ", ".join(axes)

    def _on_event(self, ev: _Event) -> None:
        kind = ev.kind
        if kind == _EVENT_FAULT:
            fault = FaultCode(ev.code)
            if ev.cause == _CAUSE_WATCHDOG:
                why = f"command watchdog: no Command for {self.watchdog_timeout_ms} ms"
            elif ev.cause == _CAUSE_LIMIT:
                side = "min" if fault is FaultCode.LIMIT_MIN else "max"
                why = f"{side} limit switch pressed at x={self._phys.truth().x_m:+.4f} m"
            elif ev.cause == _CAUSE_ESTOP:
                why = f"EStop received, reason={ev.reason}"
            else:
                why = self._port_message
            text = f"axis {ev.axis}: {fault.name} latched, drive disabled ({why})"
            self._event(fault.name.lower(), text)
            _log.warning("card %d at t=%.3f s: %s", self.node_id, self.time_s, text)
        elif kind == _EVENT_ENABLE:
            self._event("enable", f"{self._axes(ev.mask)} drive enabled")
            _log.info("card %d: %s drive enabled", self.node_id, self._axes(ev.mask))
        elif kind == _EVENT_DISABLE:
            self._event("disable", f"{self._axes(ev.mask)} drive disabled by the host")
            _log.info("card %d: %s drive disabled", self.node_id, self._axes(ev.mask))
        elif kind == _EVENT_CLEAR:
            before = self._cleared_from
            cleared = [
                f"axis {a} {before[a].name}" if before else f"axis {a}"
                for a in range(AXIS_COUNT)
                if ev.mask >> a & 1
            ]
            self._event("clear_fault", "cleared " + ", ".join(cleared))
        elif kind == _EVENT_MALFORMED:
            self._malformed_logged += 1
            n = self._malformed_logged
            if n <= _MALFORMED_LOG_FIRST or n % _MALFORMED_LOG_EVERY == 0:
                _log.warning(
                    "card %d: malformed frame 0x%03X dropped (%s) [%d so far]",
                    self.node_id,
                    ev.can_id,
                    _ERROR_TEXT.get(ev.code, f"error {ev.code}"),
                    n,
                )
        elif kind == _EVENT_TX_FAILED:  # never: _cb_send always queues
            _log.error("card %d: frame 0x%03X not sent", self.node_id, ev.can_id)

    # --- booting ----------------------------------------------------------------------

    def _boot_card(self) -> None:
        config = _Config(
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
            done = step(
                n, self._setpoint, self._mode, enabled, f_cart, f_pole, stop_at_limit=enabled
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
    def stats(self) -> FirmwareStats:
        """A snapshot of the C card's frame counters, summed over its boots."""
        s = self._stats_buf
        self._lib.hil_card_get_stats(self._card_p, ctypes.byref(s))
        b = self._stats_before_boot
        return FirmwareStats(
            frames_rx=b.frames_rx + s.frames_rx,
            malformed=b.malformed + s.malformed,
            foreign=b.foreign + s.foreign,
            ignored_frames=b.ignored_frames + s.ignored_frames,
            ignored_commands=b.ignored_commands + s.ignored_commands,
            syncs=b.syncs + s.syncs,
            commands=b.commands + s.commands,
            faults_latched=b.faults_latched + s.faults_latched,
        )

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

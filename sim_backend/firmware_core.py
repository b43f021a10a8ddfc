"""The simulated card's state machine, below its frame handling: :class:`FirmwareCore`.

The card's clock and plant, its drive, command watchdog, heartbeat, latched faults and
reboot. :class:`sim_backend.firmware.CardFirmware` builds on it and adds the frames (the
cyclic fast path, the decoding and the request handlers); the rules the card follows are
in :mod:`sim_backend.firmware`. Frames the core sends of its own accord (CardHeartbeat,
FaultEvent) are appended to the ``out`` list of the call that caused them.

Time
----
The card's notion of time is a count of RK4 sub-steps (``ticks``, ``1 / rk4_hz``
each), so it never drifts. The limit switches, the command watchdog, the heartbeat
and the disturbance windows are checked after every sub-step, a resolution of one
sub-step (1 ms at 1 kHz) instead of one control period (the physics is handed the
sub-steps between two such events in one call, see ``FirmwareCore._advance``).

* **Lockstep** (``lockstep=True``, PROTOCOL.md §5): time moves only on Sync.
  Every Sync after the first advances exactly ``period_s`` (holding the last
  command) and then latches, so the sample of the k-th Sync is the plant at
  ``t = k * period_s``. The ``now_s`` arguments are ignored. A consequence: if the
  host stops sending Syncs, time stops and the watchdog cannot trip.
* **Real time** (``lockstep=False``): every call first advances the plant to
  ``now_s`` (seconds since the firmware's time origin, whole sub-steps).

Limit switches latch only while the drive is enabled (PROTOCOL.md §6.8).
:meth:`FirmwareCore.reboot` does **not** latch ``FaultCode.REBOOT`` (PROTOCOL.md §6.7:
reserved in v1; the host detects the reboot from the changed ``boot_counter``). The
first CardHeartbeat goes out at 100 ms of card time, then every 100 ms.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict, deque
from collections.abc import Sequence
from typing import TYPE_CHECKING

from firmware_protocol import codec
from firmware_protocol.messages import (
    AXIS_COUNT,
    HOMING_SPEED_MAX_MICRO,
    PROTOCOL_VERSION,
    CardHeartbeat,
    CardState,
    CommandMode,
    FaultCode,
    FaultEvent,
    MessageId,
)
from sim_backend.card_setup import card_setup, operator_hands
from sim_backend.card_types import (  # its two constants re-exported (__all__)
    DEFAULT_WATCHDOG_TIMEOUT_MS,
    TRUTH_HISTORY,
    CardEvent,
    FirmwareStats,
    Frame,
    InitialState,
    latch_log_level,
    pulse_windows,
)
from sim_backend.params import SimParams
from sim_backend.physics import CartPendulum
from sim_backend.truth import Truth

if TYPE_CHECKING:  # a card without faults or operator runs without their modules
    from sim_backend.fault_plan import Fault, FaultPlan
    from sim_backend.faults import FaultInjector
    from sim_backend.operator import ScriptedOperator
    from sim_backend.pulse import PulseDisturbance

__all__ = [
    "DEFAULT_WATCHDOG_TIMEOUT_MS",
    "HEARTBEAT_PERIOD_S",
    "TRUTH_HISTORY",
    "FirmwareCore",
]

_log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 0.1
"""CardHeartbeat period, s of card time (10 Hz, PROTOCOL.md §6.7)."""

# The states as module globals: a member lookup on the enum class costs ~0.1 µs, and the
# state goes out with every Sync's FeedbackTime.
_STATE_FAULT = CardState.FAULT
_STATE_RUNNING = CardState.RUNNING
_STATE_READY = CardState.READY

_EVENT_HISTORY = 10_000  # bounds memory if a host floods EStop/enable requests


class FirmwareCore:
    """The state of one simulated four-axis motion card (see the module docstring); use
    :class:`sim_backend.firmware.CardFirmware`, which adds the frames.

    Args:
        params: the true rig and card parameters.
        node_id: CAN node id 1..15; ``None`` takes ``params.node_id``.
        lockstep: True: time moves only on Sync, by exactly ``params.period_s``.
            False: real time, driven by the ``now_s`` arguments.
        seed: seed of the numpy Generator used for the encoder noise.
        initial_state: start angle of every link (rad, from upright), a flat
            paper-ordered state, or ``(x_m, xdot_mps, thetas_rad, thetadots_radps)``.
        initial_angle_rad: alternative to ``initial_state``: the start angle of
            every link, cart at rest at x = 0 (give one or the other).
        protocol_version: ``(major, minor)`` announced in HelloReply (override it
            to test the host's mismatch handling).
        fw_version: ``(major, minor, patch)`` announced in HelloReply.
        boot_counter: boot counter after this boot, 0..255.
        disturbances: force pulses applied to the plant.
        watchdog_timeout_ms: command watchdog timeout after boot, ms.
        faults: lab faults to inject (a :class:`sim_backend.faults.FaultPlan`, or
            faults / ``--fault`` strings); the node carrying the card applies them
            through :attr:`fault_injector`, seeded from ``seed``.
        operator: a scripted person at the rig (:mod:`sim_backend.operator`): raises
            the pole by hand, pushes the cart off a limit switch. Its actions are
            ``operator`` events.

    Raises:
        ValueError: a bad node id, version tuple, boot counter, initial state
            (or both ``initial_state`` and ``initial_angle_rad`` given), watchdog
            timeout or fault (or from the physics, bad parameters).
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
        operator: ScriptedOperator | None = None,
    ) -> None:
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

        self._rk4_hz = params.rk4_hz
        self._h_s = 1.0 / params.rk4_hz
        self._us_per_tick = 1e6 / params.rk4_hz
        self._ticks_per_period = params.substeps_per_period
        self._hb_ticks = max(1, round(HEARTBEAT_PERIOD_S * params.rk4_hz))
        self._pulses = pulse_windows(disturbances, params.rk4_hz)

        self._hands = operator_hands(operator, params, self._event)

        self._ticks = 0  # sub-steps since construction (physics time)
        self._synced = False  # lockstep: the first Sync latches without advancing
        self._boot = boot
        self._boot_tick = 0  # card clock origin (moves at reboot)
        self._faults = [FaultCode.NONE] * AXIS_COUNT
        self._enabled = False  # the drive of axis 0
        self._homing = False  # axis 0 in homing mode (PROTOCOL.md §6.9)
        self._setpoint = 0.0
        self._mode = CommandMode.ACCELERATION
        self._wd_ms = self._default_wd_ms
        self._wd_ticks = self._ms_to_ticks(self._wd_ms)
        self._wd_deadline = 0
        self._hb_counter = 0
        self._next_hb_tick = self._hb_ticks
        self._host_heartbeat: int | None = None

        self._truth: OrderedDict[int, Truth] = OrderedDict()
        self._events: deque[CardEvent] = deque(maxlen=_EVENT_HISTORY)
        self._event_count = 0

        self._frames_rx = 0
        self._malformed = 0
        self._foreign = 0
        self._ignored_frames = 0
        self._ignored_commands = 0
        self._syncs = 0
        self._commands = 0
        self._faults_latched = 0

        # CAN ids of the cyclic frames, for CardFirmware's fast path.
        self._sync_id = MessageId.SYNC << 4 | node
        self._command_id = MessageId.COMMAND << 4 | node
        self._axis_feedback_ids = tuple(
            (MessageId.AXIS_FEEDBACK_0 + axis) << 4 | node for axis in range(AXIS_COUNT)
        )
        self._feedback_time_id = MessageId.FEEDBACK_TIME << 4 | node

    # --- public API -------------------------------------------------------------

    def advance_to(self, now_s: float) -> list[Frame]:
        """Real time: advance the plant to ``now_s`` (whole sub-steps) and return the
        frames produced meanwhile (heartbeats, fault events). A no-op returning
        ``[]`` in lockstep, and when ``now_s`` is not ahead of the card.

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
            self._advance(target - self._ticks, out)
        return out

    def truth_for(self, seq: int) -> Truth | None:
        """Ground truth latched at the Sync ``seq`` (taken mod 65536), or None if
        that Sync is not among the last :data:`TRUTH_HISTORY` ones."""
        return self._truth.get(seq & 0xFFFF)

    def truth(self) -> Truth:
        """Ground truth now (not necessarily at a latch instant)."""
        return self._phys.truth()

    def reboot(self) -> None:
        """Simulate a card reset: ``boot_counter`` + 1 (mod 256), drive disabled,
        faults cleared, setpoint zero, watchdog timeout back to its boot value,
        card clock and heartbeat counter restarted at 0. The plant keeps moving.

        ``FaultCode.REBOOT`` is **not** latched (PROTOCOL.md §6.7: the host sees
        the new boot counter in the next FeedbackTime or CardHeartbeat).
        """
        self._boot = (self._boot + 1) & 0xFF
        self._enabled = False
        self._homing = False
        self._faults = [FaultCode.NONE] * AXIS_COUNT
        self._setpoint = 0.0
        self._mode = CommandMode.ACCELERATION
        self._wd_ms = self._default_wd_ms
        self._wd_ticks = self._ms_to_ticks(self._wd_ms)
        self._boot_tick = self._ticks
        self._hb_counter = 0
        self._next_hb_tick = self._ticks + self._hb_ticks
        self._host_heartbeat = None
        self._event("reboot", f"card rebooted, boot_counter={self._boot}, drive disabled")

    def inject_fault(self, axis: int, fault: FaultCode, message: str = "injected") -> list[Frame]:
        """Latch ``fault`` on ``axis`` as if the card had detected it (fault
        injection for tests): the axis' drive is disabled (every drive for
        WATCHDOG, ESTOP and BUS), a FaultEvent is returned.

        Raises:
            ValueError: axis outside 0..3, or ``fault`` is NONE.
        """
        if not 0 <= axis < AXIS_COUNT:
            raise ValueError(f"axis must be 0..{AXIS_COUNT - 1}, got {axis!r}")
        fault = FaultCode(fault)
        if fault is FaultCode.NONE:
            raise ValueError("cannot inject FaultCode.NONE")
        out: list[Frame] = []
        if axis == 0 or fault in (FaultCode.WATCHDOG, FaultCode.ESTOP, FaultCode.BUS):
            self._enabled = False
            if fault not in (FaultCode.LIMIT_MIN, FaultCode.LIMIT_MAX):
                self._homing = False  # every fault but a switch ends it (§6.9)
        self._latch_fault(axis, fault, message, out)
        return out

    def note_event(self, kind: str, message: str) -> None:
        """Add an event to :attr:`events` at the current simulation time (e.g. an injected
        fault, ``kind="fault_injected"``)."""
        self._event(kind, message)

    @property
    def fault_injector(self) -> FaultInjector | None:
        """The injector of the faults given to the constructor (None without faults)."""
        return self._fault_injector

    @property
    def physics(self) -> CartPendulum:
        """The simulated plant (for test harnesses; mutating it bypasses the card)."""
        return self._phys

    @property
    def events(self) -> list[CardEvent]:
        """A copy of the event log, oldest first (at most the last 10 000)."""
        return list(self._events)

    @property
    def event_count(self) -> int:
        """How many events the card has noted since it was built (also those that
        :attr:`events` no longer holds)."""
        return self._event_count

    @property
    def stats(self) -> FirmwareStats:
        """A snapshot of the frame counters."""
        return FirmwareStats(
            frames_rx=self._frames_rx,
            malformed=self._malformed,
            foreign=self._foreign,
            ignored_frames=self._ignored_frames,
            ignored_commands=self._ignored_commands,
            syncs=self._syncs,
            commands=self._commands,
            faults_latched=self._faults_latched,
        )

    @property
    def time_s(self) -> float:
        """Simulation time, s (whole sub-steps since construction)."""
        return self._ticks * self._h_s

    @property
    def card_time_us(self) -> int:
        """The card clock, µs since the last boot, wrapped to u32 as on the wire."""
        return round((self._ticks - self._boot_tick) * self._us_per_tick) & 0xFFFF_FFFF

    @property
    def boot_counter(self) -> int:
        """Boot counter of the current boot, 0..255."""
        return self._boot

    @property
    def state(self) -> CardState:
        """The card state (never BOOT: the sim boots instantly)."""
        if any(self._faults):
            return _STATE_FAULT
        return _STATE_RUNNING if self._enabled else _STATE_READY

    @property
    def drive_enabled(self) -> bool:
        """True while the cart drive (axis 0) is enabled."""
        return self._enabled

    @property
    def faults(self) -> tuple[FaultCode, ...]:
        """The latched fault of each axis."""
        return tuple(self._faults)

    @property
    def fault_mask(self) -> int:
        """Bit i set if axis i has a latched fault."""
        return sum(1 << i for i, f in enumerate(self._faults) if f)

    @property
    def watchdog_timeout_ms(self) -> int:
        """Current command watchdog timeout, ms."""
        return self._wd_ms

    @property
    def last_host_heartbeat(self) -> int | None:
        """Counter of the last HostHeartbeat since boot (the card does not act on it)."""
        return self._host_heartbeat

    # --- time ---------------------------------------------------------------------

    def _ms_to_ticks(self, ms: int) -> int:
        return max(1, math.ceil(ms * 1e-3 * self._rk4_hz - 1e-9))

    def _advance(self, n_ticks: int, out: list[Frame]) -> None:
        """Advance the plant ``n_ticks`` sub-steps, checking the limit switches,
        the watchdog and the heartbeat after each one.

        The sub-steps go to the physics in runs (one call per run, not per sub-step:
        the per-call overhead was most of the cost): a run ends at the next heartbeat
        tick, at the watchdog deadline, at a pulse's start or end and (the physics
        stops there itself) at the first sub-step that presses a limit switch, so every
        check happens at exactly the sub-step it would one sub-step at a time.
        """
        phys = self._phys
        pulses = self._pulses
        step = phys.step_substeps
        while n_ticks > 0:
            tick = self._ticks
            n = n_ticks
            to_hb = self._next_hb_tick - tick
            if to_hb < n:
                n = max(1, to_hb)
            enabled = self._enabled
            if enabled:
                to_wd = self._wd_deadline - tick
                if to_wd < n:
                    n = max(1, to_wd)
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
            if self._homing:
                self._release_open_switch()
            if enabled:
                lim_min, lim_max = phys.limit_switches()
                if (lim_min or lim_max) and not self._backing_off(lim_min, lim_max):
                    self._trip_limit(lim_min, out)
                elif self._ticks >= self._wd_deadline:
                    self._trip_watchdog(out)
            if self._ticks >= self._next_hb_tick:
                self._next_hb_tick += self._hb_ticks
                out.append(
                    codec.encode(
                        CardHeartbeat(self._hb_counter, self.state, self.fault_mask, self._boot),
                        self.node_id,
                    )
                )
                self._hb_counter = (self._hb_counter + 1) & 0xFF

    # --- faults -------------------------------------------------------------------

    def _event(self, kind: str, message: str) -> None:
        self._events.append(CardEvent(self.time_s, kind, message))
        self._event_count += 1

    def _latch_fault(self, axis: int, fault: FaultCode, message: str, out: list[Frame]) -> None:
        previous = self._faults[axis]
        self._faults[axis] = fault
        self._faults_latched += 1
        t_us = self.card_time_us
        out.append(codec.encode(FaultEvent(axis, fault, t_us), self.node_id))
        text = f"axis {axis}: {fault.name} latched, drive disabled ({message})"
        self._event(fault.name.lower(), text)
        level = latch_log_level(axis, fault, previous)
        _log.log(level, "card %d at t=%.3f s: %s", self.node_id, self.time_s, text)

    # --- homing mode (PROTOCOL.md §6.9) ------------------------------------------------

    def _backing_off(self, lim_min: bool, lim_max: bool) -> bool:
        """Homing mode: the cart sits on the switch of its latched limit fault."""
        f0 = self._faults[0]
        return self._homing and (
            (f0 is FaultCode.LIMIT_MIN and lim_min) or (f0 is FaultCode.LIMIT_MAX and lim_max)
        )

    def _release_open_switch(self) -> None:
        """Homing mode: clear the cart's limit fault once its switch is open."""
        f0 = self._faults[0]
        if f0 is not FaultCode.LIMIT_MIN and f0 is not FaultCode.LIMIT_MAX:
            return
        lim_min, lim_max = self._phys.limit_switches()
        if not (lim_min if f0 is FaultCode.LIMIT_MIN else lim_max):
            self._faults[0] = FaultCode.NONE
            self._event("release", "axis 0: limit fault released, the switch is open")

    def _homing_setpoint(self, mode: CommandMode, setpoint_micro: int) -> int:
        """Homing mode: the velocity setpoint the drive gets, 1e-6 m/s (clamped, and never
        towards the switch the cart backs off)."""
        if mode is not CommandMode.VELOCITY:
            return 0
        sp = max(-HOMING_SPEED_MAX_MICRO, min(HOMING_SPEED_MAX_MICRO, setpoint_micro))
        f0 = self._faults[0]
        if (f0 is FaultCode.LIMIT_MIN and sp < 0) or (f0 is FaultCode.LIMIT_MAX and sp > 0):
            return 0
        return sp

    def _trip_limit(self, lim_min: bool, out: list[Frame]) -> None:
        self._enabled = False
        fault = FaultCode.LIMIT_MIN if lim_min else FaultCode.LIMIT_MAX
        x_m = self._phys.truth().x_m
        side = "min" if lim_min else "max"
        msg = f"{side} limit switch pressed at x={x_m:+.4f} m"
        self._latch_fault(0, fault, msg, out)

    def _trip_watchdog(self, out: list[Frame]) -> None:
        self._enabled = False
        self._homing = False
        msg = f"command watchdog: no Command for {self._wd_ms} ms"
        self._latch_fault(0, FaultCode.WATCHDOG, msg, out)

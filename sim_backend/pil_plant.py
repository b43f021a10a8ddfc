"""The plant of a processor-in-the-loop (PIL) card: physics, servo and rail for the
STM32F4 image of ``firmware_protocol/c`` running in QEMU.

The image's plant-facing HAL functions (``firmware_protocol/c/ports/stm32f4/plant_pil.c``)
exchange frames with this plant by semihosting on two FIFOs, in the card's serial
framing (PROTOCOL.md §9: COBS, CRC-16) with ids of their own (``pil_link.h``; mirrored
by :class:`LinkId`). Every request carries the card's own clock, ``now_us``: the plant
first advances its physics to that instant (whole RK4 sub-steps of the same
:class:`sim_backend.physics.CartPendulum`, servo and rail as the Python and C host
builds, the same seeded encoder noise), then applies the request; it answers with the
limit switches (a tick) or the encoder counts (a latch); enable, setpoint and events
are not answered. So the physics follows the
emulated MCU's time, whatever the host's load.

The plant keeps what a ``hil sim`` log needs: the ground truth latched at each Sync (by
its seq), and the card's events (enable, disable, faults, with their cause; the port's
fatal path) as :class:`sim_backend.card_types.CardEvent`.

Hold: like ``hil sim``'s :mod:`hil.sim.sim_hold`, the plant can be held at its initial
state until the card first enables its drive (time runs on; the state stays).
"""

from __future__ import annotations

import logging
import struct
import threading
from collections import OrderedDict, deque
from collections.abc import Callable
from enum import IntEnum, unique
from typing import Final

from firmware_protocol.messages import SETPOINT_SCALE, CommandMode, FaultCode
from firmware_protocol.serial_framing import Deframer, encode_frame
from sim_backend.c_bindings import EventKind, FaultCause, limit_bits
from sim_backend.card_setup import card_setup
from sim_backend.card_types import TRUTH_HISTORY, CardEvent
from sim_backend.params import SimParams
from sim_backend.physics import CartPendulum
from sim_backend.truth import Truth

__all__ = ["FATAL_REASONS", "Inject", "LinkId", "PilPlant"]

_log = logging.getLogger(__name__)

_U32: Final = struct.Struct("<I")
_I32X2: Final = struct.Struct("<ii")
_I16X2: Final = struct.Struct("<hh")
_EVENT_HISTORY: Final = 10_000
_WRAP_US: Final = 1 << 32


@unique
class LinkId(IntEnum):
    """Frame ids of the card-plant link (``ports/stm32f4/pil_link.h``)."""

    TICK = 0x700
    LATCH = 0x701
    ENABLE = 0x702
    EVENT = 0x703
    BOOT = 0x704
    FATAL = 0x705
    COST = 0x706
    SETPOINT = 0x710  # | axis << 1 | mode
    END = 0x008  # set in the last frame of an answer
    STATE = 0x788
    COUNTS01 = 0x781
    COUNTS23 = 0x78A
    DELTA01 = 0x78B  # i16 moves of axes 0, 1 since the last latch; 2, 3 are 0 (END set)


@unique
class Inject(IntEnum):
    """Port faults a test can ask the PIL card for (``STATE.inject``)."""

    NONE = 0
    UART_OVERRUN = 1
    HARDFAULT = 2
    REPORT_COST = 3  # not a fault: the card sends its handlers' cost (LinkId.COST)


FATAL_REASONS: Final = {
    1: "HardFault",
    2: "unexpected interrupt",
    3: "main returned",
    4: "clock start-up failed",
    5: "card configuration refused",
}
"""``board_fatal`` reasons (``ports/stm32f4/board.h``)."""


class PilPlant:
    """The plant side of the PIL card. Thread-safe: :meth:`feed` runs in the link's
    thread, the accessors anywhere.

    Args:
        params: the rig's simulation parameters (as for the host builds).
        seed: seed of the encoder noise.
        initial_angle_rad: start angle of every link, rad from upright.
        hold: hold the plant at its initial state until the drive is first enabled.

    Raises:
        ValueError: as :func:`sim_backend.card_setup.card_setup` (a bad initial state).
    """

    def __init__(
        self,
        params: SimParams,
        *,
        seed: int = 0,
        initial_angle_rad: float = 0.0,
        hold: bool = False,
    ) -> None:
        setup = card_setup(
            params,
            plant=CartPendulum,
            node_id=None,
            protocol_version=(1, 0),
            fw_version=(1, 0, 0),
            boot_counter=1,
            watchdog_timeout_ms=100,
            initial_state=None,
            initial_angle_rad=initial_angle_rad,
            seed=seed,
            faults=None,
        )
        self.params = params
        self._phys = setup.physics
        self._rng = setup.rng
        self._us_per_tick = 1e6 / params.rk4_hz
        self._h_s = 1.0 / params.rk4_hz
        self._lock = threading.Lock()
        self._deframer = Deframer("pil-link")
        self._ticks = 0  # sub-steps since the card's first boot
        self._boot_us: int | None = None  # card clock (unwrapped) at tick 0
        self._last_us = 0
        self._enabled = False
        self._setpoint = 0.0
        self._mode = CommandMode.ACCELERATION
        self._hold = hold
        t = self._phys.truth()
        self._held = (t.x_m, t.xdot_mps, t.theta_rad, t.thetadot_radps)
        self._inject = Inject.NONE
        # the counts of the last latch answered, which the card holds (DELTA01 adds to them)
        self._last_counts: tuple[int, int, int, int] | None = None
        self._truth: OrderedDict[int, Truth] = OrderedDict()
        self._counts: OrderedDict[int, tuple[int, int, int, int]] = OrderedDict()
        self._events: deque[CardEvent] = deque(maxlen=_EVENT_HISTORY)
        self.exchanges = 0
        self.ticks_seen = 0  # TICK requests: the card's 1 kHz tick runs (it has started)
        self.fatal_reason: str | None = None
        # The card's handler costs (SysTick counts, 168 MHz) when asked (Inject.REPORT_COST)
        self.cost: dict[str, int] | None = None
        self.boots = 0
        # Called (in the link's thread) with each latch and each card event, for a
        # process that mirrors this plant (sim_backend.pil_chain): (seq, truth, counts)
        # and the event.
        self.on_latch: Callable[[int, Truth, tuple[int, int, int, int]], None] | None = None
        self.on_event: Callable[[CardEvent], None] | None = None

    # --- the link ---------------------------------------------------------------------

    def feed(self, chunk: bytes) -> bytes:
        """Bytes from the card's plant link in; the plant's answers (bytes for it) out."""
        out = bytearray()
        for arb_id, data in self._deframer.feed(chunk):
            with self._lock:
                answer = self._handle(arb_id, data)
            out += answer
        return bytes(out)

    def inject(self, what: Inject) -> None:
        """Ask the card (in the next answer) to fail in its port's own code."""
        with self._lock:
            self._inject = Inject(what)

    def _card_us(self, raw_us: int) -> int:
        # unwrap the card's u32 clock against the last one seen
        last = self._last_us
        now = last + ((raw_us - last) % _WRAP_US)
        self._last_us = now
        return now

    def _handle(self, arb_id: int, data: bytes) -> bytes:
        if arb_id == LinkId.COST and len(data) == 8:
            rx_frame, rx_byte, tick, frames = struct.unpack("<4H", data)
            self.cost = {"rx_frame": rx_frame, "rx_byte": rx_byte, "tick": tick, "frames": frames}
            return b""
        if len(data) < 4:
            _log.warning("PIL link: short frame 0x%03X dropped", arb_id)
            return b""
        self.exchanges += 1
        raw_us = _U32.unpack_from(data)[0]
        if arb_id == LinkId.TICK:
            self.ticks_seen += 1
        if arb_id == LinkId.BOOT:
            self._on_boot(raw_us)
        else:
            self._advance(self._card_us(raw_us))
        if arb_id == LinkId.LATCH:
            seq = data[4] | data[5] << 8
            c0, c1, c2, c3 = self._phys.encoder_counts(self._rng)
            self._truth[seq] = self._phys.truth()
            self._truth.move_to_end(seq)
            self._counts[seq] = (c0, c1, c2, c3)
            self._counts.move_to_end(seq)
            if len(self._truth) > TRUTH_HISTORY:
                self._truth.popitem(last=False)
                self._counts.popitem(last=False)
            if self.on_latch is not None:
                self.on_latch(seq, self._truth[seq], (c0, c1, c2, c3))
            last, self._last_counts = self._last_counts, (c0, c1, c2, c3)
            if c2 == 0 and c3 == 0:  # one frame, as short as it can be: every byte costs
                if last is not None and last[2] == 0 and last[3] == 0:
                    d0, d1 = c0 - last[0], c1 - last[1]
                    if -0x8000 <= d0 < 0x8000 and -0x8000 <= d1 < 0x8000:
                        return encode_frame(LinkId.DELTA01, _I16X2.pack(d0, d1))
                return encode_frame(LinkId.COUNTS01 | LinkId.END, _I32X2.pack(c0, c1))
            return encode_frame(LinkId.COUNTS01, _I32X2.pack(c0, c1)) + encode_frame(
                LinkId.COUNTS23, _I32X2.pack(c2, c3)
            )
        if arb_id == LinkId.ENABLE:
            self._on_enable(data[4], bool(data[5]))
        elif arb_id & ~0x7 == LinkId.SETPOINT and len(data) == 8:
            axis, mode = (arb_id >> 1) & 3, arb_id & 1
            if axis == 0:
                self._setpoint = struct.unpack_from("<i", data, 4)[0] * SETPOINT_SCALE
                self._mode = CommandMode.VELOCITY if mode else CommandMode.ACCELERATION
        elif arb_id == LinkId.EVENT:
            self._on_event(data[4:8])
        elif arb_id == LinkId.FATAL:
            self._on_fatal(data[4] if len(data) > 4 else 0)
        if arb_id not in (LinkId.TICK, LinkId.BOOT):
            return b""  # not answered (pil_link.h)
        lim_min, lim_max = self._phys.limit_switches()
        inject, self._inject = self._inject, Inject.NONE
        state = bytes([limit_bits(0, lim_min, lim_max), int(inject)])
        return encode_frame(LinkId.STATE, state)

    # --- time and physics -----------------------------------------------------------

    def _on_boot(self, raw_us: int) -> None:
        self.boots += 1
        # The card's clock starts again at (about) zero: tick 0 of this boot is now.
        self._last_us = raw_us
        base = self._ticks * self._us_per_tick
        self._boot_us = raw_us - round(base)
        self._last_counts = None  # a booted card holds no counts
        if self.boots > 1:
            self._event("reboot", f"card rebooted (boot {self.boots}), drive disabled")
        self._enabled = False

    def _advance(self, now_us: int) -> None:
        if self._boot_us is None:
            self._boot_us = now_us
        target = int((now_us - self._boot_us) / self._us_per_tick + 1e-9)
        phys = self._phys
        while target > self._ticks:
            n = target - self._ticks
            enabled = self._enabled
            done = phys.step_substeps(n, self._setpoint, self._mode, enabled, stop_at_limit=enabled)
            done = max(1, done)
            self._ticks += done
            if self._hold:
                phys.set_state(*self._held)
            if enabled and done < n:
                break  # a switch is pressed: the card hears of it in this answer

    def _on_enable(self, axis: int, enable: bool) -> None:
        if axis != 0:
            return
        if enable and not self._enabled:
            if self._hold:
                self._hold = False
                _log.info("t=%.3f s: drive enabled, the pendulum is let go", self.time_s)
            t = self._phys.truth()  # bumpless: the servo references from the motion now
            self._phys.set_state(t.x_m, t.xdot_mps, t.theta_rad, t.thetadot_radps)
        self._enabled = enable

    def _on_event(self, ev: bytes) -> None:
        kind, axis_mask, code, cause_reason = ev
        axis, mask = axis_mask & 0xF, axis_mask >> 4
        cause, reason = cause_reason & 0xF, cause_reason >> 4
        if kind == EventKind.FAULT:
            fault = FaultCode(code) if code in FaultCode._value2member_map_ else None
            name = fault.name if fault is not None else f"fault {code}"
            causes: dict[int, str] = {
                FaultCause.WATCHDOG: "command watchdog: no Command in time",
                FaultCause.LIMIT: f"limit switch pressed at x={self._phys.truth().x_m:+.4f} m",
                FaultCause.ESTOP: f"EStop received, reason={reason}",
                FaultCause.PORT: "reported by the port (UART overrun, plant link lost, ...)",
            }
            why = causes.get(cause, f"cause {cause}")
            text = f"axis {axis}: {name} latched, drive disabled ({why})"
            _log.warning("PIL card at t=%.3f s: %s", self.time_s, text)
            self._event(name.lower(), text)
        elif kind == EventKind.ENABLE:
            self._event("enable", f"axes mask 0x{mask:X} drive enabled")
        elif kind == EventKind.DISABLE:
            self._event("disable", f"axes mask 0x{mask:X} drive disabled by the host")
        elif kind == EventKind.CLEAR:
            self._event("clear_fault", f"cleared axes mask 0x{mask:X}")

    def _on_fatal(self, reason: int) -> None:
        self._enabled = False
        text = FATAL_REASONS.get(reason, f"reason {reason}")
        self.fatal_reason = text
        _log.error(
            "PIL card at t=%.3f s: fatal (%s): drive disabled, card halted", self.time_s, text
        )
        self._event("fatal", f"card halted ({text}), every drive disabled")

    def _event(self, kind: str, message: str) -> None:
        event = CardEvent(self._ticks * self._h_s, kind, message)
        self._events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    # --- accessors --------------------------------------------------------------------

    def truth_for(self, seq: int) -> Truth | None:
        """Ground truth latched at the Sync ``seq`` (mod 65536), or None."""
        with self._lock:
            return self._truth.get(seq & 0xFFFF)

    def counts_for(self, seq: int) -> tuple[int, int, int, int] | None:
        """The encoder counts the plant answered the latch of Sync ``seq`` with, or None."""
        with self._lock:
            return self._counts.get(seq & 0xFFFF)

    def truth(self) -> Truth:
        """Ground truth now."""
        with self._lock:
            return self._phys.truth()

    @property
    def events(self) -> list[CardEvent]:
        """A copy of the card's events, oldest first (at most the last 10 000)."""
        with self._lock:
            return list(self._events)

    @property
    def drive_enabled(self) -> bool:
        """True while the card has the cart's drive enabled."""
        return self._enabled

    @property
    def time_s(self) -> float:
        """Plant time, s: whole sub-steps of the card's clock since its first boot."""
        return self._ticks * self._h_s

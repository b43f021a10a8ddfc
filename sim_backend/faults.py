"""Lab faults injected into the simulated card's traffic: :class:`FaultInjector`.

The faults themselves (:class:`FaultPlan` and the specifications ``Drop``, ``Burst``, ...,
parsed from ``--fault`` strings and ``[[fault]]`` tables) are
:mod:`sim_backend.fault_plan`; they are re-exported here. Every time is simulation time,
s; every random draw comes from a generator seeded from the sim's seed (one stream per
fault), so a lockstep run with faults is reproducible.


* A fault with time ``t`` acts on frames the card handles or sends once its clock is at
  or past ``t``. In lockstep the clock moves only on Sync, so a timed action (reboot,
  limit, busoff) fires just *after* the Sync that brings the clock to ``t`` has latched:
  that Sync's feedback is still the pre-fault one. A frame sent at ``t`` (that Sync's
  feedback) is already muted, glitched or lost to a burst starting at ``t``.
* Lockstep and lost Syncs: the Sync is the simulation's clock tick, so a Sync lost on
  its way to the card still advances the plant by one period (time passes in the lab
  too), but the card does not answer it. Otherwise a lost Sync would freeze the plant.
* Latency in real time delays each frame in wall-clock time. In lockstep nothing waits:
  a frame whose delay is within ``window_ms`` (default 0.8 periods, the host's
  per-cycle feedback wait, :data:`DEFAULT_WINDOW_FRACTION`) reaches the host in time,
  as if the host had waited for it; a later one is sent once the simulation clock has
  passed its release time (after a later Sync), so the host sees it as stale and misses
  that cycle. The delay's effect on the control itself (a command applied later) is not
  modelled in lockstep: use real time for that.

Every injected fault is logged in the card's events (:meth:`FaultTarget.note_event`)
with kind ``"fault_injected"``: when a fault becomes active, when a one-shot fault
fires, and every :data:`EVENT_EVERY`-th frame a frame-level fault affects.

The nodes (:class:`sim_backend.can_node.SimCanNode`, :class:`sim_backend.stream_node.
StreamNode`) call :meth:`FaultInjector.rx` for each frame from the host,
:meth:`FaultInjector.tx` for every batch of frames the firmware produced (and after
every advance of the clock, to release delayed frames and fire timed faults) and
:meth:`FaultInjector.corrupt` for the bytes a serial node writes.

The injector acts on the card only through :class:`FaultTarget` (its clock, its event
log, reboot and fault latching), which both cards
(:class:`sim_backend.firmware.CardFirmware`, :class:`sim_backend.c_firmware.CFirmware`)
satisfy structurally: this module never imports a firmware.
"""

from __future__ import annotations

import enum
import logging
import math
import random
import struct
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from firmware_protocol.messages import AXIS_COUNT, FaultCode, MessageId
from sim_backend.card_types import ERROR_FRAME, FaultTarget, Frame
from sim_backend.fault_plan import (
    FAULT_KINDS,
    Burst,
    BusOff,
    Corrupt,
    Drop,
    Fault,
    FaultPlan,
    Glitch,
    Latency,
    Limit,
    Mute,
    Reboot,
    Transport,
    as_plan,
    fault_from_table,
    fault_plan,
    parse_fault,
    spec_of,
)

__all__ = [
    "DEFAULT_WINDOW_FRACTION",
    "ERROR_FRAME",
    "EVENT_EVERY",
    "EVENT_KIND",
    "FAULT_KINDS",
    "Burst",
    "BusOff",
    "Corrupt",
    "Drop",
    "Fault",
    "FaultInjector",
    "FaultPlan",
    "FaultStats",
    "FaultTarget",
    "Glitch",
    "Latency",
    "Limit",
    "Mute",
    "Reboot",
    "RxVerdict",
    "Transport",
    "as_plan",
    "fault_from_table",
    "fault_plan",
    "parse_fault",
    "spec_of",
]

_log = logging.getLogger(__name__)

EVENT_KIND: Final = "fault_injected"
"""Kind of the firmware events that log an injected fault."""

EVENT_EVERY: Final = 100
"""A frame-level fault logs an event at its first affected frame and every this many."""

DEFAULT_WINDOW_FRACTION: Final = 0.8
"""Lockstep latency: replies later than this many periods miss the host's feedback wait
(hil.control.loop waits 0.8 periods per cycle for feedback)."""

_EPS_S: Final = 1e-9  # the firmware's clock is whole sub-steps: t = 2.0 must match 2000 ms
_I32: Final = struct.Struct("<i")


# --- the injector ------------------------------------------------------------------------


class RxVerdict(enum.Enum):
    """What happens to a frame from the host (:meth:`FaultInjector.rx`)."""

    DELIVER = "deliver"
    DROP = "drop"
    CLOCK_ONLY = "clock_only"
    """Lockstep: a lost Sync still advances the plant, but its feedback is not sent."""


@dataclass(frozen=True, slots=True)
class FaultStats:
    """Counters of a :class:`FaultInjector` (a snapshot).

    Attributes:
        rx_lost: frames from the host lost before the card (drop, burst).
        tx_lost: frames of the card lost (drop, burst).
        tx_muted: frames of the card not sent because it was mute.
        tx_delayed: frames of the card delayed (latency).
        tx_late: delayed frames that missed the host's wait (lockstep: beyond the window).
        error_frames: error frames sent in place of data frames (bus-off).
        glitched: feedback frames whose count was shifted.
        bytes_corrupted: serial bytes corrupted.
        fired: kinds of the one-shot faults that have fired, in order.
    """

    rx_lost: int = 0
    tx_lost: int = 0
    tx_muted: int = 0
    tx_delayed: int = 0
    tx_late: int = 0
    error_frames: int = 0
    glitched: int = 0
    bytes_corrupted: int = 0
    fired: tuple[str, ...] = ()


class _BurstState:
    """A burst's progress: frames still to lose, and when it started."""

    def __init__(self, fault: Burst) -> None:
        self.fault = fault
        self.left = fault.n
        self.t0_s = 0.0


class _CorruptState:
    """A corrupt fault's generator and the clean bytes left before its next corruption."""

    def __init__(self, fault: Corrupt, rng: random.Random) -> None:
        self.fault = fault
        self.rng = rng
        self.skip = -1  # < 0: draw the next gap


class _Counter:
    """Counts what a frame-level fault did and logs every :data:`EVENT_EVERY`-th."""

    def __init__(self, what: str) -> None:
        self.what = what
        self.n = 0

    def hit(self, fw: FaultTarget, detail: str) -> None:
        self.n += 1
        if self.n == 1 or self.n % EVENT_EVERY == 0:
            _event(fw, f"{self.what}: {detail} ({self.n} so far)")


def _event(fw: FaultTarget, message: str) -> None:
    fw.note_event(EVENT_KIND, message)
    _log.info("card %d at t=%.3f s: fault injected: %s", fw.node_id, fw.time_s, message)


def _direction(arb_id: int, to_card: bool) -> str:
    return f"frame 0x{arb_id:03X} {'to the card' if to_card else 'to the host'}"


class FaultInjector:
    """Applies a :class:`FaultPlan` to one card's traffic (see the module docstring).

    Not thread-safe: a node calls it under the lock that guards its firmware.

    Args:
        plan: the faults (a plan, or anything :func:`as_plan` takes).
        seed: the sim's seed; each fault draws from its own generator seeded from it.
        node_id: the card's node id (for the ids of its feedback frames).
        period_s: the control period, s (the lockstep latency window).

    Raises:
        ValueError: a bad plan.
    """

    def __init__(
        self,
        plan: FaultPlan | Sequence[str | Fault],
        *,
        seed: int = 0,
        node_id: int = 1,
        period_s: float = 0.005,
    ) -> None:
        self.plan = as_plan(plan)
        self.period_s = float(period_s)
        self._feedback_ids = frozenset(
            [(MessageId.AXIS_FEEDBACK_0 + a) << 4 | node_id for a in range(AXIS_COUNT)]
            + [MessageId.FEEDBACK_TIME << 4 | node_id]
        )
        self._sync_id = MessageId.SYNC << 4 | node_id
        self._axis_ids = tuple(
            (MessageId.AXIS_FEEDBACK_0 + a) << 4 | node_id for a in range(AXIS_COUNT)
        )

        def rng(i: int, f: Fault) -> random.Random:
            # str seeds hash with SHA-512: the same stream in every process
            return random.Random(f"hil-fault/{seed}/{i}/{f.KIND}")

        faults = self.plan.faults
        self._drops = [(f, rng(i, f)) for i, f in enumerate(faults) if isinstance(f, Drop)]
        self._drop_counter = _Counter("drop")
        self._bursts = [_BurstState(f) for f in faults if isinstance(f, Burst)]
        self._latencies = [(f, rng(i, f)) for i, f in enumerate(faults) if isinstance(f, Latency)]
        self._late_counter = _Counter("latency")
        self._corrupts = [
            _CorruptState(f, rng(i, f)) for i, f in enumerate(faults) if isinstance(f, Corrupt)
        ]
        self._corrupt_counter = _Counter("corrupt")
        self._mutes = [f for f in faults if isinstance(f, Mute)]
        self._busoff_s = min((f.t_s for f in faults if isinstance(f, BusOff)), default=math.inf)
        self._error_counter = _Counter("busoff")
        self._glitches: list[Glitch] = []
        # one-shot work by time: the actions, and the events of faults becoming active
        self._timed: list[tuple[float, int, Fault, str]] = sorted(
            [(f.t_s, i, f, "start") for i, f in enumerate(faults) if not isinstance(f, Burst)]
            + [
                (f.until_s, i, f, "end")
                for i, f in enumerate(faults)
                if isinstance(f, Drop | Latency | Corrupt | Mute) and math.isfinite(f.until_s)
            ],
            key=lambda item: (item[0], item[1]),
        )
        self._queue: deque[tuple[float, Frame]] = deque()
        self._last_release_s = -math.inf
        self._rx_lost = 0
        self._tx_lost = 0
        self._tx_muted = 0
        self._tx_delayed = 0
        self._tx_late = 0
        self._error_frames = 0
        self._glitched = 0
        self._bytes_corrupted = 0
        self._fired: list[str] = []

    # --- public state ---------------------------------------------------------------

    @property
    def stats(self) -> FaultStats:
        """A snapshot of the counters."""
        return FaultStats(
            rx_lost=self._rx_lost,
            tx_lost=self._tx_lost,
            tx_muted=self._tx_muted,
            tx_delayed=self._tx_delayed,
            tx_late=self._tx_late,
            error_frames=self._error_frames,
            glitched=self._glitched,
            bytes_corrupted=self._bytes_corrupted,
            fired=tuple(self._fired),
        )

    @property
    def pending(self) -> int:
        """Delayed frames not sent yet."""
        return len(self._queue)

    @property
    def corrupts(self) -> bool:
        """True if the plan corrupts serial bytes (the node needs to call :meth:`corrupt`)."""
        return bool(self._corrupts)

    # --- the hooks ----------------------------------------------------------------------

    @staticmethod
    def _now(fw: FaultTarget, now_s: float) -> float:
        return fw.time_s if fw.lockstep else now_s

    def _lost(self, fw: FaultTarget, t: float, arb_id: int, to_card: bool) -> bool:
        """Whether a burst or a drop takes this frame (bursts first: they count frames)."""
        for burst in self._bursts:
            f = burst.fault
            if burst.left > 0 and t >= f.t_s - _EPS_S:
                if burst.left == f.n:
                    burst.t0_s = t
                    _event(fw, f"{spec_of(f)}: losing the next {f.n} frames from t={t:.3f} s")
                burst.left -= 1
                if burst.left == 0:
                    _event(fw, f"{spec_of(f)}: {f.n} frames lost, t={burst.t0_s:.3f}..{t:.3f} s")
                return True
        for drop, rng in self._drops:
            if drop.t_s - _EPS_S <= t < drop.until_s and rng.random() < drop.p:
                self._drop_counter.hit(fw, f"{_direction(arb_id, to_card)} lost")
                return True
        return False

    def rx(self, fw: FaultTarget, arb_id: int, data: bytes | bytearray, now_s: float) -> RxVerdict:
        """Decide the fate of one frame from the host, before the firmware sees it.

        Args:
            fw: the card.
            arb_id: the frame's id.
            data: its payload.
            now_s: real time: the node's clock, s since the firmware's origin (lockstep:
                ignored, the firmware's clock is used).
        """
        if not (self._bursts or self._drops):
            return RxVerdict.DELIVER
        if not self._lost(fw, self._now(fw, now_s), arb_id, True):
            return RxVerdict.DELIVER
        self._rx_lost += 1
        if fw.lockstep and arb_id == self._sync_id:
            return RxVerdict.CLOCK_ONLY
        return RxVerdict.DROP

    def tx(
        self,
        fw: FaultTarget,
        frames: list[Frame],
        now_s: float,
        verdict: RxVerdict = RxVerdict.DELIVER,
    ) -> list[Frame]:
        """Fire the timed faults that are due, then filter the frames the firmware wants to
        send; returns what goes on the wire now (:data:`ERROR_FRAME` for an error frame).

        Call it after every ``handle`` (with the :meth:`rx` verdict of that frame) and
        after every ``advance_to`` (even with no frames: it releases delayed ones).

        Args:
            fw: the card.
            frames: what the firmware returned.
            now_s: as for :meth:`rx`.
            verdict: the verdict :meth:`rx` gave the frame that produced ``frames``.
        """
        t = self._now(fw, now_s)
        timed = self._timed
        if timed and timed[0][0] <= t + _EPS_S:
            frames = frames + self._fire(fw, t)
        if verdict is RxVerdict.CLOCK_ONLY:
            ids = self._feedback_ids
            frames = [fr for fr in frames if fr[0] not in ids]
        if not frames:
            return self._release(t) if self._queue else frames
        out: list[Frame] = []
        muted = any(m.t_s - _EPS_S <= t < m.until_s for m in self._mutes)
        busoff = t >= self._busoff_s - _EPS_S
        lossy = bool(self._bursts or self._drops)
        glitches = self._glitches
        for arb_id, data in frames:
            if muted:
                self._tx_muted += 1
                continue
            if busoff:
                self._error_frames += 1
                self._error_counter.hit(fw, f"error frame sent in place of 0x{arb_id:03X}")
                out.append(ERROR_FRAME)
                continue
            if lossy and self._lost(fw, t, arb_id, False):
                self._tx_lost += 1
                continue
            if glitches:
                data = self._glitch(arb_id, data)
            out.append((arb_id, data))
        if self._latencies or self._queue:
            return self._delay(fw, out, t)
        return out

    def _glitch(self, arb_id: int, data: bytes) -> bytes:
        for g in self._glitches:
            if arb_id == self._axis_ids[g.axis] and len(data) == 8:
                (count,) = _I32.unpack_from(data)
                shifted = ((count + g.counts + 2**31) & 0xFFFF_FFFF) - 2**31
                data = _I32.pack(shifted) + data[4:]
                self._glitched += 1
        return data

    def _delay(self, fw: FaultTarget, frames: list[Frame], t: float) -> list[Frame]:
        lat: tuple[Latency, random.Random] | None = None
        for f, rng in self._latencies:
            if f.t_s - _EPS_S <= t < f.until_s:
                lat = (f, rng)
                break
        queue = self._queue
        for frame in frames:
            release = t
            if lat is not None:
                f, rng = lat
                delay_ms = f.latency_ms + (rng.uniform(0.0, f.jitter_ms) if f.jitter_ms else 0.0)
                self._tx_delayed += 1
                if fw.lockstep:
                    window_ms = (
                        f.window_ms
                        if f.window_ms is not None
                        else DEFAULT_WINDOW_FRACTION * self.period_s * 1e3
                    )
                    if delay_ms > window_ms:
                        release = t + delay_ms * 1e-3
                        self._tx_late += 1
                        self._late_counter.hit(
                            fw,
                            f"frame 0x{frame[0]:03X} {delay_ms:.2f} ms late, beyond the host's "
                            f"{window_ms:.2f} ms wait",
                        )
                else:
                    release = t + delay_ms * 1e-3
            # one transmit queue: a frame never overtakes an earlier one
            release = max(release, self._last_release_s)
            self._last_release_s = release
            queue.append((release, frame))
        return self._release(t)

    def _release(self, t: float) -> list[Frame]:
        queue = self._queue
        out: list[Frame] = []
        while queue and queue[0][0] <= t + _EPS_S:
            out.append(queue.popleft()[1])
        return out

    def _fire(self, fw: FaultTarget, t: float) -> list[Frame]:
        out: list[Frame] = []
        timed = self._timed
        while timed and timed[0][0] <= t + _EPS_S:
            _t, _i, f, what = timed.pop(0)
            spec = spec_of(f)
            if what == "end":
                _event(fw, f"{spec}: over at t={t:.3f} s")
                continue
            self._fired.append(f.KIND)
            if isinstance(f, Reboot):
                _event(fw, f"{spec}: card reset at t={t:.3f} s")
                fw.reboot()
            elif isinstance(f, Limit):
                _event(fw, f"{spec}: {f.side} limit switch hit at t={t:.3f} s")
                code = FaultCode.LIMIT_MAX if f.side == "max" else FaultCode.LIMIT_MIN
                out += fw.inject_fault(0, code, f"{f.side} limit switch hit (injected)")
            elif isinstance(f, BusOff):
                _event(fw, f"{spec}: CAN controller bus-off at t={t:.3f} s, error frames only")
                # a real card disables its drives when its bus fails (PROTOCOL.md §6.8);
                # the FaultEvent itself becomes an error frame
                out += fw.inject_fault(0, FaultCode.BUS, "CAN bus-off (injected)")
            elif isinstance(f, Glitch):
                _event(fw, f"{spec}: encoder of axis {f.axis} jumps {f.counts:+d} counts")
                self._glitches.append(f)
            elif isinstance(f, Mute):
                _event(fw, f"{spec}: the card stops transmitting at t={t:.3f} s")
            else:
                _event(fw, f"{spec}: active from t={t:.3f} s")
        return out

    def corrupt(self, fw: FaultTarget, data: bytes) -> bytes:
        """Serial bytes the card writes, corrupted per the plan's ``corrupt`` faults (each
        byte XOR a random non-zero byte with probability p). Uses the firmware's clock."""
        if not self._corrupts:
            return data
        t = fw.time_s
        buf: bytearray | None = None
        n = len(data)
        for state in self._corrupts:
            f, rng, skip = state.fault, state.rng, state.skip
            if not (f.t_s - _EPS_S <= t < f.until_s) or f.p <= 0.0:
                continue
            # Geometric gaps between corrupted bytes: one draw per corruption, not per byte.
            pos = 0
            while True:
                if skip < 0:
                    skip = self._gap(rng, f.p)
                if pos + skip >= n:
                    skip -= n - pos
                    break
                pos += skip
                if buf is None:
                    buf = bytearray(data)
                buf[pos] ^= rng.randrange(1, 256)
                self._bytes_corrupted += 1
                self._corrupt_counter.hit(fw, f"byte corrupted (p={f.p:g})")
                pos += 1
                skip = -1
            state.skip = skip
        return bytes(buf) if buf is not None else data

    @staticmethod
    def _gap(rng: random.Random, p: float) -> int:
        if p >= 1.0:
            return 0
        u = rng.random()
        return int(math.log1p(-u) / math.log1p(-p))

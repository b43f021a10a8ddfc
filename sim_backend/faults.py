"""Lab faults injected into the simulated card: lost, late and corrupted frames, a mute,
rebooting or bus-off card, encoder glitches and limit switches.

A fault plan (:class:`FaultPlan`) is a tuple of frozen fault specifications, parsed from
``--fault KIND[:key=value,...]`` strings (:func:`parse_fault`) or from rig-file
``[[fault]]`` tables (:func:`fault_from_table`, ``kind = "drop"`` plus the same keys).
Every time is simulation time, s; every random draw comes from a generator seeded from
the sim's seed (one stream per fault), so a lockstep run with faults is reproducible.

========  ==========================  =====================================================
kind      keys (default)              effect
========  ==========================  =====================================================
drop      p, t (0), until (inf)       each frame at the card, either direction, is lost
                                      with probability p
burst     t, n                        the next n frames at the card from t are lost
latency   ms, jitter_ms (0), t (0),   the card's frames leave ms + U(0, jitter_ms) later
          until (inf), window_ms      (first in, first out)
corrupt   p, t (0), until (inf)       serial only: each byte the card writes is corrupted
                                      (XOR with a random non-zero byte) with probability p
mute      t, until (inf)              the card transmits nothing (it still receives and
                                      acts: a host's disable still disables the drive)
reboot    t                           :meth:`CardFirmware.reboot`: drive disabled, new
                                      boot counter
glitch    t, axis (1), counts (500)   from t the encoder of ``axis`` reads ``counts`` more
                                      (a permanent jump, as a counter that slipped)
limit     t, side (max)               the limit switch is hit: the card disables the drive
                                      and latches LIMIT_MIN/LIMIT_MAX
busoff    t                           CAN only: the card's controller goes bus-off: it
                                      latches FaultCode.BUS (drive disabled, PROTOCOL.md
                                      §6.8) and from then on sends an error frame in
                                      place of every data frame
========  ==========================  =====================================================

Timing rules (see also ``docs/fault-policy.md``):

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

Every injected fault is logged in the firmware's events (:attr:`CardFirmware.events`)
with kind ``"fault_injected"``: when a fault becomes active, when a one-shot fault
fires, and every :data:`EVENT_EVERY`-th frame a frame-level fault affects.

The nodes (:class:`sim_backend.can_node.SimCanNode`, :class:`sim_backend.stream_node.
StreamNode`) call :meth:`FaultInjector.rx` for each frame from the host,
:meth:`FaultInjector.tx` for every batch of frames the firmware produced (and after
every advance of the clock, to release delayed frames and fire timed faults) and
:meth:`FaultInjector.corrupt` for the bytes a serial node writes.
"""

from __future__ import annotations

import enum
import logging
import math
import random
import struct
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import MISSING, dataclass, fields
from typing import TYPE_CHECKING, ClassVar, Final, Literal, TypeAlias

from firmware_protocol.messages import AXIS_COUNT, FaultCode, MessageId

if TYPE_CHECKING:
    from sim_backend.firmware import CardFirmware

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
]

_log = logging.getLogger(__name__)

Frame: TypeAlias = tuple[int, bytes]
"""One CAN frame ``(arbitration_id, data)`` (as :data:`sim_backend.firmware.Frame`)."""

Transport: TypeAlias = Literal["can", "serial", "slcan"]
"""What carries the card's frames: a CAN bus, the card's serial framing, an slcan adapter."""

ERROR_FRAME: Final[Frame] = (-1, b"")
"""Stands for a CAN error frame in :meth:`FaultInjector.tx`'s output (bus-off)."""

EVENT_KIND: Final = "fault_injected"
"""Kind of the firmware events that log an injected fault."""

EVENT_EVERY: Final = 100
"""A frame-level fault logs an event at its first affected frame and every this many."""

DEFAULT_WINDOW_FRACTION: Final = 0.8
"""Lockstep latency: replies later than this many periods miss the host's feedback wait
(hil.control.loop waits 0.8 periods per cycle for feedback)."""

_EPS_S: Final = 1e-9  # the firmware's clock is whole sub-steps: t = 2.0 must match 2000 ms
_I32: Final = struct.Struct("<i")


def _check_time(name: str, value: float, *, allow_inf: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if value < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")


def _check_probability(kind: str, p: float) -> None:
    if isinstance(p, bool) or not isinstance(p, int | float) or not 0.0 <= p <= 1.0:
        raise ValueError(f"{kind}: p must be a probability 0..1, got {p!r}")


def _check_window(kind: str, t_s: float, until_s: float) -> None:
    _check_time(f"{kind}: t", t_s)
    _check_time(f"{kind}: until", until_s, allow_inf=True)
    if not until_s > t_s:
        raise ValueError(f"{kind}: until ({until_s}) must be after t ({t_s})")


def _check_int(name: str, value: int, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer {low}..{high}, got {value!r}")


# --- the fault specifications -----------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Drop:
    """Each frame at the card (both directions) is lost with probability ``p``.

    Attributes:
        p: probability per frame, 0..1.
        t_s: start, s of simulation time.
        until_s: end, s (``inf``: to the end of the run).

    Raises:
        ValueError: ``p`` outside 0..1, negative or non-finite start, end not after start.
    """

    KIND: ClassVar[str] = "drop"
    KEYS: ClassVar[Mapping[str, str]] = {"p": "p", "t": "t_s", "until": "until_s"}
    p: float
    t_s: float = 0.0
    until_s: float = math.inf

    def __post_init__(self) -> None:
        _check_probability(self.KIND, self.p)
        _check_window(self.KIND, self.t_s, self.until_s)


@dataclass(frozen=True, slots=True)
class Burst:
    """The next ``n`` frames at the card (both directions) from ``t_s`` are lost.

    Attributes:
        t_s: start, s of simulation time.
        n: frames lost, >= 1.

    Raises:
        ValueError: bad start or ``n``.
    """

    KIND: ClassVar[str] = "burst"
    KEYS: ClassVar[Mapping[str, str]] = {"t": "t_s", "n": "n"}
    t_s: float
    n: int

    def __post_init__(self) -> None:
        _check_time("burst: t", self.t_s)
        _check_int("burst: n", self.n, 1, 1_000_000_000)


@dataclass(frozen=True, slots=True)
class Latency:
    """The card's frames leave ``latency_ms + U(0, jitter_ms)`` later (FIFO).

    Attributes:
        latency_ms: fixed delay, ms (>= 0).
        jitter_ms: uniformly distributed extra delay, ms (>= 0).
        t_s: start, s of simulation time.
        until_s: end, s.
        window_ms: lockstep only: delays up to this reach the host in time; None:
            :data:`DEFAULT_WINDOW_FRACTION` of the period.

    Raises:
        ValueError: negative or non-finite delays, bad window.
    """

    KIND: ClassVar[str] = "latency"
    KEYS: ClassVar[Mapping[str, str]] = {
        "ms": "latency_ms",
        "jitter_ms": "jitter_ms",
        "t": "t_s",
        "until": "until_s",
        "window_ms": "window_ms",
    }
    latency_ms: float
    jitter_ms: float = 0.0
    t_s: float = 0.0
    until_s: float = math.inf
    window_ms: float | None = None

    def __post_init__(self) -> None:
        _check_time("latency: ms", self.latency_ms)
        _check_time("latency: jitter_ms", self.jitter_ms)
        _check_window(self.KIND, self.t_s, self.until_s)
        if self.window_ms is not None:
            _check_time("latency: window_ms", self.window_ms)


@dataclass(frozen=True, slots=True)
class Corrupt:
    """Serial transport only: each byte the card writes is corrupted with probability ``p``.

    Attributes:
        p: probability per byte, 0..1.
        t_s: start, s of simulation time.
        until_s: end, s.

    Raises:
        ValueError: ``p`` outside 0..1, bad window.
    """

    KIND: ClassVar[str] = "corrupt"
    KEYS: ClassVar[Mapping[str, str]] = {"p": "p", "t": "t_s", "until": "until_s"}
    p: float
    t_s: float = 0.0
    until_s: float = math.inf

    def __post_init__(self) -> None:
        _check_probability(self.KIND, self.p)
        _check_window(self.KIND, self.t_s, self.until_s)


@dataclass(frozen=True, slots=True)
class Mute:
    """From ``t_s`` (until ``until_s``) the card transmits nothing; it still receives and
    acts on every frame.

    Raises:
        ValueError: bad window.
    """

    KIND: ClassVar[str] = "mute"
    KEYS: ClassVar[Mapping[str, str]] = {"t": "t_s", "until": "until_s"}
    t_s: float
    until_s: float = math.inf

    def __post_init__(self) -> None:
        _check_window(self.KIND, self.t_s, self.until_s)


@dataclass(frozen=True, slots=True)
class Reboot:
    """The card reboots at ``t_s`` (:meth:`CardFirmware.reboot`).

    Raises:
        ValueError: bad time.
    """

    KIND: ClassVar[str] = "reboot"
    KEYS: ClassVar[Mapping[str, str]] = {"t": "t_s"}
    t_s: float

    def __post_init__(self) -> None:
        _check_time("reboot: t", self.t_s)


@dataclass(frozen=True, slots=True)
class Glitch:
    """From ``t_s`` the encoder of ``axis`` reads ``counts`` more than it should.

    Raises:
        ValueError: bad time, axis outside 0..3, zero or out-of-range counts.
    """

    KIND: ClassVar[str] = "glitch"
    KEYS: ClassVar[Mapping[str, str]] = {"t": "t_s", "axis": "axis", "counts": "counts"}
    t_s: float
    axis: int = 1
    counts: int = 500

    def __post_init__(self) -> None:
        _check_time("glitch: t", self.t_s)
        _check_int("glitch: axis", self.axis, 0, AXIS_COUNT - 1)
        _check_int("glitch: counts", self.counts, -(2**31), 2**31 - 1)
        if self.counts == 0:
            raise ValueError("glitch: counts must not be 0")


@dataclass(frozen=True, slots=True)
class Limit:
    """At ``t_s`` the ``side`` limit switch is hit: the card disables the drive and
    latches LIMIT_MIN or LIMIT_MAX.

    Raises:
        ValueError: bad time, side not ``"min"``/``"max"``.
    """

    KIND: ClassVar[str] = "limit"
    KEYS: ClassVar[Mapping[str, str]] = {"t": "t_s", "side": "side"}
    t_s: float
    side: Literal["min", "max"] = "max"

    def __post_init__(self) -> None:
        _check_time("limit: t", self.t_s)
        if self.side not in ("min", "max"):
            raise ValueError(f"limit: side must be 'min' or 'max', got {self.side!r}")


@dataclass(frozen=True, slots=True)
class BusOff:
    """CAN only: at ``t_s`` the card's CAN controller goes bus-off (see the module table).

    Raises:
        ValueError: bad time.
    """

    KIND: ClassVar[str] = "busoff"
    KEYS: ClassVar[Mapping[str, str]] = {"t": "t_s"}
    t_s: float

    def __post_init__(self) -> None:
        _check_time("busoff: t", self.t_s)


Fault: TypeAlias = Drop | Burst | Latency | Corrupt | Mute | Reboot | Glitch | Limit | BusOff
"""One fault specification."""

_CLASSES: Final[dict[str, type[Fault]]] = {
    cls.KIND: cls for cls in (Drop, Burst, Latency, Corrupt, Mute, Reboot, Glitch, Limit, BusOff)
}
FAULT_KINDS: Final = tuple(_CLASSES)
"""Every fault kind, in the order of the module table."""

_INT_FIELDS: Final = frozenset({"n", "axis", "counts"})
_STR_FIELDS: Final = frozenset({"side"})


def _value(kind: str, key: str, field_name: str, raw: object) -> object:
    """Convert a spec value (a CLI string, or a TOML number/string) to the field's type."""
    what = f"{kind}: {key}"
    if field_name in _STR_FIELDS:
        if not isinstance(raw, str):
            raise ValueError(f"{what} must be a string, got {raw!r}")
        return raw.strip()
    if field_name in _INT_FIELDS:
        if isinstance(raw, bool):
            raise ValueError(f"{what} must be an integer, got {raw!r}")
        if isinstance(raw, int):
            return raw
        if isinstance(raw, float) and raw.is_integer():
            return int(raw)
        if isinstance(raw, str):
            try:
                return int(raw.strip())
            except ValueError:
                pass
        raise ValueError(f"{what} must be an integer, got {raw!r}")
    if isinstance(raw, int | float) and not isinstance(raw, bool):
        return float(raw)
    if isinstance(raw, str):
        try:
            return float(raw.strip())
        except ValueError:
            pass
    raise ValueError(f"{what} must be a number, got {raw!r}")


def _build(kind: str, params: Mapping[str, object]) -> Fault:
    cls = _CLASSES.get(kind)
    if cls is None:
        raise ValueError(f"unknown fault kind {kind!r}; known: {', '.join(FAULT_KINDS)}")
    keys = cls.KEYS
    unknown = sorted(set(params) - set(keys))
    if unknown:
        raise ValueError(
            f"{kind}: unknown key(s) {', '.join(unknown)}; {kind} takes {', '.join(keys)}"
        )
    kwargs = {keys[key]: _value(kind, key, keys[key], raw) for key, raw in params.items()}
    required = [
        key
        for key, name in keys.items()
        if name not in kwargs and _field_default_missing(cls, name)
    ]
    if required:
        raise ValueError(f"{kind}: missing key(s) {', '.join(required)}")
    return cls(**kwargs)  # type: ignore[arg-type]  # types checked by _value / __post_init__


def _field_default_missing(cls: type[Fault], name: str) -> bool:
    for f in fields(cls):
        if f.name == name:
            return f.default is MISSING
    return False


def parse_fault(text: str) -> Fault:
    """Parse ``KIND[:key=value,...]``, e.g. ``drop:p=0.05`` or ``glitch:t=2,axis=1,counts=500``.

    Raises:
        ValueError: unknown kind or key, a missing or malformed value, a value out of range.
    """
    kind, _sep, rest = text.strip().partition(":")
    kind = kind.strip().lower()
    params: dict[str, object] = {}
    for item in rest.split(","):
        item = item.strip()
        if not item:
            continue
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise ValueError(f"--fault {text!r}: expected key=value, got {item!r}")
        if key in params:
            raise ValueError(f"--fault {text!r}: key {key!r} given twice")
        params[key] = value
    try:
        return _build(kind, params)
    except ValueError as err:
        raise ValueError(f"--fault {text!r}: {err}") from err


def fault_from_table(table: Mapping[str, object], where: str = "[[fault]]") -> Fault:
    """Build a fault from a rig-file ``[[fault]]`` table: ``kind`` plus the same keys as
    :func:`parse_fault` (``kind = "burst"``, ``t = 2.0``, ``n = 20``).

    Raises:
        ValueError: no or unknown ``kind``, unknown key, bad value (``where`` names it).
    """
    if not isinstance(table, Mapping):
        raise ValueError(f"{where}: must be a table")
    kind = table.get("kind")
    if not isinstance(kind, str):
        raise ValueError(f"{where}: needs kind = one of {', '.join(FAULT_KINDS)}")
    params = {str(k): v for k, v in table.items() if k != "kind"}
    try:
        return _build(kind.strip().lower(), params)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from err


def spec_of(fault: Fault) -> str:
    """The ``KIND:key=value,...`` text of a fault (defaults left out); parses back to it."""
    parts = []
    for key, name in fault.KEYS.items():
        value = getattr(fault, name)
        default = next(f.default for f in fields(fault) if f.name == name)
        if value == default:
            continue
        parts.append(f"{key}={value:g}" if isinstance(value, float) else f"{key}={value}")
    return fault.KIND + (":" + ",".join(parts) if parts else "")


@dataclass(frozen=True)
class FaultPlan:
    """The faults of one simulated card.

    Attributes:
        faults: the fault specifications, in the order given.
    """

    faults: tuple[Fault, ...] = ()

    def __post_init__(self) -> None:
        for f in self.faults:
            if not isinstance(f, tuple(_CLASSES.values())):
                raise ValueError(f"not a fault specification: {f!r}")

    def __bool__(self) -> bool:
        return bool(self.faults)

    def specs(self) -> list[str]:
        """The plan as ``--fault`` strings (:func:`spec_of`)."""
        return [spec_of(f) for f in self.faults]

    def check_transport(self, transport: Transport) -> None:
        """Refuse faults the transport cannot carry.

        Raises:
            ValueError: ``corrupt`` on a CAN or slcan transport (CAN carries whole frames;
                use the serial transport), ``busoff`` on a serial or slcan transport.
        """
        for f in self.faults:
            if isinstance(f, Corrupt) and transport != "serial":
                raise ValueError(
                    f"fault {spec_of(f)!r} corrupts bytes on the card's serial link; the "
                    f"{transport} transport carries whole CAN frames (use the serial "
                    "transport: hil sim --transport pty)"
                )
            if isinstance(f, BusOff) and transport != "can":
                raise ValueError(
                    f"fault {spec_of(f)!r} needs the card on a CAN bus (hil run --backend "
                    f"vcan, hil sim --transport vcan0), not the {transport} transport"
                )


def fault_plan(
    specs: Iterable[str | Fault] = (), tables: Iterable[Mapping[str, object]] = ()
) -> FaultPlan:
    """A plan from rig-file ``[[fault]]`` tables (first) and ``--fault`` strings.

    Raises:
        ValueError: a bad specification (its message names it).
    """
    out: list[Fault] = [fault_from_table(t, f"[[fault]] #{i}") for i, t in enumerate(tables)]
    for s in specs:
        out.append(parse_fault(s) if isinstance(s, str) else s)
    return FaultPlan(tuple(out))


def as_plan(value: FaultPlan | Sequence[str | Fault] | None) -> FaultPlan:
    """A :class:`FaultPlan` from a plan, a sequence of faults/``--fault`` strings, or None.

    Raises:
        ValueError: a bad specification.
    """
    if value is None:
        return FaultPlan()
    if isinstance(value, FaultPlan):
        return value
    if isinstance(value, str):
        return fault_plan([value])
    return fault_plan(value)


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

    def hit(self, fw: CardFirmware, detail: str) -> None:
        self.n += 1
        if self.n == 1 or self.n % EVENT_EVERY == 0:
            _event(fw, f"{self.what}: {detail} ({self.n} so far)")


def _event(fw: CardFirmware, message: str) -> None:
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
    def _now(fw: CardFirmware, now_s: float) -> float:
        return fw.time_s if fw.lockstep else now_s

    def _lost(self, fw: CardFirmware, t: float, arb_id: int, to_card: bool) -> bool:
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

    def rx(self, fw: CardFirmware, arb_id: int, data: bytes | bytearray, now_s: float) -> RxVerdict:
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
        fw: CardFirmware,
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

    def _delay(self, fw: CardFirmware, frames: list[Frame], t: float) -> list[Frame]:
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

    def _fire(self, fw: CardFirmware, t: float) -> list[Frame]:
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

    def corrupt(self, fw: CardFirmware, data: bytes) -> bytes:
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

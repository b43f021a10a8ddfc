"""The lab faults a simulated card can inject: their specifications and how they are parsed.

Lost, late and corrupted frames, a mute, rebooting or bus-off card, encoder glitches and
limit switches. How they act on the card's traffic is :mod:`sim_backend.faults`.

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


The specifications are plain values: this module knows nothing of the firmware or of the
injector.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import MISSING, dataclass, fields
from typing import ClassVar, Final, Literal, TypeAlias

from firmware_protocol.messages import AXIS_COUNT

__all__ = [
    "FAULT_KINDS",
    "Burst",
    "BusOff",
    "Corrupt",
    "Drop",
    "Fault",
    "FaultPlan",
    "Glitch",
    "Latency",
    "Limit",
    "Mute",
    "Reboot",
    "Transport",
    "as_plan",
    "fault_from_table",
    "fault_plan",
    "parse_fault",
    "spec_of",
]

Transport: TypeAlias = Literal["can", "serial", "slcan"]
"""What carries the card's frames: a CAN bus, the card's serial framing, an slcan adapter."""


def _check_time(name: str, value: float, *, allow_inf: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if value < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")


#: The longest ``latency`` delay, ms: far beyond every watchdog and feedback timeout the
#: rig schema allows (docs/rig-file.md's blind-interval bound, ~0.1 s); a card that stays
#: silent longer is ``mute``. A huge value (1e308) would only overflow the frame queue's
#: release times.
LATENCY_MAX_MS = 10_000.0


def _check_delay(name: str, value: float) -> None:
    _check_time(name, value)
    if value > LATENCY_MAX_MS:
        raise ValueError(f"{name} must be <= {LATENCY_MAX_MS:g} ms (use mute), got {value!r}")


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
            :data:`sim_backend.faults.DEFAULT_WINDOW_FRACTION` of the period.

    Raises:
        ValueError: negative, non-finite or over :data:`LATENCY_MAX_MS` delays, bad window.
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
        _check_delay("latency: ms", self.latency_ms)
        _check_delay("latency: jitter_ms", self.jitter_ms)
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

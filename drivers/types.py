"""The card's data types: per-axis SI conversion, the handshake result, one
feedback set, per-axis status, frame counters, and the frame-tap and
co-simulated-peer protocols shared by every transport.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Final, Literal, Protocol, TypeAlias

from firmware_protocol.messages import (
    CardState,
    FaultCode,
    StatusFlags,
)

__all__ = [
    "AxisConfig",
    "AxisStatus",
    "CardInfo",
    "CardStats",
    "Feedback",
    "FrameData",
    "FrameSetTap",
    "FrameTap",
    "Pollable",
    "wrap_to_pi",
]

FrameTap: TypeAlias = Callable[[Literal["rx", "tx"], float, int, bytes], None]
"""``tap(direction, t_s, arb_id, data)``: sees every raw frame sent or received."""

FrameData: TypeAlias = bytes | bytearray | memoryview
"""A frame's payload as a transport holds it."""

FrameSetTap: TypeAlias = Callable[
    [Literal["rx", "tx"], float, Iterable[tuple[int, FrameData]]], None
]
"""``tap.frames(direction, t_s, frames)``: a set of frames read together at ``t_s``, the
``(arb_id, data)`` pairs in order, as the tap would see them one by one. A
:data:`FrameTap` may carry one as its ``frames`` attribute: a card then taps a set it
takes in one step (a cycle's five feedback frames) with one call. ``data`` is the
transport's buffer, and ``frames`` may be the transport's queue itself: both are valid
only during the call (what is kept must be copied)."""


class Pollable(Protocol):
    """A co-simulated card run cooperatively in the host's thread (lockstep).

    A peer may also have ``deferred_ids``, a frozenset of the frame ids it takes together
    with the next frame it is sent, because taking one at once would change nothing
    (a lockstep card that only queues a valid Command until its next Sync,
    ``sim_backend.link_node``): a card that sends one need not poll the peer for it.
    """

    def poll(self) -> None:
        """Process whatever the peer has pending; must not block."""


_TWO_PI: Final = 2.0 * math.pi


def wrap_to_pi(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi] (rad); -pi itself maps to +pi."""
    wrapped = math.remainder(angle_rad, _TWO_PI)
    return math.pi if wrapped <= -math.pi else wrapped


@dataclass(frozen=True, slots=True)
class AxisConfig:
    """How one card axis converts to SI.

    ``value = (unwrapped_count - zero_count) / counts_per_unit`` in metres
    (``unit="m"``) or radians (``unit="rad"``); angles are then wrapped to
    (-pi, pi], so with ``zero_count`` at upright a pendulum hanging down reads
    about pi. ``counts_per_unit`` may be negative to flip the sign convention.

    Raises:
        ValueError: empty name, unknown unit, or ``counts_per_unit`` zero or
            not finite.
    """

    name: str
    unit: Literal["m", "rad"]
    counts_per_unit: float
    zero_count: int = 0

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("AxisConfig.name must not be empty")
        if self.unit not in ("m", "rad"):
            raise ValueError(
                f"AxisConfig {self.name!r}: unit must be 'm' or 'rad', not {self.unit!r}"
            )
        if not math.isfinite(self.counts_per_unit) or self.counts_per_unit == 0:
            raise ValueError(
                f"AxisConfig {self.name!r}: counts_per_unit must be finite and non-zero, "
                f"not {self.counts_per_unit!r}"
            )

    def to_si(self, unwrapped_count: int) -> float:
        """SI value (m or rad, angles wrapped to (-pi, pi]) of an unwrapped count."""
        value = (unwrapped_count - self.zero_count) / self.counts_per_unit
        if self.unit == "rad":
            return wrap_to_pi(value)
        return value


def si_function(
    si_axes: tuple[tuple[int, float, bool], ...],
) -> Callable[[tuple[int, ...]], tuple[float, ...]] | None:
    """The SI conversion of a rig's axes (the cart in metres, then one or two angles:
    the single and the double rig) as one function of the counts, the operations of
    :meth:`AxisConfig.to_si` written out with the axes' constants bound (once a cycle:
    FramedCard._to_si); None for any other layout.

    Args:
        si_axes: ``(zero_count, counts_per_unit, is an angle)`` of each axis, in order.
    """
    remainder = math.remainder
    pi = math.pi
    two_pi = 2.0 * math.pi  # drivers.types.wrap_to_pi's
    kinds = tuple(angle for _, _, angle in si_axes)
    if kinds == (False, True):
        (z0, c0, _), (z1, c1, _) = si_axes

        def single(counts: tuple[int, ...]) -> tuple[float, ...]:
            t1 = remainder((counts[1] - z1) / c1, two_pi)
            return (counts[0] - z0) / c0, pi if t1 <= -pi else t1

        return single
    if kinds == (False, True, True):
        (z0, c0, _), (z1, c1, _), (z2, c2, _) = si_axes

        def double(counts: tuple[int, ...]) -> tuple[float, ...]:
            t1 = remainder((counts[1] - z1) / c1, two_pi)
            t2 = remainder((counts[2] - z2) / c2, two_pi)
            return (counts[0] - z0) / c0, pi if t1 <= -pi else t1, pi if t2 <= -pi else t2

        return double
    return None


@dataclass(frozen=True, slots=True)
class CardInfo:
    """What the card said in its HelloReply."""

    proto_major: int
    proto_minor: int
    fw_version: tuple[int, int, int]
    axis_count: int
    boot_counter: int


@dataclass(frozen=True, slots=True)
class AxisStatus:
    """Decoded status of one axis in one feedback set.

    ``limit_min``/``limit_max`` are the switches *now*; ``watchdog``/``estop``
    are latched flags; ``fault`` is the latched :class:`FaultCode`.
    """

    enabled: bool
    limit_min: bool
    limit_max: bool
    watchdog: bool
    estop: bool
    fault: FaultCode

    @property
    def any_fault(self) -> bool:
        """True if a fault is latched or a limit/watchdog/e-stop flag is set."""
        return (
            self.fault is not FaultCode.NONE
            or self.limit_min
            or self.limit_max
            or self.watchdog
            or self.estop
        )

    @property
    def flag_names(self) -> tuple[str, ...]:
        """The flags that are set, of ``limit_min``, ``limit_max``, ``watchdog``, ``estop``."""
        return tuple(
            name
            for name, on in (
                ("limit_min", self.limit_min),
                ("limit_max", self.limit_max),
                ("watchdog", self.watchdog),
                ("estop", self.estop),
            )
            if on
        )

    @classmethod
    def from_wire(cls, status: StatusFlags | int, fault: FaultCode) -> AxisStatus:
        """Build from the ``status`` and ``fault`` fields of an AxisFeedback."""
        s = int(status)
        return cls(
            enabled=bool(s & StatusFlags.ENABLED),
            limit_min=bool(s & StatusFlags.LIMIT_MIN),
            limit_max=bool(s & StatusFlags.LIMIT_MAX),
            watchdog=bool(s & StatusFlags.WATCHDOG),
            estop=bool(s & StatusFlags.ESTOP),
            fault=FaultCode(fault),
        )


@dataclass(frozen=True, slots=True)
class Feedback:
    """One complete feedback set (four AxisFeedback frames + FeedbackTime).

    Attributes:
        k: the host's full cycle number (the wire carries ``seq = k & 0xFFFF``).
        seq: the 16-bit wire sequence number.
        card_time_s: card clock at the encoder latch, s, unwrapped across the
            u32 µs wrap since the last handshake.
        counts: unwrapped encoder counts of all four axes.
        raw_counts: the i32 counts as sent by the card.
        y: SI values (m or rad), one per configured :class:`AxisConfig`, in order.
        status: per-axis status of all four axes.
        boot_counter: card boot counter (a change means the card rebooted).
        state: card state machine state.
        rx_time_s: host clock when the closing frame was received, s.
    """

    k: int
    seq: int
    card_time_s: float
    counts: tuple[int, ...]
    raw_counts: tuple[int, ...]
    y: tuple[float, ...]
    status: tuple[AxisStatus, ...]
    boot_counter: int
    state: CardState
    rx_time_s: float


@dataclass(frozen=True, slots=True)
class CardStats:
    """Frame counters of a card since it was opened.

    ``stale``: feedback frames of a sequence number other than the one awaited;
    ``foreign``: frames for another node, host-direction frames, or non-protocol
    frames (extended/remote/error); ``timeouts``: CardTimeouts raised;
    ``bus_errors``: error frames seen on a CAN bus (also counted in ``foreign``).
    """

    frames_rx: int
    frames_tx: int
    malformed: int
    stale: int
    foreign: int
    timeouts: int
    bus_errors: int = 0

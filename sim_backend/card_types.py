"""The values a simulated card's firmware takes and gives, whatever implements it.

:class:`sim_backend.firmware.CardFirmware` takes :class:`PulseDisturbance` and an
:data:`InitialState`, exchanges :data:`Frame` values with its node, and reports
:class:`CardEvent` and :class:`FirmwareStats`; the nodes (:mod:`sim_backend.node`) and
:mod:`sim_backend.faults` use the same types. This module depends on nothing of
sim_backend (of firmware_protocol only). What the fault injector needs of a card
(:class:`FaultTarget`) and its error frame (:data:`ERROR_FRAME`) are here too, re-exported
by :mod:`sim_backend.faults`: a card and its node run without that module when no fault
is planned; and the constants every card shares (the Python card's and the compiled
one's need not import each other).
"""

from __future__ import annotations

import logging
import numbers
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Final, NamedTuple, Protocol, TypeAlias

from firmware_protocol.messages import FaultCode

if TYPE_CHECKING:
    from sim_backend.card_stats import FirmwareStats
    from sim_backend.pulse import PulseDisturbance

__all__ = [
    "DEFAULT_WATCHDOG_TIMEOUT_MS",
    "ERROR_FRAME",
    "TRUTH_HISTORY",
    "CardEvent",
    "FaultTarget",
    "FirmwareStats",
    "Frame",
    "InitialState",
    "PulseDisturbance",
    "check_node_id",
    "check_u8_tuple",
    "check_watchdog_ms",
    "latch_log_level",
    "pulse_windows",
    "split_initial_state",
]

Frame: TypeAlias = tuple[int, bytes]
"""One CAN frame: ``(arbitration_id, data)``."""

InitialState: TypeAlias = (
    float | Sequence[float] | tuple[float, float, Sequence[float], Sequence[float]]
)
"""A start angle for every link (rad), a flat paper-ordered state vector, or
``(x_m, xdot_mps, thetas_rad, thetadots_radps)``."""

DEFAULT_WATCHDOG_TIMEOUT_MS: Final = 100
"""Command watchdog timeout after boot, ms (PROTOCOL.md §6.2)."""

TRUTH_HISTORY: Final = 64
"""How many latched ground-truth samples a card's ``truth_for`` keeps."""

ERROR_FRAME: Final[Frame] = (-1, b"")
"""Stands for a CAN error frame in :meth:`sim_backend.faults.FaultInjector.tx`'s output
(bus-off)."""


class CardEvent(NamedTuple):
    """Something the card did that a post-mortem wants to know.

    Attributes:
        t_s: simulation time, s.
        kind: ``"watchdog"``, ``"limit_min"``, ``"limit_max"``, ``"estop"``,
            ``"drive"``, ``"bus"`` (faults, the lower-case FaultCode name),
            ``"enable"``, ``"disable"``, ``"clear_fault"``, ``"reboot"`` or
            ``"fault_injected"`` (:mod:`sim_backend.faults`) or ``"operator"`` (the
            scripted person of :mod:`sim_backend.operator`).
        message: human-readable detail.
    """

    t_s: float
    kind: str
    message: str


def __getattr__(name: str) -> Any:
    """``PulseDisturbance`` (re-exported here from :mod:`sim_backend.pulse`) and
    ``FirmwareStats`` (from :mod:`sim_backend.card_stats`), imported when first asked for
    (PEP 562): a run without force pulses, or that never asks a card for its counters,
    does not make their class."""
    if name == "PulseDisturbance":
        from sim_backend.pulse import PulseDisturbance

        return PulseDisturbance
    if name == "FirmwareStats":
        from sim_backend.card_stats import FirmwareStats

        return FirmwareStats
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def split_initial_state(
    state: InitialState, n_links: int
) -> tuple[float, float, list[float], list[float]]:
    """``(x_m, xdot_mps, thetas_rad, thetadots_radps)`` of an :data:`InitialState` for a rig
    of ``n_links`` links.

    Raises:
        ValueError: not one of the three forms, or the wrong number of values.
    """

    def is_num(v: object) -> bool:
        return isinstance(v, numbers.Real) and not isinstance(v, bool)

    def floats(v: Any) -> list[float]:
        return [float(v)] if is_num(v) else [float(e) for e in v]

    try:
        if is_num(state):
            return 0.0, 0.0, [float(state)] * n_links, [0.0] * n_links  # type: ignore[arg-type]
        items: list[Any] = list(state)  # type: ignore[arg-type]
        if len(items) == 4 and not all(is_num(v) for v in items):
            x, xd, ths, thds = items
            return float(x), float(xd), floats(ths), floats(thds)
        if len(items) == 2 + 2 * n_links and all(is_num(v) for v in items):
            flat = [float(v) for v in items]
            return flat[0], flat[1], flat[2::2], flat[3::2]
    except TypeError:
        pass
    raise ValueError(
        "initial_state must be an angle, a flat state of "
        f"{2 + 2 * n_links} numbers or (x, xdot, thetas, thetadots), got {state!r}"
    )


def check_node_id(node_id: object) -> int:
    """``node_id`` if it is a CAN node id 1..15.

    Raises:
        ValueError: anything else (a bool too).
    """
    if isinstance(node_id, bool) or not isinstance(node_id, int) or not 1 <= node_id <= 15:
        raise ValueError(f"node_id must be 1..15, got {node_id!r}")
    return node_id


def check_u8_tuple(name: str, value: Sequence[int], length: int) -> tuple[int, ...]:
    """``value`` as a tuple if it is ``length`` integers 0..255 (a version, a boot counter).

    Raises:
        ValueError: another length, or a value that is not such an integer; names ``name``.
    """
    if len(value) != length or not all(
        isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 0xFF for v in value
    ):
        raise ValueError(f"{name} must be {length} integers 0..255, got {value!r}")
    return tuple(value)


def check_watchdog_ms(timeout_ms: object) -> int:
    """``timeout_ms`` if it is a command watchdog timeout the card accepts, 10..60000 ms.

    Raises:
        ValueError: anything else.
    """
    if (
        isinstance(timeout_ms, bool)
        or not isinstance(timeout_ms, int)
        or not 10 <= timeout_ms <= 60_000
    ):
        raise ValueError(f"watchdog_timeout_ms must be 10..60000, got {timeout_ms!r}")
    return timeout_ms


def pulse_windows(
    disturbances: Sequence[PulseDisturbance], rk4_hz: float
) -> tuple[tuple[int, int, bool, float], ...]:
    """Each pulse as ``(start_tick, end_tick, on_pole, force_N)``: the sub-steps
    (``1 / rk4_hz`` s each, since construction) in ``[start_tick, end_tick)`` feel it."""
    return tuple(
        (
            round(d.t_start_s * rk4_hz),
            round((d.t_start_s + d.width_s) * rk4_hz),
            d.target == "pole",
            float(d.force_N),
        )
        for d in disturbances
    )


def latch_log_level(axis: int, fault: FaultCode, previous: FaultCode) -> int:
    """The logging level of a fault latch: a warning once a latch, not once an axis.

    An EStop latches ESTOP on every axis at once, and a host whose disable went
    unacknowledged repeats the EStop every period until the watchdog must have fired:
    one warning per axis and per EStop made 48 lines of one event. Axis 0's first ESTOP
    is a warning; the other axes' and a repeated one are debug. Every other latch is a
    warning. Every latch is in the card's events and FaultEvent frames all the same.
    """
    if fault is FaultCode.ESTOP and (axis != 0 or previous is FaultCode.ESTOP):
        return logging.DEBUG
    return logging.WARNING


class FaultTarget(Protocol):
    """What :class:`sim_backend.faults.FaultInjector` needs of the card whose traffic it disturbs.

    :class:`sim_backend.firmware.CardFirmware` and :class:`sim_backend.c_firmware.CFirmware`
    have all of it (it is part of :class:`sim_backend.firmware_api.Firmware`); any other
    implementation of the card can be given faults by providing the same.
    """

    @property
    def node_id(self) -> int:
        """The card's CAN node id (named in the log lines)."""
        ...

    @property
    def lockstep(self) -> bool:
        """True if the card's clock moves only on Sync: the injector then reads
        :attr:`time_s` instead of the node's clock."""
        ...

    @property
    def time_s(self) -> float:
        """The card's simulation time, s."""
        ...

    def note_event(self, kind: str, message: str) -> None:
        """Add ``(time_s, kind, message)`` to the card's event log."""
        ...

    def reboot(self) -> None:
        """Reset the card (``reboot`` fault)."""
        ...

    def inject_fault(self, axis: int, fault: FaultCode, message: str) -> list[Frame]:
        """Latch ``fault`` on ``axis`` as if the card had detected it (``limit``, ``busoff``
        faults) and return the frames the card sends for it (its FaultEvent)."""
        ...

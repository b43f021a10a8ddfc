"""The end of every bus replay: the drives of the cards disabled, confirmed by their Acks.

:func:`stop_drives` is what :func:`hil.runlog.bus_replay.replay_to_bus` does after the
last replayed frame and on every error or Ctrl-C path (PROTOCOL.md §6.3, §6.4): per card,
``AxisEnable(axis_mask=0xF, enable=0)``, repeated while its Ack does not come within
the wait (one control period), then ``EStop`` if it never does or is refused. Acks are
matched to requests by their order (:class:`_Acks`), so that the late Ack of a replayed
enable is not taken for the disable's. Every frame sent is logged.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Final

import can

from firmware_protocol import ProtocolError, decode, encode
from firmware_protocol.messages import (
    AXIS_MASK_ALL,
    Ack,
    AckResult,
    AxisEnable,
    EStop,
    MessageId,
    SetWatchdog,
)

__all__ = [
    "NodeShutdown",
    "ShutdownStep",
    "node_ids",
    "requests_in",
    "stop_drives",
    "watchdogs_in",
]

log = logging.getLogger(__name__)

#: Disables (then EStops) a replay sends at its end, one control period apart.
DISABLE_ATTEMPTS = 3

_DRAIN_MAX: Final = 1_000_000  # frames read at most before the end's first request


@dataclass(frozen=True)
class ShutdownStep:
    """One frame sent to stop a drive, and what came back.

    Attributes:
        request: the frame, e.g. ``AxisEnable(axis_mask=0xF, enable=0)``.
        outcome: ``Ack OK (axes 0xF)``, ``no Ack within 5 ms``, ``Ack REJECTED (axes
            0x0)`` or ``send failed: ...``.
        acknowledged: the card answered OK: the step did what it asks.
        answered: the card answered (OK or a refusal).
    """

    request: str
    outcome: str
    acknowledged: bool
    answered: bool = False


@dataclass(frozen=True)
class NodeShutdown:
    """How the drives of one card were stopped at the end of a replay.

    Attributes:
        node_id: the card (the node id of the replayed frames).
        steps: the frames sent, in order.
        watchdog_ms: the card's watchdog timeout set by the replayed frames (the last
            SetWatchdog), ms; None if they set none.
    """

    node_id: int
    steps: tuple[ShutdownStep, ...]
    watchdog_ms: int | None = None

    @property
    def disabled(self) -> bool:
        """An AxisEnable(enable=0) or an EStop was acknowledged: the drives are off."""
        return any(s.acknowledged for s in self.steps)

    @property
    def estop_sent(self) -> bool:
        """The disable was not acknowledged, so an EStop was sent."""
        return any(s.request.startswith("EStop") for s in self.steps)

    def state(self) -> str:
        """The drives' state in words."""
        if self.disabled and not self.estop_sent:
            return "drive disabled"
        if self.disabled:
            return "drive stopped by EStop (ESTOP latched; hil run clears it)"
        wd = f"{self.watchdog_ms} ms" if self.watchdog_ms is not None else "its timeout"
        return (
            "NOT CONFIRMED: no card acknowledged (is one on the bus?); if one is there, "
            f"its command watchdog stops the drive after {wd}"
        )

    def sent(self) -> list[str]:
        """The frames sent and what came back, repeats counted (``... x3: ...``)."""
        out: list[str] = []
        groups: list[tuple[ShutdownStep, int]] = []
        for step in self.steps:
            if groups and (groups[-1][0].request, groups[-1][0].outcome) == (
                step.request,
                step.outcome,
            ):
                groups[-1] = (groups[-1][0], groups[-1][1] + 1)
            else:
                groups.append((step, 1))
        for step, n in groups:
            times = f" x{n}" if n > 1 else ""
            out.append(f"{step.request}{times}: {step.outcome}")
        return out

    def describe(self) -> str:
        """One line: the frames sent and the drives' state."""
        return f"node {self.node_id}: {'; '.join(self.sent())} -> {self.state()}"


class _Acks:
    """Tells the Acks of the end's requests from those of the replayed ones.

    A card answers its requests in order, so the Acks of one (node, function) arrive in
    the order of the requests: the first ``earlier[(node, function)]`` of them answer
    requests sent before the end (the replayed frames; a card still working through a
    backlog sends them late), any later one answers a request of the end. A lost Ack
    only shifts the count towards safety: the end asks again, then escalates.
    """

    def __init__(
        self, bus: can.BusABC, earlier: Mapping[tuple[int, int], int], clock: Callable[[], float]
    ) -> None:
        self._bus = bus
        self._earlier = dict(earlier)
        self._seen: dict[tuple[int, int], int] = {}
        self._clock = clock

    def _take(self, msg: can.Message) -> tuple[int, Ack] | None:
        """Count ``msg`` if it is an Ack; return it with its node if it answers the end."""
        if msg.is_extended_id or msg.is_error_frame or msg.arbitration_id >> 4 != MessageId.ACK:
            return None
        try:
            node_id, ack = decode(msg.arbitration_id, bytes(msg.data))
        except ProtocolError:
            return None
        if not isinstance(ack, Ack):
            return None
        key = (node_id, int(ack.function))
        self._seen[key] = self._seen.get(key, 0) + 1
        if self._seen[key] <= self._earlier.get(key, 0):
            return None
        return node_id, ack

    def drain(self) -> None:
        """Count what the bus has received so far (at most :data:`_DRAIN_MAX` frames)."""
        for _ in range(_DRAIN_MAX):
            msg = self._bus.recv(0.0)
            if msg is None:
                return
            self._take(msg)

    def wait(self, node_id: int, function: MessageId, timeout_s: float) -> Ack | None:
        """The next Ack of ``node_id`` to a ``function`` request of the end, or None."""
        deadline = self._clock() + timeout_s
        while True:
            remaining = deadline - self._clock()
            if remaining <= 0.0:
                return None
            msg = self._bus.recv(remaining)
            if msg is None:
                return None
            got = self._take(msg)
            if got is not None and got[0] == node_id and got[1].function == function:
                return got[1]


def _request(
    acks: _Acks,
    bus: can.BusABC,
    node_id: int,
    msg: AxisEnable | EStop,
    what: str,
    timeout_s: float | None,
) -> ShutdownStep:
    """Send ``msg`` to ``node_id`` and wait ``timeout_s`` for its Ack (None: no wait)."""
    arb_id, data = encode(msg, node_id)
    try:
        bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
    except (can.CanError, OSError) as err:
        step = ShutdownStep(what, f"send failed: {err}", acknowledged=False)
    else:
        if timeout_s is None:
            step = ShutdownStep(what, "sent, Ack not awaited (interrupted)", acknowledged=False)
        else:
            ack = acks.wait(node_id, msg.MESSAGE_ID, timeout_s)
            if ack is None:
                step = ShutdownStep(
                    what, f"no Ack within {timeout_s * 1e3:g} ms", acknowledged=False
                )
            else:
                # both requests are for every axis: an OK for fewer did not do it (§6.3, §6.4)
                ok = ack.result is AckResult.OK and ack.detail == AXIS_MASK_ALL
                outcome = f"Ack {ack.result.name} (axes 0x{ack.detail:X})"
                step = ShutdownStep(what, outcome, acknowledged=ok, answered=True)
    log.info("end of replay, node %d: sent %s: %s", node_id, what, step.outcome)
    return step


_DISABLE_ALL: Final = AxisEnable(axis_mask=AXIS_MASK_ALL, enable=0)
_DISABLE_TEXT: Final = f"AxisEnable(axis_mask=0x{AXIS_MASK_ALL:X}, enable=0)"
_ESTOP: Final = EStop(reason=0)
_ESTOP_TEXT: Final = "EStop(reason=0)"


def _stop_node(
    acks: _Acks,
    bus: can.BusABC,
    node_id: int,
    ack_timeout_s: float,
    attempts: int,
    steps: list[ShutdownStep],
) -> None:
    """Append to ``steps`` as it goes (they survive a KeyboardInterrupt)."""
    for _ in range(attempts):
        step = _request(acks, bus, node_id, _DISABLE_ALL, _DISABLE_TEXT, ack_timeout_s)
        steps.append(step)
        if step.acknowledged:
            return
        if step.answered:
            break  # refused (PROTOCOL.md §6.3: only a card in BOOT): no use asking again
    # Disable unconfirmed or refused: the EStop disables every axis whatever the state.
    for _ in range(attempts):
        step = _request(acks, bus, node_id, _ESTOP, _ESTOP_TEXT, ack_timeout_s)
        steps.append(step)
        if step.acknowledged:
            return


def stop_drives(
    bus: can.BusABC,
    node_ids: Sequence[int],
    *,
    ack_timeout_s: float,
    attempts: int = DISABLE_ATTEMPTS,
    earlier_requests: Mapping[tuple[int, int], int] | None = None,
    watchdog_ms: Mapping[int, int] | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> tuple[NodeShutdown, ...]:
    """Disable every axis of each card in ``node_ids`` on ``bus``, confirmed by its Ack.

    Per card: ``AxisEnable(axis_mask=0xF, enable=0)``, repeated while no Ack comes within
    ``ack_timeout_s`` (``attempts`` times in all); if it stays unanswered or is refused,
    ``EStop(reason=0)`` (up to ``attempts`` times, until acknowledged). Acks are matched
    to requests by their order (``earlier_requests``), so that the late Ack of a
    replayed enable is not taken for the disable's. Every frame sent is logged. A second
    Ctrl-C while this runs skips the waiting, not the EStop.

    Args:
        bus: an open bus that receives the cards' frames.
        node_ids: the cards.
        ack_timeout_s: how long each request waits for its Ack, s.
        attempts: requests of each kind per card.
        earlier_requests: requests already sent on ``bus`` whose Acks may still come,
            by (node id, function code): the replayed AxisEnable and EStop frames.
        watchdog_ms: the cards' watchdog timeouts, ms, by node id (for the report).
        clock: monotonic clock, s.

    Returns:
        What was sent to each card, in the order of ``node_ids``.

    Raises:
        KeyboardInterrupt: after every card got at least its EStop.
    """
    acks = _Acks(bus, earlier_requests or {}, clock)
    acks.drain()
    out: list[NodeShutdown] = []
    interrupted: KeyboardInterrupt | None = None
    for node_id in node_ids:
        wd = (watchdog_ms or {}).get(node_id)
        steps: list[ShutdownStep] = []
        if interrupted is None:
            try:
                _stop_node(acks, bus, node_id, ack_timeout_s, attempts, steps)
            except KeyboardInterrupt as err:
                interrupted = err
            else:
                out.append(NodeShutdown(node_id, tuple(steps), wd))
                continue
        # Interrupted again: no more waiting for Acks, the EStop goes out at once.
        steps.append(_request(acks, bus, node_id, _ESTOP, _ESTOP_TEXT, None))
        out.append(NodeShutdown(node_id, tuple(steps), wd))
    if interrupted is not None:
        raise interrupted
    return tuple(out)


def requests_in(frames: Sequence[can.Message]) -> dict[tuple[int, int], int]:
    """AxisEnable and EStop frames in ``frames`` (requests the end also sends), by
    (node id, function code)."""
    out: dict[tuple[int, int], int] = {}
    for m in frames:
        fn = m.arbitration_id >> 4
        if m.is_extended_id or fn not in (MessageId.AXIS_ENABLE, MessageId.ESTOP):
            continue
        key = (m.arbitration_id & 0xF, fn)
        out[key] = out.get(key, 0) + 1
    return out


def node_ids(frames: Sequence[can.Message]) -> list[int]:
    """The node ids (cards) the 11-bit frames in ``frames`` address, sorted."""
    return sorted(
        {
            m.arbitration_id & 0xF
            for m in frames
            if not m.is_extended_id and m.arbitration_id <= 0x7FF and (m.arbitration_id & 0xF) != 0
        }
    )


def watchdogs_in(frames: Sequence[can.Message]) -> dict[int, int]:
    """The last SetWatchdog timeout of each node in ``frames``, ms."""
    out: dict[int, int] = {}
    for m in frames:
        if m.is_extended_id or m.arbitration_id >> 4 != MessageId.SET_WATCHDOG:
            continue
        try:
            node_id, msg = decode(m.arbitration_id, bytes(m.data))
        except ProtocolError:
            continue
        if isinstance(msg, SetWatchdog):
            out[node_id] = msg.timeout_ms
    return out

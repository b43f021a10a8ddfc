"""The end of every cycle of :class:`hil.control.loop.ControlLoop`: the heartbeat, the
cycle's raw frames (``/can/rx``, ``/can/tx``), the simulated card's events
(``/sim/events``), the card's fault events, the recorder's flush policy and the period
grid; and the same frames and events written outside a cycle (:meth:`flush_frames`).

Kept apart from the loop's cycle (hil.control.loop stays within the 600-line limit);
:meth:`CycleLogMixin._end_cycle` runs once a cycle, so it is written for that (the sim's
events looked for without a call of its own).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from hil.control.frames import Put, shaped_writer

__all__ = ["HEARTBEAT_EVERY", "CycleLogMixin"]

HEARTBEAT_EVERY = 20  # cycles: 10 Hz at 200 Hz


class CycleLogMixin:
    """The end-of-cycle part of :class:`~hil.control.loop.ControlLoop` (which supplies
    these)."""

    card: Any
    recorder: Any
    frames: Any
    sim_events: Callable[[], list[tuple[float, str, str]]] | None
    lockstep: bool
    clock: Callable[[], float]
    _put_rx: Put | None
    _put_tx: Put | None
    _flush_if_due: Callable[[], None] | None
    # (the loop's and loop_health's)
    _card_k: Callable[[], int]
    _log_time_ns: Callable[[int, float], int]
    _event: Callable[[int, float, str, str], None]
    _check_bus_errors: Callable[[int, float], None]
    _rejoin_grid: Callable[[int, float, int, float], int]

    def flush_frames(self, k: int | None = None) -> None:
        """Write the raw frames collected since the last cycle (the controlled stop, the
        disable, the EStop, a card's close and their replies) to ``/can/rx`` and
        ``/can/tx``, and the simulated card's events, as cycle ``k`` (default: that of the
        last Sync, in which a lockstep card, whose clock moves only on Sync, saw them)."""
        if k is None:
            k = self._card_k()
        log_ns = self._log_time_ns(k, self.clock())
        rx, tx = self.frames.take() if self.frames is not None else ([], [])
        if self.recorder is not None and (rx or tx):
            put = shaped_writer(self.recorder)
            put("/can/rx", log_ns, {"k": k, "frames": rx})
            put("/can/tx", log_ns, {"k": k, "frames": tx})
        self._log_sim_events(log_ns)

    def _log_sim_events(self, log_ns: int) -> None:
        """The simulated card's new events to ``/sim/events``, at ``log_ns``."""
        if self.sim_events is None or self.recorder is None:
            return
        for t_s, kind, message in self.sim_events():
            self.recorder.write("/sim/events", log_ns, {"t": t_s, "kind": kind, "message": message})

    def _end_cycle(self, k: int, t_s: float, log_ns: int, slot: int, late_s: float) -> int:
        """The end of every cycle, held or not: heartbeat, raw frames, fault events,
        the period grid; returns the next slot."""
        card = self.card
        if k % HEARTBEAT_EVERY == 0:
            card.heartbeat()
            self._check_bus_errors(k, t_s)
        frames = self.frames
        if frames is not None:
            rx, tx = frames.take()
            put_rx, put_tx = self._put_rx, self._put_tx
            if put_rx is not None and put_tx is not None:
                put_rx(log_ns, {"k": k, "frames": rx})
                put_tx(log_ns, {"k": k, "frames": tx})
        sim_events = self.sim_events
        rec = self.recorder
        if sim_events is not None and rec is not None:
            # _log_sim_events() written out: once a cycle, and nearly always nothing new
            for ev_t_s, kind, message in sim_events():
                rec.write("/sim/events", log_ns, {"t": ev_t_s, "kind": kind, "message": message})
        for ev in card.take_fault_events():
            self._event(k, t_s, "card_fault_event", f"axis {ev.axis}: {ev.fault.name}")
        if self._flush_if_due is not None:
            self._flush_if_due()  # the recorder's flush policy, once a cycle
        if self.lockstep:
            return slot
        return self._rejoin_grid(k, t_s, slot, late_s)  # the policy (loop_health)

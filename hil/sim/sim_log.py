"""The ``hil sim`` log: the simulated card's traffic as ``/sim/*`` MCAP messages.

:class:`SimLog` is the frame tap of the sim's transport (:mod:`hil.sim.sim_transport`)
and writes, through a :class:`hil.runlog.recording.McapRecorder` (crash-safe):

* ``/sim/truth``: the true state latched at every Sync: ``k`` (the Sync's seq, unwrapped),
  ``seq``, ``t`` (simulation time, s), ``state`` (paper ordering, SI) and every field of
  :class:`sim_backend.physics.Truth`.
* ``/sim/command``: every Command the card received: ``k``, ``seq``, ``t`` (simulation
  time at reception, s), ``axis``, ``mode``, ``setpoint_micro``, ``setpoint`` (SI).
* ``/sim/events``: the firmware's events (``kind`` = watchdog, limit_min, limit_max,
  estop, enable, disable, clear_fault, reboot, ...; ``t`` = simulation time, s), flushed
  to disk at once.

:class:`hil.sim.sim_process.SimProcess` adds ``/events`` (its own ``start`` and ``stop``)
and the metadata record :data:`SIM_METADATA` (``format`` :data:`SIM_FORMAT`, the rig,
transport, clock, seed, injected faults, versions; JSON values), by which the log tools
(:func:`hil.runlog.contents.log_kind`) know a sim log. (Both names live in
:mod:`hil.runlog.recording`, so that ``hil sim`` does not import the control stack.)

Log times are the wall clock in real time (so the file lines up with the host's log) and
the simulation time from 0 in lockstep.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable
from typing import Final

from firmware_protocol.messages import SETPOINT_SCALE, MessageId
from hil.runlog.recording import SIM_FORMAT, SIM_METADATA, McapRecorder
from sim_backend.card_types import CardEvent
from sim_backend.physics import Truth

__all__ = ["SIM_FORMAT", "SIM_METADATA", "SimLog"]

log = logging.getLogger(__name__)

_COMMAND_LAYOUT: Final = struct.Struct("<HBBi")  # PROTOCOL.md §3.6
_EVENT_FUNCTIONS: Final = frozenset(
    {int(MessageId.FAULT_EVENT), int(MessageId.ACK), int(MessageId.CARD_HEARTBEAT)}
)


class _SeqUnwrap:
    """Full cycle numbers from 16-bit seqs (PROTOCOL.md §7), relative to the last one."""

    def __init__(self) -> None:
        self._k: int | None = None

    def sync(self, seq: int) -> int:
        k = self.near(seq)
        self._k = k
        return k

    def near(self, seq: int) -> int:
        if self._k is None:
            return seq
        k = self._k
        return k + ((seq - k + 0x8000) & 0xFFFF) - 0x8000


class SimLog:
    """Turns the card's traffic into ``/sim/*`` messages (called in the node's thread)."""

    def __init__(
        self,
        recorder: McapRecorder | None,
        node_id: int,
        events: Callable[[], list[CardEvent]],
        truth_for: Callable[[int], Truth | None],
        lockstep: bool,
    ) -> None:
        self.recorder = recorder
        self._events = events
        self._truth_for = truth_for
        self._lockstep = lockstep
        self.wall0_ns = 0  # wall-clock time of simulation time 0 (real time)
        self._feedback_time_id = int(MessageId.FEEDBACK_TIME) << 4 | node_id
        self._command_id = int(MessageId.COMMAND) << 4 | node_id
        self._node_id = node_id
        self._seq = _SeqUnwrap()
        self._last_event: CardEvent | None = None
        self.n_events = 0

    def log_ns(self, t_s: float) -> int:
        """Log time of simulation time ``t_s``, ns."""
        base = 0 if self._lockstep else self.wall0_ns
        return base + round(t_s * 1e9)

    def tap(self, direction: str, t_s: float, arb_id: int, data: bytes) -> None:
        if arb_id & 0xF != self._node_id:
            return
        rec = self.recorder
        if direction == "tx":
            if arb_id == self._feedback_time_id and len(data) == 8:
                seq = data[0] | data[1] << 8
                truth = self._truth_for(seq)
                if truth is not None and rec is not None:
                    self._write_truth(rec, self._seq.sync(seq), seq, truth)
            elif arb_id >> 4 in _EVENT_FUNCTIONS:
                self.poll_events()
        elif arb_id == self._command_id and len(data) == 8 and rec is not None:
            seq, axis, mode, setpoint_micro = _COMMAND_LAYOUT.unpack(data)
            rec.write(
                "/sim/command",
                self.log_ns(t_s),
                {
                    "k": self._seq.near(seq),
                    "seq": seq,
                    "t": t_s,
                    "axis": axis,
                    "mode": mode,
                    "setpoint_micro": setpoint_micro,
                    "setpoint": setpoint_micro * SETPOINT_SCALE,
                },
            )

    def _write_truth(self, rec: McapRecorder, k: int, seq: int, truth: Truth) -> None:
        state: list[float] = [truth.x_m, truth.xdot_mps]
        for th, thd in zip(truth.theta_rad, truth.thetadot_radps, strict=True):
            state += (th, thd)
        payload = {"k": k, "seq": seq, "t": truth.t_s, "state": state, **truth.to_dict()}
        rec.write("/sim/truth", self.log_ns(truth.t_s), payload)

    def poll_events(self) -> None:
        """Write the firmware events not logged yet to ``/sim/events`` and flush."""
        events = self._events()
        last = self._last_event
        new = events
        if last is not None:
            for i in range(len(events) - 1, -1, -1):
                if events[i] is last:
                    new = events[i + 1 :]
                    break
        if not new:
            return
        self._last_event = new[-1]
        self.n_events += len(new)
        rec = self.recorder
        for ev in new:
            log.info("card event %s at t=%.3f s: %s", ev.kind, ev.t_s, ev.message)
            if rec is not None:
                rec.write(
                    "/sim/events",
                    self.log_ns(ev.t_s),
                    {"t": ev.t_s, "kind": ev.kind, "message": ev.message},
                )
        if rec is not None:
            # a post-mortem needs the trip on disk even if this process is killed next
            rec.flush()

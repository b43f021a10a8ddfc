"""The kinds of the loop's ``/events``, by what they mean.

No imports: the run log (:mod:`hil.runlog.topics` gives each kind its ``foxglove.Log``
level) uses these without loading the control stack, whose controllers pull in
python-control and scipy (over a second of import time), so ``hil sim`` starts fast.
"""

from __future__ import annotations

__all__ = ["NON_TRIP_EVENTS", "REFUSED_TUNING_EVENTS", "ROUTINE_EVENTS", "TOLERATED_EVENTS"]

#: /events kinds of every run: the start, the phases (hil.control.start) and the end.
ROUTINE_EVENTS = frozenset({"handshake", "enabled", "disabled", "phase", "tune"})
#: /events kinds of faults the policy tolerates (the run goes on).
TOLERATED_EVENTS = frozenset({"feedback_missed", "bus_errors", "realtime_warning"})
#: /events kinds of a live-tuning change refused, or whose re-design failed
#: (hil.control.tuning): nothing changed, the run goes on.
REFUSED_TUNING_EVENTS = frozenset({"tune_refused", "tune_failed"})
#: /events kinds that are not what stopped a run (``estop`` is the remedy of a
#: ``disable_failed``, which is).
NON_TRIP_EVENTS = (
    ROUTINE_EVENTS | TOLERATED_EVENTS | REFUSED_TUNING_EVENTS | {"card_fault_event", "estop"}
)

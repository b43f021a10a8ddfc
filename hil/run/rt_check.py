"""``hil doctor``'s real-time checks: can this machine keep the 200 Hz loop's deadlines?

Two checks, neither of which touches the card (the drive is never enabled):

* **bare loop**: the loop's own wait (sleep, then spin to the absolute deadline, and
  re-join the period grid after an overrun: :class:`hil.control.loop.ControlLoop`) for
  a short while with nothing else to do, its lateness judged by the rig's loop-health
  policy (:class:`hil.control.loop_health.LoopHealth`, docs/safety.md "Loop health"). It
  fails when the policy would warn or trip: a run here would stop with ``realtime_lost``.
* **--rt privileges**: whether ``hil run --rt`` would get SCHED_FIFO (tried in a thread
  of its own that ends at once, so this process keeps its policy), locked memory
  (``RLIMIT_MEMLOCK``) and its CPU (:func:`hil.run.realtime.choose_cpu`). ``--rt`` never
  makes a run fail, so this check only informs (it passes, with the refusals named).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

from hil.control.loop_health import LoopHealth, rejoin_grid, wait_until
from hil.control.stats import percentile
from hil.errors import SafetyStop
from hil.rig.config import RigConfig
from hil.rig.doctor import Check
from hil.run.realtime import DEFAULT_PRIORITY, _memlock_unlimited, choose_cpu

__all__ = ["bare_loop_check", "realtime_checks", "rt_privileges_check"]

#: How long the bare loop runs by default, s.
BARE_LOOP_S = 2.0
_SPIN_S = 0.0003
_HINT = (
    "close other programs, run with --rt, or give the loop a CPU of its own "
    "(docs/benchmark.md, 'Real time on a lab PC')"
)


def bare_loop_check(
    rig: RigConfig,
    duration_s: float = BARE_LOOP_S,
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> Check:
    """Run the loop's wait alone for ``duration_s`` and judge its lateness by the rig's
    ``[safety]`` loop-health policy (see the module docstring)."""
    period = rig.period_s
    health = LoopHealth.for_rig(rig)
    n = max(1, round(duration_s / period))
    late_us: list[float] = []
    tripped = ""
    warned = ""
    t0 = clock()
    slot = 0
    for _ in range(n):
        late = wait_until(t0 + slot * period, clock, sleep, _SPIN_S)
        late_us.append(late * 1e6)
        skipped, slot = rejoin_grid(slot, clock() - t0, period)
        try:
            health.cycle(late * 1e6, skipped)
        except SafetyStop as err:
            tripped = err.message
            break
        warned = warned or health.warning
    late_us.sort()
    detail = (
        f"{len(late_us)} cycles of {period * 1e3:g} ms: lateness p99 "
        f"{percentile(late_us, 99.0):.0f} µs, max {late_us[-1]:.0f} µs; "
        f"{health.late_slots} of {health.slots} slots late (> {health.late_limit_us:.0f} µs) "
        "or skipped"
    )
    if tripped:
        return Check("real time: bare loop", False, f"{detail}; would trip: {tripped}", _HINT)
    if warned:
        return Check("real time: bare loop", False, f"{detail}; would warn: {warned}", _HINT)
    return Check("real time: bare loop", True, detail)


def _try_fifo(priority: int) -> str:
    """Try SCHED_FIFO in a thread that ends at once; '' when granted, else why not."""
    if not hasattr(os, "sched_setscheduler"):
        return "not supported on this OS"
    result: list[str] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as err:
            result.append(err.strerror or type(err).__name__)
        else:
            result.append("")

    thread = threading.Thread(target=attempt, name="hil-doctor-rt")
    thread.start()
    thread.join(5.0)
    return result[0] if result else "no answer"


def rt_privileges_check(priority: int = DEFAULT_PRIORITY) -> Check:
    """What ``hil run --rt`` would get here (see the module docstring); always ``ok``."""
    got: list[str] = []
    refused: list[str] = []
    why = _try_fifo(priority)
    (refused.append(f"SCHED_FIFO {priority} ({why})") if why else got.append("SCHED_FIFO"))
    if _memlock_unlimited():
        got.append("locked memory")
    else:
        refused.append("locked memory (RLIMIT_MEMLOCK is not unlimited)")
    cpu = choose_cpu()
    if cpu is None:
        refused.append("CPU pinning (not supported)")
    else:
        got.append(f"CPU {cpu}")
    detail = "--rt would get " + (", ".join(got) or "nothing")
    if refused:
        detail += "; refused: " + ", ".join(refused)
    hint = (
        "grant CAP_SYS_NICE and memlock unlimited (docs/benchmark.md, 'Real time on a lab PC')"
        if refused
        else ""
    )
    return Check("real time: --rt privileges", True, detail, hint)


def realtime_checks(rig: RigConfig, duration_s: float = BARE_LOOP_S) -> list[Check]:
    """Both checks, the bare loop first."""
    return [bare_loop_check(rig, duration_s), rt_privileges_check()]

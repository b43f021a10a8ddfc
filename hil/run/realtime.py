"""``hil run --rt``: ask the operating system for real-time treatment of the loop.

:func:`realtime` is a context manager around the loop of a real-time run. In its thread
(the loop's, which also polls an in-process simulated card) it asks for, in order:

* **SCHED_FIFO** at :attr:`RtSettings.priority` (``os.sched_setscheduler``): the loop
  preempts every ordinary process on its CPU;
* **locked memory** (``mlockall(MCL_CURRENT | MCL_FUTURE)``): no page fault waits for the
  disk mid-cycle; only where ``RLIMIT_MEMLOCK`` is unlimited or the process is root, since
  with a finite limit a later allocation could fail instead;
* **one CPU** (``os.sched_setaffinity``): :attr:`RtSettings.cpu`, by default the first
  CPU the kernel isolates (``/sys/devices/system/cpu/isolated``, from ``isolcpus=``), else
  the last CPU this process may use;
* **no garbage collection**: ``gc.collect()``, then ``gc.freeze()`` (the objects made so
  far are never scanned again) and ``gc.disable()`` for the run (the loop allocates no
  reference cycles, so nothing accumulates).

Each request that the system refuses (no CAP_SYS_NICE, a container, another OS) is one
warning line and the run goes on without it: ``--rt`` never makes a run fail. Everything
is undone on the way out, in reverse order. What a lab PC should set (PREEMPT_RT,
``isolcpus``, limits) is in docs/benchmark.md, "Real time on a lab PC".
"""

from __future__ import annotations

import gc
import logging
import os
import resource
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

__all__ = ["RtReport", "RtSettings", "choose_cpu", "realtime"]

log = logging.getLogger(__name__)

DEFAULT_PRIORITY: Final = 80
"""SCHED_FIFO priority of the loop (1..99): above the kernel's threaded IRQs (50), below
its watchdogs (99)."""

_MCL_CURRENT: Final = 1
_MCL_FUTURE: Final = 2
_ISOLATED: Final = Path("/sys/devices/system/cpu/isolated")


@dataclass(frozen=True)
class RtSettings:
    """What ``--rt`` asks for.

    Attributes:
        priority: SCHED_FIFO priority, 1..99.
        cpu: the CPU to pin the loop to; None: :func:`choose_cpu`.
        lock_memory: ask for ``mlockall``.
        freeze_gc: freeze and disable the garbage collector for the run.
    """

    priority: int = DEFAULT_PRIORITY
    cpu: int | None = None
    lock_memory: bool = True
    freeze_gc: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.priority <= 99:
            raise ValueError(f"SCHED_FIFO priority must be 1..99, got {self.priority}")
        if self.cpu is not None and self.cpu < 0:
            raise ValueError(f"CPU must be >= 0, got {self.cpu}")


@dataclass
class RtReport:
    """What :func:`realtime` obtained (``applied``) and what it was refused (``refused``,
    each with the reason), for the run's metadata."""

    applied: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, list[str]]:
        """JSON-serialisable form."""
        return {"applied": list(self.applied), "refused": list(self.refused)}


def _parse_cpu_list(text: str) -> list[int]:
    """``"2-3,5"`` -> ``[2, 3, 5]`` (the kernel's cpulist format)."""
    cpus: list[int] = []
    for part in text.strip().split(","):
        if not part:
            continue
        lo, _, hi = part.partition("-")
        cpus.extend(range(int(lo), int(hi or lo) + 1))
    return cpus


def choose_cpu() -> int | None:
    """The CPU for the loop: the first isolated one (``isolcpus=``), else the last CPU
    this process may run on; None where affinity is not supported."""
    try:
        isolated = _parse_cpu_list(_ISOLATED.read_text())
    except (OSError, ValueError):
        isolated = []
    if isolated:
        return isolated[0]
    if not hasattr(os, "sched_getaffinity"):
        return None
    allowed = sorted(os.sched_getaffinity(0))
    return allowed[-1] if allowed else None


def _refuse(report: RtReport, what: str, why: str) -> None:
    report.refused.append(f"{what}: {why}")
    log.warning("--rt: %s not obtained (%s); running without it", what, why)


def _memlock_unlimited() -> bool:
    soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    return soft == resource.RLIM_INFINITY or os.geteuid() == 0


@contextmanager
def realtime(settings: RtSettings) -> Iterator[RtReport]:
    """Real-time treatment for the calling thread while the block runs (see the module
    docstring); yields the :class:`RtReport`. Never raises for a refused request."""
    report = RtReport()
    undo: list[tuple[str, Callable[[], object]]] = []
    try:
        # 1. SCHED_FIFO
        if not hasattr(os, "sched_setscheduler"):
            _refuse(report, "SCHED_FIFO", "not supported on this OS")
        else:
            try:
                old_policy = os.sched_getscheduler(0)
                old_param = os.sched_getparam(0)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.priority))
            except OSError as err:
                _refuse(report, f"SCHED_FIFO priority {settings.priority}", err.strerror or "")
            else:
                undo.append(("SCHED_FIFO", lambda: os.sched_setscheduler(0, old_policy, old_param)))
                report.applied.append(f"SCHED_FIFO priority {settings.priority}")
        # 2. mlockall
        if settings.lock_memory:
            import ctypes  # here: only a --rt run needs it (and ctypes.util runs ldconfig)
            import ctypes.util

            libc_name = ctypes.util.find_library("c")
            libc = ctypes.CDLL(libc_name, use_errno=True) if libc_name else None
            if libc is None or not hasattr(libc, "mlockall"):
                _refuse(report, "locked memory", "no mlockall in this C library")
            elif not _memlock_unlimited():
                soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
                _refuse(
                    report,
                    "locked memory",
                    f"RLIMIT_MEMLOCK is {soft // 1024} kB; set memlock unlimited",
                )
            elif libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                _refuse(report, "locked memory", os.strerror(ctypes.get_errno()))
            else:
                undo.append(("locked memory", libc.munlockall))
                report.applied.append("memory locked (mlockall)")
        # 3. one CPU
        cpu = settings.cpu if settings.cpu is not None else choose_cpu()
        if cpu is None or not hasattr(os, "sched_setaffinity"):
            _refuse(report, "CPU pinning", "not supported on this OS")
        else:
            try:
                old_cpus = os.sched_getaffinity(0)
                os.sched_setaffinity(0, {cpu})
            except OSError as err:
                _refuse(report, f"pinning to CPU {cpu}", err.strerror or "")
            else:
                undo.append(("CPU pinning", lambda: os.sched_setaffinity(0, old_cpus)))
                report.applied.append(f"pinned to CPU {cpu}")
        # 4. garbage collector
        if settings.freeze_gc:
            was_enabled = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()

            def restore_gc() -> None:
                gc.unfreeze()
                if was_enabled:
                    gc.enable()

            undo.append(("garbage collector", restore_gc))
            report.applied.append("garbage collector frozen and disabled")
        yield report
    finally:
        for what, restore in reversed(undo):
            try:
                restore()
            except OSError as err:
                log.debug("--rt: undoing %s failed: %s", what, err)

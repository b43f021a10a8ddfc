"""The measurements of tools/bench.py (each returns figures; bench.py prints them).

* :func:`lockstep_logged` / :func:`lockstep_unlogged`: a lockstep run, wall and CPU time;
* :func:`real_time` and :func:`bare_loop`: hil's 200 Hz real-time loop, and a bare
  sleep-then-spin loop at the same period (no hil code), for the lateness ratio;
* :func:`machine_jitter`: how punctual the machine itself is;
* :func:`startup`: ``hil run`` as a process: start to the first SYNC, and the whole
  ``hil run --lockstep --duration 30``; :func:`import_breakdown`: its imports by package.

Kept free of imports that only this version of hil has, so that the same tool can
measure an older checkout (``PYTHONPATH=/path/to/checkout python tools/bench.py``).
"""

from __future__ import annotations

import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from hil.control.design import build_controller
from hil.control.loop import ControlLoop, LoopStatus
from hil.rig.backends import open_backend
from hil.run.runner import RunOptions, configured_rig, run_once

RIGS = ("single", "double")
PERIOD_S = 0.005  # both rig presets run at 200 Hz
SPIN_S = 0.0003  # the loop's own spin before a deadline (ControlLoop's default)


def rt_settings(rt: bool) -> Any:
    """``RtSettings()`` for ``--rt`` (None without it, or where hil has no --rt)."""
    if not rt:
        return None
    from hil.run.realtime import RtSettings

    return RtSettings()


# --- machine ---------------------------------------------------------------------------


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo ("unknown" elsewhere)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_average() -> str:
    """The 1/5/15-minute load average, or "n/a"."""
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


def package_version(dist: str) -> str:
    """Installed version of ``dist``, or "not installed"."""
    try:
        return version(dist)
    except PackageNotFoundError:
        return "not installed"


def print_machine() -> None:
    """Print the machine facts the figures depend on."""
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "n/a"
    print("## Machine")
    print(f"- nproc: {os.cpu_count()} (usable by this process: {affinity})")
    print(f"- CPU: {cpu_model()}")
    print(f"- Python: {platform.python_implementation()} {platform.python_version()}")
    print(f"- OS: {platform.platform()}")
    print(
        f"- python-can {package_version('python-can')}, mcap {package_version('mcap')}, "
        f"numpy {package_version('numpy')}"
    )
    print(f"- load average at start: {load_average()}")
    print()


# --- lockstep ----------------------------------------------------------------------------


STATUS_EVERY = 20  # cycles between two loop-speed stamps (the loop's on_status callback)


@dataclass
class LockstepResult:
    """One lockstep run. ``window_speed_x``: simulated s per wall s of the loop alone,
    the median over windows of ``STATUS_EVERY`` cycles (start-up excluded, and robust to
    the few windows a stall of the machine hits)."""

    wall_s: float
    sim_s: float
    window_speed_x: float
    cpu_s: float = float("nan")
    compute_median_us: float = float("nan")
    compute_p99_us: float = float("nan")
    mcap_bytes: int = 0

    @property
    def speed_x(self) -> float:
        """Simulated seconds per wall second, end to end."""
        return self.sim_s / self.wall_s

    @property
    def cpu_speed_x(self) -> float:
        """Simulated seconds per CPU second of this process, end to end: what the run
        would reach with a CPU of its own (robust to other load on the machine)."""
        return self.sim_s / self.cpu_s


class Stamps:
    """An ``on_status`` callback that only notes the time; no display."""

    def __init__(self) -> None:
        self.t_s: list[float] = []

    def __call__(self, _status: LoopStatus) -> None:
        self.t_s.append(time.perf_counter())

    def window_speed_x(self) -> float:
        """Median simulated/wall speed over the windows between stamps (nan if < 2)."""
        windows = [b - a for a, b in zip(self.t_s, self.t_s[1:], strict=False)]
        if not windows:
            return float("nan")
        return STATUS_EVERY * PERIOD_S / statistics.median(windows)


def lockstep_logged(rig: str, seconds: float, log_path: Path) -> LockstepResult:
    """A lockstep ``run_once`` with its MCAP log, timed end to end.

    Raises:
        RuntimeError: the run ended with an error.
    """
    opts = RunOptions(backend="vcan", rig=rig, lockstep=True, duration_s=seconds, log_path=log_path)
    stamps = Stamps()
    t0, c0 = time.perf_counter(), time.process_time()
    res = run_once(opts, on_status=stamps)
    wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    if res.error is not None:
        raise RuntimeError(f"lockstep {rig} run failed: {res.error!r}")
    s = res.summary
    return LockstepResult(
        wall_s=wall_s,
        sim_s=s.duration_s,
        window_speed_x=stamps.window_speed_x(),
        cpu_s=cpu_s,
        compute_median_us=s.compute_median_us,
        compute_p99_us=s.compute_p99_us,
        mcap_bytes=log_path.stat().st_size,
    )


def lockstep_unlogged(rig: str, seconds: float) -> LockstepResult:
    """The pieces of ``run_once`` (rig, controller, backend, loop) without any logging.

    Raises:
        RuntimeError: the run ended with an error.
    """
    opts = RunOptions(backend="vcan", rig=rig, lockstep=True, duration_s=seconds)
    stamps = Stamps()
    t0, c0 = time.perf_counter(), time.process_time()
    rig_cfg = configured_rig(opts)
    controller = build_controller(
        opts.controller, rig_cfg, eta=opts.eta, eta_mode=opts.eta_mode, gains=opts.gains
    )
    backend = open_backend(
        opts.backend,
        rig_cfg,
        lockstep=True,
        seed=opts.seed,
        initial_angle_rad=opts.initial_angle_rad,
        sim_options=opts.sim_options,
    )
    try:
        loop = ControlLoop(backend.card, controller, rig_cfg, lockstep=True, on_status=stamps)
        summary = loop.run(seconds)
    finally:
        backend.close()
    wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    if loop.summary.stop_kind is not None:
        raise RuntimeError(f"lockstep {rig} run stopped: {loop.summary.stop_message}")
    return LockstepResult(
        wall_s=wall_s,
        sim_s=summary.duration_s,
        window_speed_x=stamps.window_speed_x(),
        cpu_s=cpu_s,
        compute_median_us=summary.compute_median_us,
        compute_p99_us=summary.compute_p99_us,
    )


@dataclass
class RealTimeResult:
    """One real-time run (``error``: what ended it early, "" if it ran to the end)."""

    seconds: float
    late_p99_us: float
    late_max_us: float
    missed: int
    cycles: int
    compute_median_us: float
    compute_p99_us: float
    mcap_bytes: int
    error: str


# A stall of the whole process (the VM, not hil) longer than the rig's watchdog (50 ms) or
# feedback timeout (2 periods) ends a real-time run; with these the run goes on, so the
# timing distribution covers the whole duration. Only used when the rig-as-is run ended
# early, and labelled as such. The rig's physics bounds both (docs/rig-file.md: 1/2 u_max
# t^2 <= limit_switch_m - soft_limit_m): a 0.2 m soft limit leaves 0.16 m to the switches,
# 179 ms at 10 m/s^2 (single), 163 ms at 12 m/s^2 (double; its cart stays within 0.1 m).
# The loop-health policy (docs/safety.md, "Loop health") is relaxed with them: a late loop
# is what these runs measure.
RELAXED_TRIPS: tuple[tuple[str, Any], ...] = (
    ("rail.soft_limit_m", 0.2),
    ("safety.watchdog_ms", 160),
    ("safety.feedback_timeout_periods", 31),
    ("safety.late_share_max", 1.0),
    ("safety.late_cycles_in_a_row", 1_000_000),
    ("safety.interval_slack_periods", 1000.0),
)


def real_time(
    rig: str, seconds: float, log_path: Path, relaxed: bool = False, rt: bool = False
) -> RealTimeResult:
    """A 200 Hz real-time ``run_once`` (the simulated card polled from the loop's thread),
    no live display.

    A run that a trip ends early (a feedback timeout, or the card's watchdog, when the
    machine stalls the process) is reported with its error and the cycles it ran.
    ``relaxed``: with :data:`RELAXED_TRIPS`. ``rt``: as ``hil run --rt``.
    """
    extra = {"rt": rt_settings(True)} if rt else {}
    opts = RunOptions(
        backend="vcan",
        rig=rig,
        lockstep=False,
        duration_s=seconds,
        log_path=log_path,
        assignments=RELAXED_TRIPS if relaxed else (),
        **extra,
    )
    res = run_once(opts)
    s = res.summary
    return RealTimeResult(
        seconds=s.duration_s,
        late_p99_us=s.late_p99_us,
        late_max_us=s.late_max_us,
        missed=s.missed_deadlines,
        cycles=s.cycles,
        compute_median_us=s.compute_median_us,
        compute_p99_us=s.compute_p99_us,
        mcap_bytes=log_path.stat().st_size,
        error="" if res.error is None else f"{type(res.error).__name__}: {res.error}",
    )


@dataclass
class Jitter:
    """How punctual the machine itself is (no hil code involved), µs."""

    sleep_median_us: float
    sleep_p99_us: float
    sleep_max_us: float
    spin_gaps: int
    spin_gap_max_us: float
    spin_s: float


def machine_jitter(n_sleeps: int = 2000, spin_s: float = 2.0) -> Jitter:
    """Overshoot of ``time.sleep(1 ms)`` and the gaps (> 0.5 ms) a busy loop sees: the
    floor under any real-time figure of a Python process on this machine."""
    clock = time.perf_counter
    over: list[float] = []
    for _ in range(n_sleeps):
        t0 = clock()
        time.sleep(0.001)
        over.append((clock() - t0 - 0.001) * 1e6)
    over.sort()
    gaps: list[float] = []
    last = clock()
    t_end = last + spin_s
    while last < t_end:
        now = clock()
        if now - last > 0.0005:
            gaps.append((now - last) * 1e6)
        last = now
    return Jitter(
        sleep_median_us=statistics.median(over),
        sleep_p99_us=over[int(0.99 * (len(over) - 1))],
        sleep_max_us=over[-1],
        spin_gaps=len(gaps),
        spin_gap_max_us=max(gaps, default=0.0),
        spin_s=spin_s,
    )


@dataclass
class Lateness:
    """Wake-up lateness of a periodic loop, µs."""

    cycles: int
    p99_us: float
    max_us: float
    median_us: float


def lateness(late_us: list[float]) -> Lateness:
    """p99 (nearest rank, as numpy's default would interpolate: close enough here), max
    and median of a list of lateness values in µs."""
    if not late_us:
        return Lateness(0, float("nan"), float("nan"), float("nan"))
    ordered = sorted(late_us)
    return Lateness(
        cycles=len(ordered),
        p99_us=ordered[round(0.99 * (len(ordered) - 1))],
        max_us=ordered[-1],
        median_us=statistics.median(ordered),
    )


def bare_loop(seconds: float, rt: bool = False, period_s: float = PERIOD_S) -> Lateness:
    """A bare sleep-then-spin loop at ``period_s`` for ``seconds`` (no hil code in it): the
    same wait as the control loop's (sleep until ``SPIN_S`` before the absolute deadline,
    spin to it), nothing else; its lateness is the floor under hil's on this machine, now.
    ``rt``: inside ``hil.run.realtime`` with the default settings, as ``--rt`` runs are."""
    from contextlib import nullcontext

    context: Any = nullcontext()
    if rt:
        from hil.run.realtime import realtime

        context = realtime(rt_settings(True))
    clock = time.monotonic
    late: list[float] = []
    with context:
        t0 = clock()
        for k in range(1, max(1, round(seconds / period_s)) + 1):
            deadline = t0 + k * period_s
            remaining = deadline - clock() - SPIN_S
            if remaining > 0:
                time.sleep(remaining)
            while clock() < deadline:
                pass
            late.append((clock() - deadline) * 1e6)
    return lateness(late)


# --- start-up -------------------------------------------------------------------------------

# Run in a fresh interpreter: note the monotonic time of the first Sync sent, then do
# exactly what the ``hil`` console script does. CLOCK_MONOTONIC is one clock for every
# process on Linux, so the parent can subtract its own start time.
_FIRST_SYNC_BOOT = """
import sys, time
out = sys.argv.pop(1)
import drivers.framed as framed
real_sync = framed.FramedCard.sync
def sync(self, k):
    if not getattr(sync, "seen", False):
        sync.seen = True
        with open(out, "w") as f:
            f.write(repr(time.monotonic()))
    return real_sync(self, k)
framed.FramedCard.sync = sync
from hil.cli.app import main
sys.argv[0] = "hil"
main()
"""


@dataclass
class Startup:
    """``hil run`` as a process, s: ``first_sync_s`` from the spawn to the first Sync on
    the bus, ``whole_s`` the whole ``hil run --lockstep --duration 30`` (wall), and
    ``whole_cpu_s`` the CPU time it used (user + system); ``one_cycle_cpu_s`` the CPU
    time of a whole 1-cycle run (start-up, one cycle, shut-down)."""

    first_sync_s: list[float]
    whole_s: list[float]
    whole_cpu_s: list[float]
    one_cycle_cpu_s: list[float]


def child_cpu_s() -> float:
    """CPU seconds (user + system) of the child processes waited for so far."""
    usage = os.times()
    return usage.children_user + usage.children_system


def installed_env(pythonpath: str | None = None) -> dict[str, str]:
    """This environment for a child ``hil``, with Python's bytecode cache as an installed
    hil has it (``PYTHONDONTWRITEBYTECODE`` removed: see :func:`startup`); ``pythonpath``
    set as ``PYTHONPATH`` (another tree's code) when given."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    return env


def startup(repeats: int, tmp_dir: Path, duration_s: float = 30.0) -> Startup:
    """Spawn ``hil run`` ``repeats`` times each way (alternating), timing from just before
    the spawn. The first-Sync runs are 1-cycle lockstep runs; the whole runs are
    ``hil run --lockstep --duration 30 --no-live``, as a user would type it.

    The children run with Python's bytecode cache, as an installed hil has it (pip
    compiles the ``.pyc`` files at install time; an editable install writes them on the
    first import): ``PYTHONDONTWRITEBYTECODE``, which some machines (CI images among them)
    set, is removed from their environment, and one unmeasured run first writes the cache.
    Without it every start compiles hil's ~120 modules from source again (~0.1 s of CPU).
    """
    hil = Path(sys.executable).with_name("hil")
    env = installed_env()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "run",
            "--lockstep",
            "--no-live",
            "--duration",
            "0.005",
            "--log",
            str(tmp_dir / "warm-up.mcap"),
        ],
        check=True,
        capture_output=True,
        env=env,
    )
    first: list[float] = []
    whole: list[float] = []
    whole_cpu: list[float] = []
    one_cpu: list[float] = []
    log = tmp_dir / "startup.mcap"
    stamp = tmp_dir / "first-sync.txt"
    args = ["run", "--lockstep", "--no-live", "--log", str(log)]
    for _ in range(repeats):
        c0 = child_cpu_s()
        t0 = time.monotonic()
        subprocess.run(
            [sys.executable, "-c", _FIRST_SYNC_BOOT, str(stamp), *args, "--duration", "0.005"],
            check=True,
            capture_output=True,
            env=env,
        )
        first.append(float(stamp.read_text()) - t0)
        one_cpu.append(child_cpu_s() - c0)
        cmd = [str(hil)] if hil.exists() else [sys.executable, "-m", "hil.cli"]
        c0 = child_cpu_s()
        t0 = time.monotonic()
        subprocess.run(
            [*cmd, *args, "--duration", f"{duration_s:g}"], check=True, capture_output=True, env=env
        )
        whole.append(time.monotonic() - t0)
        whole_cpu.append(child_cpu_s() - c0)
    return Startup(
        first_sync_s=first, whole_s=whole, whole_cpu_s=whole_cpu, one_cycle_cpu_s=one_cpu
    )


_IMPORT_LINE = re.compile(r"import time:\s+(\d+)\s+\|\s+(\d+)\s+\|(\s*)(\S+)")


def import_breakdown(tmp_dir: Path) -> list[tuple[str, float]]:
    """The imports of a 1-cycle ``hil run --lockstep`` (``python -X importtime``), each
    module's own time summed by top-level package, ms, largest first."""
    with tempfile.TemporaryDirectory(dir=tmp_dir) as where:
        proc = subprocess.run(
            [
                sys.executable,
                "-X",
                "importtime",
                "-m",
                "hil.cli",
                "run",
                "--lockstep",
                "--no-live",
                "--duration",
                "0.005",
                "--log",
                str(Path(where) / "imports.mcap"),
            ],
            check=True,
            capture_output=True,
            text=True,
            # with the bytecode cache, as startup() runs (its warm-up wrote it)
            env=installed_env(),
        )
    by_package: defaultdict[str, float] = defaultdict(float)
    for line in proc.stderr.splitlines():
        m = _IMPORT_LINE.match(line)
        if m:
            by_package[m.group(4).split(".")[0]] += int(m.group(1)) / 1000.0
    return sorted(by_package.items(), key=lambda item: -item[1])

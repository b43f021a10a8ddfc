"""Benchmark of the per-cycle path (issue #2): compute time, real-time lateness, lockstep
speed and log size, measured side by side in one run (alternating repeats, medians).

    cd /work/main && python tools/bench.py [--quick] [--rt-seconds 60] [--repeats 5]

Every figure comes from the real path, :func:`hil.run.runner.run_once` against the simulated
card on ``vcan`` (python-can's virtual bus when the kernel has no vcan0):

* compute (feedback received -> command sent, the loop's ``compute_us``), median and p99,
  from the lockstep runs with logging on;
* lockstep speed, simulated seconds per wall second of the whole ``run_once`` (rig,
  controller design, handshake, loop, log finalised), logging on; and logging off: the
  same pieces as ``run_once`` (rig, controller, backend, loop) without the recorder, the
  frame tap and the ground-truth lookups (``run_once`` always logs);
* a 200 Hz real-time run (``lockstep=False``: the simulated card runs in its own thread
  in this process), live display off: lateness p99 and max, missed deadlines;
* MCAP bytes per second of run, from the lockstep and real-time logs;
* a per-component breakdown (µs per lockstep cycle, logging on) from one instrumented run:
  each component's own time, excluding the components it calls.

``--live`` measures only the live view (issue #10): 200 Hz real-time runs and lockstep
runs of the single rig, logging on, alternating three variants: no live view, the live
view serving with no client, and the live view with a Foxglove WebSocket client
(``websockets``, in a process of its own, as Foxglove is) subscribed to every topic;
lateness, missed deadlines, compute and what the client received.

    python tools/bench.py --live [--live-seconds 10] [--repeats 2]

Prints only; the machine (nproc, CPU model, Python, load average) comes first.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.control.design import build_controller
from hil.control.loop import ControlLoop, FrameCollector, LoopStatus, RunSummary
from hil.rig.backends import open_backend
from hil.run.runner import RunOptions, configured_rig, run_once
from hil.runlog.recording import McapRecorder, MessageSink

RIGS = ("single", "double")
PERIOD_S = 0.005  # both rig presets run at 200 Hz

GOAL_COMPUTE_MEDIAN_US = 50.0
GOAL_COMPUTE_P99_US = 150.0
GOAL_RT_LATE_P99_US = 200.0
GOAL_LOCKSTEP_X = 50.0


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
        f"numpy {package_version('numpy')}, foxglove-sdk {package_version('foxglove-sdk')}, "
        f"websockets {package_version('websockets')}"
    )
    print(f"- load average at start: {load_average()}")
    print()


# --- measurements ----------------------------------------------------------------------


BREAKDOWN_REPEATS = 3
STATUS_EVERY = 20  # cycles between two loop-speed stamps (the loop's on_status callback)


@dataclass
class LockstepResult:
    """One lockstep run. ``window_speed_x``: simulated s per wall s of the loop alone,
    the median over windows of ``STATUS_EVERY`` cycles (start-up excluded, and robust to
    the few windows a stall of the machine hits)."""

    wall_s: float
    sim_s: float
    window_speed_x: float
    compute_median_us: float = float("nan")
    compute_p99_us: float = float("nan")
    mcap_bytes: int = 0

    @property
    def speed_x(self) -> float:
        """Simulated seconds per wall second, end to end."""
        return self.sim_s / self.wall_s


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
    t0 = time.perf_counter()
    res = run_once(opts, on_status=stamps)
    wall_s = time.perf_counter() - t0
    if res.error is not None:
        raise RuntimeError(f"lockstep {rig} run failed: {res.error!r}")
    s = res.summary
    return LockstepResult(
        wall_s=wall_s,
        sim_s=s.duration_s,
        window_speed_x=stamps.window_speed_x(),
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
    t0 = time.perf_counter()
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
    wall_s = time.perf_counter() - t0
    if loop.summary.stop_kind is not None:
        raise RuntimeError(f"lockstep {rig} run stopped: {loop.summary.stop_message}")
    return LockstepResult(
        wall_s=wall_s,
        sim_s=summary.duration_s,
        window_speed_x=stamps.window_speed_x(),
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
# early, and labelled as such.
RELAXED_TRIPS: tuple[tuple[str, Any], ...] = (
    ("safety.watchdog_ms", 2000),
    ("safety.feedback_timeout_periods", 100),
)


def real_time(rig: str, seconds: float, log_path: Path, relaxed: bool = False) -> RealTimeResult:
    """A 200 Hz real-time ``run_once`` (simulated card in its own thread), no live display.

    A run that a trip ends early (a feedback timeout, or the card's watchdog, when the
    machine stalls the process) is reported with its error and the cycles it ran.
    ``relaxed``: with :data:`RELAXED_TRIPS`.
    """
    opts = RunOptions(
        backend="vcan",
        rig=rig,
        lockstep=False,
        duration_s=seconds,
        log_path=log_path,
        assignments=RELAXED_TRIPS if relaxed else (),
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


def startup_s(rig: str, log_path: Path, repeats: int = 3) -> float:
    """Median wall time of a 1-cycle lockstep ``run_once``: the fixed cost of a run (rig,
    controller design, sim start, handshake, log open and finalise), s."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        lockstep_logged(rig, PERIOD_S, log_path)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


# --- per-component breakdown -------------------------------------------------------------


class Breakdown:
    """Exclusive wall time per component: each wrapped call's duration minus the time of
    the wrapped calls it made, corrected for the wrappers' own cost.

    :meth:`calibrate` measures what a wrapper adds to a call, split into the part inside
    the timed interval (charged to the callee, subtracted from it) and the part outside
    (charged to the caller, subtracted from it); :attr:`overhead_s` is the total of both
    over all wrapped calls, to be taken off the instrumented run's total.
    """

    def __init__(self) -> None:
        self.seconds: defaultdict[str, float] = defaultdict(float)
        self.calls: defaultdict[str, int] = defaultdict(int)
        self._stack: list[float] = []
        self.inner_s = 0.0  # wrapper cost inside the timed interval, per call
        self.outer_s = 0.0  # wrapper cost outside it (in the caller's time), per call

    @property
    def overhead_s(self) -> float:
        """Total instrumentation cost of all wrapped calls so far, s."""
        return sum(self.calls.values()) * (self.inner_s + self.outer_s)

    def wrap(self, obj: Any, name: str, label: str) -> None:
        """Replace ``obj.name`` (an instance attribute) by a timing wrapper."""
        fn: Callable[..., Any] = getattr(obj, name)
        clock = time.perf_counter
        seconds = self.seconds
        calls = self.calls
        stack = self._stack
        bd = self

        def timed(*args: Any, **kwargs: Any) -> Any:
            stack.append(0.0)
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = clock() - t0
                child = stack.pop()
                seconds[label] += dt - child - bd.inner_s
                calls[label] += 1
                if stack:
                    stack[-1] += dt + bd.outer_s

        setattr(obj, name, timed)

    def calibrate(self, n: int = 200_000) -> None:
        """Measure the wrapper's cost on a no-op (median of 5 rounds of ``n`` calls)."""

        class Target:
            def noop(self) -> None:
                pass

        clock = time.perf_counter
        inner: list[float] = []
        outer: list[float] = []
        for _ in range(5):
            raw_target, wrapped_target = Target(), Target()
            calib = Breakdown()
            calib.wrap(wrapped_target, "noop", "noop")
            raw, wrapped = raw_target.noop, wrapped_target.noop
            t0 = clock()
            for _ in range(n):
                pass
            t_loop = clock() - t0
            t0 = clock()
            for _ in range(n):
                raw()
            t_raw = clock() - t0
            calib._stack.append(0.0)  # as if called from another wrapped call
            t0 = clock()
            for _ in range(n):
                wrapped()
            t_wrapped = clock() - t0
            call_s = max(t_raw - t_loop, 0.0) / n
            timed_s = calib.seconds["noop"] / n  # the interval, noop included
            inner.append(max(timed_s - call_s, 0.0))
            outer.append(max((t_wrapped - t_raw) / n - inner[-1], 0.0))
        self.inner_s = statistics.median(inner)
        self.outer_s = statistics.median(outer)


def breakdown(rig: str, seconds: float, log_path: Path) -> tuple[dict[str, float], float, float]:
    """One instrumented lockstep run with logging (the run_once pieces, built here so that
    every component can be wrapped). Returns µs per cycle: by component, the loop's total
    less the instrumentation, and the instrumentation itself."""
    opts = RunOptions(backend="vcan", rig=rig, lockstep=True, duration_s=seconds)
    rig_cfg = configured_rig(opts)
    controller = build_controller(
        opts.controller, rig_cfg, eta=opts.eta, eta_mode=opts.eta_mode, gains=opts.gains
    )
    bd = Breakdown()
    bd.calibrate()
    frames = FrameCollector()
    bd.wrap(frames, "tap", "host: frame tap (/can/* dicts)")
    backend = open_backend(
        opts.backend,
        rig_cfg,
        lockstep=True,
        seed=opts.seed,
        initial_angle_rad=opts.initial_angle_rad,
        tap=frames.tap,
        sim_options=opts.sim_options,
    )
    card: Any = backend.card
    node: Any = backend.sim
    fw = node.firmware
    for name in ("sync", "read_feedback", "command", "heartbeat", "_recv_frame", "_send_frame"):
        bd.wrap(card, name, "host: CanCard (protocol, decode, SI)")
    bd.wrap(card.bus, "recv", "python-can: host bus recv")
    bd.wrap(card.bus, "send", "python-can: host bus send (virtual: copy to queue)")
    bd.wrap(node, "poll", "sim: SimCanNode (frames in/out)")
    bd.wrap(node.bus, "recv", "python-can: sim bus recv")
    bd.wrap(node.bus, "send", "python-can: sim bus send (virtual: copy to queue)")
    bd.wrap(fw, "handle", "sim: firmware (state machine, encode)")
    bd.wrap(fw.physics, "step_substeps", "sim: physics (RK4, 5 sub-steps)")
    bd.wrap(fw.physics, "encoder_counts", "sim: encoder latch + noise")
    bd.wrap(fw.physics, "truth", "sim: truth snapshot")
    bd.wrap(backend, "truth", "host: /sim/truth lookup + to_dict")
    try:
        with McapRecorder(log_path) as rec:
            bd.wrap(rec, "write", "recorder: write (MCAP record, flush)")
            bd.wrap(rec, "_encode", "recorder: JSON encode")
            loop = ControlLoop(
                card,
                controller,
                rig_cfg,
                recorder=rec,
                lockstep=True,
                frames=frames,
                truth=backend.truth,
            )
            bd.wrap(loop.controller, "step", "controller: step")
            bd.wrap(loop.estimator, "update", "loop: estimator")
            bd.wrap(loop.safety, "check_feedback", "loop: safety")
            bd.wrap(loop.safety, "limit", "loop: safety")
            # Time only the cycles: start() (handshake, enable) is outside the loop figure.
            inner = loop._cycles

            def cycles(n: int) -> int:
                t0 = time.perf_counter()
                try:
                    return inner(n)
                finally:
                    cycles_s[0] = time.perf_counter() - t0

            cycles_s = [0.0]
            loop._cycles = cycles  # type: ignore[method-assign,assignment]
            summary = loop.run(seconds)
    finally:
        backend.close()
    n = summary.cycles
    per_cycle = {label: s / n * 1e6 for label, s in bd.seconds.items()}
    return per_cycle, (cycles_s[0] - bd.overhead_s) / n * 1e6, bd.overhead_s / n * 1e6


# --- report ------------------------------------------------------------------------------


# --- live view (issue #10) ---------------------------------------------------------------


class LiveClient:
    """A Foxglove WebSocket client in a process of its own (as Foxglove is): subscribes to
    every channel the server advertises and counts the message frames it receives. Runs
    ``python tools/bench.py --live-client URL``; :meth:`close` ends it and reads its counts.
    """

    def __init__(self, url: str) -> None:
        self.messages = 0
        self.bytes = 0
        self._proc = subprocess.Popen(
            [sys.executable, __file__, "--live-client", url],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self._proc.stdout is not None
        line = self._proc.stdout.readline()
        if line.strip() != "connected":
            self._proc.kill()
            raise RuntimeError(f"live client could not connect to {url}: {line!r}")

    def close(self) -> None:
        """Stop the client (closing its stdin) and read what it received."""
        out, _ = self._proc.communicate(timeout=30)
        counts = json.loads(out.strip().splitlines()[-1])
        self.messages, self.bytes = counts["messages"], counts["bytes"]


def live_client_main(url: str) -> int:
    """``--live-client URL``: subscribe to everything; print ``connected``, then, when
    stdin closes, ``{"messages": N, "bytes": B}``."""
    import websockets
    from websockets.typing import Subprotocol

    from hil.runlog.live import SUBPROTOCOL

    counts = {"messages": 0, "bytes": 0}

    async def client() -> None:
        loop = asyncio.get_running_loop()
        stdin_closed = loop.run_in_executor(None, sys.stdin.read)
        async with websockets.connect(url, subprotocols=[Subprotocol(SUBPROTOCOL)]) as ws:
            await ws.recv()  # serverInfo
            print("connected", flush=True)
            next_id = 0
            while not stdin_closed.done():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.1)
                except TimeoutError:
                    continue
                if isinstance(frame, bytes):
                    counts["messages"] += 1
                    counts["bytes"] += len(frame)
                    continue
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    subs = [
                        {"id": next_id + i, "channelId": ch["id"]}
                        for i, ch in enumerate(msg["channels"])
                    ]
                    next_id += len(subs)
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    try:
        asyncio.run(client())
    except Exception as err:
        print(f"error: {err!r}", flush=True)
        return 1
    print(json.dumps(counts), flush=True)
    return 0


def run_with_sinks(
    rig: str, seconds: float, log_path: Path, *, lockstep: bool, sinks: list[MessageSink]
) -> tuple[RunSummary, str]:
    """``run_once`` with ``sinks`` on its recorder (real time: with the trips relaxed);
    the summary and the error that ended it ("")."""
    opts = RunOptions(
        backend="vcan",
        rig=rig,
        lockstep=lockstep,
        duration_s=seconds,
        log_path=log_path,
        assignments=() if lockstep else RELAXED_TRIPS,
    )
    res = run_once(opts, sinks=sinks)
    error = "" if res.error is None else f"{type(res.error).__name__}: {res.error}"
    return res.summary, error


LIVE_VARIANTS = ("no live view", "live view, no client", "live view + client (all topics)")


def live_variant(
    variant: str, seconds: float, log_path: Path, *, lockstep: bool
) -> tuple[RunSummary, str, int, int]:
    """One run of ``variant``: summary, error, messages and bytes the client received."""
    from hil.runlog.live import LiveView

    if variant == LIVE_VARIANTS[0]:
        summary, error = run_with_sinks("single", seconds, log_path, lockstep=lockstep, sinks=[])
        return summary, error, 0, 0
    with LiveView(port=0) as view:
        client = LiveClient(view.url) if variant == LIVE_VARIANTS[2] else None
        try:
            summary, error = run_with_sinks(
                "single", seconds, log_path, lockstep=lockstep, sinks=[view]
            )
            time.sleep(0.3)  # let the last frames arrive before counting
        finally:
            if client is not None:
                client.close()
    if client is None:
        return summary, error, 0, 0
    return summary, error, client.messages, client.bytes


def live_main(seconds: float, repeats: int) -> int:
    """``--live``: the live view's cost, three variants alternating, real time and lockstep."""
    try:
        import foxglove  # noqa: F401
        import websockets  # noqa: F401
    except ImportError as err:
        print(f"--live needs foxglove-sdk and websockets (pip install -e '.[test]'): {err}")
        return 2
    print(
        f"live view: single rig, logging on, {repeats} repeats x {seconds:g} s per variant "
        "(variants alternate); real time with the trips relaxed ("
        + ", ".join(f"{k} = {v}" for k, v in RELAXED_TRIPS)
        + ") so that a stall of the machine does not end a run"
    )
    print()
    with tempfile.TemporaryDirectory(prefix="hil-bench-live-") as tmp:
        log_path = Path(tmp) / "live.mcap"
        run_with_sinks("single", 0.5, log_path, lockstep=True, sinks=[])  # warm-up
        for lockstep in (False, True):
            results: dict[str, list[tuple[RunSummary, str, int, int]]] = {
                v: [] for v in LIVE_VARIANTS
            }
            for rep in range(repeats):
                order = LIVE_VARIANTS if rep % 2 == 0 else tuple(reversed(LIVE_VARIANTS))
                for variant in order:
                    results[variant].append(
                        live_variant(variant, seconds, log_path, lockstep=lockstep)
                    )
            mode = "lockstep" if lockstep else "real time, 200 Hz"
            print(f"## Live view, {mode} (median over the repeats; per run in brackets)")
            print()
            print(
                "| variant | cycles | lateness p99 / max (µs) | missed deadlines "
                "| compute median / p99 (µs) | client received (messages, kB/s) |"
            )
            print("|---|---|---|---|---|---|")
            for variant, runs in results.items():
                sums = [r[0] for r in runs]
                errors = [r[1] for r in runs if r[1]]
                received = (
                    f"{median([float(r[2]) for r in runs]):.0f}, "
                    f"{median([r[3] / max(r[0].duration_s, PERIOD_S) / 1e3 for r in runs]):.0f}"
                    if variant == LIVE_VARIANTS[2]
                    else "—"
                )
                late = (
                    f"{median([x.late_p99_us for x in sums]):.1f} / "
                    f"{median([x.late_max_us for x in sums]):.0f} "
                    f"({', '.join(f'{x.late_p99_us:.0f}' for x in sums)})"
                    if not lockstep
                    else "— (lockstep)"
                )
                print(
                    f"| {variant} | {median([float(x.cycles) for x in sums]):.0f} | {late} "
                    f"| {median([float(x.missed_deadlines) for x in sums]):.0f} "
                    f"| {median([x.compute_median_us for x in sums]):.1f} / "
                    f"{median([x.compute_p99_us for x in sums]):.1f} "
                    f"({', '.join(f'{x.compute_median_us:.1f}' for x in sums)}) "
                    f"| {received} |" + (f" ended early: {'; '.join(errors)}" if errors else "")
                )
            print()
    return 0


def median(values: list[float]) -> float:
    """Median (nan for no values)."""
    return statistics.median(values) if values else float("nan")


def fmt(value: float, unit: str = "", digits: int = 1) -> str:
    """A number with its unit."""
    return f"{value:.{digits}f}{unit}"


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the report."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short runs (10 s real time, 3 repeats)")
    ap.add_argument("--rt-seconds", type=float, default=None, help="real-time run length, s")
    ap.add_argument("--lockstep-seconds", type=float, default=None, help="simulated s per run")
    ap.add_argument("--repeats", type=int, default=None, help="lockstep repeats per variant")
    ap.add_argument("--no-breakdown", action="store_true", help="skip the component breakdown")
    ap.add_argument("--live", action="store_true", help="only the live view's cost (issue #10)")
    ap.add_argument("--live-seconds", type=float, default=10.0, help="--live: s per run")
    ap.add_argument("--live-client", metavar="URL", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.live_client:
        return live_client_main(args.live_client)
    rt_seconds = args.rt_seconds if args.rt_seconds is not None else (10.0 if args.quick else 60.0)
    ls_seconds = args.lockstep_seconds or (10.0 if args.quick else 30.0)
    repeats = args.repeats or (3 if args.quick else 5)

    print("# hil benchmark (tools/bench.py)")
    print(f"command: python tools/bench.py {' '.join(sys.argv[1:] if argv is None else argv)}")
    print()
    print_machine()
    if args.live:
        return live_main(args.live_seconds, args.repeats or 2)
    print(
        f"lockstep: {repeats} repeats x {ls_seconds:g} s simulated per rig and variant, "
        f"logging on/off alternating; real time: {rt_seconds:g} s at 200 Hz (single rig)"
    )
    print()

    logged: dict[str, list[LockstepResult]] = {rig: [] for rig in RIGS}
    unlogged: dict[str, list[LockstepResult]] = {rig: [] for rig in RIGS}
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        tmp_dir = Path(tmp)
        # Warm-up: imports, rig parsing and the controller design caches, not timed.
        for rig in RIGS:
            lockstep_logged(rig, 0.5, tmp_dir / "warmup.mcap")
        for rep in range(repeats):
            for rig in RIGS:
                log_path = tmp_dir / f"{rig}-{rep}.mcap"
                if rep % 2 == 0:
                    logged[rig].append(lockstep_logged(rig, ls_seconds, log_path))
                    unlogged[rig].append(lockstep_unlogged(rig, ls_seconds))
                else:
                    unlogged[rig].append(lockstep_unlogged(rig, ls_seconds))
                    logged[rig].append(lockstep_logged(rig, ls_seconds, log_path))
                log_path.unlink()
        fixed_s = {rig: startup_s(rig, tmp_dir / "startup.mcap") for rig in RIGS}
        jitter = machine_jitter()
        rt = real_time("single", rt_seconds, tmp_dir / "rt.mcap")
        rt_relaxed = (
            real_time("single", rt_seconds, tmp_dir / "rt-relaxed.mcap", relaxed=True)
            if rt.error
            else None
        )
        components: dict[str, tuple[dict[str, float], float, float]] = {}
        if not args.no_breakdown:
            for rig in RIGS:
                # Of BREAKDOWN_REPEATS instrumented runs, the one with the median total (a
                # whole run, so that its components add up to its total).
                bd_runs = sorted(
                    (
                        breakdown(rig, min(ls_seconds, 10.0), tmp_dir / "bd.mcap")
                        for _ in range(BREAKDOWN_REPEATS)
                    ),
                    key=lambda run: run[1],
                )
                components[rig] = bd_runs[len(bd_runs) // 2]

    print("## Lockstep runs (each: median over the repeats)")
    print()
    print(
        "| rig | logging | speed, end to end (x real time) | wall per cycle (µs) "
        "| loop alone, median 20-cycle window (x) | compute median / p99 (µs) |"
    )
    print("|---|---|---|---|---|---|")
    stats: dict[str, dict[str, float]] = {}
    for rig in RIGS:
        on = median([r.speed_x for r in logged[rig]])
        off = median([r.speed_x for r in unlogged[rig]])
        stats[rig] = {
            "compute_median": median([r.compute_median_us for r in logged[rig]]),
            "compute_p99": median([r.compute_p99_us for r in logged[rig]]),
            "speed_on": on,
            "speed_off": off,
            "window_on": median([r.window_speed_x for r in logged[rig]]),
            "window_off": median([r.window_speed_x for r in unlogged[rig]]),
            "bytes_per_s": median([r.mcap_bytes / r.sim_s for r in logged[rig]]),
        }
        for label, runs, speed in (("on", logged[rig], on), ("off", unlogged[rig], off)):
            print(
                f"| {rig} | {label} | {speed:.1f} "
                f"(runs: {', '.join(f'{r.speed_x:.1f}' for r in runs)}) "
                f"| {PERIOD_S / speed * 1e6:.0f} "
                f"| {median([r.window_speed_x for r in runs]):.1f} "
                f"| {median([r.compute_median_us for r in runs]):.1f} / "
                f"{median([r.compute_p99_us for r in runs]):.1f} |"
            )
    print()
    print(
        "fixed cost of a run (a 1-cycle run_once; included in the wall times above): "
        + ", ".join(f"{rig} {fixed_s[rig] * 1e3:.0f} ms" for rig in RIGS)
    )
    print()
    print(f"## Real time, single rig, {rt_seconds:g} s at 200 Hz")
    print()
    print(
        f"machine alone (no hil code): time.sleep(1 ms) overshoot median "
        f"{jitter.sleep_median_us:.0f} µs, p99 {jitter.sleep_p99_us:.0f} µs, "
        f"max {jitter.sleep_max_us:.0f} µs; a {jitter.spin_s:g} s busy loop saw "
        f"{jitter.spin_gaps} gaps > 0.5 ms, the longest {jitter.spin_gap_max_us:.0f} µs"
    )
    print()
    rt_runs = [("rig as is", rt)]
    if rt_relaxed is not None:
        trips = ", ".join(f"{k} = {v}" for k, v in RELAXED_TRIPS)
        rt_runs.append((f"trips relaxed ({trips})", rt_relaxed))
    for label, r in rt_runs:
        ended = f" — **ended early**: {r.error}" if r.error else ""
        print(
            f"- {label}: {r.cycles} cycles{ended}. Lateness p99 {r.late_p99_us:.1f} µs, "
            f"max {r.late_max_us:.1f} µs, missed deadlines {r.missed}; compute median "
            f"{r.compute_median_us:.1f} µs, p99 {r.compute_p99_us:.1f} µs; MCAP "
            f"{r.mcap_bytes / max(r.seconds, PERIOD_S) / 1e3:.1f} kB/s"
        )
    print()

    if components:
        print(
            "## Where a lockstep cycle goes (logging on; own time per cycle; the median "
            f"of {BREAKDOWN_REPEATS} instrumented runs)"
        )
        print()
        print(
            "The instrumented runs are slower than the timed ones (the wrappers' cost is "
            "calibrated on a no-op and taken off, but not all of it); the shares are the "
            "robust part."
        )
        print()
        totals = {rig: components[rig][1] for rig in RIGS}
        rest = {rig: totals[rig] - sum(components[rig][0].values()) for rig in RIGS}
        ordered = sorted(
            {label for per, _t, _o in components.values() for label in per},
            key=lambda lb: -components[RIGS[0]][0].get(lb, 0.0),
        )
        print("| component | " + " | ".join(f"{rig} µs | {rig} %" for rig in RIGS) + " |")
        print("|---|" + "---|---|" * len(RIGS))

        def cells(values: dict[str, float]) -> str:
            return " | ".join(
                f"{values[rig]:.1f} | {100 * values[rig] / totals[rig]:.0f}" for rig in RIGS
            )

        for label in ordered:
            per_rig = {rig: components[rig][0].get(label, 0.0) for rig in RIGS}
            print(f"| {label} | {cells(per_rig)} |")
        print(f"| loop itself (payload dicts, bookkeeping) | {cells(rest)} |")
        print(
            "| **total per cycle** (instrumented, less instrumentation) | "
            + " | ".join(f"**{totals[rig]:.1f}** | 100" for rig in RIGS)
            + " |"
        )
        print(
            "| (instrumentation taken off) | "
            + " | ".join(f"{components[rig][2]:.1f} | " for rig in RIGS)
            + " |"
        )
        print(
            "| (timed runs above: wall per cycle, logging on) | "
            + " | ".join(f"{PERIOD_S / stats[rig]['speed_on'] * 1e6:.1f} | " for rig in RIGS)
            + " |"
        )
        print()

    def met(ok: bool) -> str:
        return "yes" if ok else "**no**"

    s, d = stats["single"], stats["double"]
    rows = [
        (
            "compute median (lockstep, logging on)",
            f"≤ {GOAL_COMPUTE_MEDIAN_US:g} µs",
            fmt(s["compute_median"], " µs"),
            fmt(d["compute_median"], " µs"),
            met(max(s["compute_median"], d["compute_median"]) <= GOAL_COMPUTE_MEDIAN_US),
        ),
        (
            "compute p99 (lockstep, logging on)",
            f"≤ {GOAL_COMPUTE_P99_US:g} µs",
            fmt(s["compute_p99"], " µs"),
            fmt(d["compute_p99"], " µs"),
            met(max(s["compute_p99"], d["compute_p99"]) <= GOAL_COMPUTE_P99_US),
        ),
        (
            f"real-time lateness p99 (200 Hz, {rt_seconds:g} s)"
            + (f" — ended early after {rt.cycles} cycles" if rt.error else ""),
            f"≤ {GOAL_RT_LATE_P99_US:g} µs",
            fmt(rt.late_p99_us, " µs"),
            "—",
            met(rt.late_p99_us <= GOAL_RT_LATE_P99_US and not rt.error),
        ),
        ("real-time lateness max", "reported", fmt(rt.late_max_us, " µs"), "—", "—"),
        (
            "real-time missed deadlines",
            "0",
            str(rt.missed),
            "—",
            met(rt.missed == 0 and not rt.error),
        ),
        (
            "lockstep speed, logging on",
            f"≥ {GOAL_LOCKSTEP_X:g}× real time",
            fmt(s["speed_on"], "×"),
            fmt(d["speed_on"], "×"),
            met(min(s["speed_on"], d["speed_on"]) >= GOAL_LOCKSTEP_X),
        ),
        (
            "lockstep speed, logging off",
            "reported",
            fmt(s["speed_off"], "×"),
            fmt(d["speed_off"], "×"),
            "—",
        ),
        (
            "lockstep loop alone (median 20-cycle window), logging on / off",
            "reported",
            f"{s['window_on']:.1f}× / {s['window_off']:.1f}×",
            f"{d['window_on']:.1f}× / {d['window_off']:.1f}×",
            "—",
        ),
        (
            "logging off / on speed ratio",
            "reported",
            fmt(s["speed_off"] / s["speed_on"], "", 2),
            fmt(d["speed_off"] / d["speed_on"], "", 2),
            "—",
        ),
        (
            "MCAP bytes per second of run (lockstep)",
            "reported",
            f"{s['bytes_per_s'] / 1e3:.1f} kB/s",
            f"{d['bytes_per_s'] / 1e3:.1f} kB/s",
            "—",
        ),
        (
            "MCAP bytes per second of run (real time)",
            "reported",
            f"{rt.mcap_bytes / max(rt.seconds, PERIOD_S) / 1e3:.1f} kB/s",
            "—",
            "—",
        ),
    ]
    if rt_relaxed is not None:
        r = rt_relaxed
        rows[5:5] = [
            (
                f"real-time lateness p99, trips relaxed ({r.cycles} cycles"
                + (f", ended early: {r.error}" if r.error else "")
                + ")",
                f"≤ {GOAL_RT_LATE_P99_US:g} µs",
                fmt(r.late_p99_us, " µs"),
                "—",
                met(r.late_p99_us <= GOAL_RT_LATE_P99_US and not r.error),
            ),
            (
                "real-time lateness max, trips relaxed",
                "reported",
                fmt(r.late_max_us, " µs"),
                "—",
                "—",
            ),
            (
                "real-time missed deadlines, trips relaxed",
                "0",
                str(r.missed),
                "—",
                met(r.missed == 0 and not r.error),
            ),
        ]
    print("## Summary")
    print()
    print("| figure | goal | measured (single) | measured (double) | goal met |")
    print("|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print()
    print(f"load average at end: {load_average()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

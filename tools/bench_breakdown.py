"""The per-component breakdown of a lockstep cycle for tools/bench.py.

Each component's own time per cycle (excluding the components it calls), from one
instrumented lockstep run with logging. By default the time is the thread's CPU time
(``time.thread_time``): on a machine shared with other work, wall-clock intervals also
hold the time other processes had the CPU; ``--breakdown-clock wall`` uses
``time.perf_counter`` as before.
"""

from __future__ import annotations

import statistics
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from hil.control.design import build_controller
from hil.control.loop import ControlLoop, FrameCollector
from hil.rig.backends import open_backend
from hil.run.runner import RunOptions, configured_rig
from hil.runlog.recording import McapRecorder

BREAKDOWN_REPEATS = 3
CLOCKS: dict[str, Callable[[], float]] = {"cpu": time.thread_time, "wall": time.perf_counter}


class Breakdown:
    """Exclusive wall time per component: each wrapped call's duration minus the time of
    the wrapped calls it made, corrected for the wrappers' own cost.

    :meth:`calibrate` measures what a wrapper adds to a call, split into the part inside
    the timed interval (charged to the callee, subtracted from it) and the part outside
    (charged to the caller, subtracted from it); :attr:`overhead_s` is the total of both
    over all wrapped calls, to be taken off the instrumented run's total.
    """

    def __init__(self, clock: Callable[[], float] = time.thread_time) -> None:
        self.clock = clock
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
        clock = self.clock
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

        clock = self.clock
        inner: list[float] = []
        outer: list[float] = []
        for _ in range(5):
            raw_target, wrapped_target = Target(), Target()
            calib = Breakdown(clock)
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


def _wrap_writers(bd: Breakdown, rec: Any, label: str) -> None:
    """Time each function ``rec.writer(topic)`` returns, and ``rec.flush_if_due``."""
    make = rec.writer

    def writer(topic: str, **kw: Any) -> Any:
        holder = SimpleNamespace(put=make(topic, **kw))
        bd.wrap(holder, "put", label)
        return holder.put

    rec.writer = writer
    bd.wrap(rec, "flush_if_due", label)


def breakdown(
    rig: str, seconds: float, log_path: Path, clock: str = "cpu"
) -> tuple[dict[str, float], float, float]:
    """One instrumented lockstep run with logging (the run_once pieces, built here so that
    every component can be wrapped). Returns µs per cycle: by component, the loop's total
    less the instrumentation, and the instrumentation itself."""
    opts = RunOptions(backend="vcan", rig=rig, lockstep=True, duration_s=seconds)
    rig_cfg = configured_rig(opts)
    controller = build_controller(
        opts.controller, rig_cfg, eta=opts.eta, eta_mode=opts.eta_mode, gains=opts.gains
    )
    bd = Breakdown(CLOCKS[clock])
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
    kind = type(card.bus).__name__
    bd.wrap(card.bus, "recv", f"bus ({kind}): host recv")
    bd.wrap(card.bus, "send", f"bus ({kind}): host send")
    bd.wrap(node, "poll", "sim: SimCanNode (frames in/out)")
    # (the in-process link's node has a link, not a bus; its answers go out in one
    # send_many; the host's LocalCard takes queued frames from its end's inbox itself)
    sim_bus = node.bus if hasattr(node, "bus") else node.link
    bd.wrap(sim_bus, "recv", f"bus ({kind}): sim recv")
    bd.wrap(sim_bus, "send", f"bus ({kind}): sim send")
    if hasattr(sim_bus, "send_many"):
        bd.wrap(sim_bus, "send_many", f"bus ({kind}): sim send")
    bd.wrap(fw, "handle", "sim: firmware (state machine, encode)")
    bd.wrap(fw.physics, "step_substeps", "sim: physics (RK4, 5 sub-steps)")
    bd.wrap(fw.physics, "encoder_counts", "sim: encoder latch + noise")
    bd.wrap(fw.physics, "truth", "sim: truth snapshot")
    bd.wrap(backend, "truth", "host: /sim/truth lookup + to_dict")
    try:
        with McapRecorder(log_path) as rec:
            bd.wrap(rec, "write", "recorder: write (MCAP record, flush)")
            if hasattr(rec, "write_shaped"):  # the loop's payloads, already shaped
                bd.wrap(rec, "write_shaped", "recorder: write (MCAP record, flush)")
            if hasattr(rec, "_encode"):  # older trees: the encode a method of its own
                bd.wrap(rec, "_encode", "recorder: JSON encode")
            if hasattr(rec, "writer"):  # the loop's writer of each topic, and its flush
                _wrap_writers(bd, rec, "recorder: write (MCAP record, flush)")
            loop = ControlLoop(
                card,
                controller,
                rig_cfg,
                recorder=rec,
                lockstep=True,
                frames=frames,
                truth=backend.truth_record,
            )
            bd.wrap(loop.controller, "step", "controller: step")
            bd.wrap(loop.estimator, "update", "loop: estimator")
            bd.wrap(loop.safety, "check_feedback", "loop: safety")
            bd.wrap(loop.safety, "limit", "loop: safety")
            # Time only the cycles: start() (handshake, enable) is outside the loop figure.
            inner = loop._cycles

            def cycles(n: int) -> int:
                t0 = bd.clock()
                try:
                    return inner(n)
                finally:
                    cycles_s[0] = bd.clock() - t0

            cycles_s = [0.0]
            loop._cycles = cycles  # type: ignore[method-assign,assignment]
            summary = loop.run(seconds)
    finally:
        backend.close()
    n = summary.cycles
    per_cycle = {label: s / n * 1e6 for label, s in bd.seconds.items()}
    return per_cycle, (cycles_s[0] - bd.overhead_s) / n * 1e6, bd.overhead_s / n * 1e6


def main(argv: list[str] | None = None) -> int:
    """``python tools/bench_breakdown.py [--rig single] [--seconds 10] [--repeats 3]``:
    the breakdown alone (the median of the repeats), for the tree on ``PYTHONPATH``."""
    import argparse
    import tempfile

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--rig", default="single", choices=("single", "double"))
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=BREAKDOWN_REPEATS)
    ap.add_argument("--clock", choices=tuple(CLOCKS), default="cpu")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as where:
        runs = [
            breakdown(args.rig, args.seconds, Path(where) / f"bd{i}.mcap", args.clock)
            for i in range(args.repeats)
        ]
    total = statistics.median(r[1] for r in runs)
    labels = {label for r in runs for label in r[0]}
    parts = {label: statistics.median(r[0].get(label, 0.0) for r in runs) for label in labels}
    print(f"{args.rig}: {total:.1f} us a cycle ({args.clock} time, median of {args.repeats})")
    for label in sorted(parts, key=lambda name: -parts[name]):
        print(f"  {parts[label]:6.1f}  {label}")
    print(f"  {total - sum(parts.values()):6.1f}  loop itself (the rest)")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())

"""Benchmark of hil's speed (issues #2, #13): lockstep speed, compute per cycle, start-up,
real-time lateness against a bare loop, and log size, measured side by side in one run.

    python tools/bench.py [--quick] [--rt] [--rt-seconds 60] [--repeats 5]

Every figure comes from the real path, :func:`hil.run.runner.run_once` against the simulated
card on ``vcan`` (an in-process bus when the kernel has no vcan0), or from ``hil run``
spawned as a process:

* lockstep speed, simulated seconds per wall second of the whole ``run_once`` (rig,
  controller design, handshake, loop, log finalised), logging on and off, alternating;
  and the same per CPU second of this process (what the run reaches with a CPU to
  itself: on a shared machine the wall figure also holds everybody else's load);
* compute (feedback received -> command sent, the loop's ``compute_us``), median and p99,
  from the lockstep runs with logging on;
* start-up: ``hil run`` spawned, to its first Sync on the bus, and the whole
  ``hil run --lockstep --duration 30``; the imports of a run by package;
* real time: a 200 Hz ``run_once`` (``lockstep=False``), between two halves of a bare
  sleep-then-spin loop at the same period (no hil code), so both see the same machine:
  lateness p99/max of each and their ratio (``--rt``: both under ``hil run --rt``'s
  settings);
* MCAP bytes per second of run;
* a per-component breakdown of a logged lockstep cycle (CPU time by default).

``--live`` measures only the live view's cost instead (``tools/bench_live.py``: lateness
and compute with no view, a view without client, a view with a client subscribed to every
topic; ``--live-seconds``, ``--repeats``).

Prints only; the machine (nproc, CPU model, Python, load average) comes first. To measure
another checkout with this tool: ``PYTHONPATH=CHECKOUT python tools/bench.py``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

if not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_breakdown import BREAKDOWN_REPEATS, breakdown
from bench_runs import (
    PERIOD_S,
    RELAXED_TRIPS,
    RIGS,
    Lateness,
    LockstepResult,
    RealTimeResult,
    bare_loop,
    import_breakdown,
    load_average,
    lockstep_logged,
    lockstep_unlogged,
    machine_jitter,
    print_machine,
    real_time,
    startup,
)

# The targets of issue #13.
GOAL_LOCKSTEP_X = {"single": 100.0, "double": 80.0}
GOAL_COMPUTE_MEDIAN_US = 20.0
GOAL_COMPUTE_P99_US = 80.0
GOAL_FIRST_SYNC_S = 0.5
GOAL_WHOLE_RUN_S = 1.0
GOAL_MCAP_BPS = 100e3
GOAL_RT_RATIO = 1.2


def median(values: list[float]) -> float:
    """Median (nan for no values)."""
    return statistics.median(values) if values else float("nan")


def fmt(value: float, unit: str = "", digits: int = 1) -> str:
    """A number with its unit."""
    return f"{value:.{digits}f}{unit}"


def met(ok: bool) -> str:
    """A goal-met cell."""
    return "yes" if ok else "**no**"


def print_lockstep(
    logged: dict[str, list[LockstepResult]], unlogged: dict[str, list[LockstepResult]]
) -> dict[str, dict[str, float]]:
    """The lockstep table; returns the medians per rig."""
    print("## Lockstep runs (each: median over the repeats)")
    print()
    print(
        "| rig | logging | speed, wall (x real time) | speed, CPU (x real time) "
        "| wall / CPU per cycle (µs) | loop alone, 20-cycle windows (x) "
        "| compute median / p99 (µs) |"
    )
    print("|---|---|---|---|---|---|---|")
    stats: dict[str, dict[str, float]] = {}
    for rig in RIGS:
        stats[rig] = {
            "compute_median": median([r.compute_median_us for r in logged[rig]]),
            "compute_p99": median([r.compute_p99_us for r in logged[rig]]),
            "speed_on": median([r.speed_x for r in logged[rig]]),
            "speed_off": median([r.speed_x for r in unlogged[rig]]),
            "cpu_on": median([r.cpu_speed_x for r in logged[rig]]),
            "cpu_off": median([r.cpu_speed_x for r in unlogged[rig]]),
            "bytes_per_s": median([r.mcap_bytes / r.sim_s for r in logged[rig]]),
        }
        for label, runs in (("on", logged[rig]), ("off", unlogged[rig])):
            speed = median([r.speed_x for r in runs])
            cpu = median([r.cpu_speed_x for r in runs])
            print(
                f"| {rig} | {label} | {speed:.1f} "
                f"(runs: {', '.join(f'{r.speed_x:.1f}' for r in runs)}) "
                f"| {cpu:.1f} (runs: {', '.join(f'{r.cpu_speed_x:.1f}' for r in runs)}) "
                f"| {PERIOD_S / speed * 1e6:.0f} / {PERIOD_S / cpu * 1e6:.0f} "
                f"| {median([r.window_speed_x for r in runs]):.1f} "
                f"| {median([r.compute_median_us for r in runs]):.1f} / "
                f"{median([r.compute_p99_us for r in runs]):.1f} |"
            )
    print()
    return stats


def print_breakdown(
    components: dict[str, tuple[dict[str, float], float, float]],
    clock: str,
    stats: dict[str, dict[str, float]],
) -> None:
    """The per-component table."""
    print(
        f"## Where a lockstep cycle goes (logging on; own {clock} time per cycle; the "
        f"median of {BREAKDOWN_REPEATS} instrumented runs)"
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
    key = "cpu_on" if clock == "cpu" else "speed_on"
    print(
        f"| (timed runs above: {clock} per cycle, logging on) | "
        + " | ".join(f"{PERIOD_S / stats[rig][key] * 1e6:.1f} | " for rig in RIGS)
        + " |"
    )
    print()


def print_real_time(
    rt_seconds: float, rt_runs: list[tuple[str, RealTimeResult]], bare: Lateness, rt: bool
) -> None:
    """The real-time section: hil's run(s) beside the bare loop."""
    print(f"## Real time, single rig, {rt_seconds:g} s at 200 Hz" + (" (--rt)" if rt else ""))
    print()
    print(
        f"- bare sleep-then-spin loop, same period, {rt_seconds / 2:g} s before and "
        f"{rt_seconds / 2:g} s after hil's run: {bare.cycles} cycles, lateness median "
        f"{bare.median_us:.1f} µs, p99 {bare.p99_us:.1f} µs, max {bare.max_us:.1f} µs"
    )
    for label, r in rt_runs:
        ended = f" — **ended early**: {r.error}" if r.error else ""
        print(
            f"- hil, {label}: {r.cycles} cycles{ended}. Lateness p99 {r.late_p99_us:.1f} µs "
            f"({r.late_p99_us / bare.p99_us:.2f}× the bare loop's), max {r.late_max_us:.1f} µs "
            f"({r.late_max_us / bare.max_us:.2f}×), missed deadlines {r.missed}; compute "
            f"median {r.compute_median_us:.1f} µs, p99 {r.compute_p99_us:.1f} µs; MCAP "
            f"{r.mcap_bytes / max(r.seconds, PERIOD_S) / 1e3:.1f} kB/s"
        )
    print()


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the report."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short runs (10 s real time, 3 repeats)")
    ap.add_argument("--rt-seconds", type=float, default=None, help="real-time run length, s")
    ap.add_argument("--lockstep-seconds", type=float, default=None, help="simulated s per run")
    ap.add_argument("--repeats", type=int, default=None, help="lockstep repeats per variant")
    ap.add_argument("--no-breakdown", action="store_true", help="skip the component breakdown")
    ap.add_argument("--breakdown-clock", choices=("cpu", "wall"), default="cpu")
    ap.add_argument("--no-startup", action="store_true", help="skip the start-up figures")
    ap.add_argument("--rt", action="store_true", help="real-time runs as hil run --rt")
    ap.add_argument("--live", action="store_true", help="only the live view's cost (issue #10)")
    ap.add_argument("--live-seconds", type=float, default=10.0, help="--live: s per run")
    args = ap.parse_args(argv)
    rt_seconds = args.rt_seconds if args.rt_seconds is not None else (10.0 if args.quick else 60.0)
    ls_seconds = args.lockstep_seconds or (10.0 if args.quick else 30.0)
    repeats = args.repeats or (3 if args.quick else 5)

    print("# hil benchmark (tools/bench.py)")
    print(f"command: python tools/bench.py {' '.join(sys.argv[1:] if argv is None else argv)}")
    print()
    print_machine()
    if args.live:
        from bench_live import live_main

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
        boot = None if args.no_startup else startup(3 if args.quick else 5, tmp_dir)
        imports = None if args.no_startup else import_breakdown(tmp_dir)
        jitter = machine_jitter()
        bare_before = bare_loop(rt_seconds / 2, rt=args.rt)
        rt = real_time("single", rt_seconds, tmp_dir / "rt.mcap", rt=args.rt)
        bare_after = bare_loop(rt_seconds / 2, rt=args.rt)
        rt_relaxed = (
            real_time("single", rt_seconds, tmp_dir / "rt-relaxed.mcap", relaxed=True, rt=args.rt)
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
                        breakdown(
                            rig, min(ls_seconds, 10.0), tmp_dir / "bd.mcap", args.breakdown_clock
                        )
                        for _ in range(BREAKDOWN_REPEATS)
                    ),
                    key=lambda run: run[1],
                )
                components[rig] = bd_runs[len(bd_runs) // 2]

    stats = print_lockstep(logged, unlogged)
    if boot is not None and imports is not None:
        print("## Start-up (`hil run` spawned as a process)")
        print()
        print(
            f"- spawn to the first Sync on the bus: median {median(boot.first_sync_s):.3f} s "
            f"(runs: {', '.join(f'{v:.3f}' for v in boot.first_sync_s)}); CPU of a whole "
            f"1-cycle run: median {median(boot.one_cycle_cpu_s):.3f} s"
        )
        print(
            f"- whole `hil run --lockstep --duration 30 --no-live`: median "
            f"{median(boot.whole_s):.3f} s wall (runs: "
            f"{', '.join(f'{v:.3f}' for v in boot.whole_s)}), "
            f"{median(boot.whole_cpu_s):.3f} s CPU"
        )
        total_ms = sum(ms for _p, ms in imports)
        top = ", ".join(f"{p} {ms:.0f}" for p, ms in imports[:12])
        print(f"- imports of a run (`-X importtime`, own time by package, ms): {total_ms:.0f} in")
        print(f"  all; {top}")
        print()
    print(
        f"machine alone (no hil code): time.sleep(1 ms) overshoot median "
        f"{jitter.sleep_median_us:.0f} µs, p99 {jitter.sleep_p99_us:.0f} µs, "
        f"max {jitter.sleep_max_us:.0f} µs; a {jitter.spin_s:g} s busy loop saw "
        f"{jitter.spin_gaps} gaps > 0.5 ms, the longest {jitter.spin_gap_max_us:.0f} µs"
    )
    print()
    bare = Lateness(
        cycles=bare_before.cycles + bare_after.cycles,
        p99_us=max(bare_before.p99_us, bare_after.p99_us),
        max_us=max(bare_before.max_us, bare_after.max_us),
        median_us=(bare_before.median_us + bare_after.median_us) / 2,
    )
    rt_runs = [("rig as is", rt)]
    if rt_relaxed is not None:
        trips = ", ".join(f"{k} = {v}" for k, v in RELAXED_TRIPS)
        rt_runs.append((f"trips relaxed ({trips})", rt_relaxed))
    print_real_time(rt_seconds, rt_runs, bare, args.rt)
    if components:
        print_breakdown(components, args.breakdown_clock, stats)

    s, d = stats["single"], stats["double"]
    rows = [
        (
            "lockstep speed, logging on, wall",
            "≥ 100× single, ≥ 80× double",
            fmt(s["speed_on"], "×"),
            fmt(d["speed_on"], "×"),
            met(all(stats[r]["speed_on"] >= GOAL_LOCKSTEP_X[r] for r in RIGS)),
        ),
        (
            "lockstep speed, logging on, CPU",
            "(same goal, one CPU to itself)",
            fmt(s["cpu_on"], "×"),
            fmt(d["cpu_on"], "×"),
            met(all(stats[r]["cpu_on"] >= GOAL_LOCKSTEP_X[r] for r in RIGS)),
        ),
        (
            "lockstep speed, logging off, wall / CPU",
            "reported",
            f"{s['speed_off']:.1f}× / {s['cpu_off']:.1f}×",
            f"{d['speed_off']:.1f}× / {d['cpu_off']:.1f}×",
            "—",
        ),
        (
            "compute median / p99 (lockstep, logging on)",
            f"≤ {GOAL_COMPUTE_MEDIAN_US:g} / {GOAL_COMPUTE_P99_US:g} µs",
            f"{s['compute_median']:.1f} / {s['compute_p99']:.1f} µs",
            f"{d['compute_median']:.1f} / {d['compute_p99']:.1f} µs",
            met(
                max(s["compute_median"], d["compute_median"]) <= GOAL_COMPUTE_MEDIAN_US
                and max(s["compute_p99"], d["compute_p99"]) <= GOAL_COMPUTE_P99_US
            ),
        ),
        (
            "MCAP bytes per second of run (lockstep)",
            f"≤ {GOAL_MCAP_BPS / 1e3:g} kB/s",
            f"{s['bytes_per_s'] / 1e3:.1f} kB/s",
            f"{d['bytes_per_s'] / 1e3:.1f} kB/s",
            met(max(s["bytes_per_s"], d["bytes_per_s"]) <= GOAL_MCAP_BPS),
        ),
    ]
    if boot is not None:
        rows += [
            (
                "`hil run` spawn to first Sync",
                f"≤ {GOAL_FIRST_SYNC_S:g} s",
                fmt(median(boot.first_sync_s), " s", 3),
                "—",
                met(median(boot.first_sync_s) <= GOAL_FIRST_SYNC_S),
            ),
            (
                "whole `hil run --lockstep --duration 30`, wall",
                f"≤ {GOAL_WHOLE_RUN_S:g} s",
                fmt(median(boot.whole_s), " s", 3),
                "—",
                met(median(boot.whole_s) <= GOAL_WHOLE_RUN_S),
            ),
        ]
    rows.append(
        (
            "real-time lateness p99 / max, hil ÷ bare loop",
            f"≤ {GOAL_RT_RATIO:g}×",
            f"{rt.late_p99_us / bare.p99_us:.2f}× / {rt.late_max_us / bare.max_us:.2f}×",
            "—",
            met(rt.late_p99_us / bare.p99_us <= GOAL_RT_RATIO and not rt.error),
        )
    )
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

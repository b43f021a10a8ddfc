"""Benchmark of ``hil sweep``: campaign runs per CPU core-second, the fixed cost of a run
beside the cost of its cycles, and the speed-up from one to two local worker processes.

    python tools/bench_sweep.py [--runs 12] [--duration 2.0] [--short 0.05] [--repeats 3]

Every run is a full lockstep run exactly as ``hil sweep`` runs it (rig, controller design,
simulated card, handshake, loop, the run's record, the metrics). CPU time is this
process's plus that of the processes it waited for (``git``), or, in a pool, every
worker's, so that other load on the machine does not count; wall figures are printed
beside. Repeats alternate between the variants measured (so drifting load hits each
alike) and the figures are medians. Pool start-up (spawning, importing hil) is excluded:
each pool is warmed up before it is timed.

Fixed cost and cost per cycle: the same campaign is run with ``--duration`` and with
``--short`` simulated seconds (alternately); with the cycles the runs actually ran,
``cpu = runs x fixed + cycles x per_cycle`` is solved for both.

To measure another tree's code (main's, an old commit's) put it first on the path:

    PYTHONPATH=/work/main python tools/bench_sweep.py --runs 12 --repeats 3

(the tool then imports hil from there; it needs only ``parse_campaign``, ``run_batch``,
``plan_batches`` and ``worker_environment`` of :mod:`hil.campaigns.sweep`.)

In process, BLAS starts the threads its environment asks for, as in ``hil sweep
--workers 1``; a pool worker gets one (``worker_environment``). To measure in process as
a worker runs, set ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1``.

    python tools/bench_sweep.py --compare /tmp/old /work/main . [--repeats 5]

runs the in-process measurement of each tree in turn, a process each with
``PYTHONPATH=TREE``, ``--repeats`` rounds (so that drifting load hits every tree alike),
and prints the medians side by side with the ratio to the first tree.

    python tools/bench_sweep.py --breakdown [--runs 40]

profiles short runs in process (cProfile) and prints where a run's fixed cost goes, per
step of its set-up and tear-down (profiled times: inflated, read them as shares).

    python tools/bench_sweep.py --limits

measures instead what the bounds of ``hil.campaigns.sweep.checks`` guard: the memory the
parent's rows hold and the time to rebuild and rewrite the results file at 100,000 and
1,000,000 runs (MAX_RUNS), and a fresh worker's peak RSS over one 10 s and one 60 s run
(MAX_RUN_CYCLES).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import cProfile
import json
import multiprocessing
import os
import platform
import pstats
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
import tracemalloc
from collections.abc import Sequence
from pathlib import Path
from typing import Any

if not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hil
from hil.campaigns.sweep.execution import plan_batches, worker_environment
from hil.campaigns.sweep.parsing import parse_campaign
from hil.campaigns.sweep.runs import run_batch

#: What worker_environment sets in a pool worker (BLAS threads).
SINGLE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

CAMPAIGN = """
[campaign]
name = "bench"
seed = 1
runs = {runs}

[base]
rig = "single"
controller = "pidnnc"
eta_mode = "fixed"
duration_s = {duration}

[disturbance]
t_start_s = 0.5
width_s = 0.05
force_N = 0.0
target = "pole"

[[parameter]]
name = "plant.cart_mass_kg"
distribution = "normal"
mean = 1.096
std = 0.05
low = 0.9

[[parameter]]
name = "controller.eta"
distribution = "uniform"
low = 0.0
high = 30.0

[[parameter]]
name = "disturbance.force_N"
distribution = "uniform"
low = 0.0
high = 0.4
"""

#: Steps of a run's set-up and tear-down for --breakdown: (label, file suffix, function).
#: Names that a tree does not have are left out of its table.
STEPS: tuple[tuple[str, str, str], ...] = (
    ("whole run (campaign's _run_one)", "campaigns/sweep/runs.py", "_run_one"),
    ("  run document as TOML", "campaigns/sweep/runs.py", "toml_dumps"),
    ("  rig parse + validation", "hil/rig/config.py", "parse_rig"),
    ("  controller build (LQR design, cache)", "hil/control/design.py", "build_controller"),
    ("  simulated card + bus (open_backend)", "hil/rig/backends.py", "open_backend"),
    ("  provenance: versions()", "hil/provenance.py", "versions"),
    ("  provenance: git_revision()", "hil/provenance.py", "git_revision"),
    ("  MCAP recorder created", "hil/runlog/recording.py", "__init__"),
    ("  handshake + start (loop.start)", "hil/control/loop.py", "start"),
    ("  the cycles (loop._cycles)", "hil/control/loop.py", "_cycles"),
    ("  shutdown (disable, events)", "hil/control/shutdown.py", "_shutdown"),
    ("  MCAP log finalised (close)", "hil/runlog/recording.py", "close"),
    ("  log read back (read_run)", "hil/runlog/mcap_read.py", "read_run"),
    ("  metrics", "campaigns/sweep/runs.py", "_run_metrics"),
)


def _campaign(runs: int, duration_s: float) -> Any:
    return parse_campaign(tomllib.loads(CAMPAIGN.format(runs=runs, duration=duration_s)), "bench")


def _cpu_s() -> float:
    """CPU s of this process and of the children it has waited for (``git``)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def _timed_batch(campaign: Any, run_ids: Sequence[int]) -> tuple[float, float, int]:
    """Run a batch here: (CPU s, wall s, cycles run)."""
    c0, w0 = _cpu_s(), time.perf_counter()
    rows = run_batch(campaign, run_ids)
    cpu, wall = _cpu_s() - c0, time.perf_counter() - w0
    return cpu, wall, sum(int(r["cycles"]) for r in rows)


def _warm(delay_s: float) -> int:
    """Import the run path in a worker and hold it, so every worker gets one."""
    import hil.run.runner  # noqa: F401

    time.sleep(delay_s)
    return os.getpid()


def _time_pool(pool: cf.ProcessPoolExecutor, campaign: Any, batch_size: int) -> tuple[float, float]:
    """(CPU s of the workers and of this process, wall s) of one campaign on ``pool``."""
    batches = plan_batches(range(campaign.n_runs), batch_size)
    c0, w0 = _cpu_s(), time.perf_counter()
    futures = [pool.submit(_timed_batch, campaign, b) for b in batches]
    worker_cpu = sum(f.result()[0] for f in futures)
    return worker_cpu + _cpu_s() - c0, time.perf_counter() - w0


def _peak_rss_mb() -> float:
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the parent into a child.
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise OSError("no VmHWM in /proc/self/status")


def _run_rss(duration_s: float) -> tuple[float, float, int]:
    """In a fresh worker, after a 0.1 s run has imported the run path: (peak RSS before,
    after one run of ``duration_s``) in MB, and its cycles."""

    def one(d: float) -> dict[str, Any]:
        doc = tomllib.loads(CAMPAIGN.format(runs=1, duration=d))
        doc["parameter"] = []
        return run_batch(parse_campaign(doc, "bench"), [0])[0]

    one(0.1)
    before = _peak_rss_mb()
    row = one(duration_s)
    return before, _peak_rss_mb(), int(row["cycles"])


def _limits() -> None:
    """Print the figures behind MAX_RUNS and MAX_RUN_CYCLES."""
    from hil.campaigns.sweep.results import results_table, write_atomic

    campaign = _campaign(100_000, 0.2)
    row = run_batch(campaign, [0])[0]  # one real row, every metric group
    print(f"python {platform.python_version()}, {os.cpu_count()} CPUs; rows of {len(row)} columns")
    with tempfile.TemporaryDirectory() as tmp:
        for n in (100_000, 1_000_000):
            tracemalloc.start()
            rows = {i: {**row, "run_id": i, "max_abs_x_m": float(i)} for i in range(n)}
            held = tracemalloc.get_traced_memory()[0]
            tracemalloc.stop()
            t0 = time.perf_counter()
            write_atomic(results_table(campaign, rows.values()), Path(tmp) / "r.parquet")
            print(
                f"{n:>9,} rows: {held / 1e6:5.0f} MB held by the parent, "
                f"rebuild + rewrite {time.perf_counter() - t0:4.1f} s"
            )
            del rows
    ctx = multiprocessing.get_context("spawn")
    for duration_s in (10.0, 60.0):
        with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
            before, after, cycles = pool.submit(_run_rss, duration_s).result()
        print(
            f"one {duration_s:g} s run ({cycles:,} cycles): worker peak RSS {before:.0f} MB "
            f"-> {after:.0f} MB, {(after - before) * 1e3 / cycles:.1f} kB per cycle"
        )
    print(f"1-min load average: {os.getloadavg()[0]:.2f}")


def _breakdown(runs: int, duration_s: float) -> None:
    """Profile ``runs`` short runs in process; print the fixed cost's steps per run."""
    campaign = _campaign(runs, duration_s)
    run_batch(campaign, [0])  # imports and first-run caches, as a worker's first batch
    cpu, _, cycles = _timed_batch(campaign, range(runs))
    prof = cProfile.Profile()
    prof.enable()
    run_batch(campaign, range(runs))
    prof.disable()
    stats: dict[Any, Any] = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    cum: dict[tuple[str, str], float] = {}
    for (filename, _line, func), (_cc, _nc, _tt, ct, _callers) in stats.items():
        for _label, suffix, name in STEPS:
            if func == name and filename.replace(os.sep, "/").endswith(suffix):
                cum[(suffix, name)] = cum.get((suffix, name), 0.0) + ct
    print(
        f"{runs} runs x {duration_s} s ({cycles / runs:.0f} cycles each): "
        f"{cpu / runs * 1e3:.2f} ms CPU per run unprofiled"
    )
    whole = cum.get((STEPS[0][1], STEPS[0][2]))
    print(f"{'step (profiled; cumulative)':42} {'ms/run':>8} {'share':>6}")
    for label, suffix, name in STEPS:
        t = cum.get((suffix, name))
        if t is None:
            continue
        share = f"{t / whole:6.1%}" if whole else ""
        print(f"{label:42} {t / runs * 1e3:8.2f} {share}")


def _measure_in_process(args: argparse.Namespace) -> dict[str, Any]:
    """CPU and wall s of the long and the short campaign in this process, per repeat."""
    long_c = _campaign(args.runs, args.duration)
    short_c = _campaign(args.runs, args.short)
    run_batch(long_c, [0])  # warm this process (imports, first-run caches)
    run_batch(short_c, [0])
    long_t: list[tuple[float, float, int]] = []
    short_t: list[tuple[float, float, int]] = []
    for _ in range(args.repeats):  # alternate, so that drifting machine load hits both
        long_t.append(_timed_batch(long_c, range(args.runs)))
        short_t.append(_timed_batch(short_c, range(args.runs)))
    return {
        "long_cpu": [t[0] for t in long_t],
        "long_wall": [t[1] for t in long_t],
        "short_cpu": [t[0] for t in short_t],
        # deterministic: the same every repeat
        "long_cycles": long_t[0][2],
        "short_cycles": short_t[0][2],
    }


def _fit(m: dict[str, Any], runs: int) -> dict[str, float]:
    """Medians, and ``cpu = runs x fixed + cycles x per_cycle`` solved (s)."""
    cpu_l = statistics.median(m["long_cpu"])
    cpu_s = statistics.median(m["short_cpu"])
    per_cycle = (cpu_l - cpu_s) / (m["long_cycles"] - m["short_cycles"])
    return {
        "cpu_l": cpu_l,
        "wall_l": statistics.median(m["long_wall"]),
        "cpu_s": cpu_s,
        "per_cycle": per_cycle,
        "fixed": (cpu_s - m["short_cycles"] * per_cycle) / runs,
    }


def _in_process(args: argparse.Namespace) -> None:
    m = _measure_in_process(args)
    f = _fit(m, args.runs)
    n = args.runs
    cyc_l, cyc_s = m["long_cycles"], m["short_cycles"]
    print(
        f"one core, in process: {n / f['cpu_l']:6.2f} runs per core-second "
        f"({n / f['wall_l']:.2f} runs/s wall; {n * args.duration / f['cpu_l']:.0f} x real "
        "time per core)"
    )
    print(
        f"  per run: {f['cpu_l'] / n * 1e3:.1f} ms CPU = fixed {f['fixed'] * 1e3:.2f} ms + "
        f"{cyc_l / n:.0f} cycles x {f['per_cycle'] * 1e6:.1f} us "
        f"(fixed share {f['fixed'] * n / f['cpu_l']:.0%}; short runs: {cyc_s / n:.0f} cycles, "
        f"{f['cpu_s'] / n * 1e3:.2f} ms)"
    )
    print("  CPU s per repeat: " + ", ".join(f"{t:.3f}" for t in m["long_cpu"]))
    print("  short runs:       " + ", ".join(f"{t:.3f}" for t in m["short_cpu"]))


def _compare(args: argparse.Namespace) -> None:
    """In process, one tree after the other per round (PYTHONPATH=TREE, a process each),
    so that drifting load hits every tree alike; medians over the rounds."""
    per_tree: dict[str, dict[str, list[float]]] = {}
    cycles: dict[str, tuple[int, int]] = {}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--json", "--no-pool"]
    cmd += ["--runs", str(args.runs), "--duration", str(args.duration)]
    cmd += ["--short", str(args.short), "--repeats", "1"]
    for _ in range(args.repeats):
        for tree in args.compare:
            env = {**os.environ, "PYTHONPATH": str(Path(tree).resolve())}
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            m = json.loads(out.stdout.strip().splitlines()[-1])
            acc = per_tree.setdefault(tree, {"long_cpu": [], "long_wall": [], "short_cpu": []})
            for key in acc:
                acc[key] += m[key]
            cycles[tree] = (m["long_cycles"], m["short_cycles"])
    n = args.runs
    print(
        f"{'tree':32} {'runs/core-s':>11} {'x first':>7} {'ms/run':>7} {'fixed ms':>8} "
        f"{'us/cycle':>8}"
    )
    first: float | None = None
    for tree in args.compare:
        m = {**per_tree[tree], "long_cycles": cycles[tree][0], "short_cycles": cycles[tree][1]}
        f = _fit(m, n)
        rate = n / f["cpu_l"]
        first = rate if first is None else first
        print(
            f"{tree:32} {rate:11.2f} {rate / first:7.2f} {f['cpu_l'] / n * 1e3:7.1f} "
            f"{f['fixed'] * 1e3:8.2f} {f['per_cycle'] * 1e6:8.1f}"
        )
    for tree in args.compare:
        cells = ", ".join(f"{t:.3f}" for t in per_tree[tree]["long_cpu"])
        print(f"  {tree}: CPU s per round {cells}")


def _pools(args: argparse.Namespace) -> None:
    campaign = _campaign(args.runs, args.duration)
    ctx = multiprocessing.get_context("spawn")
    pools = {n: cf.ProcessPoolExecutor(max_workers=n, mp_context=ctx) for n in (1, 2)}
    try:
        for n, pool in pools.items():
            with worker_environment():  # as hil sweep's pool (spawned in submit)
                warm = [pool.submit(_warm, 0.5) for _ in range(n)]
            assert len({f.result() for f in warm}) == n, "a worker was not warmed up"
            _time_pool(pool, campaign, args.batch_size)  # first-run caches in every worker
        times: dict[int, list[tuple[float, float]]] = {1: [], 2: []}
        for _ in range(args.repeats):
            for n in (1, 2):  # alternate, so that drifting machine load hits both
                times[n].append(_time_pool(pools[n], campaign, args.batch_size))
    finally:
        for pool in pools.values():
            pool.shutdown()
    wall = {n: statistics.median(t[1] for t in times[n]) for n in (1, 2)}
    for n in (1, 2):
        cpu = statistics.median(t[0] for t in times[n])
        print(
            f"pool, {n} worker(s): {args.runs / cpu:6.2f} runs per core-second, "
            f"{args.runs / wall[n]:6.2f} runs/s wall"
        )
    print(f"  wall speed-up 1 -> 2 workers: {wall[1] / wall[2]:.2f}x")
    for n in (1, 2):
        cells = ", ".join(f"{c:.2f}/{w:.2f}" for c, w in times[n])
        print(f"  {n} worker(s), CPU s/wall s per repeat: {cells}")


def main() -> None:
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--runs", type=int, default=12, help="runs per timed campaign")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated s per run")
    ap.add_argument("--short", type=float, default=0.05, help="simulated s of the short runs")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats (medians)")
    ap.add_argument("--batch-size", type=int, default=2, help="runs per pool task")
    ap.add_argument("--no-pool", action="store_true", help="in process only")
    ap.add_argument("--breakdown", action="store_true", help="profile the fixed cost instead")
    ap.add_argument("--limits", action="store_true", help="measure the campaign bounds instead")
    ap.add_argument(
        "--compare",
        nargs="+",
        metavar="TREE",
        help="in process, each TREE's code in turn (a process each, PYTHONPATH=TREE), "
        "--repeats rounds; the first is the reference",
    )
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # for --compare
    args = ap.parse_args()
    if args.json:
        print(json.dumps(_measure_in_process(args)))
        return
    if args.limits:
        _limits()
        return
    blas = {k: os.environ[k] for k in SINGLE_THREAD_ENV if k in os.environ}
    print(
        f"hil from {Path(hil.__file__).resolve().parents[1]}; python {platform.python_version()}, "
        f"{os.cpu_count()} CPUs; in process BLAS threads {blas or 'as numpy starts them'} "
        "(pool workers: one)"
    )
    if args.breakdown:
        _breakdown(args.runs, args.short)
        return
    if args.compare:
        print(
            f"{args.runs} runs x {args.duration} s simulated (short: {args.short} s), "
            f"{args.repeats} rounds, in process"
        )
        load_before = os.getloadavg()[0]
        _compare(args)
        print(f"1-min load average: {load_before:.2f} before, {os.getloadavg()[0]:.2f} after")
        return
    print(
        f"{args.runs} runs x {args.duration} s simulated (short: {args.short} s), "
        f"{args.repeats} repeats, pool batch size {args.batch_size}"
    )
    load_before = os.getloadavg()[0]
    _in_process(args)
    if not args.no_pool:
        _pools(args)
    # Other processes on the box distort the wall figures: say how busy it was.
    print(f"1-min load average: {load_before:.2f} before, {os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()

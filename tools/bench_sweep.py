"""Benchmark of ``hil sweep``: runs per second on one core, and the speed-up from one to
two local worker processes, measured side by side (alternating repeats, medians).

    cd /work/main && python tools/bench_sweep.py [--runs 24] [--duration 2.0] [--repeats 5]

Every run is a full lockstep run (protocol, sim firmware, loop, MCAP log written, read
back and deleted), exactly as in a campaign. Pool start-up (spawning, importing hil) is
excluded: each pool is warmed up before it is timed.

    python tools/bench_sweep.py --limits

measures instead what the bounds of ``hil.campaigns.sweep.checks`` guard: the memory the
parent's rows hold and the time to rebuild and rewrite the results file at 100,000 and
1,000,000 runs (MAX_RUNS), and a fresh worker's peak RSS over one 10 s and one 60 s run
(MAX_RUN_CYCLES).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import os
import platform
import statistics
import sys
import tempfile
import time
import tomllib
import tracemalloc
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.campaigns.sweep.campaign import Campaign
from hil.campaigns.sweep.execution import plan_batches, worker_environment
from hil.campaigns.sweep.parsing import parse_campaign
from hil.campaigns.sweep.results import results_table, write_atomic
from hil.campaigns.sweep.runs import run_batch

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


def _warm(delay_s: float) -> int:
    """Import the run path in a worker and hold it, so every worker gets one."""
    import hil.run.runner  # noqa: F401

    time.sleep(delay_s)
    return os.getpid()


def _time_inline(campaign: Campaign) -> float:
    t0 = time.perf_counter()
    run_batch(campaign, range(campaign.n_runs))
    return time.perf_counter() - t0


def _time_pool(pool: cf.ProcessPoolExecutor, campaign: Campaign, batch_size: int) -> float:
    batches = plan_batches(range(campaign.n_runs), batch_size)
    t0 = time.perf_counter()
    futures = [pool.submit(run_batch, campaign, b) for b in batches]
    for f in futures:
        f.result()
    return time.perf_counter() - t0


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
    campaign = parse_campaign(tomllib.loads(CAMPAIGN.format(runs=100_000, duration=0.2)), "bench")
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


def main() -> None:
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--runs", type=int, default=24, help="runs per timed campaign")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated s per run")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats (medians)")
    ap.add_argument("--batch-size", type=int, default=2, help="runs per pool task")
    ap.add_argument("--limits", action="store_true", help="measure the campaign bounds instead")
    args = ap.parse_args()
    if args.limits:
        _limits()
        return

    campaign = parse_campaign(
        tomllib.loads(CAMPAIGN.format(runs=args.runs, duration=args.duration)), "bench"
    )
    print(
        f"python {platform.python_version()}, {os.cpu_count()} CPUs, {args.runs} runs x "
        f"{args.duration} s simulated, {args.repeats} repeats, batch size {args.batch_size}"
    )
    load_before = os.getloadavg()[0]
    run_batch(campaign, [0])  # warm this process (imports, first-run caches)
    inline = [_time_inline(campaign) for _ in range(args.repeats)]
    ctx = multiprocessing.get_context("spawn")
    pools = {n: cf.ProcessPoolExecutor(max_workers=n, mp_context=ctx) for n in (1, 2)}
    try:
        for n, pool in pools.items():
            with worker_environment():  # as hil sweep's pool (spawned in submit)
                warm = [pool.submit(_warm, 0.5) for _ in range(n)]
            assert len({f.result() for f in warm}) == n, "a worker was not warmed up"
        times: dict[int, list[float]] = {1: [], 2: []}
        for _ in range(args.repeats):
            for n in (1, 2):  # alternate, so that drifting machine load hits both
                times[n].append(_time_pool(pools[n], campaign, args.batch_size))
    finally:
        for pool in pools.values():
            pool.shutdown()

    t_inline = statistics.median(inline)
    t1, t2 = statistics.median(times[1]), statistics.median(times[2])
    rate = args.runs / t_inline
    print(f"one core, in process:  {rate:6.2f} runs/s  ({rate * args.duration:6.1f} x real time)")
    print(f"pool, 1 worker:        {args.runs / t1:6.2f} runs/s  (median of {args.repeats})")
    print(f"pool, 2 workers:       {args.runs / t2:6.2f} runs/s  (median of {args.repeats})")
    print(f"speed-up 1 -> 2 workers: {t1 / t2:.2f}x")
    print("all times (s): inline " + ", ".join(f"{t:.2f}" for t in inline))
    for n in (1, 2):
        print(f"  {n} worker(s): " + ", ".join(f"{t:.2f}" for t in times[n]))
    # Other processes on the box distort the figures: say how busy it was.
    print(f"1-min load average: {load_before:.2f} before, {os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()

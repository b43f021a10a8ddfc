"""Issue #13's figures for several source trees side by side, in interleaved rounds.

    python tools/bench_compare.py TREE [TREE ...] [--rounds 5] [--lockstep-seconds 10]

Each round runs, for every tree in turn (a fresh process each, ``PYTHONPATH=TREE``, with
the bytecode cache as an installed hil has it), the same measurements as
``tools/bench.py``'s lockstep and start-up parts (their code, from ``bench_runs``):

* a logged lockstep ``run_once`` of each rig: simulated seconds per CPU second of the
  process (and per wall second), compute median / p99, MCAP bytes per second of run;
* the same run with logging off;
* ``hil run --lockstep --duration 30 --no-live`` spawned whole: wall and CPU seconds.

The trees take turns within each round, so a change of the machine's load falls on all
of them; the table gives each figure's median over the rounds and its ratio to the first
tree's. Prints only. The first tree is the baseline: e.g. a ``git archive`` of the
commit before a change, then the checkout with it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))

from bench_runs import child_cpu_s, installed_env  # noqa: E402 (the tools' directory first)

_CHILD = r"""
import json, sys, tempfile
from pathlib import Path
sys.path.insert(0, sys.argv[1])  # this tool's bench_runs; hil comes from PYTHONPATH
from bench_runs import lockstep_logged, lockstep_unlogged
import hil
seconds = float(sys.argv[2])
out = {"hil": str(Path(hil.__file__).resolve().parents[1])}
with tempfile.TemporaryDirectory() as where:
    for rig in ("single", "double"):
        on = lockstep_logged(rig, seconds, Path(where) / f"{rig}.mcap")
        off = lockstep_unlogged(rig, seconds)
        out[rig] = {
            "cpu_x": on.cpu_speed_x, "wall_x": on.speed_x,
            "cpu_x_unlogged": off.cpu_speed_x,
            "compute_median_us": on.compute_median_us, "compute_p99_us": on.compute_p99_us,
            "mcap_kBps": on.mcap_bytes / on.sim_s / 1e3,
        }
print(json.dumps(out))
"""


def _env(tree: Path) -> dict[str, str]:
    env = installed_env(str(tree))
    env.setdefault("HIL_CACHE_DIR", str(Path(tempfile.gettempdir()) / "hil-bench-cache"))
    return env


def measure(tree: Path, seconds: float, tmp: Path) -> dict[str, float]:
    """One round's figures for ``tree``, flattened to ``rig.figure`` keys."""
    env = _env(tree)
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(TOOLS), str(seconds)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        cwd=tmp,
    )
    data = json.loads(proc.stdout.strip().splitlines()[-1])
    if Path(data["hil"]) != tree.resolve():
        raise SystemExit(f"{tree}: the child imported hil from {data['hil']}")
    flat = {
        f"{rig}.{key}": value for rig in ("single", "double") for key, value in data[rig].items()
    }
    log = tmp / "whole.mcap"
    cmd = [sys.executable, "-m", "hil.cli", "run", "--lockstep", "--duration", "30"]
    c0, t0 = child_cpu_s(), time.monotonic()
    subprocess.run(
        [*cmd, "--no-live", "--log", str(log)], env=env, capture_output=True, check=True, cwd=tmp
    )
    flat["whole_30s_run.wall_s"] = time.monotonic() - t0
    flat["whole_30s_run.cpu_s"] = child_cpu_s() - c0
    return flat


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trees", nargs="+", type=Path, help="source trees; the first is the baseline")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default 5)")
    ap.add_argument("--lockstep-seconds", type=float, default=10.0, help="simulated s per run")
    args = ap.parse_args(argv)
    if args.rounds < 1 or not args.lockstep_seconds > 0:
        ap.error("--rounds must be >= 1 and --lockstep-seconds > 0")
    for tree in args.trees:
        if not (tree / "hil" / "__init__.py").is_file():
            ap.error(f"{tree} is not a hil source tree")
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    results: dict[Path, list[dict[str, float]]] = {tree: [] for tree in args.trees}
    with tempfile.TemporaryDirectory() as where:
        for tree in args.trees:  # warm-up: bytecode cache and design cache of each tree
            measure(tree, 0.05, Path(where))
        for i in range(args.rounds):
            for tree in args.trees:
                results[tree].append(measure(tree, args.lockstep_seconds, Path(where)))
            print(f"round {i + 1}/{args.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
    keys = list(results[args.trees[0]][0])
    base = args.trees[0]
    print()
    print("| figure | " + " | ".join(str(t) for t in args.trees) + " |")
    print("|---|" + "---|" * len(args.trees))
    for key in keys:
        cells = []
        ref = statistics.median(r[key] for r in results[base])
        for tree in args.trees:
            value = statistics.median(r[key] for r in results[tree])
            ratio = f" ({value / ref:.2f}×)" if tree != base and ref else ""
            cells.append(f"{value:.3g}{ratio}")
        print(f"| {key} | " + " | ".join(cells) + " |")
    print()
    print(
        f"{args.rounds} rounds, {args.lockstep_seconds:g} s simulated per lockstep run; "
        f"medians; load {os.getloadavg()[0]:.2f} at the end"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Issue #13's and #24's figures for several source trees side by side, in interleaved rounds.

    python tools/bench_compare.py TREE [TREE ...] [--rounds 5] [--lockstep-seconds 10]
        [--whole-seconds 30]

Each round runs, for every tree in turn (a fresh process each, ``PYTHONPATH=TREE``, with
the bytecode cache as an installed hil has it), two kinds of measurement:

* **through the CLI** (``cli.*``, every tree: ``hil run`` is the interface every version
  has): ``hil run --lockstep --rig RIG --duration W --no-live --log FILE`` for each rig,
  and the same run of 10 cycles. The ``W`` s run's wall and CPU seconds (for the single
  rig: the issue's whole ``hil run --lockstep --duration 30``); the loop's speed per CPU
  second with start-up taken off, ``(W - 0.05) / (CPU(W) - CPU(0.05))``; the MCAP bytes
  per second of run; the compute median the run's summary prints, where it prints one.
* **in process** (``single.*``, ``double.*``: trees that have the interfaces of
  ``tools/bench_runs.py``, else "n/a" and the reason once): the measurements of
  ``tools/bench.py``'s lockstep part (their code): a logged lockstep ``run_once`` of each
  rig, simulated seconds per CPU second of the process (and per wall second), compute
  median / p99, MCAP bytes per second of run; the same run with logging off.
* **imports** (``imports.*``, every tree): a 1-cycle ``hil run --lockstep`` under
  ``python -X importtime``, each module's own time summed by top-level package (the
  packages of :data:`IMPORT_PACKAGES`) and in all.

Every child masks the import hook of an editable install (that of the checkout this tool
is installed from), so that a module a tree lacks fails the measurement instead of being
taken from another tree; each child checks where ``hil`` came from.

The trees take turns within each round, so a change of the machine's load falls on all
of them; the table gives each figure's median over the rounds and its ratio to the first
tree's, and beside it the median and range of the ratios taken within each round (a drift
of the machine's speed over the rounds cancels in those). Prints only. The first tree is
the baseline: e.g. ``git worktree add --detach /tmp/old COMMIT`` (or a ``git archive`` of
it), then the checkout with the change.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
RIGS = ("single", "double")
SHORT_S = 0.05  # the 10-cycle run whose CPU time is taken off (start-up and shut-down)

# Every child starts with this: without the editable install's finder (it comes after the
# path finder, so it answers only for what PYTHONPATH's tree lacks: the checkout the tool
# is installed from would fill the gaps of an older tree with its own modules).
_PRELUDE = r"""
import sys
from pathlib import Path
def _not_editable(hook):
    return not getattr(hook, "__module__", "").startswith("__editable__")
sys.meta_path[:] = [f for f in sys.meta_path if _not_editable(type(f)) and _not_editable(f)]
sys.path_hooks[:] = [h for h in sys.path_hooks if _not_editable(h)]
sys.path_importer_cache.clear()
TREE = Path(sys.argv[1]).resolve()
def _check_tree():
    import hil
    got = Path(hil.__file__).resolve().parents[1]
    if got != TREE:
        sys.exit(f"hil came from {got}, not {TREE}")
"""

_CLI = (
    _PRELUDE
    + r"""
import runpy
_check_tree()
sys.argv = ["hil", *sys.argv[2:]]
runpy.run_module("hil.cli", run_name="__main__", alter_sys=True)
"""
)

_IN_PROCESS = (
    _PRELUDE
    + r"""
import json, tempfile
_check_tree()
try:
    sys.path.insert(0, sys.argv[2])  # this tool's bench_runs; hil comes from PYTHONPATH
    from bench_runs import lockstep_logged, lockstep_unlogged
except Exception as err:  # an older tree without these interfaces
    print(json.dumps({"error": f"{type(err).__name__}: {err}"}))
    sys.exit(0)
seconds = float(sys.argv[3])
out = {}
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
)

#: The compute median in a run's printed summary (a rich table), where it has one.
_COMPUTE = re.compile(r"compute median / p99\D*?([0-9.]+) / ([0-9.]+)")


def child_cpu_s() -> float:
    """CPU seconds (user + system) of the child processes waited for so far."""
    usage = os.times()
    return usage.children_user + usage.children_system


def _env(tree: Path) -> dict[str, str]:
    # The bytecode cache as an installed hil has it (tools/bench_runs.installed_env).
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(tree)
    env.setdefault("HIL_CACHE_DIR", str(Path(tempfile.gettempdir()) / "hil-bench-cache"))
    return env


def _run(tree: Path, args: list[str], tmp: Path) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        [sys.executable, "-c", _CLI, str(tree), *args],
        env=_env(tree),
        capture_output=True,
        text=True,
        cwd=tmp,
    )
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"{tree}: hil {' '.join(args)} failed ({proc.returncode}): {tail}")
    return proc


def cli_run(tree: Path, rig: str, seconds: float, tmp: Path) -> tuple[float, float, int, str]:
    """``hil run --lockstep`` of ``tree``: wall s, CPU s, log bytes, printed output."""
    log = tmp / f"cli-{rig}.mcap"
    log.unlink(missing_ok=True)
    args = ["run", "--lockstep", "--rig", rig, "--duration", f"{seconds:g}", "--no-live"]
    c0, t0 = child_cpu_s(), time.monotonic()
    proc = _run(tree, [*args, "--log", str(log)], tmp)
    wall, cpu = time.monotonic() - t0, child_cpu_s() - c0
    return wall, cpu, log.stat().st_size, proc.stdout + proc.stderr


#: The packages whose imports are given one by one (each module's own time summed by
#: top-level package, ``python -X importtime``); the rest is in the total.
IMPORT_PACKAGES = (
    "numpy",
    "hil",
    "can",
    "asyncio",
    "mcap",
    "rich",
    "sim_backend",
    "firmware_protocol",
    "drivers",
    "foxglove",
    "click",
)
_ONE_CYCLE = ("run", "--lockstep", "--duration", "0.005", "--no-live", "--log")
_IMPORT_LINE = re.compile(r"import time:\s+(\d+) \|\s+(\d+) \|( *)(\S+)")


def imports(tree: Path, tmp: Path) -> dict[str, float]:
    """The imports of a 1-cycle ``hil run --lockstep`` of ``tree`` by package, ms."""
    log = tmp / "imports.mcap"
    log.unlink(missing_ok=True)
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", _CLI, str(tree), *_ONE_CYCLE, str(log)],
        env=_env(tree),
        capture_output=True,
        text=True,
        cwd=tmp,
    )
    if proc.returncode != 0:
        raise SystemExit(f"{tree}: the import measurement failed ({proc.returncode})")
    by_package: dict[str, float] = dict.fromkeys(IMPORT_PACKAGES, 0.0)
    total = 0.0
    for line in proc.stderr.splitlines():
        m = _IMPORT_LINE.match(line)
        if m:
            own_ms = int(m.group(1)) / 1000.0
            total += own_ms
            top = m.group(4).split(".")[0]
            if top in by_package:
                by_package[top] += own_ms
    out = {f"imports.{name}_ms": ms for name, ms in by_package.items()}
    out["imports.total_ms"] = total
    return out


def measure(
    tree: Path, seconds: float, whole_s: float, tmp: Path, notes: dict[Path, str]
) -> dict[str, float]:
    """One round's figures for ``tree``, flattened to ``group.figure`` keys (NaN: n/a)."""
    flat: dict[str, float] = {}
    proc = subprocess.run(
        [sys.executable, "-c", _IN_PROCESS, str(tree), str(TOOLS), str(seconds)],
        env=_env(tree),
        capture_output=True,
        text=True,
        cwd=tmp,
    )
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"{tree}: the in-process measurement failed: {tail}")
    data = json.loads(proc.stdout.strip().splitlines()[-1])
    if "error" in data:
        notes[tree] = f"in-process figures n/a ({data['error']})"
    for rig in RIGS:
        for key in ("cpu_x", "wall_x", "cpu_x_unlogged", "compute_median_us", "compute_p99_us"):
            flat[f"{rig}.{key}"] = data.get(rig, {}).get(key, float("nan"))
        flat[f"{rig}.mcap_kBps"] = data.get(rig, {}).get("mcap_kBps", float("nan"))
    for rig in RIGS:
        wall, cpu, size, text = cli_run(tree, rig, whole_s, tmp)
        _w, cpu_short, _s, _t = cli_run(tree, rig, SHORT_S, tmp)
        flat[f"cli.{rig}.whole_{whole_s:g}s.wall_s"] = wall
        flat[f"cli.{rig}.whole_{whole_s:g}s.cpu_s"] = cpu
        loop_cpu = cpu - cpu_short
        flat[f"cli.{rig}.loop_cpu_x"] = (whole_s - SHORT_S) / loop_cpu if loop_cpu > 0 else 0.0
        flat[f"cli.{rig}.mcap_kBps"] = size / whole_s / 1e3
        match = _COMPUTE.search(text)
        flat[f"cli.{rig}.compute_median_us"] = float(match.group(1)) if match else float("nan")
    flat.update(imports(tree, tmp))
    return flat


def _cell(value: float, ref: float, is_base: bool, per_round: list[float]) -> str:
    """A tree's median, its ratio to the baseline's median and, where there are several
    rounds, the median and range of the ratios taken within each round (the trees of one
    round ran minutes apart, so a drift of the machine's speed cancels in them)."""
    if value != value:  # NaN
        return "n/a"
    if is_base or not (ref == ref and ref):
        return f"{value:.3g}"
    paired = sorted(r for r in per_round if r == r)
    if len(paired) < 2:
        return f"{value:.3g} ({value / ref:.2f}×)"
    spread = f"{statistics.median(paired):.2f}× in {paired[0]:.2f}–{paired[-1]:.2f}"
    return f"{value:.3g} ({value / ref:.2f}×; per round {spread})"


def _round_ratios(
    mine: list[dict[str, float]], base: list[dict[str, float]], key: str
) -> list[float]:
    return [m[key] / b[key] if b[key] else float("nan") for m, b in zip(mine, base, strict=True)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trees", nargs="+", type=Path, help="source trees; the first is the baseline")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default 5)")
    ap.add_argument(
        "--lockstep-seconds", type=float, default=10.0, help="simulated s per in-process run"
    )
    ap.add_argument(
        "--whole-seconds", type=float, default=30.0, help="simulated s of the CLI runs (30)"
    )
    args = ap.parse_args(argv)
    if args.rounds < 1 or not args.lockstep_seconds > 0 or not args.whole_seconds > SHORT_S:
        ap.error("--rounds must be >= 1, --lockstep-seconds > 0, --whole-seconds > 0.05")
    for tree in args.trees:
        if not (tree / "hil" / "__init__.py").is_file():
            ap.error(f"{tree} is not a hil source tree")
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load {os.getloadavg()}")
    results: dict[Path, list[dict[str, float]]] = {tree: [] for tree in args.trees}
    notes: dict[Path, str] = {}
    with tempfile.TemporaryDirectory() as where:
        for tree in args.trees:  # warm-up: bytecode cache and design cache of each tree
            measure(tree, 0.05, 0.1, Path(where), notes)
        for i in range(args.rounds):
            for tree in args.trees:
                results[tree].append(
                    measure(tree, args.lockstep_seconds, args.whole_seconds, Path(where), notes)
                )
            print(f"round {i + 1}/{args.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
    keys = list(results[args.trees[0]][0])
    base = args.trees[0]
    print()
    for tree, note in notes.items():
        print(f"{tree}: {note}")
    print("| figure | " + " | ".join(str(t) for t in args.trees) + " |")
    print("|---|" + "---|" * len(args.trees))
    for key in keys:
        ref = statistics.median(r[key] for r in results[base])
        cells = [
            _cell(
                statistics.median(r[key] for r in results[tree]),
                ref,
                tree == base,
                _round_ratios(results[tree], results[base], key),
            )
            for tree in args.trees
        ]
        print(f"| {key} | " + " | ".join(cells) + " |")
    print()
    print(
        f"{args.rounds} rounds; in process {args.lockstep_seconds:g} s simulated per lockstep "
        f"run, through the CLI {args.whole_seconds:g} s; medians (ratio of the medians; per "
        f"round: the median and range of each round's ratio); load {os.getloadavg()} at the end"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

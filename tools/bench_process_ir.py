"""Instructions of a whole ``hil run --lockstep`` process, counted by valgrind: start-up
(a 1-cycle run) and the issue's whole 30 s run, for several trees side by side.

    python tools/bench_process_ir.py TREE [TREE ...] [--rig single] [--duration 0.005 30]
        [--jobs 2]

The CPU seconds of a run move by tens of per cent within minutes on a shared VM
(docs/benchmark.md, "Machine"); the instructions it executes (``Ir``, the whole process
under ``valgrind --tool=callgrind``) do not. Each tree runs through the CLI as
``tools/bench_compare.py`` runs it (``PYTHONPATH=TREE``, the editable install's import
hook masked, the bytecode cache written by one run without valgrind first), with
``PYTHONHASHSEED=0`` and one BLAS/OpenMP thread; ``git`` (the run's revision) is a child
process and is not counted. Prints the Ir of each run and its ratio to the first tree's.
Needs ``valgrind`` on PATH.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))

from bench_compare import _CLI, _env  # noqa: E402  (the same child and environment)

_COLLECTED = re.compile(r"Collected : (\d+)")


def _args(rig: str, duration_s: float, log: Path) -> list[str]:
    run = ["run", "--lockstep", "--rig", rig, "--duration", f"{duration_s:g}", "--no-live"]
    return [*run, "--log", str(log)]


def count(tree: Path, rig: str, duration_s: float, valgrind: bool = True) -> int:
    """Ir of one ``hil run`` process (0 without valgrind: the warm-up run)."""
    env = _env(tree)
    env.update(PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env["MKL_NUM_THREADS"] = "1"
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-c", _CLI, str(tree), *_args(rig, duration_s, Path(tmp) / "r.mcap")]
        if valgrind:
            cmd = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={tmp}/cg.out", *cmd]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tmp, check=False)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"{tree}: hil run {duration_s:g} s failed ({proc.returncode}): {tail}")
    if not valgrind:
        return 0
    found = _COLLECTED.findall(proc.stderr)
    if not found:
        raise SystemExit(f"{tree}: no count in valgrind's output")
    return int(found[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trees", nargs="+", type=Path)
    ap.add_argument("--rig", default="single")
    ap.add_argument("--duration", nargs="+", type=float, default=[0.005, 30.0])
    ap.add_argument("--jobs", type=int, default=2, help="valgrind processes at once")
    args = ap.parse_args(argv)
    if shutil.which("valgrind") is None:
        print("valgrind is not on PATH", file=sys.stderr)
        return 2
    trees = [t.resolve() for t in args.trees]
    for tree in trees:
        count(tree, args.rig, 0.005, valgrind=False)  # the bytecode cache
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        jobs = [(tree, d) for tree in trees for d in args.duration]
        futures = {(tree, d): pool.submit(count, tree, args.rig, d) for tree, d in jobs}
        ir = {key: f.result() for key, f in futures.items()}
    print(f"Ir of a whole 'hil run --lockstep --rig {args.rig}' process (M = 10^6)")
    print("| tree | " + " | ".join(f"--duration {d:g}" for d in args.duration) + " |")
    print("|---|" + "---|" * len(args.duration))
    for tree in trees:
        cells = [
            f"{ir[tree, d] / 1e6:,.1f} M ({ir[tree, d] / ir[trees[0], d]:.3f}x)"
            for d in args.duration
        ]
        print(f"| {tree} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""What the first lockstep run of a process costs beyond the next ones, counted by valgrind.

    python tools/bench_first_run.py TREE [TREE ...] [--rig single] [--jobs 2] [--seconds 0.005]

``tools/bench_compare.py``'s in-process figures (``single.cpu_x``, ``double.cpu_x``) time
the first logged ``run_once`` of a fresh process, so whatever that run imports or builds
for the first time (the simulated card's modules, the compiled library's handle, caches
filled on first use) counts in its speed. This tool separates it. Each tree runs three
processes under ``valgrind --tool=callgrind`` (``PYTHONPATH=TREE``, the child of
``bench_compare``, ``PYTHONHASHSEED=0``): ``tools/bench_runs.py`` imported and then 0, 1
and 2 logged ``lockstep_logged`` runs of ``--seconds`` each (one cycle by default; 10 s
is the very run whose CPU time ``single.cpu_x`` is). It prints, in instructions (``Ir``):

* ``first``: the first run (1 run less 0 runs),
* ``again``: a later run (2 runs less 1), the per-run set-up a campaign pays each time,
* ``first_extra``: their difference, the first run's one-off cost.

Needs ``valgrind`` on PATH. Prints only.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))

from bench_compare import _PRELUDE, _env  # noqa: E402  (the same child and environment)

_CHILD = (
    _PRELUDE
    + r"""
import tempfile
_check_tree()
sys.path.insert(0, sys.argv[2])
from bench_runs import lockstep_logged
rig, runs, seconds = sys.argv[3], int(sys.argv[4]), float(sys.argv[5])
with tempfile.TemporaryDirectory() as where:
    for i in range(runs):
        lockstep_logged(rig, seconds, Path(where) / f"{i}.mcap")
"""
)
_COLLECTED = re.compile(r"Collected : (\d+)")


def _child(tree: Path, rig: str, runs: int, valgrind: list[str], seconds: float = 0.005) -> str:
    env = _env(tree)
    env.update(PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as cwd:
        proc = subprocess.run(
            [
                *valgrind,
                sys.executable,
                "-c",
                _CHILD,
                str(tree),
                str(TOOLS),
                rig,
                str(runs),
                str(seconds),
            ],
            env=env,
            cwd=cwd,
            capture_output=True,
            text=True,
            check=False,
        )
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        raise RuntimeError(f"{tree} {rig} {runs} runs failed ({proc.returncode}):\n{tail}")
    return proc.stderr


def count(tree: Path, rig: str, runs: int, seconds: float = 0.005) -> int:
    """The instructions of one process (bench_runs imported, ``runs`` logged runs of
    ``seconds`` simulated s each)."""
    with tempfile.TemporaryDirectory() as out:
        stderr = _child(
            tree,
            rig,
            runs,
            ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}/cg.out"],
            seconds,
        )
    found = _COLLECTED.findall(stderr)
    if not found:
        raise RuntimeError(f"{tree} {rig} {runs} runs: no count in valgrind's output")
    return int(found[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trees", nargs="+", type=Path, help="source trees; the first is the baseline")
    ap.add_argument("--rig", default="single", choices=("single", "double"))
    ap.add_argument("--jobs", type=int, default=2, help="valgrind processes at once")
    ap.add_argument(
        "--seconds",
        type=float,
        default=0.005,
        help="simulated s of each run (default 0.005, one cycle; 10: single.cpu_x's run)",
    )
    args = ap.parse_args(argv)
    for tree in args.trees:
        if not (tree / "hil" / "__init__.py").is_file():
            ap.error(f"{tree} is not a hil source tree")
        _child(tree, args.rig, 2, [], 0.005)  # the bytecode cache and design cache written first
    jobs = [(tree, runs) for tree in args.trees for runs in (0, 1, 2)]
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        counts = dict(
            zip(
                jobs,
                pool.map(lambda j: count(j[0], args.rig, j[1], args.seconds), jobs),
                strict=True,
            )
        )
    base = args.trees[0]
    figures: dict[Path, dict[str, int]] = {}
    for tree in args.trees:
        first = counts[(tree, 1)] - counts[(tree, 0)]
        again = counts[(tree, 2)] - counts[(tree, 1)]
        figures[tree] = {"first": first, "again": again, "first_extra": first - again}
    what = "1-cycle" if args.seconds == 0.005 else f"{args.seconds:g} s"
    print(f"| Ir, {args.rig} rig, {what} logged run | " + " | ".join(map(str, args.trees)) + " |")
    print("|---|" + "---|" * len(args.trees))
    for key in ("first", "again", "first_extra"):
        ref = figures[base][key]
        cells = [
            f"{figures[t][key] / 1e6:.2f} M"
            + (f" ({figures[t][key] / ref:.2f}×)" if t != base and ref else "")
            for t in args.trees
        ]
        print(f"| {key} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

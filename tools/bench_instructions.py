"""Instructions a lockstep cycle costs, logged and with logging off, counted by valgrind.

    python tools/bench_instructions.py TREE [TREE ...] [--rig single double]
        [--short-s 1] [--long-s 3] [--jobs 2] [--top N] [--keep DIR]

On a shared VM the CPU time of a cycle moves by tens of per cent within minutes
(docs/benchmark.md, "Instructions a cycle"); the instructions it executes do not. For each
tree (``PYTHONPATH=TREE``, the editable install's import hook masked as in
``tools/bench_compare.py``), each rig and each mode this runs one process under
``valgrind --tool=callgrind`` per duration and takes the whole process's instruction count
(``Ir``): a ``run_once`` of ``--long-s`` less one of ``--short-s``, over the cycles between,
is what one cycle costs, start-up, imports and shut-down cancelled out. In each process a
0.2 s run comes first (lazy imports, the compiled sim's load, first-call caches), then
``gc.freeze()``, then the measured run.

Modes:

* ``logged``: ``hil run``'s logging: ``run_once`` with an :class:`McapRecorder` (the
  default compression and chunk size), the 3D scene attached, the raw frames, the
  simulated truth and the sim's events; the flush policy off (``flush_interval_s=1e9``: a
  flush every 0.25 s of *wall* time would fall on other cycles in every process; chunks
  are still closed at the chunk size);
* ``off``: the same ``run_once`` into a recorder that keeps no topic (``topics`` empty: no
  payload built, no frames collected, no truth looked up) and drops what it is given.

Deterministic settings: ``PYTHONHASHSEED=0``, one BLAS/OpenMP thread (their spinning
made the counts scatter by ±70 k), the bytecode cache on (written by a short run of each
mode without valgrind first). The wall-clock fields of a
logged run (``/timing``, each frame's ``t``) still differ between processes: their
digits move a count by a few hundred Ir a cycle.

``--top N`` also prints the N functions whose own instructions a cycle (long less short,
by ``callgrind_annotate``) are the most, for the last tree's logged and off runs and
their difference. Prints only; needs ``valgrind`` on PATH.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))

from bench_compare import _PRELUDE  # noqa: E402  (the same masking of the editable hook)

MODES = ("off", "logged")
PERIOD_S = 0.005
WARM_UP_S = 0.2

_CHILD = (
    _PRELUDE
    + r"""
import gc, tempfile
_check_tree()
from hil.run.runner import RunOptions, run_once
from hil.runlog.recording import McapRecorder
from hil.runlog.scene import RigGeometry, attach_scene
from hil.run.runner import configured_rig

rig_name, mode, seconds = sys.argv[2], sys.argv[3], float(sys.argv[4])
WARM_UP_S = float(sys.argv[5])


class Dropped:
    # A recorder that keeps no topic: the loop builds no payload for it.
    topics = frozenset()
    def write(self, topic, log_time_ns, payload): pass
    def metadata(self, name, data): pass
    def __enter__(self): return self
    def __exit__(self, *exc): pass


def one(duration_s, where):
    opts = RunOptions(backend="vcan", rig=rig_name, lockstep=True, duration_s=duration_s)
    if mode == "logged":
        rec = McapRecorder(Path(where) / "run.mcap", flush_interval_s=1e9)
        attach_scene(rec, RigGeometry.of_rig(configured_rig(opts)))
    else:
        rec = Dropped()
    result = run_once(opts, recorder=rec, run_versions={}, git_rev="bench")
    if result.error is not None:
        sys.exit(f"the run failed: {result.error!r}")


with tempfile.TemporaryDirectory() as where:
    one(WARM_UP_S, where)
    gc.collect()
    gc.freeze()
    one(seconds, where)
"""
)

_COLLECTED = re.compile(r"Collected : (\d+)")


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.update(PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env["MKL_NUM_THREADS"] = "1"
    return env


def _child(tree: Path, rig: str, mode: str, seconds: float, valgrind: list[str]) -> str:
    env = _env()
    env["PYTHONPATH"] = str(tree)
    cmd = [
        *valgrind,
        sys.executable,
        "-c",
        _CHILD,
        str(tree),
        rig,
        mode,
        str(seconds),
        str(WARM_UP_S),
    ]
    proc = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        raise RuntimeError(f"{tree} {rig} {mode} {seconds} s failed ({proc.returncode}):\n{tail}")
    return proc.stderr


def prepare(tree: Path, rig: str, mode: str) -> None:
    """One short run without valgrind: the tree's bytecode cache written before the
    counted processes (two of them compiling the same module at once would count it in
    one and not the other)."""
    _child(tree, rig, mode, 0.05, [])


def count(tree: Path, rig: str, mode: str, seconds: float, out_file: str) -> int:
    """The instructions of one process (a run_once of ``seconds``) under callgrind."""
    stderr = _child(
        tree,
        rig,
        mode,
        seconds,
        ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out_file}"],
    )
    found = _COLLECTED.findall(stderr)
    if not found:
        raise RuntimeError(f"{tree} {rig} {mode} {seconds} s: no count in valgrind's output")
    return int(found[-1])


def by_function(out_file: str) -> collections.Counter[str]:
    """Own instructions by function of one callgrind output (callgrind_annotate)."""
    text = subprocess.run(
        ["callgrind_annotate", "--threshold=100", "--inclusive=no", out_file],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    counts: collections.Counter[str] = collections.Counter()
    for line in text.splitlines():
        m = re.match(r"^\s*([0-9,]+)\s+(?:\([^)]*\)\s+)?(.*)$", line)
        if not m or not m.group(2) or m.group(2).startswith("PROGRAM TOTALS"):
            continue
        name = re.sub(r"^/tmp/python-build[^:]*/", "", m.group(2))
        name = re.sub(r" \[.*\]$", "", name)
        counts[re.sub(r"'\d+", "", name)] += int(m.group(1).replace(",", ""))
    return counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trees", nargs="+", type=Path)
    ap.add_argument("--rig", nargs="+", default=["single", "double"])
    ap.add_argument("--mode", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--short-s", type=float, default=1.0)
    ap.add_argument("--long-s", type=float, default=3.0)
    ap.add_argument("--jobs", type=int, default=2, help="valgrind processes at once")
    ap.add_argument("--top", type=int, default=0, help="functions to list (last tree)")
    ap.add_argument("--keep", type=Path, help="keep the callgrind outputs in this folder")
    args = ap.parse_args(argv)
    if shutil.which("valgrind") is None:
        print("valgrind is not on PATH", file=sys.stderr)
        return 2
    cycles = round((args.long_s - args.short_s) / PERIOD_S)
    if cycles <= 0:
        ap.error("--long-s must be longer than --short-s")
    trees = [t.resolve() for t in args.trees]
    out_dir = Path(args.keep or tempfile.mkdtemp(prefix="bench-ir-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = [
        (i, tree, rig, mode, s)
        for i, tree in enumerate(trees)
        for rig in args.rig
        for mode in args.mode
        for s in (args.short_s, args.long_s)
    ]

    def out_file(i: int, rig: str, mode: str, s: float) -> str:
        return str(out_dir / f"cg.{i}.{rig}.{mode}.{s:g}.out")

    for tree in trees:
        for rig in args.rig:
            for mode in args.mode:
                prepare(tree, rig, mode)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {
            (i, rig, mode, s): pool.submit(count, tree, rig, mode, s, out_file(i, rig, mode, s))
            for i, tree, rig, mode, s in jobs
        }
        ir = {key: f.result() for key, f in futures.items()}
    per: dict[tuple[int, str, str], float] = {
        (i, rig, mode): (ir[i, rig, mode, args.long_s] - ir[i, rig, mode, args.short_s]) / cycles
        for i, _tree, rig, mode, _s in jobs
    }
    print(f"Ir a cycle ({args.long_s:g} s run less {args.short_s:g} s, {cycles} cycles)")
    print(f"| tree | rig | {' | '.join(args.mode)} | logging's cost |")
    print("|---|---|" + "---|" * (len(args.mode) + 1))
    for i, tree in enumerate(trees):
        for rig in args.rig:
            cells = [f"{per[i, rig, m]:,.0f}" for m in args.mode]
            cost = ""
            if set(MODES) <= set(args.mode):
                cost = f"{per[i, rig, 'logged'] - per[i, rig, 'off']:,.0f}"
            print(f"| {tree} | {rig} | {' | '.join(cells)} | {cost} |")
    if args.top:
        i = len(trees) - 1
        for rig in args.rig:
            funcs = {}
            for mode in args.mode:
                short = by_function(out_file(i, rig, mode, args.short_s))
                long = by_function(out_file(i, rig, mode, args.long_s))
                funcs[mode] = {k: (long[k] - short[k]) / cycles for k in set(short) | set(long)}
            if set(MODES) <= set(args.mode):
                on, off = funcs["logged"], funcs["off"]
                funcs["logged - off"] = {
                    k: on.get(k, 0) - off.get(k, 0) for k in set(on) | set(off)
                }
            for mode, f in funcs.items():
                print(f"\n{trees[i]} {rig} {mode}: own Ir a cycle, top {args.top}")
                for name, v in sorted(f.items(), key=lambda kv: -abs(kv[1]))[: args.top]:
                    print(f"{v:10,.0f}  {name}")
    if args.keep is None:
        shutil.rmtree(out_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

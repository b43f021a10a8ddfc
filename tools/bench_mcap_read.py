"""The run-log reader (hil/runlog/mcap_read.py) against an older version of it, side by side.

    python tools/bench_mcap_read.py [--baseline REV] [--duration 30] [--rounds 15] [--cuts 98]

Records a fresh lockstep run (``--duration`` s, the single preset, the PIDNNC; or reads
``--log FILE``), then:

1. reads it, and ``--cuts`` copies of it cut at evenly spaced bytes, with both readers
   (this tree's :func:`hil.runlog.mcap_read.read_run` and the one at git revision
   ``--baseline``, loaded from ``git show``) and checks that they give the same result:
   messages by topic, metadata, truncated, message count, last log time, profile (or the
   same error);
2. times ``read_run`` of the whole file and of the file cut at its middle, the two readers
   taking turns in each of ``--rounds`` rounds, in CPU seconds of this process (less
   moved by other processes on a shared machine than wall time); prints the median of
   each and the ratio.

Prints only; exit 1 if the readers disagree anywhere.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def _baseline(rev: str, tmp: Path) -> ModuleType:
    source = subprocess.run(
        ["git", "show", f"{rev}:hil/runlog/mcap_read.py"],
        cwd=REPO,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = tmp / "mcap_read_baseline.py"
    path.write_text(source, encoding="utf-8")
    spec = importlib.util.spec_from_file_location("mcap_read_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _outcome(read_run: Callable[[Path], Any], errors: tuple[type, ...], path: Path) -> Any:
    try:
        log = read_run(path)
    except errors as err:
        return ("error", str(err).split(": ", 1)[0])
    return (
        log.messages_by_topic,
        log.metadata,
        log.truncated,
        log.message_count,
        log.last_log_time_ns,
        log.profile,
    )


def main() -> None:
    """Parse the options, record the run, compare, time, print."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="main", help="git revision of the other reader")
    ap.add_argument("--log", type=Path, help="a run log to read instead of a fresh run")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--cuts", type=int, default=98)
    args = ap.parse_args()

    from hil.runlog import mcap_read as new

    with tempfile.TemporaryDirectory(prefix="hil-bench-read-") as tmp_name:
        tmp = Path(tmp_name)
        old = _baseline(args.baseline, tmp)
        if args.log is None:
            from hil.run.runner import RunOptions, run_once

            src = tmp / "run.mcap"
            res = run_once(
                RunOptions(backend="vcan", lockstep=True, duration_s=args.duration, log_path=src)
            )
            if res.error is not None:
                raise SystemExit(f"the run failed: {res.error}")
        else:
            src = args.log
        data = src.read_bytes()
        cut = tmp / "cut.mcap"
        half = tmp / "half.mcap"
        half.write_bytes(data[: len(data) // 2])

        errors = (new.RunLogError, old.RunLogError)
        disagree = 0
        points = sorted({len(data) * i // (args.cuts + 1) for i in range(1, args.cuts + 1)})
        for n in [*points, len(data)]:
            cut.write_bytes(data[:n])
            a = _outcome(old.read_run, errors, cut)
            b = _outcome(new.read_run, errors, cut)
            if a != b:
                disagree += 1
                print(f"cut at byte {n}: the readers disagree")
        print(
            f"{src.name}: {len(data)} bytes, {new.read_run(src).message_count} messages; "
            f"{len(points)} cut points and the whole file: "
            + ("the same result from both readers" if disagree == 0 else f"{disagree} differ")
        )

        times: dict[tuple[str, str], list[float]] = {}
        readers = (("baseline", old.read_run), ("this tree", new.read_run))
        for _ in range(args.rounds):
            for file_name, path in (("whole", src), ("cut at half", half)):
                for name, read_run in readers:
                    t0 = time.process_time()
                    read_run(path)
                    times.setdefault((file_name, name), []).append(time.process_time() - t0)
        print(
            f"read_run, CPU time, median of {args.rounds} interleaved rounds "
            f"(baseline {args.baseline}):"
        )
        for file_name in ("whole", "cut at half"):
            base = statistics.median(times[(file_name, "baseline")])
            mine = statistics.median(times[(file_name, "this tree")])
            print(
                f"  {file_name:12s} baseline {base * 1e3:8.1f} ms   this tree {mine * 1e3:8.1f} ms"
                f"   baseline / this tree = {base / mine:.2f}"
            )
        if disagree:
            raise SystemExit(1)


if __name__ == "__main__":
    main()

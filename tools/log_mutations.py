"""How a run log reads back after random byte mutations: corrupt, truncated, unchanged,
or changed (a complete log whose content differs: what must never happen).

    python tools/log_mutations.py [--mutations 2400] [--seed 7] [--duration 2.0]

Records a fresh lockstep run (``--duration`` s, the single preset, the PIDNNC), then
reads ``--mutations`` copies of it, each with 1 to 3 bytes replaced or bit-flipped at
random places, with :func:`hil.runlog.mcap_read.read_run`, and counts the outcomes. The
suite's bounded fuzzer is ``tests/hil/runlog/test_log_integrity.py``.
"""

from __future__ import annotations

import argparse
import random
import tempfile
from pathlib import Path

from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import RunLog, RunLogError, read_run


def _content(runlog: RunLog) -> tuple[object, ...]:
    return (runlog.messages_by_topic, runlog.metadata, runlog.profile)


def main() -> None:
    """Parse the options, record the run, mutate it, print the counts."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mutations", type=int, default=2400)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--duration", type=float, default=2.0)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="hil-mutations-") as tmp:
        src = Path(tmp) / "run.mcap"
        res = run_once(
            RunOptions(backend="vcan", lockstep=True, duration_s=args.duration, log_path=src)
        )
        if res.error is not None:
            raise SystemExit(f"the run failed: {res.error}")
        data = src.read_bytes()
        reference = _content(read_run(src))
        counts = {"corrupt": 0, "truncated": 0, "unchanged": 0, "changed": 0}
        path = Path(tmp) / "mutated.mcap"
        for _ in range(args.mutations):
            bad = bytearray(data)
            for _ in range(rng.choice([1, 1, 2, 3])):
                j = rng.randrange(len(bad))
                bad[j] = (
                    rng.randrange(256) if rng.random() < 0.5 else bad[j] ^ (1 << rng.randrange(8))
                )
            path.write_bytes(bytes(bad))
            try:
                runlog = read_run(path)
            except RunLogError:
                counts["corrupt"] += 1
                continue
            if runlog.truncated:
                counts["truncated"] += 1
            elif _content(runlog) == reference:
                counts["unchanged"] += 1
            else:
                counts["changed"] += 1
    print(f"{args.mutations} mutations of a {len(data):,}-byte log ({args.duration:g} s run):")
    for name, n in counts.items():
        print(f"  {name:10} {n:5}")


if __name__ == "__main__":
    main()

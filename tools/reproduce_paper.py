#!/usr/bin/env python3
"""Reproduce the paper's experiments (Fig. 3, Fig. 6) in the lockstep sim and write the pages.

Usage (from the repository root)::

    python tools/reproduce_paper.py                 # full, into runs/paper/
    python tools/reproduce_paper.py --out docs      # regenerate the committed pages:
                                                    # docs/paper-reproduction.md,
                                                    # docs/paper-gains.md, docs/figures/*.png
    python tools/reproduce_paper.py --check docs    # into runs/paper/, then exit 1 if a
                                                    # page differs from docs/ (CI)
    python tools/reproduce_paper.py --quick --out /tmp/paper   # short runs (pipeline check)
    python tools/reproduce_paper.py --runs-dir runs/paper/runs # keep the MCAP files

The same as ``hil experiment paper`` (which has the progress bar). The MCAP files of the
runs (about 11 MB per 30 s run) go to a temporary directory that is deleted at the end
unless ``--runs-dir`` is given. The logic lives in :mod:`hil.campaigns.experiments`; this
script only parses arguments and reports.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hil.campaigns.experiments import (  # noqa: E402
    RunProgress,
    compare_pages,
    run_paper_experiments,
)
from hil.errors import HilError  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, run the experiments, print where the results are."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("runs") / "paper",
        help="where the pages go (default runs/paper; docs regenerates the committed ones)",
    )
    parser.add_argument(
        "--check", type=Path, default=None, help="compare the pages with this directory's"
    )
    parser.add_argument("--quick", action="store_true", help="short runs (tests, smoke check)")
    parser.add_argument(
        "--runs-dir", type=Path, default=None, help="keep the MCAP files here (default: temp)"
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no line per run")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    def progress(p: RunProgress) -> None:
        if not args.quiet:
            print(p, flush=True)

    t0 = time.monotonic()
    try:
        if args.runs_dir is not None:
            report = run_paper_experiments(
                args.out, args.quick, runs_dir=args.runs_dir, progress=progress
            )
        else:
            with tempfile.TemporaryDirectory(prefix="hil-paper-runs-") as tmp:
                report = run_paper_experiments(
                    args.out, args.quick, runs_dir=Path(tmp), progress=progress
                )
    except HilError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"wrote {report}, {args.out / 'paper-gains.md'} and {args.out / 'figures'}/")
    print(
        f"run time {time.monotonic() - t0:.0f} s on {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.1f} at the end"
    )
    if args.check is not None:
        diffs = compare_pages(args.out, args.check)
        if diffs:
            sys.stdout.write("".join(diffs))
            return 1
        print(f"the pages are the same as in {args.check}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

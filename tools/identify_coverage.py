#!/usr/bin/env python3
"""How often ``hil identify``'s 95 % intervals cover the true values (docs/lab.md,
"hil identify").

    python tools/identify_coverage.py [--kind single] [--runs 20] [--noise 2.0]

Each run: the test rig of ``tests/hil/identify/rigs.py`` (a ``[plant]`` up to 30 % off
the preset, ``[model]`` = the preset) with ``[sim] encoder_noise_counts = --noise``, the
two experiments in lockstep on the simulated rig with the run's seed (``--first``,
``--first`` + 1, ...), the fit; then, for every estimate reported with an interval,
whether it holds the true plant's value (an interval without a true value to check is an
error). Prints one line per run (each estimate's error in standard deviations,
``z = (estimate - true) / sd``, a ✗ where it is not covered) and the coverage per
estimate; writes nothing. ``--kind K --combine LOG ...`` instead reads the saved outputs of
several invocations (a campaign run in parts side by side) and prints the combined
coverage of their runs.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.identify.estimate import identify_model
from hil.identify.excitation import Chirp
from hil.identify.experiment import run_experiments
from hil.identify.fit import Z95
from hil.identify.setup import model_space, sim_operator
from hil.rig.config import load_rig
from tests.hil.identify.rigs import perturbed_rig, true_values

ROOT = Path(__file__).resolve().parents[1]


def combine(kind: str, paths: list[str]) -> None:
    """The combined coverage of saved outputs, from their per-run lines (an invocation
    stopped early has no summary; its ``z`` are rounded to 0.1)."""
    hits: dict[str, int] = {}
    zs: dict[str, list[float]] = {}
    seeds: list[int] = []
    for path in paths:
        for ln in Path(path).read_text(encoding="utf-8").splitlines():
            if not ln.startswith("seed "):
                continue
            _, seed, rest = ln.split(maxsplit=2)
            seeds.append(int(seed))
            for cell in rest.split("  "):
                key, z, *miss = cell.split()
                zs.setdefault(key, []).append(float(z))
                hits[key] = hits.get(key, 0) + (not miss)
    if len(set(seeds)) != len(seeds):
        raise SystemExit("a seed is in two of the outputs")
    with tempfile.TemporaryDirectory() as tmp:
        true = true_values(perturbed_rig(kind, Path(tmp) / "rig.toml"))
    print(f"{kind} rig, {len(seeds)} runs, seeds {', '.join(map(str, sorted(seeds)))}:")
    print(f"  {'estimate':34s} {'true':>11s} {'covered':>12s} {'rms z':>6s}")
    for key, z in zs.items():
        name = key if key in true else f"links.{key}"
        n = len(z)
        rms = (sum(v * v for v in z) / n) ** 0.5
        print(
            f"  {name:34s} {true[name]:11.5g} {hits[key]:3d}/{n} {100 * hits[key] / n:4.0f} % "
            f"{rms:6.2f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", choices=("single", "double"), default="single")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--first", type=int, default=0, help="the first run's seed")
    ap.add_argument("--noise", type=float, default=2.0, help="encoder noise σ, counts")
    ap.add_argument("--combine", nargs="+", metavar="LOG", help="combine saved outputs")
    args = ap.parse_args()
    if args.combine:
        combine(args.kind, args.combine)
        return
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {commit or '?'}")
    covered: dict[str, int] = {}
    zs: dict[str, list[float]] = {}
    inflation: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rig.toml"
        true = true_values(perturbed_rig(args.kind, path, noise_counts=args.noise))
        rig = load_rig(str(path))
        u_max = rig.safety.u_max_mps2
        chirp = Chirp(accel_mps2=0.3 * u_max, u_limit_mps2=u_max)
        for seed in range(args.first, args.first + args.runs):
            exps = run_experiments(
                "vcan",
                rig,
                chirp=chirp,
                lockstep=True,
                seed=seed,
                sim_options={"operator": sim_operator(("swing=1.5",))},
            )
            ident = identify_model(model_space(rig), exps.swing, exps.excitation)
            if ident.final.covariance is not None:
                inflation.append(float(ident.final.covariance.inflation.max()))
            line = [f"seed {seed:2d}"]
            for key, e in ident.estimates.items():
                if not e.has_interval:
                    continue
                if key not in true:
                    raise SystemExit(f"{key} has an interval but no true value to check")
                ok = e.covers(true[key])
                covered[key] = covered.get(key, 0) + ok
                sd = (e.high - e.low) / (2 * Z95)
                z = (e.value - true[key]) / sd if sd > 0 else float("inf")
                zs.setdefault(key, []).append(z)
                line.append(f"{key.removeprefix('links.')} {z:+.1f}{'' if ok else ' ✗'}")
            print("  ".join(line), flush=True)
    print(f"{args.kind} rig, encoder noise σ = {args.noise:g} counts, {args.runs} runs:")
    print(f"  {'estimate':34s} {'true':>11s} {'covered':>12s} {'rms z':>6s}")
    for key, n in covered.items():
        share = 100 * n / args.runs
        rms = (sum(z * z for z in zs[key]) / len(zs[key])) ** 0.5
        print(f"  {key:34s} {true[key]:11.5g} {n:3d}/{args.runs} {share:4.0f} % {rms:6.2f}")
    if inflation:
        print(
            f"  HAC sd / independent-residual sd, largest per run: {min(inflation):.2f}"
            f" to {max(inflation):.2f}"
        )


if __name__ == "__main__":
    main()

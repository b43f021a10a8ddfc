#!/usr/bin/env python3
"""How often ``hil identify``'s 95 % intervals cover the true values (docs/lab.md,
"hil identify").

    python tools/identify_coverage.py [--kind single] [--runs 20] [--noise 2.0]

Each run: the test rig of ``tests/hil/identify/rigs.py`` (a ``[plant]`` up to 30 % off
the preset, ``[model]`` = the preset) with ``[sim] encoder_noise_counts = --noise``, the
two experiments in lockstep on the simulated rig with the run's seed (0, 1, ...), the fit;
then, for each linearised coefficient and the servo bandwidth, whether its interval holds
the true plant's value. Prints one line per run and the coverage; writes nothing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.identify.estimate import identify_model, linear_coefficients
from hil.identify.excitation import Chirp
from hil.identify.experiment import run_experiments
from hil.identify.setup import model_space, sim_operator
from hil.rig.config import load_rig
from tests.hil.identify.rigs import perturbed_rig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", choices=("single", "double"), default="single")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--noise", type=float, default=2.0, help="encoder noise σ, counts")
    args = ap.parse_args()
    covered: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rig.toml"
        truth = perturbed_rig(args.kind, path, noise_counts=args.noise)
        true = linear_coefficients(truth["plant"])
        true["servo.bandwidth_hz"] = truth["servo"]["bandwidth_hz"]
        rig = load_rig(str(path))
        u_max = rig.safety.u_max_mps2
        chirp = Chirp(accel_mps2=0.3 * u_max, u_limit_mps2=u_max)
        for seed in range(args.runs):
            exps = run_experiments(
                "vcan",
                rig,
                chirp=chirp,
                lockstep=True,
                seed=seed,
                sim_options={"operator": sim_operator(("swing=1.5",))},
            )
            ident = identify_model(model_space(rig), exps.swing, exps.excitation)
            line = [f"seed {seed:2d}"]
            for key, value in true.items():
                e = ident.estimates[key]
                ok = e.covers(value)
                covered[key] = covered.get(key, 0) + ok
                line.append(f"{key} {e.value:.5g} [{e.low:.5g}, {e.high:.5g}] {'✓' if ok else '✗'}")
            print("  ".join(line), flush=True)
    print(f"{args.kind} rig, encoder noise σ = {args.noise:g} counts, {args.runs} runs:")
    for key, n in covered.items():
        share = 100 * n / args.runs
        print(f"  {key}: true {true[key]:.5g}, covered in {n}/{args.runs} ({share:.0f} %)")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Cost of one step of each controller and velocity estimator (docs/pidnnc.md, "Performance").

    python tools/bench_controllers.py [--steps 20000] [--repeats 3]

Pure Python objects, no loop and no I/O: best of ``--repeats`` passes over ``--steps``
random measurements, µs per step. Prints only.
"""

from __future__ import annotations

import argparse
import os
import sys
import timeit
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from hil.control.controllers.base import FloatArray, Measurement
from hil.control.controllers.lqr import (
    PAPER_K_DOUBLE,
    PAPER_K_SINGLE,
    LqrController,
    pidnnc_initial_weights,
)
from hil.control.controllers.pidnnc import Pidnnc, PidnncConfig
from hil.control.estimator import StateEstimator, estimator_for_rig
from hil.rig.config import load_rig


def _best_us(run: Callable[[], None], steps: int, repeats: int) -> float:
    return min(timeit.repeat(run, number=1, repeat=repeats)) / steps * 1e6


def main(argv: list[str] | None = None) -> int:
    """Print µs per step of each PIDNNC variant, the LQR and each estimator."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    for gains in (PAPER_K_SINGLE, PAPER_K_DOUBLE):
        s = len(gains) // 2
        ms = [
            Measurement(k=i, t_s=0.0, y=0.01 * rng.standard_normal(s), x_hat=np.zeros(2 * s))
            for i in range(args.steps)
        ]
        lqr = LqrController(gains)

        def run_lqr(lqr: LqrController = lqr, ms: list[Measurement] = ms) -> None:
            for m in ms:
                lqr.step(m)

        print(f"s = {s}: LQR {_best_us(run_lqr, args.steps, args.repeats):.2f} us")
        for nodes in ("PD", "PID"):
            for mode in ("fixed", "adaptive"):
                for d_input in ("error_difference", "velocity_estimate"):
                    cfg = PidnncConfig(
                        period_s=0.005,
                        nodes=nodes,
                        eta_mode=mode,  # type: ignore[arg-type]
                        eta=1e-3,
                        eta_max=1.0,
                        d_input=d_input,  # type: ignore[arg-type]
                        **pidnnc_initial_weights(gains, 0.005),
                    )
                    pid = Pidnnc(cfg)

                    def run(pid: Pidnnc = pid, ms: list[Measurement] = ms) -> None:
                        pid.reset()
                        for m in ms:
                            pid.step(m)

                    us = _best_us(run, args.steps, args.repeats)
                    print(f"s = {s}: PIDNNC {nodes:3s} {mode:8s} {d_input:17s} {us:.2f} us")
    for name in ("single", "double"):
        rig = load_rig(name)
        ys = [0.01 * rng.standard_normal(rig.n_outputs) for _ in range(args.steps)]
        for table in ({}, {"kind": "filtered_derivative", "cutoff_hz": 20.0}, {"kind": "observer"}):
            est = estimator_for_rig(rig, table)

            def run_est(est: StateEstimator = est, ys: list[FloatArray] = ys) -> None:
                est.reset()
                for y in ys:
                    est.update(y)
                    est.command_applied(0.1)

            print(f"{name}: {est.kind:19s} {_best_us(run_est, args.steps, args.repeats):.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())

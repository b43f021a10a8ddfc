#!/usr/bin/env python3
"""Compute the designs the presets and the paper reproduction use, for hil/control/designs.json.

Usage (from the repository root)::

    python tools/design_data.py --write    # regenerate hil/control/designs.json
    python tools/design_data.py            # print what would be written

Every design is made afresh with python-control and SciPy (never read from the committed
file or the cache): the LQR of each rig (K, Ad, Bd, S, eigenvalues), its PIDNNC initial
weights and weight margin (the adaptive cap's derivation), and the Kalman observer of the
rig with the ``[estimator]`` defaults. The rigs are :func:`committed_rigs`: the presets,
the reproduction's scenario rigs and their fine-encoder copies. See
:mod:`hil.control.design_data`.
"""

from __future__ import annotations

import argparse
import json
import sys
from importlib.metadata import version
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from hil.campaigns.experiments import (  # noqa: E402
    ExperimentSettings,
    fine_encoder_tables,
    scenario_rig_tables,
)
from hil.campaigns.experiments.settings import FINE_ENCODER_SCALE  # noqa: E402
from hil.control import adaptive_eta, design_data  # noqa: E402
from hil.control.controllers.lqr import pidnnc_initial_weights, solve_lqr  # noqa: E402
from hil.control.design import design_matrices  # noqa: E402
from hil.control.estimator import estimator_for_rig  # noqa: E402
from hil.control.observer import KalmanObserver, solve_observer  # noqa: E402
from hil.rig.config import RigConfig, load_rig, parse_rig  # noqa: E402

OUT = ROOT / "hil" / "control" / design_data.DATA_FILE


def committed_rigs() -> list[RigConfig]:
    """The rigs whose designs are committed: the presets, the reproduction's scenario rigs
    (full settings) and their fine-encoder copies."""
    rigs = [load_rig("single"), load_rig("double")]
    settings = ExperimentSettings.full()
    for kind in ("single", "double"):
        tables, _bias = scenario_rig_tables(kind, settings)
        rigs.append(parse_rig(tables, f"scenario:{kind}"))
        fine = fine_encoder_tables(tables, FINE_ENCODER_SCALE)
        rigs.append(parse_rig(fine, f"scenario:{kind}:fine"))
    return rigs


def observer_of(rig: RigConfig) -> KalmanObserver:
    """The rig's Kalman observer with the ``[estimator]`` defaults (as the reproduction's
    observer runs and ``[estimator] kind = "observer"`` build it)."""
    est = estimator_for_rig(rig, {"kind": "observer"})
    assert isinstance(est, KalmanObserver)
    return est


def _complex_pairs(values: Any) -> list[list[float]]:
    return [[float(v.real), float(v.imag)] for v in np.asarray(values).ravel()]


def lqr_entry(rig: RigConfig) -> dict[str, Any]:
    """The committed record of ``rig``'s LQR, designed afresh."""
    a, b = design_matrices(rig)
    q, r, t = tuple(rig.lqr.q_diag), float(rig.lqr.r), float(rig.period_s)
    entry = solve_lqr(a, b, q, r, t)
    k = np.asarray(entry["K"], dtype=np.float64).ravel()
    weights = pidnnc_initial_weights(k, t)
    margin = adaptive_eta.weight_margin(
        entry["Ad"], entry["Bd"], k.tolist(), t, use_committed=False
    )
    return {
        "rig": rig.name,
        "inputs": design_data.lqr_inputs(a, b, q, r, t),
        **entry,
        "pidnnc_initial_weights": {name: list(v) for name, v in weights.items()},
        "weight_margin": {
            "column_intervals": [list(iv) for iv in margin.column_intervals],
            "box_radius": margin.box_radius,
            "spectral_radius": margin.spectral_radius,
        },
    }


def observer_entry(rig: RigConfig) -> dict[str, Any]:
    """The committed record of ``rig``'s default Kalman observer, designed afresh."""
    obs = observer_of(rig)
    a, b = design_matrices(rig)
    ad, bd, m, eig, p = solve_observer(
        a, b, obs.period_s, obs.accel_noise, obs.measurement_noise, obs.input_noise
    )
    return {
        "rig": rig.name,
        "inputs": design_data.observer_inputs(
            a, b, obs.period_s, obs.accel_noise, obs.measurement_noise, obs.input_noise
        ),
        "Ad": ad.tolist(),
        "Bd": bd.tolist(),
        "M": m.tolist(),
        "P": p.tolist(),
        "eigenvalues": _complex_pairs(eig),
    }


def build() -> dict[str, Any]:
    """The whole file: every distinct design of :func:`committed_rigs`."""
    lqr: dict[str, dict[str, Any]] = {}
    obs: dict[str, dict[str, Any]] = {}
    for rig in committed_rigs():
        e = lqr_entry(rig)
        lqr.setdefault(json.dumps(e["inputs"], sort_keys=True), e)
        o = observer_entry(rig)
        obs.setdefault(json.dumps(o["inputs"], sort_keys=True), o)
    return {
        "format": design_data.FORMAT,
        "command": "python tools/design_data.py --write",
        "made_with": {lib: version(lib) for lib in ("control", "scipy", "numpy")},
        "lqr": list(lqr.values()),
        "observer": list(obs.values()),
    }


def main(argv: list[str] | None = None) -> int:
    """Print or write the committed designs."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--write", action="store_true", help=f"write {OUT.relative_to(ROOT)}")
    args = parser.parse_args(argv)
    text = json.dumps(build(), indent=1) + "\n"
    if args.write:
        OUT.write_text(text, encoding="utf-8")
        print(f"wrote {OUT.relative_to(ROOT)}")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

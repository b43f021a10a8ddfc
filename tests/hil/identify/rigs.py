"""Test rigs for ``hil identify``: a ``[plant]`` (the simulated rig's truth) that differs
from the preset by up to 30 % per parameter, and ``[model]`` = the preset's plant."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import tomlkit

from hil.control.model import DesignParams, linear_model

PRESETS = Path(__file__).resolve().parents[3] / "hil" / "rig" / "rigs"

#: Factors on the preset: link mass, COM, inertia, joint damping per link; cart friction;
#: servo bandwidth.
FACTORS: dict[str, dict[str, Any]] = {
    "single": {
        "links": [(1.3, 0.85, 0.75, 1.3)],
        "cart_viscous": 1.3,
        "cart_coulomb": 0.7,
        "bandwidth": 0.75,
    },
    "double": {
        "links": [(1.3, 0.85, 0.75, 1.3), (0.8, 1.2, 1.3, 0.7)],
        "cart_viscous": 1.3,
        "cart_coulomb": 0.7,
        "bandwidth": 0.75,
    },
}


def perturbed_rig(kind: str, path: Path, *, noise_counts: float = 0.0) -> dict[str, Any]:
    """Write the test rig to ``path``; returns its tables."""
    doc = tomllib.loads((PRESETS / f"{kind}.toml").read_text())
    doc["model"] = copy.deepcopy({k: v for k, v in doc["plant"].items() if k != "track_tilt_rad"})
    f = FACTORS[kind]
    plant = doc["plant"]
    for link, (fm, fc, fi, fb) in zip(plant["links"], f["links"], strict=True):
        link["mass_kg"] *= fm
        link["com_m"] *= fc
        link["inertia_kgm2"] *= fi
        link["joint_viscous_Nms_per_rad"] *= fb
    plant["cart_viscous_Ns_per_m"] *= f["cart_viscous"]
    plant["cart_coulomb_N"] *= f["cart_coulomb"]
    doc["servo"]["bandwidth_hz"] *= f["bandwidth"]
    doc["sim"]["encoder_noise_counts"] = noise_counts
    doc["rig"]["name"] = f"{kind}-perturbed"
    path.write_text(tomlkit.dumps(doc))
    return doc


def continuous_poles(table: dict[str, Any], K: Any, period_s: float) -> np.ndarray:
    """The closed-loop poles ``ln(z) / T`` (1/s) of the discrete LQR ``K`` on the plant
    ``table`` (zero-order hold at ``period_s``), sorted."""
    from scipy.signal import cont2discrete

    A, B = linear_model(DesignParams.from_table(table))
    Ad, Bd, *_ = cont2discrete((A, B, np.eye(A.shape[0]), np.zeros((A.shape[0], 1))), period_s)
    z = np.linalg.eigvals(Ad - Bd @ np.asarray(K, dtype=float).reshape(1, -1))
    s = np.log(z.astype(complex)) / period_s
    return np.array(sorted(s, key=lambda v: (round(v.real, 6), v.imag)))


def relative_error(a: float, b: float) -> float:
    """``|b / a - 1|``."""
    return abs(b / a - 1.0) if a else math.inf


def true_values(doc: dict[str, Any]) -> dict[str, float]:
    """What ``hil identify`` reports with an interval, of the test rig's true ``[plant]``
    and ``[servo]``: the linearised coefficients, the physical combinations the data fix,
    the servo's bandwidth and the cart's friction."""
    from hil.identify.estimate import linear_coefficients, physical_combinations

    plant = doc["plant"]
    out = linear_coefficients(plant)
    out.update(physical_combinations(plant))
    out["servo.bandwidth_hz"] = float(doc["servo"]["bandwidth_hz"])
    out["cart_viscous_Ns_per_m"] = float(plant["cart_viscous_Ns_per_m"])
    out["cart_coulomb_N"] = float(plant["cart_coulomb_N"])
    return out

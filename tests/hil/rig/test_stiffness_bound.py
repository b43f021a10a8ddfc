"""The RK4 stiffness check's norm bound (hil.rig.validate): it lets through only a rig
that the eigenvalues let through, and hands every other to them (issue #24: the preset
rigs pass it without numpy)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.rig import config, validate
from hil.rig.config import load_rig, parse_rig
from sim_backend.params import SimParams
from sim_backend.physics import CartPendulum
from tests.hil.rig_fixtures import MINIMAL_SINGLE

RIGS = Path(validate.__file__).parent / "rigs"
#: a light pole with a damped joint: a joint mode beyond the 2 / h of 1000 Hz
STIFF = (
    MINIMAL_SINGLE.replace("mass_kg = 0.1\n", "mass_kg = 0.01\n")
    .replace("com_m = 0.25", "com_m = 0.02")
    .replace("inertia_kgm2 = 0.002", "inertia_kgm2 = 1e-6\njoint_viscous_Nms_per_rad = 0.01")
)


def _bound_and_radius(doc: dict[str, Any]) -> tuple[float, float, float]:
    """(the norm bound, the largest |eigenvalue| as the numpy path computes it, rk4_hz)."""
    rk4_hz = float(doc.get("sim", {}).get("rk4_hz", 1000))
    params = SimParams.from_dict(doc)
    phys = CartPendulum(params.plant, params.servo, params.rail, params.encoders, rk4_hz)
    n_links = params.plant.n_links
    kv = params.servo.velocity_gain_Ns_per_m
    grid = (0.0, math.pi / 2, math.pi)
    configs = [(a,) for a in grid] if n_links == 1 else [(a, b) for a in grid for b in grid]
    worst = 0.0
    for angles in configs:
        s0 = np.zeros(2 + 2 * n_links)
        s0[2::2] = angles
        jac = np.empty((s0.size, s0.size))
        for i in range(s0.size):
            step = np.zeros(s0.size)
            step[i] = 1e-7
            hi = np.asarray(phys.force_derivative(s0 + step, -kv * (s0 + step)[1]))
            lo = np.asarray(phys.force_derivative(s0 - step, -kv * (s0 - step)[1]))
            jac[:, i] = (hi - lo) / 2e-7
        worst = max(worst, float(np.max(np.abs(np.linalg.eigvals(jac)))))
    return validate._norm_bound(phys, kv, configs, n_links), worst, rk4_hz


@pytest.mark.parametrize("name", ["single", "double"])
def test_the_bound_holds_the_eigenvalues_and_passes_the_presets(name: str) -> None:
    with (RIGS / f"{name}.toml").open("rb") as f:
        bound, radius, rk4_hz = _bound_and_radius(tomllib.load(f))
    assert radius <= bound * (1 + 1e-9)
    assert bound <= 0.999 * 2.0 * rk4_hz  # the presets take the shortcut (no numpy)


def test_a_too_fast_mode_fails_by_its_eigenvalues() -> None:
    doc = tomllib.loads(STIFF)
    bound, radius, _ = _bound_and_radius(doc)
    assert radius > 2000.0 and bound >= radius
    with pytest.raises(ConfigError, match=r"fastest mode.* is 2018 1/s") as info:
        parse_rig(doc, "stiff.toml")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("name", ["single", "double"])
def test_without_the_bound_the_eigenvalues_pass_the_presets(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    asked: list[float] = []

    def no_bound(*args: Any) -> float:
        asked.append(math.inf)
        return math.inf

    monkeypatch.setattr(validate, "_norm_bound", no_bound)
    config._parsed.cache_clear()  # checked now, not taken from an earlier load
    rig = load_rig(name)
    assert asked == [math.inf] and rig.name == name

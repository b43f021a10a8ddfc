"""Pole-placement state feedback for hil: the worked example of docs/controllers.md.

The controller designs itself from the rig's model: it discretises ``Xdot = A X + B u``
with a zero-order hold at the period T (``model.discrete()``), puts the closed-loop
poles of ``Ad - Bd K`` at ``z_i = exp(s_i T)`` with ``s_i = -speed_radps * spread_i``
(one real pole a state, spread ``1, 1.5, 2, ...``; scipy's ``place_poles``), and runs
``u = -K x_hat`` (m/s^2). ``speed_radps`` is its one setting, in
``[controller.pole_placement]`` of the rig file.

    hil run --backend vcan --lockstep --duration 10 \\
        --controller docs/examples/pole_placement.py:PolePlacement --log pp.mcap
    hil replay pp.mcap --verify
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from scipy.signal import place_poles

from hil.control.controllers import ControlOutput, DesignModel, Measurement, Num


class PolePlacement:
    """``u = -K x_hat`` with K placing the discrete closed-loop poles."""

    name = "pole_placement"
    settings: ClassVar = {
        "speed_radps": Num(
            0.5, 30.0, "rad/s", default=3.0, doc="the slowest closed-loop pole, -speed_radps"
        ),
    }
    internals_schema: ClassVar = {
        "x_hat": {"type": "array", "items": {"type": "number"}, "description": "state, SI"},
        "u_raw": {"type": "number", "description": "-K x_hat, m/s^2"},
    }
    step_budget_s = 0.0005

    def __init__(self, model: DesignModel, settings: Mapping[str, Any]) -> None:
        n = model.A.shape[0]
        speed = float(settings["speed_radps"])
        s = -speed * (1.0 + 0.5 * np.arange(n))
        ad, bd = model.discrete()
        placed = place_poles(ad, bd, np.exp(s * model.period_s))
        self.K = np.asarray(placed.gain_matrix, dtype=np.float64).ravel()
        self.poles_radps = s.tolist()
        self.speed_radps = speed

    def reset(self) -> None:
        """Memoryless: nothing to forget."""

    def step(self, meas: Measurement) -> ControlOutput:
        """One period, pure: the same x_hat gives the same u, bit for bit."""
        u = -float(self.K @ meas.x_hat)
        return ControlOutput(u, {"x_hat": meas.x_hat.tolist(), "u_raw": u})

    def describe(self) -> dict[str, Any]:
        """What ran: the gains and the poles they place."""
        return {
            "type": self.name,
            "K": self.K.tolist(),
            "poles_radps": self.poles_radps,
            "speed_radps": self.speed_radps,
        }

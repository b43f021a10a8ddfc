"""The model ``hil identify`` fits: the project's own nonlinear rig, parameterised.

The simulated rig integrates :class:`sim_backend.physics.CartPendulum` (the nonlinear
cart and links of :mod:`sim_backend.rig_model`, the card's cart servo, RK4 at ``rk4_hz``);
the fit simulates the very same equations for a candidate parameter set, driven by the
setpoints the card held, and compares the encoders (an output-error fit).

What the experiments can tell apart (docs/lab.md, "hil identify"): the link equations
``D(q) thetadd = ... - h_j cos(theta_j) xdd + g h_j sin(theta_j) - joint friction`` are
unchanged when ``D`` and ``h`` are scaled together, so the encoders fix only ratios:

* single link: ``m l / J_pivot`` (and with it ``m g l / J_pivot``, the swing's
  ``omega^2``) and the joint's ``b_j / J_pivot``. The link's mass and centre of mass stay
  at the preset; its inertia carries the identified ratio.
* double: of ``h_1, h_2, D_11, D_22, D_12 = L_1 h_2`` the three ratios ``h_1 / h_2``,
  ``D_11 / h_2``, ``D_22 / h_2`` (``L_1`` is measured with a ruler), and the two joints'
  damping. Both masses, the lengths and the lower link's centre of mass stay at the
  preset; the upper link's centre of mass and both inertias carry the three ratios.

Those ratios are all the free swing fixes: it is unchanged when the links' masses,
inertias and joint damping are scaled together (:data:`LINK_SCALE`), and with them the
cart's mass and friction. The cart excitation is not: the servo's velocity loop
(``velocity_gain_Ns_per_m``, which the rig file gives) pushes a moving mass ``M_tot`` and
feels the links' reaction ``h_j``, so it fixes the scale. With it the identifiable set
is complete: ``M_tot``, each ``h_j`` and ``D_jj`` (pivot inertia), each joint's damping,
the cart's friction and the servo's bandwidth. How ``M_tot`` splits into the cart and the
links, and ``h_j`` into a mass and a centre of mass, they cannot tell.

The servo's velocity gain and its clamps stay as the rig file gives them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from firmware_protocol import CommandMode
from sim_backend.params import LinkParams, PlantParams, RailParams, ServoParams
from sim_backend.physics import CartPendulum
from sim_backend.rig_model import COULOMB_SMOOTHING_MPS

__all__ = ["LINK_SCALE", "ModelSpace", "Param", "link_param_names"]

#: A factor on every link's mass, inertia and joint damping (module docstring).
LINK_SCALE = "link_scale"

_PLANT_FIELDS = frozenset(f.name for f in dataclasses.fields(PlantParams)) - {"links"}


@dataclass(frozen=True)
class Param:
    """One parameter of the fit.

    Attributes:
        name: ``links.J.KEY`` (a ``[[model.links]]`` key), a ``[model]`` key,
            ``servo.bandwidth_hz``, or a nuisance (``swing.theta1_0`` ...).
        value: the starting value (SI).
        log: fitted as ``log(value)`` (a positive quantity whose error is relative).
        lower, upper: bounds on the value.
        unit: for reports.
    """

    name: str
    value: float
    log: bool = False
    lower: float = -math.inf
    upper: float = math.inf
    unit: str = ""

    def to_x(self, value: float) -> float:
        """The value as the fit's coordinate."""
        return math.log(value) if self.log else value

    def from_x(self, x: float) -> float:
        """The fit's coordinate as the value."""
        return math.exp(min(x, 700.0)) if self.log else x

    @property
    def x_bounds(self) -> tuple[float, float]:
        """The bounds in the fit's coordinate."""
        if self.log:
            return (
                math.log(self.lower) if self.lower > 0 else -math.inf,
                math.log(self.upper) if math.isfinite(self.upper) else math.inf,
            )
        return self.lower, self.upper


def link_param_names(n_links: int) -> tuple[str, ...]:
    """The link parameters that carry what the encoders fix (module docstring)."""
    if n_links == 1:
        return ("links.0.inertia_kgm2",)
    return ("links.0.inertia_kgm2", "links.1.inertia_kgm2", "links.1.com_m")


class ModelSpace:
    """Maps named parameter values onto the model's plant and servo, and simulates it.

    Args:
        plant: the starting plant (the rig file's ``[model]``, else ``[plant]``; the
            cart's servo gain and the values not fitted stay as they are here).
        servo: the starting servo (``[servo]``).
        rail: the rail (its stops are part of the model; the excitation stays far inside).
        period_s: the control period.
        rk4_hz: the model's RK4 rate (a multiple of 1 / period_s).
    """

    def __init__(
        self,
        plant: PlantParams,
        servo: ServoParams,
        rail: RailParams,
        period_s: float,
        rk4_hz: float = 1000.0,
    ) -> None:
        self.plant = plant
        self.servo = servo
        self.rail = rail
        self.period_s = period_s
        self.rk4_hz = rk4_hz
        self.n_sub = round(period_s * rk4_hz)
        self.n_links = plant.n_links

    def coulomb_max_N(self) -> float:
        """The largest Coulomb friction the model's fixed RK4 step integrates stably, N."""
        mt = self.plant.total_mass_kg
        room = 2.0 * mt * self.rk4_hz - self.servo.velocity_gain_Ns_per_m
        return 0.9 * max(room, 0.0) * COULOMB_SMOOTHING_MPS

    def value(self, name: str) -> float:
        """The current (starting) value of a plant or servo parameter."""
        plant, servo = self.plant, self.servo
        if name == LINK_SCALE:
            return 1.0
        if name.startswith("links."):
            _, j, key = name.split(".")
            return float(getattr(plant.links[int(j)], key))
        if name.startswith("servo."):
            return float(getattr(servo, name.split(".", 1)[1]))
        return float(getattr(plant, name))

    def build(self, values: Mapping[str, float]) -> tuple[PlantParams, ServoParams]:
        """The plant and servo with ``values`` (plant/servo names only) put in."""
        links = [dataclasses.asdict(lk) for lk in self.plant.links]
        plant_kw: dict[str, float] = {}
        servo_kw: dict[str, float] = {}
        for name, v in values.items():
            if name.startswith("links."):
                _, j, key = name.split(".")
                links[int(j)][key] = float(v)
            elif name.startswith("servo."):
                servo_kw[name.split(".", 1)[1]] = float(v)
            elif name in _PLANT_FIELDS:
                plant_kw[name] = float(v)
        scale = float(values.get(LINK_SCALE, 1.0))
        if scale != 1.0:
            for lk in links:
                for key in ("mass_kg", "inertia_kgm2", "joint_viscous_Nms_per_rad"):
                    lk[key] *= scale
        plant = dataclasses.replace(
            self.plant, links=tuple(LinkParams(**lk) for lk in links), **plant_kw
        )
        return plant, dataclasses.replace(self.servo, **servo_kw)

    def simulate(
        self,
        values: Mapping[str, float],
        state0: Sequence[float],
        u: np.ndarray,
        drive: np.ndarray,
    ) -> np.ndarray:
        """The model's positions ``(N, 1 + n_links)`` from ``state0`` (paper ordering),
        holding ``u[k]`` (m/s^2) with the drive ``drive[k]`` for the period after sample k.

        Raises:
            ValueError: parameters the physics refuses (too stiff a friction).
        """
        plant, servo = self.build(values)
        phys = CartPendulum(plant, servo, self.rail, (), self.rk4_hz)
        n = self.n_links
        phys.set_state(state0[0], state0[1], list(state0[2::2]), list(state0[3::2]))
        out = np.empty((len(u), 1 + n))
        out[0] = phys.state()[0::2]
        step = phys.step_substeps
        n_sub = self.n_sub
        acc = CommandMode.ACCELERATION
        u_list = u.tolist()
        d_list = drive.tolist()
        for k in range(len(u) - 1):
            step(n_sub, u_list[k], acc, d_list[k])
            out[k + 1] = phys.state()[0::2]
        return out

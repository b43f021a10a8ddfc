"""Shared builders of the sim_backend tests: rigs from the presets or built by hand, and a
host that talks to a firmware directly (no bus)."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from sim_backend.firmware_api import Firmware
from sim_backend.params import (
    EncoderParams,
    LinkParams,
    PlantParams,
    RailParams,
    ServoParams,
    SimParams,
)
from sim_backend.physics import CartPendulum

RIGS = Path(__file__).resolve().parents[2] / "hil" / "rig" / "rigs"
ACC = m.CommandMode.ACCELERATION
VEL = m.CommandMode.VELOCITY

# --- the preset rigs (physics) ----------------------------------------------------------


def rig_doc(name: str) -> dict[str, Any]:
    """The preset rig file ``hil/rig/rigs/<name>.toml``, parsed."""
    with (RIGS / f"{name}.toml").open("rb") as f:
        return tomllib.load(f)


def make_plant(
    name: str, *, frictionless: bool = False, plant_changes: dict[str, Any] | None = None
) -> PlantParams:
    """The preset's plant, optionally without friction and with fields replaced."""
    plant = SimParams.from_dict(rig_doc(name)).plant
    if frictionless:
        plant = dataclasses.replace(
            plant,
            cart_viscous_Ns_per_m=0.0,
            cart_coulomb_N=0.0,
            links=tuple(
                dataclasses.replace(lk, joint_viscous_Nms_per_rad=0.0) for lk in plant.links
            ),
        )
    if plant_changes:
        plant = dataclasses.replace(plant, **plant_changes)
    return plant


def make_sim(
    name: str,
    *,
    frictionless: bool = False,
    wide_rail: bool = False,
    plant_changes: dict[str, Any] | None = None,
    servo_changes: dict[str, Any] | None = None,
) -> CartPendulum:
    """The preset's plant (see :func:`make_plant`) on its servo and rail (or a 100 m one)."""
    params = SimParams.from_dict(rig_doc(name))
    plant = make_plant(name, frictionless=frictionless, plant_changes=plant_changes)
    servo = params.servo
    if servo_changes:
        servo = dataclasses.replace(servo, **servo_changes)
    rail = RailParams(100.0, 99.0, 98.0) if wide_rail else params.rail
    return CartPendulum(plant, servo, rail, params.encoders, params.rk4_hz)


# --- a rig built by hand (firmware, nodes) ------------------------------------------------

PERIOD_S = 0.005
CART_CPM = 40_000.0  # counts per metre
POLE_CPR = 10_000.0 / (2.0 * math.pi)  # counts per radian
LIMIT_SWITCH_M = 0.36
CART_MASS_KG = 1.096
POLE_MASS_KG = 0.109
POLE_COM_M = 0.25


def make_params(
    *,
    noise_counts: float = 0.0,
    offsets: tuple[int, int] = (0, 0),
    cart_viscous_Ns_per_m: float = 0.1,
    cart_coulomb_N: float = 0.3,
    node_id: int = 1,
) -> SimParams:
    """A single rig like hil/rig/rigs/single.toml (built here so the tests do not
    depend on the preset file)."""
    plant = PlantParams(
        cart_mass_kg=CART_MASS_KG,
        links=(LinkParams(POLE_MASS_KG, 0.5, POLE_COM_M, 0.0034, 1e-4),),
        cart_viscous_Ns_per_m=cart_viscous_Ns_per_m,
        cart_coulomb_N=cart_coulomb_N,
    )
    servo = ServoParams(
        bandwidth_hz=25.0,
        accel_max_mps2=15.0,
        vel_max_mps=1.5,
        velocity_gain_Ns_per_m=60.0,
        force_max_N=40.0,
    )
    rail = RailParams(stop_m=0.40, limit_switch_m=LIMIT_SWITCH_M, soft_limit_m=0.30)
    encoders = (
        EncoderParams(CART_CPM, offsets[0], noise_counts),
        EncoderParams(POLE_CPR, offsets[1], noise_counts),
    )
    return SimParams(
        plant, servo, rail, encoders, period_s=PERIOD_S, rk4_hz=1000.0, node_id=node_id
    )


class Host:
    """Talks to a firmware directly: encodes requests, decodes every answer."""

    def __init__(self, fw: Firmware, node_id: int = 1) -> None:
        self.fw = fw
        self.node_id = node_id
        self.k = 0

    def send(self, msg: m.Message, now_s: float = 0.0) -> list[m.Message]:
        frames = self.fw.handle(*encode(msg, self.node_id), now_s)
        return [decode(arb, data)[1] for arb, data in frames]

    def sync(self) -> list[m.Message]:
        out = self.send(m.Sync(self.k & 0xFFFF))
        self.k += 1
        return out

    def command(self, setpoint: float, mode: m.CommandMode = ACC, axis: int = 0) -> None:
        out = self.send(m.Command((self.k - 1) & 0xFFFF, axis, mode, round(setpoint * 1e6)))
        assert out == []  # Commands are never answered (PROTOCOL.md §6.3)

    def enable(self, mask: int = 1) -> m.Ack:
        (ack,) = self.send(m.AxisEnable(mask, 1))
        assert isinstance(ack, m.Ack)
        return ack


def feedback(frames: list[m.Message]) -> tuple[list[m.AxisFeedback], m.FeedbackTime]:
    """The feedback set in a Sync's answer (other frames may precede it)."""
    axes = [f for f in frames if isinstance(f, m.AxisFeedback)]
    times = [f for f in frames if isinstance(f, m.FeedbackTime)]
    assert len(axes) == 4 and len(times) == 1
    assert frames[-1] is times[0]
    return axes, times[0]


def fault_events(frames: list[m.Message]) -> list[m.FaultEvent]:
    """The FaultEvents among the frames."""
    return [f for f in frames if isinstance(f, m.FaultEvent)]

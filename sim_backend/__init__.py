"""sim_backend: the simulated rig (plant, servo, rail, encoders) and the card's firmware.

Depends only on ``firmware_protocol`` (never on ``hil`` or ``drivers``)::

    from sim_backend import CardFirmware, SimCanNode, SimParams
    fw = CardFirmware(params, lockstep=True, seed=0, initial_state=0.05)
    node = SimCanNode(bus, fw)   # node.poll() in lockstep, node.start() in real time
"""

from __future__ import annotations

from sim_backend.can_node import SimCanNode
from sim_backend.card_types import CardEvent, FirmwareStats, PulseDisturbance
from sim_backend.firmware import CardFirmware
from sim_backend.params import SimParams
from sim_backend.truth import Truth

__all__ = [
    "CardEvent",
    "CardFirmware",
    "FirmwareStats",
    "PulseDisturbance",
    "SimCanNode",
    "SimParams",
    "Truth",
]

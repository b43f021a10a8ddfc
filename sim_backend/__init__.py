"""sim_backend: the simulated rig (plant, servo, rail, encoders) and the card's firmware.

Depends only on ``firmware_protocol`` (never on ``hil`` or ``drivers``)::

    from sim_backend import CardFirmware, SimCanNode, SimParams
    fw = CardFirmware(params, lockstep=True, seed=0, initial_state=0.05)
    node = SimCanNode(bus, fw)   # node.poll() in lockstep, node.start() in real time

:class:`SimCanNode` is imported on first use (``sim_backend.SimCanNode``): python-can
takes ~0.1 s to import, and a card on the host's in-process link
(:mod:`sim_backend.link_node`) needs none of it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sim_backend.card_types import CardEvent, FirmwareStats, PulseDisturbance
from sim_backend.firmware import CardFirmware
from sim_backend.params import SimParams
from sim_backend.truth import Truth

if TYPE_CHECKING:
    from sim_backend.can_node import SimCanNode

__all__ = [
    "CardEvent",
    "CardFirmware",
    "FirmwareStats",
    "PulseDisturbance",
    "SimCanNode",
    "SimParams",
    "Truth",
]


def __getattr__(name: str) -> Any:
    """``sim_backend.SimCanNode``, imported when first asked for (PEP 562)."""
    if name == "SimCanNode":
        from sim_backend.can_node import SimCanNode

        return SimCanNode
    raise AttributeError(f"module 'sim_backend' has no attribute {name!r}")

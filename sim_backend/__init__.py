"""sim_backend: the simulated rig (plant, servo, rail, encoders) and the card's firmware.

Depends only on ``firmware_protocol`` (never on ``hil`` or ``drivers``)::

    from sim_backend import CardFirmware, SimCanNode, SimParams
    fw = CardFirmware(params, lockstep=True, seed=0, initial_state=0.05)
    node = SimCanNode(bus, fw)   # node.poll() in lockstep, node.start() in real time

The names of ``__all__`` are imported on first use (PEP 562): importing any module of the
package runs this one first, and a run on the compiled sim (:mod:`sim_backend.c_sim`)
needs neither the Python card nor python-can (:class:`SimCanNode`: ~0.1 s to import; a
card on the host's in-process link, :mod:`sim_backend.link_node`, needs none of it).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sim_backend.can_node import SimCanNode
    from sim_backend.card_stats import FirmwareStats
    from sim_backend.card_types import CardEvent
    from sim_backend.firmware import CardFirmware
    from sim_backend.params import SimParams
    from sim_backend.pulse import PulseDisturbance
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

#: Where each name of ``__all__`` is defined.
_HOMES = {
    "CardEvent": "sim_backend.card_types",
    "CardFirmware": "sim_backend.firmware",
    "FirmwareStats": "sim_backend.card_stats",
    "PulseDisturbance": "sim_backend.pulse",
    "SimCanNode": "sim_backend.can_node",
    "SimParams": "sim_backend.params",
    "Truth": "sim_backend.truth",
}


def __getattr__(name: str) -> Any:
    """A name of ``__all__``, imported from its module when first asked for (PEP 562)."""
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'sim_backend' has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value  # asked once: the next lookup is the module's own
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})

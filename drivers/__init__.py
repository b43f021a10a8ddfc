"""drivers: the motion card's hardware-abstraction layer.

    from drivers import AxisConfig, open_card
    axes = [AxisConfig("x", "m", 40_000.0), AxisConfig("theta", "rad", 4096 / (2 * math.pi))]
    with open_card("can0", axes) as card:
        card.handshake()
        card.enable(0x1)
        card.sync(k)
        fb = card.read_feedback(k, timeout_s=0.01)
        card.command(k, u_mps2)

:class:`base.Card` is the interface, :class:`framed.FramedCard` the
transport-independent protocol logic (its wire helpers in :mod:`wire`),
:mod:`types` the data types, :class:`can_card.CanCard` its python-can transport,
:class:`local_card.LocalCard` its in-process one (:mod:`local_bus`), and
:func:`registry.open_card` opens one from a URI.

:class:`CanCard` is imported on first use (``drivers.CanCard``): python-can takes
~0.1 s to import, and a run on the in-process link needs none of it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from drivers.base import Card
from drivers.errors import (
    BackendUnavailable,
    CardError,
    CardFault,
    CardTimeout,
    ProtocolError,
    ProtocolMismatch,
)
from drivers.framed import FramedCard
from drivers.registry import KNOWN_URIS, BackendUri, open_card, parse_uri, socketcan_up
from drivers.types import (
    AxisConfig,
    AxisStatus,
    CardInfo,
    CardStats,
    Feedback,
    FrameTap,
    Pollable,
    wrap_to_pi,
)

if TYPE_CHECKING:
    from drivers.can_card import CanCard

__all__ = [
    "KNOWN_URIS",
    "AxisConfig",
    "AxisStatus",
    "BackendUnavailable",
    "BackendUri",
    "CanCard",
    "Card",
    "CardError",
    "CardFault",
    "CardInfo",
    "CardStats",
    "CardTimeout",
    "Feedback",
    "FrameTap",
    "FramedCard",
    "Pollable",
    "ProtocolError",
    "ProtocolMismatch",
    "open_card",
    "parse_uri",
    "socketcan_up",
    "wrap_to_pi",
]


def __getattr__(name: str) -> Any:
    """``drivers.CanCard``, imported when first asked for (PEP 562)."""
    if name == "CanCard":
        from drivers.can_card import CanCard

        return CanCard
    raise AttributeError(f"module 'drivers' has no attribute {name!r}")

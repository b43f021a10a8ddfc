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
:mod:`types` the data types, :class:`can_card.CanCard` its python-can transport
and :func:`registry.open_card` opens one from a URI.
"""

from __future__ import annotations

from drivers.base import Card
from drivers.can_card import CanCard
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

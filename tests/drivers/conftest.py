"""Fixtures: a host card and a scripted FakeCard, on a fresh python-can virtual bus
(CanCard) and on an in-process link (LocalCard): every test of the ``rig`` fixture runs
on both transports."""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field

import can
import pytest

from drivers.can_card import CanCard
from drivers.framed import FramedCard
from drivers.local_bus import local_bus_pair
from drivers.local_card import LocalCard
from drivers.types import AxisConfig
from tests.drivers.fake_card import FakeCard, LinkAsCanBus

COUNTS_PER_M = 10_000.0  # 0.1 mm per count
COUNTS_PER_REV = 4096
COUNTS_PER_RAD = COUNTS_PER_REV / (2.0 * math.pi)
X_ZERO_COUNT = 500

AXES = (
    AxisConfig("x", "m", COUNTS_PER_M, zero_count=X_ZERO_COUNT),
    AxisConfig("theta", "rad", COUNTS_PER_RAD),
)


@dataclass
class Rig:
    """A host card, the fake card it talks to and every frame the tap saw."""

    card: FramedCard
    fake: FakeCard
    channel: str
    frames: list[tuple[str, float, int, bytes]] = field(default_factory=list)


def new_channel() -> str:
    """A virtual-bus channel no other test uses."""
    return f"drivers-test-{uuid.uuid4().hex}"


@pytest.fixture(params=["virtual", "local"])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    """A lockstep pair: the FakeCard is the host card's peer (same thread); a CanCard on
    python-can's virtual bus, or a LocalCard on the in-process link."""
    channel = new_channel()
    frames: list[tuple[str, float, int, bytes]] = []

    def tap(direction: str, t_s: float, arb_id: int, data: bytes) -> None:
        frames.append((direction, t_s, arb_id, data))

    card: FramedCard
    if request.param == "virtual":
        fake = FakeCard(can.Bus(interface="virtual", channel=channel))
        card = CanCard(
            can.Bus(interface="virtual", channel=channel),
            AXES,
            peer=fake,
            tap=tap,
            ack_timeout_s=0.02,
        )
    else:
        card_end, host_end = local_bus_pair(channel)
        fake = FakeCard(LinkAsCanBus(card_end))
        card = LocalCard(host_end, AXES, peer=fake, tap=tap, ack_timeout_s=0.02)
    try:
        yield Rig(card=card, fake=fake, channel=channel, frames=frames)
    finally:
        card.close()
        fake.close()

"""The feedback's SI values: the card's conversion of a set is each axis's to_si."""

from __future__ import annotations

import math
import random
import struct

import pytest

from drivers.local_bus import local_bus_pair
from drivers.local_card import LocalCard
from drivers.types import AxisConfig
from tests.drivers.conftest import AXES, COUNTS_PER_RAD


class _Halved(AxisConfig):
    """An axis type of its own: the card must call its to_si."""

    __slots__ = ()

    def to_si(self, unwrapped_count: int) -> float:
        return super().to_si(unwrapped_count) / 2.0


def _bits(values: tuple[float, ...]) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


@pytest.mark.parametrize("n_axes", [2, 3, 4])  # the single rig, the double, another
def test_the_set_s_si_values_are_each_axis_s_to_si_bit_for_bit(n_axes: int) -> None:
    axes = (
        *AXES,
        AxisConfig("theta2", "rad", -COUNTS_PER_RAD, zero_count=-77),
        AxisConfig("y", "m", 3.0, zero_count=11),
    )[:n_axes]
    rng = random.Random(5)
    # around zero, at the wrap (±pi: 2048 counts a half turn) and far out
    samples = [0, 1, -1, 2048, -2048, 2047, -2049, 4096, -4096, 2**31, -(2**31)]
    samples += [rng.randrange(-(2**40), 2**40) for _ in range(300)]
    host, other = local_bus_pair()
    card = LocalCard(host, axes)
    try:
        for c in samples:
            counts = (c, c + 3, -c, 0)
            expected = tuple(ax.to_si(counts[i]) for i, ax in enumerate(axes))
            got = card._to_si(counts)
            assert _bits(got) == _bits(expected), (counts, got, expected)
            assert all(-math.pi < v <= math.pi for v in got[1:3])
    finally:
        card.close()
        other.shutdown()


def test_an_axis_type_of_its_own_converts_through_its_to_si() -> None:
    axes = (_Halved("x", "m", 1000.0), AXES[1])
    host, other = local_bus_pair()
    card = LocalCard(host, axes)
    try:
        assert card._to_si((1000, 0, 0, 0)) == (0.5, 0.0)
    finally:
        card.close()
        other.shutdown()

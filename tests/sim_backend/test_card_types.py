"""Tests of sim_backend.card_types: the values a card's firmware takes and gives."""

from __future__ import annotations

import pytest

from sim_backend.card_types import PulseDisturbance, split_initial_state


@pytest.mark.parametrize(
    ("state", "n_links", "expected"),
    [
        (0.2, 1, (0.0, 0.0, [0.2], [0.0])),
        (0.2, 2, (0.0, 0.0, [0.2, 0.2], [0.0, 0.0])),
        ((0.1, -0.5, 0.2, 0.3), 1, (0.1, -0.5, [0.2], [0.3])),
        ((0.1, -0.5, [0.2], [0.3]), 1, (0.1, -0.5, [0.2], [0.3])),
        ([0.1, -0.5, 0.2, 0.3, -0.4, 0.6], 2, (0.1, -0.5, [0.2, -0.4], [0.3, 0.6])),
        ((0.1, -0.5, [0.2, -0.4], [0.3, 0.6]), 2, (0.1, -0.5, [0.2, -0.4], [0.3, 0.6])),
    ],
)
def test_split_initial_state_forms(
    state: object, n_links: int, expected: tuple[float, float, list[float], list[float]]
) -> None:
    assert split_initial_state(state, n_links) == expected  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("state", "n_links"),
    [([0.1, 0.2, 0.3], 1), ("up", 1), (True, 1), (None, 1), ((0.1, 0.0, 0.2, 0.0), 2)],
)
def test_split_initial_state_rejects(state: object, n_links: int) -> None:
    with pytest.raises(ValueError, match="initial_state must be"):
        split_initial_state(state, n_links)  # type: ignore[arg-type]


def test_pulse_disturbance_validation() -> None:
    with pytest.raises(ValueError):
        PulseDisturbance(0.0, 0.0, 1.0)
    with pytest.raises(ValueError):
        PulseDisturbance(-1.0, 0.1, 1.0)
    with pytest.raises(ValueError):
        PulseDisturbance(0.0, 0.1, 1.0, target="wall")  # type: ignore[arg-type]

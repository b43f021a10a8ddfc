"""The raw frames of a cycle, for the run log's ``/can/rx`` and ``/can/tx``."""

from __future__ import annotations

import time
from typing import Any

__all__ = ["FrameCollector"]


class FrameCollector:
    """Collects the raw frames of the current cycle for ``/can/rx`` and ``/can/tx``.

    Pass :meth:`tap` to the card as its frame tap. The tap only keeps each frame (the
    card calls it inside the cycle, the Command's between feedback and command); the
    ``{"t", "id", "data"}`` items are made by :meth:`take`, after the command is out.
    """

    def __init__(self) -> None:
        self._rx: list[tuple[float, int, str]] = []
        self._tx: list[tuple[float, int, str]] = []
        self._t0 = time.monotonic()

    def tap(self, direction: str, t_s: float, arb_id: int, data: bytes) -> None:
        """Frame tap: record one frame (t relative to the collector's creation)."""
        # data.hex(): bytes, bytearray and memoryview all have it; taken now, what the
        # caller does with its buffer afterwards does not matter.
        (self._rx if direction == "rx" else self._tx).append((t_s, arb_id, data.hex()))

    def take(self) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """Return and clear the frames collected since the last call, received and sent,
        each ``{"t": s since the collector's creation, "id": arb_id, "data": hex}``."""
        rx, tx = self._rx, self._tx
        self._rx, self._tx = [], []
        t0 = self._t0
        return (
            [{"t": t - t0, "id": arb_id, "data": data} for t, arb_id, data in rx],
            [{"t": t - t0, "id": arb_id, "data": data} for t, arb_id, data in tx],
        )

"""The raw frames of a cycle, for the run log's ``/can/rx`` and ``/can/tx``, and the
loop's other helpers for payloads built in the log's shape."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

__all__ = ["FrameCollector", "shaped_writer", "to_ns_us"]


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
        each ``{"t": s since the collector's creation, "id": arb_id, "data": hex}``.

        ``t`` is given to the nanosecond, the resolution of the monotonic clock it comes
        from (what the run log stores: :mod:`hil.runlog.topics`), rounded here once,
        where the items are made, instead of copied and rounded again by the recorder.
        """
        rx, tx = self._rx, self._tx
        self._rx, self._tx = [], []
        t0 = self._t0
        return (
            [{"t": round((t - t0) * 1e9) / 1e9, "id": i, "data": d} for t, i, d in rx],
            [{"t": round((t - t0) * 1e9) / 1e9, "id": i, "data": d} for t, i, d in tx],
        )


def shaped_writer(rec: Any) -> Callable[[str, int, dict[str, Any]], None]:
    """``rec.write_shaped`` where the run's recorder has one (payloads already in the
    log's shape: :meth:`hil.runlog.recording.McapRecorder.write_shaped`), else
    ``rec.write``."""
    put: Callable[[str, int, dict[str, Any]], None] = getattr(rec, "write_shaped", rec.write)
    return put


def to_ns_us(value_us: float) -> float:
    """A host clock interval in µs to the nanosecond (the clock's resolution: what the
    run log stores for ``/timing``, :mod:`hil.runlog.topics`)."""
    return round(value_us * 1e3) / 1e3

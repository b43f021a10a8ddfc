"""The raw frames of a cycle, for the run log's ``/can/rx`` and ``/can/tx``, and the
loop's other helpers for payloads built in the log's shape."""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Iterable
from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import Any

from drivers.types import FrameData

__all__ = [
    "CyclePut",
    "FrameCollector",
    "LoopWriters",
    "Put",
    "flush_check",
    "shaped_writer",
    "to_ns_us",
    "topic_writer",
]

Put = Callable[[int, dict[str, Any]], None]
"""``put(log_time_ns, payload)``: one message of one topic (:func:`topic_writer`)."""

CyclePut = Callable[
    [int, dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any] | None],
    None,
]
"""``put_cycle(log_time_ns, feedback, controller, command, timing, truth)``: a cycle's
``/feedback``, ``/controller``, ``/command``, ``/timing`` and ``/sim/truth`` (None: no
message) in one call (:attr:`LoopWriters.cycle`)."""


class FrameCollector:
    """Collects the raw frames of the current cycle for ``/can/rx`` and ``/can/tx``.

    Pass :attr:`tap` to the card as its frame tap (with its ``frames`` attribute, the
    :data:`drivers.types.FrameSetTap` of a set read together); :attr:`take` returns the
    cycle's frames, each already the ``{"t", "id", "data"}`` item the run log stores.
    """

    tap: Callable[[str, float, int, bytes], None]
    """Frame tap ``tap(direction, t_s, arb_id, data)``: record one frame (``direction``
    ``"rx"`` or ``"tx"``, ``t_s`` the host's monotonic clock)."""

    take: Callable[[], tuple[list[dict[str, Any]], list[dict[str, Any]]]]
    """``take()``: return and clear the frames collected since the last call, received
    and sent, each ``{"t": s since the collector's creation, "id": arb_id, "data": hex}``.

    ``t`` is given to the nanosecond, the resolution of the monotonic clock it comes
    from (what the run log stores: :mod:`hil.runlog.topics`), rounded once where the item
    is made instead of copied and rounded again by the recorder."""

    def __init__(self) -> None:
        t0 = time.monotonic()
        self._t0 = t0
        rx: list[dict[str, Any]] = []
        tx: list[dict[str, Any]] = []
        last_t_s = -math.inf  # (no frame's: the first is rounded)
        last_t = 0.0

        # Closures, not methods: the card calls the tap for every frame (~7 a cycle) and
        # a method's attribute loads were most of it. Each frame is made its log item at
        # once (one dict, no tuple in between to be unpacked into it by take()). Frames
        # read in one go share their time (a cycle's 5 feedback frames one): a rounding
        # is ~1 k instructions, so a time is rounded once for the frames that have it.
        # The work here is after a sent frame is on the wire (the driver taps it then).
        def tap(direction: str, t_s: float, arb_id: int, data: bytes) -> None:
            nonlocal last_t_s, last_t
            if t_s != last_t_s:
                last_t_s = t_s
                last_t = round((t_s - t0) * 1e9) / 1e9
            # data.hex(): bytes, bytearray and memoryview all have it; taken now, what
            # the caller does with its buffer afterwards does not matter.
            item = {"t": last_t, "id": arb_id, "data": data.hex()}
            if direction == "rx":
                rx.append(item)
            else:
                tx.append(item)

        # The tap of a set of frames read together (drivers.types.FrameSetTap: a cycle's
        # five feedback frames, one call instead of five). Their buffers are the
        # transport's and are hexed here, at once: the driver need not copy them.
        def tap_set(direction: str, t_s: float, frames: Iterable[tuple[int, FrameData]]) -> None:
            nonlocal last_t_s, last_t
            if t_s != last_t_s:
                last_t_s = t_s
                last_t = round((t_s - t0) * 1e9) / 1e9
            t = last_t
            append = rx.append if direction == "rx" else tx.append
            for arb_id, data in frames:  # (a loop: a comprehension is a call more in 3.11)
                append({"t": t, "id": arb_id, "data": data.hex()})

        def take() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
            nonlocal rx, tx
            out = rx, tx
            rx, tx = [], []
            return out

        tap.frames = tap_set  # type: ignore[attr-defined]  # (FrameSetTap's place)
        self.tap = tap
        self.take = take


def topic_writer(rec: Any, topic: str, *, shaped: bool = True, finite: bool = False) -> Put | None:
    """``put(log_time_ns, payload)`` of ``topic`` into the run's recorder, found once a
    run: the recorder's own ``writer(topic)`` where it has one
    (:meth:`hil.runlog.recording.McapRecorder.writer`: the payload is the caller's, in
    its file shape, and the caller checks the flush policy: :func:`flush_check`), else
    its ``write_shaped`` (``shaped``) or ``write`` bound to the topic. None: the recorder
    keeps no such topic (a ``topics`` set without it: ``hil sweep``'s), so the caller
    need not build the payload. ``finite``: the caller's payloads hold no None and no
    non-finite float, by construction (the writer need not look for them)."""
    topics = getattr(rec, "topics", None)
    if isinstance(topics, AbstractSet) and topic not in topics:
        return None
    make = getattr(rec, "writer", None)
    if callable(make):
        put: Put = make(topic, finite=True) if finite else make(topic)
        return put
    write = getattr(rec, "write_shaped", rec.write) if shaped else rec.write
    return functools.partial(write, topic)


def flush_check(rec: Any) -> Callable[[], None] | None:
    """The recorder's ``flush_if_due`` (its flush policy, once a cycle), or None."""
    check = getattr(rec, "flush_if_due", None)
    return check if callable(check) else None


@dataclass(frozen=True, slots=True)
class LoopWriters:
    """The loop's writer of each topic it writes every cycle (None: not written), and the
    recorder's flush check (:func:`flush_check`)."""

    fb: Put | None = None
    ctl: Put | None = None
    cmd: Put | None = None
    timing: Put | None = None
    truth: Put | None = None
    rx: Put | None = None
    tx: Put | None = None
    flush: Callable[[], None] | None = None
    cycle: CyclePut | None = None

    @classmethod
    def of(cls, rec: Any, *, truth: bool, frames: bool) -> LoopWriters:
        """The writers into ``rec`` (None: none at all); ``/sim/truth`` if ``truth``, the
        frames' topics if ``frames``. ``/controller`` goes to ``write``, not
        ``write_shaped``, where the recorder has no ``writer``: its weight rows are the
        recorder's to shape. ``/timing`` and the frames are ``finite``: the loop's
        ``round()`` of each of their floats would raise on a NaN or an infinity, and
        their other values are ints and hex strings; ``/command`` too: its ``u`` and
        ``u_raw`` are :meth:`~hil.control.safety.SafetyMonitor.limit`'s, which raises on
        a command that is not finite, ``t`` is ``k`` periods.

        ``cycle``: the recorder's ``cycle_writer`` of the first five
        (:func:`hil.runlog.topic_writer.cycle_writer`: a cycle's five messages in one
        call), where it has one and can join them; None: the loop calls each."""
        if rec is None:
            return cls()
        fb = topic_writer(rec, "/feedback")
        ctl = topic_writer(rec, "/controller", shaped=False)
        cmd = topic_writer(rec, "/command", finite=True)
        timing = topic_writer(rec, "/timing", finite=True)
        truth_put = topic_writer(rec, "/sim/truth") if truth else None
        join = getattr(rec, "cycle_writer", None)
        cycle = None
        if callable(join) and None not in (fb, ctl, cmd, timing) and (truth_put or not truth):
            cycle = join(fb, ctl, cmd, timing, truth_put)
        return cls(
            fb=fb,
            ctl=ctl,
            cmd=cmd,
            timing=timing,
            truth=truth_put,
            rx=topic_writer(rec, "/can/rx", finite=True) if frames else None,
            tx=topic_writer(rec, "/can/tx", finite=True) if frames else None,
            flush=flush_check(rec),
            cycle=cycle,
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

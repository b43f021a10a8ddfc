"""A CAN link between two ends in one process: :func:`local_bus_pair`.

The host's :class:`drivers.local_card.LocalCard` and a co-simulated card (``hil run
--backend vcan`` without a kernel ``vcan0``) share one thread: the card is polled from
the host's own thread before every wait. python-can's ``virtual`` interface works for
that, but it is built for any number of receivers in any number of threads: it deep-copies
every frame once per receiver and queues it through a ``queue.Queue`` (a lock and a
condition per put and get), and every frame is a :class:`can.Message` of twelve fields
built and read again. A link with exactly two ends, both in this process, needs none of it.

A frame on a :class:`LocalBus` is what the card protocol needs of a CAN frame: an
``(arb_id, data)`` tuple of an 11-bit data frame (``data`` bytes, 0..8 of them), or
``(ERROR_FRAME_ID, b"")`` for a CAN error frame (a simulated bus-off). No python-can is
imported: a lockstep run does without it (issue #24). Each end's :meth:`LocalBus.send`
appends the tuple to the other end's inbox (a :class:`collections.deque`), and
:meth:`LocalBus.recv` takes from its own: the receiver gets the very tuple sent. Order is
kept per direction; nothing is dropped, except what is sent to an end that is shut down
(as on any bus).

Waiting: ``recv(timeout_s)`` on an empty inbox sleeps in slices of at most
:data:`WAIT_SLICE_S` until a frame arrives or the timeout ends. In the cooperative
(single-thread) use nothing can arrive while the one thread sleeps, so this is the wait
a bus would do; a peer in another thread is also served (a deque's ``append``,
``extend`` and ``popleft`` are atomic), with at most one slice of extra latency.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterable
from typing import Final, TypeAlias

__all__ = ["ERROR_FRAME_ID", "WAIT_SLICE_S", "LinkFrame", "LocalBus", "local_bus_pair"]

#: Longest sleep of a waiting ``recv`` between two looks at the inbox, s.
WAIT_SLICE_S: Final = 0.0002

ERROR_FRAME_ID: Final = -1
"""The ``arb_id`` of a CAN error frame on a :class:`LocalBus` (with ``data`` ``b""``):
what :data:`sim_backend.faults.ERROR_FRAME` stands for (a test holds them equal)."""

LinkFrame: TypeAlias = tuple[int, bytes]
"""``(arb_id, data)``: an 11-bit data frame, or ``(ERROR_FRAME_ID, b"")``."""


class LocalBus:
    """One end of an in-process two-ended CAN link (make both with :func:`local_bus_pair`).

    Args:
        channel: a name, for :attr:`channel_info`.
    """

    def __init__(self, channel: str) -> None:
        self._inbox: deque[LinkFrame] = deque()
        self._peer: LocalBus | None = None
        self._is_shutdown = False
        self.channel = channel
        self.channel_info = f"hil local bus {channel}"

    def send(self, arb_id: int, data: bytes) -> None:
        """Hand one frame to the other end (never blocks).

        Raises:
            ConnectionError: this end is shut down.
        """
        if self._is_shutdown:
            raise ConnectionError(f"{self.channel_info} is shut down")
        peer = self._peer
        if peer is not None and not peer._is_shutdown:
            peer._inbox.append((arb_id, data))
        # else nobody listening: lost, as on any bus

    def send_many(self, frames: Iterable[LinkFrame]) -> None:
        """Hand ``frames`` to the other end, in order (one call for a card's answers).

        Raises:
            ConnectionError: this end is shut down.
        """
        if self._is_shutdown:
            raise ConnectionError(f"{self.channel_info} is shut down")
        peer = self._peer
        if peer is not None and not peer._is_shutdown:
            peer._inbox.extend(frames)

    def recv(self, timeout_s: float | None = 0.0) -> LinkFrame | None:
        """The next frame sent to this end, waiting up to ``timeout_s`` s (None: forever).

        Raises:
            ConnectionError: this end is shut down.
        """
        inbox = self._inbox
        if inbox:
            return inbox.popleft()
        if self._is_shutdown:
            raise ConnectionError(f"{self.channel_info} is shut down")
        if timeout_s is not None and timeout_s <= 0.0:
            return None
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not inbox:
            if self._is_shutdown:
                raise ConnectionError(f"{self.channel_info} is shut down")
            if deadline is None:
                time.sleep(WAIT_SLICE_S)
                continue
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            time.sleep(min(remaining, WAIT_SLICE_S))
        return inbox.popleft()

    def shutdown(self) -> None:
        """Close this end (idempotent); what was not received is dropped."""
        self._is_shutdown = True
        self._inbox.clear()

    @property
    def inbox(self) -> deque[LinkFrame]:
        """The frames sent to this end and not received yet, oldest first: a reader in
        the sending thread (a co-simulated card polled by the host) may take them with
        ``popleft`` instead of :meth:`recv` (nothing is in it once this end is shut
        down)."""
        return self._inbox

    @property
    def is_shutdown(self) -> bool:
        """True once :meth:`shutdown` was called."""
        return self._is_shutdown

    @property
    def pending(self) -> int:
        """Frames sent to this end and not received yet."""
        return len(self._inbox)


def local_bus_pair(channel: str = "local") -> tuple[LocalBus, LocalBus]:
    """The two ends of a new in-process link: what one sends, the other receives."""
    a, b = LocalBus(channel), LocalBus(channel)
    a._peer, b._peer = b, a
    return a, b

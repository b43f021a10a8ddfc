"""A CAN bus between two ends in one process: :func:`local_bus_pair`.

The host's :class:`drivers.can_card.CanCard` and a co-simulated card (``hil run
--backend vcan`` without a kernel ``vcan0``) share one thread: the card is polled from
the host's own thread before every wait. python-can's ``virtual`` interface works for
that, but it is built for any number of receivers in any number of threads: it deep-copies
every frame once per receiver and queues it through a ``queue.Queue`` (a lock and a
condition per put and get), ~6 µs a frame and seven frames a cycle. A bus with exactly
two ends needs none of it.

:class:`LocalBus` is a :class:`can.BusABC`, so nothing above it changes: each end's
``send`` appends the message to the other end's inbox (a :class:`collections.deque`), and
``recv`` takes from its own. The receiver gets the very object sent, stamped with the
send time (``time.time()``, as the virtual bus does) and the channel name: **a sender
must not change a message after sending it** (CanCard and SimCanNode build a new one per
frame). Order is kept per direction; nothing is dropped, except what is sent to an end
that is shut down (as on the virtual bus).

Waiting: ``recv(timeout)`` on an empty inbox sleeps in slices of at most
:data:`WAIT_SLICE_S` until a message arrives or the timeout ends. In the cooperative
(single-thread) use nothing can arrive while the one thread sleeps, so this is the wait
the virtual bus would do; a peer in another thread is also served (a deque's ``append``
and ``popleft`` are atomic), with at most one slice of extra latency. Filters
(``can_filters``, :meth:`can.BusABC.set_filters`) are honoured on the generic path.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any, Final

import can

__all__ = ["WAIT_SLICE_S", "LocalBus", "local_bus_pair"]

#: Longest sleep of a waiting ``recv`` between two looks at the inbox, s.
WAIT_SLICE_S: Final = 0.0002


class LocalBus(can.BusABC):
    """One end of an in-process two-ended CAN bus (make both with :func:`local_bus_pair`).

    Args:
        channel: a name for :attr:`channel_info` and the messages' ``channel``.
        kwargs: :class:`can.BusABC`'s (``can_filters``).
    """

    def __init__(self, channel: str, **kwargs: Any) -> None:
        self._inbox: deque[can.Message] = deque()
        self._peer: LocalBus | None = None
        self._channel = channel
        self.channel_info = f"hil local bus {channel}"
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Hand ``msg`` to the other end (never blocks: ``timeout`` is not needed).

        Raises:
            can.CanOperationError: this end is shut down.
        """
        if self._is_shutdown:
            raise can.CanOperationError("Cannot operate on a closed bus")
        peer = self._peer
        if peer is None or peer._is_shutdown:
            return  # nobody listening: lost, as on any bus (the virtual bus too)
        msg.timestamp = time.time()
        msg.channel = self._channel
        peer._inbox.append(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next message sent to this end, waiting up to ``timeout`` s (None: forever).

        Raises:
            can.CanOperationError: this end is shut down.
        """
        # The common cases written out: a message already there, no filters; or none
        # there and no wait (each poll of a co-simulated card ends with one of those).
        inbox = self._inbox
        if inbox:
            if self._filters is None and not self._is_shutdown:
                return inbox.popleft()
        elif timeout is not None and timeout <= 0.0:
            if self._is_shutdown:
                raise can.CanOperationError("Cannot operate on a closed bus")
            return None
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._is_shutdown:
            raise can.CanOperationError("Cannot operate on a closed bus")
        inbox = self._inbox
        if inbox:
            return inbox.popleft(), False
        if timeout is not None and timeout <= 0.0:
            return None, False
        deadline = None if timeout is None else time.monotonic() + timeout
        while not inbox:
            if deadline is None:
                time.sleep(WAIT_SLICE_S)
                continue
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None, False
            time.sleep(min(remaining, WAIT_SLICE_S))
        return inbox.popleft(), False

    def shutdown(self) -> None:
        """Close this end (idempotent); what was not received is dropped."""
        super().shutdown()
        self._inbox.clear()

    @property
    def pending(self) -> int:
        """Messages sent to this end and not received yet."""
        return len(self._inbox)


def local_bus_pair(channel: str = "local") -> tuple[LocalBus, LocalBus]:
    """The two ends of a new in-process bus: what one sends, the other receives."""
    a, b = LocalBus(channel), LocalBus(channel)
    a._peer, b._peer = b, a
    return a, b

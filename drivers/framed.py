"""The transport-independent protocol logic of a card: :class:`FramedCard`.

:class:`FramedCard` implements :class:`drivers.base.Card` on *decoded messages*
of :mod:`firmware_protocol`: handshake, Ack handling, feedback assembly, count
and clock unwrapping, SI conversion, statistics and the frame tap. The session state
and the requests that wait for an Ack are :class:`drivers.framed_session.FramedSession`'s;
this module holds the cyclic path (sync, command, read_feedback), once per cycle. It only
needs two transport primitives, :meth:`FramedCard._send_frame` and
:meth:`FramedCard._recv_frame`, plus :meth:`FramedCard._close_transport`;
:class:`drivers.can_card.CanCard` implements them over python-can.

Building a frame (:func:`firmware_protocol.encode`) and doing the I/O
(``_send_frame``) are separate steps.

Timestamps (``Feedback.rx_time_s`` and the tap's ``t_s``) come from the card's
``clock`` (default :func:`time.monotonic`, seconds); deadlines always use
:func:`time.monotonic`.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import time
from collections import deque
from typing import Final, cast

from drivers.errors import (
    CardTimeout,
    ProtocolError,
)
from drivers.framed_session import LATE_FRAMES_MAX, READY_FRAMES_MAX, FramedSession
from drivers.types import AxisStatus, Feedback
from drivers.wire import (
    AXES,
    AXIS_FEEDBACK_KEYED,
    AXIS_FEEDBACK_SIZE,
    COMMAND_LAYOUT,
    COMMAND_MODES,
    FEEDBACK_TIME_LAYOUT,
    FEEDBACK_TIME_SIZE,
    SEQ_MASK,
    SETPOINT_MAX,
    SETPOINT_MIN,
    STATE_BY_CODE,
    STATUS_KEY_VALID,
    SYNC_LAYOUT,
)
from firmware_protocol import decode
from firmware_protocol.messages import (
    AXIS_COUNT,
    AXIS_MASK_ALL,
    SETPOINT_SCALE,
    CardState,
    CommandMode,
    FaultCode,
)

__all__ = ["FramedCard"]

_remainder = math.remainder
_PI: Final = math.pi
_TWO_PI: Final = 2.0 * math.pi  # drivers.types.wrap_to_pi's


class _FeedbackSlots:
    """:class:`Feedback`'s slots, in its field order, set by a plain ``__init__``: an
    instance whose class is then set to Feedback (``__class__`` assignment between two
    classes of the same slots) is the Feedback the constructor makes, for a fifth of what
    the frozen ``__init__`` costs (one ``object.__setattr__`` a field) and less than ten
    slot setters' calls (~5 k instructions a cycle less; once a cycle, checked against
    the constructor on a sample: :func:`_by_class_swap`)."""

    __slots__ = tuple(f.name for f in dataclasses.fields(Feedback))

    def __init__(
        self,
        k: int,
        seq: int,
        card_time_s: float,
        counts: tuple[int, ...],
        raw_counts: tuple[int, ...],
        y: tuple[float, ...],
        status: tuple[AxisStatus, ...],
        boot_counter: int,
        state: CardState,
        rx_time_s: float,
    ) -> None:
        self.k = k
        self.seq = seq
        self.card_time_s = card_time_s
        self.counts = counts
        self.raw_counts = raw_counts
        self.y = y
        self.status = status
        self.boot_counter = boot_counter
        self.state = state
        self.rx_time_s = rx_time_s


def _by_class_swap() -> bool:
    """Whether a :class:`_FeedbackSlots` turned into a Feedback is the Feedback of the
    same values (the same fields in the same slots, no ``__post_init__``)."""
    if hasattr(Feedback, "__post_init__") or _FeedbackSlots.__slots__ != getattr(
        Feedback, "__slots__", ()
    ):
        return False
    values = (7, 7, 0.5, (1, 2, 3, 4), (1, 2, 3, 4), (0.1,), (), 3, CardState.READY, 1.5)
    try:
        fast: object = _FeedbackSlots(*values)
        fast.__class__ = Feedback
    except TypeError:  # another layout (another Python): the constructor
        return False
    return type(fast) is Feedback and fast == Feedback(*values)


_CLASS_SWAP: Final = _by_class_swap()

# Distinct four-axis status combinations kept (see FramedCard._status_set).
_STATUS_SETS_MAX: Final = 256


class FramedCard(FramedSession):
    """The protocol logic of a card, on top of an abstract frame transport.

    Subclasses implement :meth:`_send_frame`, :meth:`_recv_frame` and
    :meth:`_close_transport`; the arguments are :class:`FramedSession`'s.
    """

    # -- cyclic path -------------------------------------------------------------

    def sync(self, k: int) -> None:
        """Send Sync(seq = k & 0xFFFF): the card latches its encoders."""
        data = SYNC_LAYOUT.pack(k & SEQ_MASK)
        if self._closed or self._refused:  # (once a cycle: no call more than needed)
            self._transmit_msg(decode(self._sync_id, data)[1])  # raises the right error
            return
        t_s = self._send_frame(self._sync_id, data)
        self._n_tx += 1
        if self._tap is not None:
            self._tap("tx", self._clock() if t_s is None else t_s, self._sync_id, data)

    def command(
        self,
        k: int,
        setpoint: float,
        axis: int = 0,
        mode: CommandMode = CommandMode.ACCELERATION,
    ) -> None:
        """Send the setpoint answering cycle ``k``: m/s^2 (ACCELERATION) or m/s (VELOCITY).

        Raises:
            ValueError: setpoint not finite or beyond the wire range (±2147).
            ProtocolError: axis outside 0..3.
        """
        # NaN fails both comparisons, so this also rejects non-finite values.
        if not SETPOINT_MIN <= setpoint <= SETPOINT_MAX:
            raise ValueError(
                f"setpoint {setpoint!r} not finite or outside ±{SETPOINT_MAX:.3f} (m/s^2 or m/s)"
            )
        if axis not in AXES or mode not in COMMAND_MODES:
            raise ProtocolError(f"Command: axis {axis!r} or mode {mode!r} invalid")
        try:
            data = COMMAND_LAYOUT.pack(k & SEQ_MASK, axis, mode, round(setpoint / SETPOINT_SCALE))
        except struct.error as err:  # rounding at the very edge of the i32 range
            raise ValueError(f"setpoint {setpoint!r} outside the wire range") from err
        if self._closed or self._refused:
            self._transmit_msg(decode(self._command_id, data)[1])  # raises the right error
            return
        t_s = self._send_frame(self._command_id, data)
        self._n_tx += 1
        if self._tap is not None:
            self._tap("tx", self._clock() if t_s is None else t_s, self._command_id, data)

    def read_feedback(self, k: int, timeout_s: float) -> Feedback:
        """Collect the four AxisFeedback frames and the FeedbackTime of cycle ``k``.

        Frames of another seq are dropped (``stats.stale``), frames of other
        nodes too (``stats.foreign``), malformed frames are logged and dropped
        (``stats.malformed``); heartbeats and fault events are recorded. A
        FeedbackTime arriving before all four axes keeps the wait going.

        Raises:
            CardTimeout: the set was not complete within ``timeout_s``.
        """
        seq = k & SEQ_MASK
        queue = self._rx_queue
        if queue is not None and len(queue) >= 5:
            fb = self._queued_set(k, seq, queue)
            if fb is not None:
                return fb
        raw = self._fb_raw
        keys = self._fb_keys
        axis_by_id = self._axis_by_id
        time_id = self._feedback_time_id
        recv = self._recv_frame
        ready = self._recv_ready
        tap = self._tap
        unpack_axis_feedback = AXIS_FEEDBACK_KEYED.unpack
        unpack_feedback_time = FEEDBACK_TIME_LAYOUT.unpack
        key_valid = STATUS_KEY_VALID
        state_by_code = STATE_BY_CODE
        have = 0
        closing: tuple[int, int, CardState] | None = None  # (card_time_us, boot, state)
        rx_time_s = 0.0
        monotonic = time.monotonic
        deadline = monotonic() + timeout_s
        late = 0
        # Frames already queued are taken without a look at the clock (a set of five is
        # there at once on an in-process link); after READY_FRAMES_MAX of them every
        # frame goes the way that checks the deadline (a babbling peer is still bounded).
        n_ready = READY_FRAMES_MAX if ready is not None else 0
        n_rx = 0
        try:
            while True:
                frame = None
                if n_ready:
                    n_ready -= 1
                    frame = ready()  # type: ignore[misc]  # not None when n_ready
                if frame is None:
                    remaining = deadline - monotonic()
                    if remaining <= 0.0:
                        # Past the deadline, frames already queued are still taken: a
                        # host-side hiccup must not discard a set that arrived in time.
                        late += 1
                        if late > LATE_FRAMES_MAX:
                            break
                        remaining = 0.0
                    frame = recv(remaining)
                    if frame is None:
                        if late:
                            break
                        continue
                arb_id, data, t_s = frame
                n_rx += 1
                if tap is not None:
                    tap("rx", t_s, arb_id, data if data.__class__ is bytes else bytes(data))
                axis = axis_by_id.get(arb_id)
                if axis is not None:
                    # fast_axis_feedback() written out (four frames a cycle), its two
                    # checks of status and fault one look-up of their u16 key.
                    if len(data) == AXIS_FEEDBACK_SIZE:
                        count, fb_seq, key = unpack_axis_feedback(data)
                        if key_valid[key]:
                            if fb_seq == seq:
                                raw[axis] = count
                                keys[axis] = key  # the status, built at the end
                                have |= 1 << axis
                                if have == AXIS_MASK_ALL and closing is not None:
                                    return self._assembled(k, seq, closing, rx_time_s)
                            else:
                                self._n_stale += 1
                            continue
                elif arb_id == time_id:
                    # fast_feedback_time() written out (once a cycle).
                    if len(data) == FEEDBACK_TIME_SIZE:
                        ft_seq, t_us, boot, code = unpack_feedback_time(data)
                        state = state_by_code[code]
                        if state is not None:
                            if ft_seq == seq:
                                closing = (t_us, boot, state)
                                rx_time_s = t_s
                                if have == AXIS_MASK_ALL:
                                    return self._assembled(k, seq, closing, rx_time_s)
                            else:
                                self._n_stale += 1
                            continue
                # everything else (and anything the fast path refused) goes the generic way
                msg = self._decode_own(arb_id, data)
                if msg is not None:
                    self._dispatch(msg)
                if not have and closing is None and queue is not None and len(queue) >= 5:
                    # what came ahead of the set (the card's heartbeat, every 100 ms) is
                    # taken: the set itself may now be at the head of the queue
                    fb = self._queued_set(k, seq, queue)
                    if fb is not None:
                        return fb
        finally:
            self._n_rx += n_rx
        self._n_timeouts += 1
        missing = [i for i in range(AXIS_COUNT) if not have & (1 << i)]
        raise CardTimeout(
            f"incomplete feedback for k={k} (seq {seq}) from card node {self._node_id} "
            f"within {timeout_s * 1e3:.1f} ms: missing axes {missing or 'none'}"
            f"{'' if closing is not None else ', no FeedbackTime'}"
        )

    # -- internals ------------------------------------------------------------------

    def _queued_set(self, k: int, seq: int, queue: deque[tuple[int, bytes]]) -> Feedback | None:
        """read_feedback's fast path (nearly every cycle on an in-process link): when the
        five frames at the head of the transport's queue are this cycle's set in order
        (axes 0..3, then the FeedbackTime), each well formed, they are taken, tapped and
        assembled in one step, as the frame-by-frame path would (the same counts, tap
        calls and Feedback). Anything else returns None and leaves the queue as it was
        for the frame-by-frame path, which handles every case."""
        alone = len(queue) == 5  # the set and nothing else (nearly every lockstep cycle)
        if alone:
            (a0, d0), (a1, d1), (a2, d2), (a3, d3), (a4, d4) = queue
        else:
            (a0, d0), (a1, d1), (a2, d2), (a3, d3), (a4, d4) = (
                queue[0],
                queue[1],
                queue[2],
                queue[3],
                queue[4],
            )
        if (a0, a1, a2, a3, a4) != self._set_ids:
            return None
        unpack = AXIS_FEEDBACK_KEYED.unpack
        try:  # (an unpack is also the length check: a payload of another size raises)
            c0, s0, k0 = unpack(d0)
            c1, s1, k1 = unpack(d1)
            c2, s2, k2 = unpack(d2)
            c3, s3, k3 = unpack(d3)
            ft_seq, t_us, boot, code = FEEDBACK_TIME_LAYOUT.unpack(d4)
        except (struct.error, TypeError):
            return None
        state = STATE_BY_CODE[code]
        valid = STATUS_KEY_VALID
        if not (
            s0 == seq
            and s1 == seq
            and s2 == seq
            and s3 == seq
            and ft_seq == seq
            and state is not None
            and valid[k0]
            and valid[k1]
            and valid[k2]
            and valid[k3]
        ):
            return None
        self._n_rx += 5
        t_s = self._rx_queue_s
        tap = self._tap
        if tap is not None:
            # the set itself when it is all the queue holds (no tuple of it to build)
            frames = queue if alone else ((a0, d0), (a1, d1), (a2, d2), (a3, d3), (a4, d4))
            tap_set = self._tap_set
            if tap_set is not None:
                tap_set("rx", t_s, frames)  # one call for the five (the buffers as they are)
            else:
                for arb_id, data in frames:
                    tap("rx", t_s, arb_id, data if data.__class__ is bytes else bytes(data))
        if alone:
            queue.clear()
        else:
            popleft = queue.popleft
            popleft()
            popleft()
            popleft()
            popleft()
            popleft()
        key = k0 | k1 << 16 | k2 << 32 | k3 << 48
        return self._assemble(k, seq, c0, c1, c2, c3, key, t_us, boot, state, t_s)

    def _assembled(
        self, k: int, seq: int, closing: tuple[int, int, CardState], rx_time_s: float
    ) -> Feedback:
        """The Feedback of the set read_feedback collected frame by frame."""
        r0, r1, r2, r3 = self._fb_raw
        k0, k1, k2, k3 = self._fb_keys
        t_us, boot, state = closing
        key = k0 | k1 << 16 | k2 << 32 | k3 << 48
        return self._assemble(k, seq, r0, r1, r2, r3, key, t_us, boot, state, rx_time_s)

    def _assemble(
        self,
        k: int,
        seq: int,
        r0: int,
        r1: int,
        r2: int,
        r3: int,
        key: int,
        t_us: int,
        boot: int,
        state: CardState,
        rx_time_s: float,
    ) -> Feedback:
        """The Feedback of a complete set: raw counts ``r0..r3``, the four axes' status
        key (each axis's ``status | fault << 8`` in 16 bits, axis 0 lowest), and the
        FeedbackTime's fields."""
        raw = (r0, r1, r2, r3)  # (the Feedback's raw_counts and the unwrapper's)
        counts = self._unwrap.counts4(r0, r1, r2, r3, raw)
        time_us = self._unwrap.time_us(t_us)
        if boot != self._seen_boot:
            self._note_boot(boot)
        xy = self._si_xy  # (_to_si's common case, without its call)
        y = xy(counts) if xy is not None else self._to_si(counts)
        # The four axes' status as one key: the same set of AxisStatus objects, built
        # once per distinct combination (nearly always one for a whole run).
        status = self._status_sets.get(key)
        if status is None:
            status = self._status_set(key)
        if not _CLASS_SWAP:
            return Feedback(
                k=k,
                seq=seq,
                card_time_s=time_us * 1e-6,
                counts=counts,
                raw_counts=raw,
                y=y,
                status=status,
                boot_counter=boot,
                state=state,
                rx_time_s=rx_time_s,
            )
        made: object = _FeedbackSlots(
            k, seq, time_us * 1e-6, counts, raw, y, status, boot, state, rx_time_s
        )
        made.__class__ = Feedback  # (_FeedbackSlots: the same slots)
        return cast(Feedback, made)

    def _status_set(self, key: int) -> tuple[AxisStatus, ...]:
        """The four axes' :class:`AxisStatus` of a status key (see :meth:`_assemble`),
        built and kept (a bounded number of them: a card flapping through every flag
        combination must not grow the cache without end)."""
        cache = self._status_cache
        status = []
        for axis in range(AXIS_COUNT):
            wire = key >> (16 * axis) & 0xFFFF  # status | fault << 8
            ast = cache.get(wire)
            if ast is None:
                ast = cache[wire] = AxisStatus.from_wire(wire & 0xFF, FaultCode(wire >> 8))
            status.append(ast)
        sets = self._status_sets
        if len(sets) >= _STATUS_SETS_MAX:
            sets.clear()
        result = sets[key] = tuple(status)
        return result

    def _to_si(self, counts: tuple[int, ...]) -> tuple[float, ...]:
        """Each axis's :meth:`AxisConfig.to_si` of its unwrapped count, in axis order:
        written out for plain AxisConfig axes (the same operations, without two calls
        an axis), through ``to_si`` for any other."""
        xy = self._si_xy
        if xy is not None:
            return xy(counts)
        si_axes = self._si_axes
        if not si_axes:
            return tuple([ax.to_si(counts[i]) for i, ax in enumerate(self._axes)])
        y = []
        for (zero_count, counts_per_unit, angle), count in zip(si_axes, counts, strict=False):
            value = (count - zero_count) / counts_per_unit
            if angle:  # wrap_to_pi()
                value = _remainder(value, _TWO_PI)
                if value <= -_PI:
                    value = _PI
            y.append(value)
        return tuple(y)

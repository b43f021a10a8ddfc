"""The 200 Hz loop's way into a run log: one function per topic, made once a run.

:meth:`hil.runlog.recording.McapRecorder.writer` returns ``put(log_time_ns, payload)``
for one topic, built here. It is the recorder's :meth:`write_shaped` with everything
that is the same for every message of the topic taken out of the call: the channel is
looked up once, the sinks and observers are bound (a topic with neither gets a function
without their loops), and the flush policy is checked once a cycle
(:meth:`~hil.runlog.recording.McapRecorder.flush_if_due`), not on every message. Left per
message: the encode, one scan of its bytes for an object's ``null`` (the slow encode
then leaves that value out, as :meth:`write` does), the SDK's append, a count.

Why the shape is this one: a logged lockstep cycle writes ~7 messages and each Python
call, attribute load and clock reading of each is paid ~1400 times a simulated second;
the encode and foxglove-sdk's append are the floor (tools/bench_recorder.py,
docs/benchmark.md).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final

import foxglove
import orjson

from hil.runlog.encode import ORJSON_FAST, encode_checked
from hil.runlog.topics import WEIGHT_ROWS

__all__ = [
    "CycleWriter",
    "TopicWriter",
    "create_channel",
    "cycle_writer",
    "make_writer",
    "rows_in_place",
]

TopicWriter = Callable[[int, dict[str, Any]], None]
"""``put(log_time_ns, payload)``: one message of the writer's topic."""

logger = logging.getLogger(__name__)

_NULL: Final = b":null"
# Looked for with ``data.find(_NULL)``, not ``_NULL in data``: a bytes ``in`` first tries
# its operand as an integer (``b"..." in data`` is also ``65 in data``) and makes and
# drops a TypeError, with its formatted message, on every message (~1 k instructions of
# the ~2.4 k of the test; valgrind, docs/benchmark.md).


def rows_in_place(payload: dict[str, Any]) -> None:
    """``/controller``'s 3-row weight matrices ``w`` and ``w_next`` as ``{"I": row,
    "P": row, "D": row}``, in ``payload`` itself (the key keeps its place: the same bytes
    as :func:`hil.runlog.topics.file_shape`'s copy)."""
    i, p, d = WEIGHT_ROWS
    w = payload.get("w")
    if isinstance(w, _ROWS) and len(w) == 3:
        payload["w"] = {i: w[0], p: w[1], d: w[2]}
    w = payload.get("w_next")
    if isinstance(w, _ROWS) and len(w) == 3:
        payload["w_next"] = {i: w[0], p: w[1], d: w[2]}


# A tuple of types, not ``list | tuple``: that expression builds a types.UnionType each
# time it is evaluated (twice a cycle here), and isinstance is slower with one.
_ROWS: Final = (list, tuple)


def make_writer(
    log: Callable[[bytes, int], None],
    sinks: tuple[Callable[[bytes, int], None], ...],
    observed: tuple[tuple[Callable[[int, Mapping[str, Any]], None], list[int] | None], ...],
    count: list[int],
    is_open: list[bool],
    *,
    rows: bool = False,
    finite: bool = False,
) -> TopicWriter:
    """``put(log_time_ns, payload)`` of one channel (module docstring).

    Args:
        log: the SDK channel's ``log``.
        sinks: as the recorder's channel has them.
        observed: the channel's observers, each with its gate (``[ns]`` or None:
            :meth:`~hil.runlog.recording.McapRecorder.observe`); a topic's one observer
            with a gate is called only for a message at ``log_time_ns >= gate[0]``.
        count: ``[n]``, incremented by each message written.
        is_open: ``[True]`` while the recorder is open (its close() sets it False).
        rows: ``/controller``: the weight rows put in place first (:func:`rows_in_place`;
            the payload is the caller's own, built for this message).
        finite: the producer's payloads hold no ``None`` and no non-finite float, by
            construction (the loop's ``/timing`` and frames): no scan of the bytes for
            an object's ``null``. (What orjson refuses still goes the slow way.)

    The function raises ValueError once the recorder is closed or for a negative log
    time, and TypeError for a payload JSON cannot represent (as ``write`` does).
    """
    # orjson.dumps(payload, None, ORJSON_FAST): positional (its keywords are parsed on
    # every call) and no ``default``: a value that would need jsonable (a numpy number)
    # makes it raise TypeError, and encode_checked, which has jsonable, encodes it as
    # before; a normal cycle has none (tests/hil/runlog/test_log_bytes.py).
    observers = tuple(fn for fn, _gate in observed)
    gate = observed[0][1] if len(observed) == 1 else None
    if not sinks and len(observed) <= 1 and (gate is not None or not observers):
        parts = _Parts(log, observers[0] if observers else None, gate, rows, finite, count, is_open)
    else:
        parts = None
    put = _make_put(log, sinks, observers, gate, count, is_open, rows=rows, finite=finite)
    put.parts = parts  # type: ignore[attr-defined]  # (cycle_writer's)
    return put


def _make_put(
    log: Callable[[bytes, int], None],
    sinks: tuple[Callable[[bytes, int], None], ...],
    observers: tuple[Callable[[int, Mapping[str, Any]], None], ...],
    gate: list[int] | None,
    count: list[int],
    is_open: list[bool],
    *,
    rows: bool,
    finite: bool,
) -> TopicWriter:
    """make_writer's function, in the shape its topic needs."""
    dumps = orjson.dumps
    fast = ORJSON_FAST

    if not sinks and not observers and not rows:
        if finite:

            def put_finite(log_time_ns: int, payload: dict[str, Any]) -> None:
                if not is_open[0] or log_time_ns < 0:
                    _refuse(is_open[0], log_time_ns)
                try:
                    data = dumps(payload, None, fast)
                except TypeError:
                    data = encode_checked(payload)
                log(data, log_time_ns)
                count[0] += 1

            return put_finite

        # The loop's usual topic: nothing but the encode, the check and the append.
        def put(log_time_ns: int, payload: dict[str, Any]) -> None:
            if not is_open[0] or log_time_ns < 0:
                _refuse(is_open[0], log_time_ns)
            try:
                data = dumps(payload, None, fast)
            except TypeError:
                data = encode_checked(payload)
            else:
                if data.find(_NULL) >= 0:
                    data = encode_checked(payload)
            log(data, log_time_ns)
            count[0] += 1

        return put

    if not sinks and not observers:
        # /controller without a live view: rows_in_place() written out (a call less).
        i, p, d = WEIGHT_ROWS

        def put_rows(log_time_ns: int, payload: dict[str, Any]) -> None:
            if not is_open[0] or log_time_ns < 0:
                _refuse(is_open[0], log_time_ns)
            w = payload.get("w")
            if isinstance(w, _ROWS) and len(w) == 3:
                payload["w"] = {i: w[0], p: w[1], d: w[2]}
            w = payload.get("w_next")
            if isinstance(w, _ROWS) and len(w) == 3:
                payload["w_next"] = {i: w[0], p: w[1], d: w[2]}
            try:
                data = dumps(payload, None, fast)
            except TypeError:
                data = encode_checked(payload)
            else:
                if data.find(_NULL) >= 0:
                    data = encode_checked(payload)
            log(data, log_time_ns)
            count[0] += 1

        return put_rows

    if not sinks and gate is not None and not rows:
        # The loop's topics the 3D scene observes, no live view: the scene, which draws
        # at 25 Hz, is called only when its gate says it wants the message (a call less
        # on most cycles).
        (observer,) = observers

        def put_gated(log_time_ns: int, payload: dict[str, Any]) -> None:
            if not is_open[0] or log_time_ns < 0:
                _refuse(is_open[0], log_time_ns)
            try:
                data = dumps(payload, None, fast)
            except TypeError:
                data = encode_checked(payload)
            else:
                if finite is False and data.find(_NULL) >= 0:
                    data = encode_checked(payload)
            log(data, log_time_ns)
            count[0] += 1
            if log_time_ns >= gate[0]:
                observer(log_time_ns, payload)

        return put_gated

    if not sinks:
        # The loop's topics the 3D scene observes: no live view.
        def put_observed(log_time_ns: int, payload: dict[str, Any]) -> None:
            if not is_open[0] or log_time_ns < 0:
                _refuse(is_open[0], log_time_ns)
            if rows:
                rows_in_place(payload)
            try:
                data = dumps(payload, None, fast)
            except TypeError:
                data = encode_checked(payload)
            else:
                if finite is False and data.find(_NULL) >= 0:
                    data = encode_checked(payload)
            log(data, log_time_ns)
            count[0] += 1
            for observer in observers:
                observer(log_time_ns, payload)

        return put_observed

    def put_all(log_time_ns: int, payload: dict[str, Any]) -> None:
        if not is_open[0] or log_time_ns < 0:
            _refuse(is_open[0], log_time_ns)
        if rows:
            rows_in_place(payload)
        try:
            data = dumps(payload, None, fast)
        except TypeError:
            data = encode_checked(payload)
        else:
            if finite is False and data.find(_NULL) >= 0:
                data = encode_checked(payload)
        log(data, log_time_ns)
        for sink in sinks:
            sink(data, log_time_ns)
        count[0] += 1
        for observer in observers:
            observer(log_time_ns, payload)

    return put_all


@dataclass(frozen=True, slots=True)
class _Parts:
    """What a writer without sinks, with at most one observer (gated), is made of:
    :func:`cycle_writer` joins such writers."""

    log: Callable[[bytes, int], None]
    observer: Callable[[int, Mapping[str, Any]], None] | None
    gate: list[int] | None
    rows: bool
    finite: bool
    count: list[int]
    is_open: list[bool]


CycleWriter = Callable[
    [int, dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any] | None],
    None,
]
"""``put_cycle(log_time_ns, feedback, controller, command, timing, truth)``: a cycle's
five messages (``truth`` None: none this cycle), :func:`cycle_writer`'s."""

_NEVER: Final = [1 << 63]  # the gate of a topic without an observer (a log time never reaches it)


def _never_called(log_time_ns: int, payload: Mapping[str, Any]) -> None:
    raise AssertionError("an observer behind a gate no log time reaches")  # pragma: no cover


def _no_log(data: bytes, log_time_ns: int) -> None:
    raise ValueError("a /sim/truth message to a recorder without the topic")


def cycle_writer(
    fb: TopicWriter,
    ctl: TopicWriter,
    cmd: TopicWriter,
    timing: TopicWriter,
    truth: TopicWriter | None,
) -> CycleWriter | None:
    """The 200 Hz loop's ``/feedback``, ``/controller``, ``/command``, ``/timing`` and
    ``/sim/truth`` writers (:func:`make_writer`'s, of one recorder) as one function that
    writes a cycle's five messages, in that order, with one call: what each writer does
    for its message (the encode, the null scan but for the finite ``/command`` and
    ``/timing``, ``/controller``'s rows, the SDK's append, the gated observer), the
    recorder's checks and the count once. A logged cycle calls it once instead of the
    five writers (each Python call, check and count is paid ~1400 times a simulated
    second). ``truth`` None: a run without ``/sim/truth`` (its messages are always None).
    None: a writer that is not such (a live view's sinks, an observer without a gate,
    other flags): the caller calls the writers.
    """
    p_fb, p_ctl, p_cmd, p_timing = (getattr(w, "parts", None) for w in (fb, ctl, cmd, timing))
    p_truth = getattr(truth, "parts", None)
    if p_fb is None or p_ctl is None or p_cmd is None or p_timing is None:
        return None
    if truth is not None and p_truth is None:
        return None
    parts = [p_fb, p_ctl, p_cmd, p_timing] + ([p_truth] if p_truth is not None else [])
    expected = [(False, False), (True, False), (False, True), (False, True), (False, False)]
    if (
        any(p.is_open is not p_fb.is_open for p in parts)
        or [(p.rows, p.finite) for p in parts] != expected[: len(parts)]
        or p_ctl.observer is not None
        or p_timing.observer is not None
    ):
        return None
    dumps = orjson.dumps
    fast = ORJSON_FAST
    is_open = p_fb.is_open
    count = p_fb.count  # (the recorder sums its writers' counts)
    log_fb, log_ctl, log_cmd = p_fb.log, p_ctl.log, p_cmd.log
    see_fb = p_fb.observer or _never_called
    gate_fb = p_fb.gate or _NEVER
    see_cmd = p_cmd.observer or _never_called
    gate_cmd = p_cmd.gate or _NEVER
    log_timing = p_timing.log
    log_truth = p_truth.log if p_truth is not None else _no_log
    see_truth = (p_truth.observer if p_truth is not None else None) or _never_called
    gate_truth = (p_truth.gate if p_truth is not None else None) or _NEVER
    i, p, d = WEIGHT_ROWS

    def put_cycle(
        log_time_ns: int,
        fb: dict[str, Any],
        ctl: dict[str, Any],
        cmd: dict[str, Any],
        timing: dict[str, Any],
        truth: dict[str, Any] | None,
    ) -> None:
        if not is_open[0] or log_time_ns < 0:
            _refuse(is_open[0], log_time_ns)
        written = 0
        try:
            try:  # /feedback: put's
                data = dumps(fb, None, fast)
            except TypeError:
                data = encode_checked(fb)
            else:
                if data.find(_NULL) >= 0:
                    data = encode_checked(fb)
            log_fb(data, log_time_ns)
            written = 1
            if log_time_ns >= gate_fb[0]:
                see_fb(log_time_ns, fb)
            w = ctl.get("w")  # /controller: put_rows'
            if isinstance(w, _ROWS) and len(w) == 3:
                ctl["w"] = {i: w[0], p: w[1], d: w[2]}
            w = ctl.get("w_next")
            if isinstance(w, _ROWS) and len(w) == 3:
                ctl["w_next"] = {i: w[0], p: w[1], d: w[2]}
            try:
                data = dumps(ctl, None, fast)
            except TypeError:
                data = encode_checked(ctl)
            else:
                if data.find(_NULL) >= 0:
                    data = encode_checked(ctl)
            log_ctl(data, log_time_ns)
            written = 2
            try:  # /command: put_finite's (finite)
                data = dumps(cmd, None, fast)
            except TypeError:
                data = encode_checked(cmd)
            log_cmd(data, log_time_ns)
            written = 3
            if log_time_ns >= gate_cmd[0]:
                see_cmd(log_time_ns, cmd)
            try:  # /timing: put_finite's
                data = dumps(timing, None, fast)
            except TypeError:
                data = encode_checked(timing)
            log_timing(data, log_time_ns)
            written = 4
            if truth is None:
                return
            try:  # /sim/truth: put's
                data = dumps(truth, None, fast)
            except TypeError:
                data = encode_checked(truth)
            else:
                if data.find(_NULL) >= 0:
                    data = encode_checked(truth)
            log_truth(data, log_time_ns)
            written = 5
            if log_time_ns >= gate_truth[0]:
                see_truth(log_time_ns, truth)
        finally:
            count[0] += written

    return put_cycle


def _refuse(is_open: bool, log_time_ns: int) -> None:
    if not is_open:
        raise ValueError("the run log is closed")
    raise ValueError(f"log_time_ns must be >= 0, got {log_time_ns}")


def create_channel(
    context: foxglove.Context, topic: str, schema: foxglove.Schema
) -> foxglove._foxglove_py.BaseChannel:
    """A JSON (protobuf: a typed topic's) channel of ``topic`` in ``context`` (its sinks only).

    ``foxglove.Channel`` also enters every channel into a module-level registry that is never
    emptied, which would keep ~25 kB per recorder alive in a long-lived process (a campaign
    worker records thousands of runs); the context's own constructor, which it calls, does
    not. Where a foxglove-sdk lacks that constructor (or it takes other arguments), the
    public class is used.
    """
    encoding = "protobuf" if schema.encoding == "protobuf" else "json"
    create = getattr(context, "_create_channel", None)
    if create is not None:
        try:
            channel: foxglove._foxglove_py.BaseChannel = create(
                topic, message_encoding=encoding, schema=schema
            )
        except TypeError:
            # A private constructor whose signature moved in another SDK version.
            logger.debug("foxglove Context._create_channel refused; using foxglove.Channel")
        else:
            return channel
    return foxglove.Channel(topic, schema=schema, message_encoding=encoding, context=context).base

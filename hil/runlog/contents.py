"""What a log holds, decoded: which kind of log it is, its metadata, the stop event,
the logged frames.

Shared by everything that reads a log back (:mod:`hil.runlog.info`,
:mod:`hil.runlog.sim_info`, :mod:`hil.runlog.plotting`, :mod:`hil.runlog.export`,
:mod:`hil.runlog.verify`, :mod:`hil.runlog.counterfactual`, :mod:`hil.runlog.bus_replay`).
Lenient by design: a missing topic or metadata key is an empty result, never an
exception, except for a malformed frame record and the checks :func:`require_data` and
:func:`require_host_log`.

Two kinds of log share the format. A *host run log* (``hil run``, or a counterfactual made
from one) has the metadata record ``"run"`` and the cycle topics ``/feedback``,
``/command``, ``/can/tx`` ...; a *sim log* (``hil sim``, :mod:`hil.sim.sim_log`) has the
metadata record :data:`SIM_METADATA` (``format`` :data:`SIM_FORMAT`) and only the
simulated card's topics ``/sim/truth``, ``/sim/command``, ``/sim/events`` and its own
``/events`` (start, stop).
"""

from __future__ import annotations

import json
import os
from typing import Any, Final, Literal

import can

from hil.control.loop import NON_TRIP_EVENTS
from hil.runlog.mcap_read import RunLog, RunLogError
from hil.runlog.recording import RUN_METADATA, SIM_FORMAT, SIM_METADATA

__all__ = [
    "COUNTERFACTUAL_MODE",
    "NON_TRIP_EVENT_KINDS",
    "SIM_FORMAT",
    "SIM_METADATA",
    "LogKind",
    "decoded_metadata",
    "log_kind",
    "logged_frames",
    "require_data",
    "require_host_log",
    "run_metadata",
    "sim_metadata",
    "stop_event",
]

LogKind = Literal["run", "sim"]
"""``"run"``: a host run log; ``"sim"``: a ``hil sim`` log."""

_HOST_TOPICS: Final = frozenset({"/feedback", "/command", "/controller", "/timing", "/can/tx"})

COUNTERFACTUAL_MODE: Final = "open-loop counterfactual"
"""Value of the metadata key ``mode`` (and text printed) for a counterfactual run."""

NON_TRIP_EVENT_KINDS: Final = NON_TRIP_EVENTS | {"counterfactual"}
"""``/events`` kinds that are part of every run; any other kind is what stopped it."""


def decoded_metadata(runlog: RunLog, name: str) -> dict[str, Any]:
    """The metadata record ``name`` with each value JSON-decoded where it is JSON.

    Lenient on purpose: a value that is not valid JSON (a plain string such as
    ``backend = "vcan"``) is returned as the string itself, so that a log is never
    unreadable because of one badly encoded field. Empty dict if there is no such record.
    """
    raw = runlog.metadata.get(name, {})
    out: dict[str, Any] = {}
    for key, value in raw.items():
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def run_metadata(runlog: RunLog) -> dict[str, Any]:
    """The ``"run"`` metadata, decoded (:func:`decoded_metadata`); {} if absent."""
    return decoded_metadata(runlog, RUN_METADATA)


def sim_metadata(runlog: RunLog) -> dict[str, Any]:
    """The :data:`SIM_METADATA` metadata of a sim log, decoded; {} if absent."""
    return decoded_metadata(runlog, SIM_METADATA)


def log_kind(runlog: RunLog) -> LogKind:
    """``"sim"`` for a ``hil sim`` log, else ``"run"``.

    A sim log is one with :data:`SIM_METADATA`, or, cut before that record was written,
    one with no ``"run"`` metadata whose topics are only the sim's (``/sim/*``,
    ``/events``). A host run of the simulated card (``hil run --backend vcan``) also has
    ``/sim/truth`` and ``/sim/events``, but with its ``"run"`` metadata and cycle topics.
    """
    if SIM_METADATA in runlog.metadata and RUN_METADATA not in runlog.metadata:
        return "sim"
    topics = set(runlog.messages_by_topic)
    if (
        RUN_METADATA not in runlog.metadata
        and not topics & _HOST_TOPICS
        and any(t.startswith("/sim/") for t in topics)
    ):
        return "sim"
    return "run"


def require_data(runlog: RunLog) -> None:
    """Refuse a log from which nothing at all was recovered (no message, no metadata).

    :func:`hil.runlog.mcap_read.read_run` reads an empty file, or one cut inside its
    first records, as a truncated log with nothing in it; there is nothing to summarise,
    plot, export or replay in it.

    Raises:
        RunLogError: nothing was recovered.
    """
    if runlog.message_count > 0 or runlog.metadata:
        return
    try:
        size = f"{os.path.getsize(runlog.path)} bytes"
    except OSError:
        size = "size unknown"
    if runlog.truncated:
        why = "the file is empty, or was cut before any message or metadata record was complete"
    else:
        why = "a complete MCAP file with no messages and no metadata"
    raise RunLogError(f"{runlog.path} holds no log data ({size}): {why}")


def require_host_log(runlog: RunLog, what: str) -> None:
    """Refuse a ``hil sim`` log where a host run log is needed.

    Args:
        runlog: the log.
        what: what needs it, for the message (e.g. ``"hil plot"``).

    Raises:
        RunLogError: ``runlog`` is a sim log.
    """
    if log_kind(runlog) == "sim":
        raise RunLogError(
            f"{runlog.path} is a hil sim log (the simulated card's own log), not a host "
            f"run log: {what} needs the log 'hil run --log' wrote; 'hil info' summarises it"
        )


def stop_event(runlog: RunLog) -> dict[str, Any] | None:
    """The first ``/events`` message that is a trip or stop (not handshake/enable/...)."""
    for ev in runlog.topic("/events"):
        if ev.get("kind") not in NON_TRIP_EVENT_KINDS:
            return ev
    return None


def logged_frames(
    runlog: RunLog, topic: str = "/can/tx", *, cycle_timing: bool = False
) -> list[can.Message]:
    """The frames of ``topic`` as :class:`can.Message`, in logged order.

    ``timestamp`` is the frame's logged host time ``t`` (s, relative to the start of the
    run's frame clock); ``is_rx`` is True for ``/can/rx``.

    With ``cycle_timing`` the timestamp is instead the cycle's log time plus the frame's
    offset from the first frame of its cycle: a lockstep run ran as fast as the CPU
    allowed, so only its cycle grid (``k * T``) has the rig's timing.

    Raises:
        RunLogError: a frame record is malformed.
    """
    out: list[can.Message] = []
    is_rx = topic.endswith("rx")
    for msg in runlog.topic(topic):
        cycle_s = int(msg.get("log_time_ns", 0)) / 1e9
        first_t: float | None = None
        for fr in msg.get("frames", []):
            try:
                data = bytes.fromhex(str(fr["data"]))
                arb_id = int(fr["id"])
                t_s = float(fr["t"])
            except (KeyError, TypeError, ValueError) as err:
                raise RunLogError(f"{runlog.path}: malformed frame on {topic}: {fr!r}") from err
            if cycle_timing:
                first_t = t_s if first_t is None else first_t
                t_s = cycle_s + (t_s - first_t)
            out.append(
                can.Message(
                    timestamp=t_s,
                    arbitration_id=arb_id,
                    is_extended_id=arb_id > 0x7FF,
                    data=data,
                    is_rx=is_rx,
                )
            )
    return out


def describe_rig(name: str | None, kind: str | None, period_s: float | None) -> str:
    """``hil info``'s rig line: ``single (single pendulum), period 5 ms`` (``n/a`` parts
    left out)."""
    rig = name or "n/a"
    if kind:
        rig += f" ({kind} pendulum)"
    if period_s is not None:
        rig += f", period {period_s * 1e3:g} ms"
    return rig

"""What a run log holds, decoded: the run metadata, the stop event, the logged frames.

Shared by everything that reads a run back (:mod:`hil.runlog.info`, :mod:`hil.runlog.plotting`,
:mod:`hil.runlog.export`, :mod:`hil.runlog.verify`, :mod:`hil.runlog.counterfactual`,
:mod:`hil.runlog.bus_replay`). Lenient by design: a missing topic or metadata key is an
empty result, never an exception, except for a malformed frame record.
"""

from __future__ import annotations

import json
from typing import Any, Final

import can

from hil.control.loop import NON_TRIP_EVENTS
from hil.runlog.mcap_read import RunLog, RunLogError
from hil.runlog.recording import RUN_METADATA

__all__ = [
    "COUNTERFACTUAL_MODE",
    "NON_TRIP_EVENT_KINDS",
    "logged_frames",
    "run_metadata",
    "stop_event",
]

COUNTERFACTUAL_MODE: Final = "open-loop counterfactual"
"""Value of the metadata key ``mode`` (and text printed) for a counterfactual run."""

NON_TRIP_EVENT_KINDS: Final = NON_TRIP_EVENTS | {"counterfactual"}
"""``/events`` kinds that are part of every run; any other kind is what stopped it."""


def run_metadata(runlog: RunLog) -> dict[str, Any]:
    """The ``"run"`` metadata with each value JSON-decoded where it is JSON.

    Lenient on purpose: a value that is not valid JSON (a plain string such as
    ``backend = "vcan"``) is returned as the string itself, so that a log is never
    unreadable because of one badly encoded field. Empty dict if there is no metadata.
    """
    raw = runlog.metadata.get(RUN_METADATA, {})
    out: dict[str, Any] = {}
    for key, value in raw.items():
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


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

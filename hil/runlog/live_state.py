"""The run's latched state for a live client that joins mid-run: the ``/run/state`` topic.

A Foxglove client that connects to the live view (:mod:`hil.runlog.live`) while a run is
under way gets only what is written from then on: not the run's enable, not the phase
the run is in, not the trip that came before it. :class:`RunState` folds what the view is
handed (the run's ``"run"`` metadata, every ``/events`` and ``/sim/events`` message) into
one snapshot: the run's description, the card, the current phase, the drive's state and
the last trip and fault, each with its time and message. The view publishes it on
``/run/state`` whenever it changes and again each time a client subscribes to it
(foxglove-sdk's ``ServerListener.on_subscribe``; foxglove-sdk 0.30 has no latched
channels and cannot send to one client alone, so the clients already subscribed get the
same snapshot once more: it is a state, not an event, and a repeat changes nothing).

``/run/state`` is the live view's own topic: a log file holds the same facts in its
metadata and its ``/events`` and ``/sim/events``, from its start.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any, Final

from hil.control.events import NON_TRIP_EVENTS
from hil.runlog.topics import TopicSpec

__all__ = ["STATE_SPEC", "STATE_TOPIC", "RunState"]

STATE_TOPIC: Final = "/run/state"
"""The live view's latched state topic."""

#: foxglove.Log levels (foxglove-sdk's LogLevel): WARNING and above is a fault.
_WARNING: Final = 3

#: The drive's state after each /events kind that changes it (hil.control.shutdown).
_DRIVE_AFTER: Final = {
    "enabled": "enabled",
    "disabled": "disabled",
    "estop": "estop",
    "estop_failed": "unconfirmed",
}

#: The run metadata keys the description keeps (the rest, the rig's whole file among
#: them, is in the log).
_RUN_KEYS: Final = (
    "backend_description",
    "lockstep",
    "duration_s",
    "period_s",
    "start",
    "faults",
    "git_revision",
)


def _event_schema(what: str) -> dict[str, Any]:
    return {
        "type": "object",
        "description": what,
        "properties": {
            "t": {"type": "number", "description": "event time on the run's time base, s"},
            "kind": {"type": "string", "description": "the event's kind"},
            "message": {"type": "string"},
            "topic": {"type": "string", "description": "/events or /sim/events"},
        },
    }


STATE_SPEC: Final = TopicSpec(
    "hil.RunState",
    {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "The run's state so far (latched: sent again to each new subscriber)",
        "type": "object",
        "properties": {
            "t": {"type": "number", "description": "time of the latest event folded in, s"},
            "run": {
                "type": "object",
                "description": "the run (its metadata): rig, controller, backend, ...",
                "properties": {
                    "rig": {"type": "string"},
                    "controller": {"type": "string"},
                    "backend_description": {"type": "string"},
                    "lockstep": {"type": "boolean"},
                    "duration_s": {"type": "number"},
                    "period_s": {"type": "number"},
                    "start": {"type": "string"},
                    "faults": {"type": "array", "items": {"type": "string"}},
                    "git_revision": {"type": "string"},
                },
            },
            "card": {"type": "string", "description": "the card's handshake"},
            "phase": {
                "type": "string",
                "description": "waiting, swing-up or balance (hil.control.start)",
            },
            "phase_event": _event_schema("the event that began the phase"),
            "drive": {
                "type": "string",
                "description": "not_enabled, enabled, disabled, estop or unconfirmed",
            },
            "drive_event": _event_schema("the event that left the drive so"),
            "last_trip": _event_schema("what stopped the run"),
            "last_fault": _event_schema("the latest warning or worse, host's or card's"),
        },
        "required": ["drive"],
    },
)


class RunState:
    """The snapshot of ``/run/state``, folded from the messages of a run's log."""

    def __init__(self) -> None:
        self._state: dict[str, Any] = {"drive": "not_enabled"}

    @property
    def state(self) -> dict[str, Any]:
        """The snapshot (a copy)."""
        state: dict[str, Any] = json.loads(self.encode())
        return state

    def encode(self) -> bytes:
        """The snapshot as the JSON bytes of a ``/run/state`` message."""
        return json.dumps(self._state, separators=(",", ":"), sort_keys=True).encode()

    def describe(self, metadata: Mapping[str, str]) -> None:
        """Take the run's description from its ``"run"`` metadata (values JSON-encoded).

        Raises:
            ValueError: a value is not JSON.
        """
        meta = {key: json.loads(value) for key, value in metadata.items()}
        run: dict[str, Any] = {k: meta[k] for k in _RUN_KEYS if meta.get(k) is not None}
        rig = meta.get("rig")
        if isinstance(rig, Mapping) and rig.get("name"):
            run["rig"] = str(rig["name"])
        controller = meta.get("controller")
        if isinstance(controller, Mapping):
            name = controller.get("name") or controller.get("controller")
            if name:
                run["controller"] = str(name)
        self._state["run"] = run

    def fold(self, topic: str, data: bytes) -> bool:
        """Fold one ``/events`` or ``/sim/events`` message (its ``foxglove.Log`` JSON
        bytes, as the log has them) into the snapshot; whether the snapshot changed.
        Other topics, and bytes that are not such a message, change nothing."""
        if topic not in ("/events", "/sim/events"):
            return False
        try:
            log = json.loads(data)
        except ValueError:
            return False
        if not isinstance(log, Mapping):
            return False
        kind = str(log.get("name", ""))
        t = log.get("t")
        event: dict[str, Any] = {
            "kind": kind,
            "message": str(log.get("message", "")),
            "topic": topic,
        }
        if isinstance(t, int | float):
            event["t"] = t
            self._state["t"] = t
        state = self._state
        changed = False
        if topic == "/events":
            if kind == "handshake":
                state["card"] = event["message"]
                changed = True
            elif kind == "phase":
                state["phase"] = event["message"].split(":", 1)[0]
                state["phase_event"] = event
                changed = True
            if kind in _DRIVE_AFTER:
                state["drive"] = _DRIVE_AFTER[kind]
                state["drive_event"] = event
                if kind == "enabled" and "phase" not in state:
                    state["phase"] = "balance"  # --start now: balancing from the enable
                    state["phase_event"] = event
                changed = True
            if kind not in NON_TRIP_EVENTS and kind not in _DRIVE_AFTER:
                state["last_trip"] = event
                changed = True
        level = log.get("level")
        if isinstance(level, int) and level >= _WARNING:
            state["last_fault"] = event
            changed = True
        return changed

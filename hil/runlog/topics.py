"""The topics of a run log, their JSON Schemas, and the shapes Foxglove reads.

Foxglove's MCAP loader parses each ``jsonschema`` with rules of its own (foxglove/studio,
packages/mcap-support/src/parseJsonSchema.ts) and drops the whole topic when its schema
does not parse. Every schema in :data:`TOPICS` therefore gives each field exactly one type
(number, integer, string, boolean, object, or an array of one of those), and
:func:`file_shape` puts the run's payloads into the matching shapes before the recorder
(:mod:`hil.runlog.recording`) encodes them:

* ``/controller``'s weight matrices ``w`` and ``w_next`` (3 x s, rows = the PIDNNC's
  hidden nodes I, P, D) are written as objects of rows, ``{"I": [...], "P": [...],
  "D": [...]}``, because Foxglove has no array of arrays; in Foxglove the P node's
  weight on output 1 is ``/controller.w.P[1]``. :func:`hil.runlog.mcap_read.read_run`
  gives them back as lists of rows, and reads logs of the old shape as they are.
* ``/events`` and ``/sim/events`` are ``foxglove.Log`` messages (the schema of
  @foxglove/schemas, vendored as ``schemas/foxglove.Log.json``), so Foxglove's Log panel
  shows them: ``name`` is the event kind (machine-readable), ``level`` follows from it
  (:func:`event_level`: a trip is ERROR, a tolerated fault WARNING, a routine step INFO),
  ``timestamp`` is the log time and ``t`` (the run's time, s) is kept as one extra field.
  Writers still pass ``{"t", "kind", "message"}`` (optionally ``"level"``); the reader
  gives that shape back.
* The host clock readings, each CAN frame's ``t`` on ``/can/rx`` and ``/can/tx`` and
  ``/timing``'s ``late_us`` and ``compute_us``, are written to the nanosecond (the
  resolution of the monotonic clock they come from). The difference of two clock readings
  carries float noise below 1e-10 s in its last digits, and those digits were the largest
  part of the compressed file that was no information (a 10 s real-time run of the double
  rig: ~96 kB/s with them, ~94 without; docs/benchmark.md). Same field, same type: readers
  need nothing to read either.

A value that is ``None`` or not finite is left out of its object by the recorder's
encoder (:func:`hil.runlog.recording.sanitize_json`), so no schema lists ``null``.
"""

from __future__ import annotations

import json
import logging
import pkgutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Final

from firmware_protocol import FaultCode
from hil.control.events import REFUSED_TUNING_EVENTS, ROUTINE_EVENTS, TOLERATED_EVENTS

__all__ = [
    "EVENT_TOPICS",
    "GENERIC_SCHEMA",
    "LOG_SCHEMA",
    "RUN_TOPICS",
    "SIM_TOPICS",
    "TOPICS",
    "TYPED_TOPICS",
    "WEIGHT_ROWS",
    "LogLevel",
    "Shaper",
    "TopicSpec",
    "controller_spec",
    "event_level",
    "file_shape",
    "shaper_for",
    "spec_for",
    "typed_schema",
]

logger = logging.getLogger(__name__)

EVENT_TOPICS: Final = frozenset({"/events", "/sim/events"})
"""Topics written as ``foxglove.Log``."""

WEIGHT_ROWS: Final = ("I", "P", "D")
"""Keys of the rows of ``/controller``'s ``w`` and ``w_next`` in the file, in row order
(the PIDNNC's hidden nodes i = 1, 2, 3; :data:`hil.control.controllers.pidnnc.NODE_ORDER`)."""


def _load_log_schema() -> dict[str, Any]:
    # Through the package's loader (pkgutil.get_data), as hil.rig.config reads its
    # presets: importlib.resources would import zipfile and tempfile into every run's
    # start-up (~8.5 M instructions).
    raw = pkgutil.get_data(__package__, "schemas/foxglove.Log.json")
    if raw is None:
        raise OSError(f"the loader of {__package__} reads no data files")
    schema: dict[str, Any] = json.loads(raw)
    return schema


LOG_SCHEMA: Final[Mapping[str, Any]] = _load_log_schema()
"""``foxglove.Log`` as JSON Schema, exactly as @foxglove/schemas 2.1.0 ships it."""


class LogLevel(IntEnum):
    """``foxglove.LogLevel``, the ``level`` of a ``foxglove.Log`` (the enum of
    :data:`LOG_SCHEMA`; tests/hil/runlog/test_foxglove.py checks that they agree)."""

    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


#: /events kinds written by the recorder's other users (hil sim, replay) that are routine.
_ROUTINE_EVENTS: Final = ROUTINE_EVENTS | {"start", "stop", "counterfactual"}
#: /events kinds that are no trip but worth a look: tolerated faults, an operator's stop,
#: the EStop that turned the drive off after a failed disable.
_WARNING_EVENTS: Final = (
    TOLERATED_EVENTS | REFUSED_TUNING_EVENTS | {"card_fault_event", "interrupted", "estop"}
)
#: /events kinds after which the drive may still be enabled.
_FATAL_EVENTS: Final = frozenset({"estop_failed"})
#: /sim/events kinds of the simulated card's routine steps.
_SIM_ROUTINE_EVENTS: Final = frozenset({"enable", "disable", "clear_fault"})
#: /sim/events kinds that are a latched card fault (the card disabled its drive).
_SIM_FAULT_EVENTS: Final = frozenset(f.name.lower() for f in FaultCode if f is not FaultCode.NONE)


def event_level(topic: str, kind: str) -> int:
    """The ``foxglove.Log`` level of an event of ``kind`` on ``topic``.

    ``/events``: a routine step of a run (handshake, enabled, disabled, start, stop,
    counterfactual) is INFO; a fault the policy tolerates (feedback_missed, bus_errors,
    card_fault_event), an operator's stop (interrupted) and the EStop that turned the
    drive off after a failed disable (estop) are WARNING; an EStop that was not
    acknowledged either (estop_failed: the drive may still be enabled) is FATAL; anything
    else is what stopped the run (a trip: fallen, saturation, feedback_timeout,
    no_card, a card error, disable_failed, ...) and is ERROR.

    ``/sim/events``: enable, disable and clear_fault are INFO, a latched card fault
    (watchdog, limit_min, estop, ...) is ERROR, and the rest (an injected fault, a clock
    stall) WARNING.
    """
    if topic == "/sim/events":
        if kind in _SIM_ROUTINE_EVENTS:
            return int(LogLevel.INFO)
        return int(LogLevel.ERROR if kind in _SIM_FAULT_EVENTS else LogLevel.WARNING)
    if kind in _ROUTINE_EVENTS:
        return int(LogLevel.INFO)
    if kind in _FATAL_EVENTS:
        return int(LogLevel.FATAL)
    return int(LogLevel.WARNING if kind in _WARNING_EVENTS else LogLevel.ERROR)


def _level_of(value: Any, topic: str, kind: str) -> int:
    """A writer's explicit ``level`` (a LogLevel, its int or its name), else the default."""
    if value is None:
        return event_level(topic, kind)
    try:
        return int(LogLevel[value.upper()] if isinstance(value, str) else LogLevel(value))
    except (KeyError, ValueError):
        logger.warning("event %r on %s: unknown level %r; using the default", kind, topic, value)
        return event_level(topic, kind)


# Foxglove reads a JSON "integer" as uint32: a field that can be negative is a "number"
# (float64 holds every value it takes exactly) with "signed integer" in its description.
_NUM: Final[dict[str, Any]] = {"type": "number"}
_INT: Final[dict[str, Any]] = {"type": "integer"}
_BOOL: Final[dict[str, Any]] = {"type": "boolean"}


def _num(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _array(items: Mapping[str, Any], description: str) -> dict[str, Any]:
    return {"type": "array", "items": dict(items), "description": description}


_NON_FINITE_NOTE: Final = " (a non-finite value is written as null)"


def _object_schema(
    title: str, properties: Mapping[str, Any], required: tuple[str, ...] = ()
) -> dict[str, Any]:
    # additionalProperties stays open: other packages may add fields without a schema change.
    schema: dict[str, Any] = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": dict(properties),
        "additionalProperties": True,
    }
    if required:
        schema["required"] = list(required)
    return schema


@dataclass(frozen=True)
class TopicSpec:
    """A topic's MCAP schema name and its JSON Schema (a ``"type": "object"`` schema)."""

    schema_name: str
    schema: Mapping[str, Any]

    def schema_bytes(self) -> bytes:
        """The schema as UTF-8 JSON, as stored in the MCAP schema record: encoded at the
        first call and kept with the spec (a spec's schema is not changed once made, and
        :data:`TOPICS`' are the process's constants: each run's recorder asks for ~9)."""
        data: bytes | None = self.__dict__.get("_schema_bytes")
        if data is None:
            data = json.dumps(self.schema, separators=(",", ":"), sort_keys=True).encode()
            object.__setattr__(self, "_schema_bytes", data)  # a memo, not a field
        return data


_CAN_FRAMES: Final[dict[str, Any]] = {
    "type": "array",
    "description": "the frames of the cycle, in the order they crossed the bus",
    "items": {
        "type": "object",
        "properties": {
            "t": _num("host monotonic time of the frame, s (to the ns)"),
            "id": {"type": "integer", "description": "CAN arbitration id"},
            "data": {"type": "string", "description": "payload bytes as lower-case hex"},
            "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
        },
        "required": ["t", "id", "data"],
    },
}

_CAN_CYCLE: Final[dict[str, Any]] = {
    "k": {"type": "integer", "description": "cycle the frames belong to"},
    "t": _num("cycle time, s (optional: the log time is the cycle's)"),
    "frames": _CAN_FRAMES,
}


def _weights(description: str) -> dict[str, Any]:
    row = _array(_NUM, "weights w_ij of the node, j = output index")
    return {
        "type": "object",
        "description": description + " (rows I, P, D = hidden nodes i = 1, 2, 3)",
        "properties": {name: row for name in WEIGHT_ROWS},
    }


_COMMAND: Final[dict[str, Any]] = {
    "k": _INT,
    "t": _num("cycle time, s"),
    "u": _num("commanded cart acceleration, m/s^2"),
    "u_raw": _num("controller output before limits, m/s^2"),
    "saturated": {"type": "boolean", "description": "u was clamped to the limit"},
}

_SIM_TRUTH: Final[dict[str, Any]] = {
    "k": _INT,
    "seq": {"type": "integer", "description": "the Sync's seq (hil sim)"},
    "t": _num("cycle / simulation time, s"),
    "state": _array(_NUM, "true state [x, xdot, theta1, theta1dot, ...], SI (hil sim)"),
    "t_s": _num("simulation time, s"),
    "x_m": _num("cart position, m"),
    "xdot_mps": _num("cart velocity, m/s"),
    "theta_rad": _array(_NUM, "link angles from upright, lower link first, rad"),
    "thetadot_radps": _array(_NUM, "link angular rates, rad/s"),
    "cart_force_N": _num("drive force, N"),
    "a_ref_mps2": _num("servo acceleration reference, m/s^2"),
    "v_ref_mps": _num("servo velocity reference, m/s"),
    "drive_enabled": _BOOL,
    "at_stop": _num("-1 / +1 at the -/+ end stop, else 0 (signed integer)"),
    "limit_min": _BOOL,
    "limit_max": _BOOL,
}


def _log_schema_with_t() -> dict[str, Any]:
    schema = json.loads(json.dumps(LOG_SCHEMA))  # a deep copy
    schema["properties"]["t"] = _num("event time on the run's time base, s (hil)")
    return schema


TOPICS: Final[Mapping[str, TopicSpec]] = {
    "/feedback": TopicSpec(
        "hil.Feedback",
        _object_schema(
            "Card feedback of one cycle",
            {
                "k": _INT,
                "t": _num("cycle time, s"),
                "counts": _array(_NUM, "raw encoder counts per axis (signed integers)"),
                "y": _array(_NUM, "outputs in SI: [x_m, theta_rad, ...]" + _NON_FINITE_NOTE),
                "card_time_s": _num("card clock at the Sync, s (absent if not reported)"),
                "seq": _INT,
                "status": _array(_INT, "axis status bits"),
                "fault": _array(_INT, "axis fault codes"),
            },
            ("k", "t"),
        ),
    ),
    "/command": TopicSpec(
        "hil.Command", _object_schema("Command sent this cycle", _COMMAND, ("k", "t"))
    ),
    "/original/command": TopicSpec(
        # not "hil.Command": a schema of its own (k alone required) needs a name of its own
        "hil.OriginalCommand",
        _object_schema("The original run's command (replay counterfactual)", _COMMAND, ("k",)),
    ),
    "/controller": TopicSpec(
        "hil.Controller",
        _object_schema(
            "Controller internals (PIDNNC or LQR; other fields free-form)",
            {
                "k": _INT,
                "t": _num("cycle time, s"),
                "e": _array(_NUM, "errors e_j = r_j - y_j, SI"),
                "a": _array(_NUM, "hidden-node outputs a1 (I), a2 (P), a3 (D), m/s^2"),
                "w": _weights("weights used at k"),
                "w_next": _weights("weights after the update, used at k+1"),
                "eta": _num("learning rate used"),
                "eta_uncapped": _num("the eta the rule asked for (adaptive: before the cap)"),
                "eta_capped": _BOOL,
                "eta_bound": _array(_NUM, "Theorem 1 interval [lo, hi] (absent: undefined)"),
                "eta_bound_defined": _BOOL,
                "eta_branch": {"type": "string", "description": "'14' or '15' (absent: none)"},
                "eta_in_bound": _BOOL,
                "p": _num("p(k) of (22)"),
                "q": _num("q(k) of (16)"),
                "S": _num("S of Theorem 1"),
                "D": _num("D of Theorem 1"),
                "sgn": _array(_NUM, "sgn(dy_j/du)"),
                "dV_pred": _num("predicted Lyapunov change (28)"),
                "x_hat": _array(_NUM, "LQR state estimate, SI"),
            },
            ("k",),
        ),
    ),
    "/timing": TopicSpec(
        "hil.Timing",
        _object_schema(
            "Loop timing of one cycle",
            {
                "k": _INT,
                "late_us": _num("wake-up lateness, us (to the ns)"),
                "compute_us": _num("compute time of the cycle, us (to the ns)"),
            },
            ("k",),
        ),
    ),
    "/events": TopicSpec("foxglove.Log", _log_schema_with_t()),
    "/sim/events": TopicSpec("foxglove.Log", _log_schema_with_t()),
    "/can/rx": TopicSpec(
        "hil.CanFrames",
        _object_schema("CAN frames of one cycle", _CAN_CYCLE, ("k", "frames")),
    ),
    "/can/tx": TopicSpec(
        "hil.CanFrames",
        _object_schema("CAN frames of one cycle", _CAN_CYCLE, ("k", "frames")),
    ),
    "/tuning": TopicSpec(
        "hil.Tuning",
        _object_schema(
            "A live-tuning change, applied or refused (hil.control.tuning)",
            {
                "k": {"type": "integer", "description": "cycle from which it is in force"},
                "t": _num("cycle time, s"),
                "name": {"type": "string", "description": "the setting, e.g. pidnnc.eta"},
                "status": {"type": "string", "description": "applied, refused or failed"},
                "old": {"type": "string", "description": "value before, as JSON text"},
                "new": {"type": "string", "description": "value asked for, as JSON text"},
                "source": {"type": "string", "description": "who asked (a Foxglove client)"},
                "reason": {"type": "string", "description": "why it was refused"},
                "K": _array(_NUM, "the LQR gains re-designed for it, u = -K x"),
            },
            ("k", "name", "status"),
        ),
    ),
    "/sim/truth": TopicSpec(
        "hil.SimTruth",
        _object_schema("True simulated state (sim backend only)", _SIM_TRUTH, ("k", "t")),
    ),
    "/sim/command": TopicSpec(
        "hil.SimCommand",
        _object_schema(
            "A Command the simulated card received (hil sim)",
            {
                "k": _INT,
                "seq": _INT,
                "t": _num("simulation time at reception, s"),
                "axis": _INT,
                "mode": {"type": "integer", "description": "CommandMode"},
                "setpoint_micro": _num("setpoint in micro-units (signed integer)"),
                "setpoint": _num("setpoint in SI (m/s^2 or m/s by mode)"),
            },
            ("k", "t"),
        ),
    ),
}
"""The well-known topics. Topics sharing a schema name share one schema record."""

RUN_TOPICS: Final = (
    "/feedback",
    "/controller",
    "/command",
    "/timing",
    "/events",
    "/can/rx",
    "/can/tx",
    "/sim/truth",
    "/sim/events",
    "/rig/scene",
    "/tuning",
)
"""The topics ``hil run`` writes (the ``/sim/*`` ones with a simulated card only;
``/rig/scene`` unless ``--no-scene``)."""

TYPED_TOPICS: Final[Mapping[str, str]] = {"/rig/scene": "SceneUpdate"}
"""Topics of foxglove-sdk's own message types, with the type's name in
``foxglove.messages``: protobuf, encoded by the type's ``encode()``, with the schema its
``get_schema()`` gives (the 3D scene, :mod:`hil.runlog.scene`), not JSON.
:func:`hil.runlog.mcap_read.read_run` skips them."""


def typed_schema(topic: str) -> Any | None:
    """The ``foxglove.Schema`` of a :data:`TYPED_TOPICS` topic, foxglove-sdk's own for its
    message type (protobuf); None for any other topic."""
    name = TYPED_TOPICS.get(topic)
    if name is None:
        return None
    import foxglove.messages

    return getattr(foxglove.messages, name).get_schema()


SIM_TOPICS: Final = ("/sim/truth", "/sim/command", "/sim/events", "/events")
"""The topics ``hil sim`` writes."""


def controller_spec(name: str, properties: Mapping[str, Any]) -> TopicSpec:
    """``/controller``'s schema for a controller that declares the fields of its internals
    (``internals_schema``, docs/controllers.md): ``k``, ``t`` and those."""
    return TopicSpec(
        f"hil.Controller.{name}",
        _object_schema(
            f"Controller internals ({name})",
            {"k": _INT, "t": _num("cycle time, s"), **properties},
            ("k",),
        ),
    )


GENERIC_SCHEMA: Final = TopicSpec("hil.Object", _object_schema("Free-form object", {}))
"""Schema used for a topic that is not in :data:`TOPICS`."""


def spec_for(topic: str) -> TopicSpec:
    """The schema of ``topic``: its :data:`TOPICS` entry or :data:`GENERIC_SCHEMA`."""
    return TOPICS.get(topic, GENERIC_SCHEMA)


def _as_log(topic: str, log_time_ns: int, payload: Mapping[str, Any]) -> Mapping[str, Any]:
    """An event ``{t, kind, message[, level, file, line]}`` as a ``foxglove.Log`` message."""
    kind = payload.get("kind")
    if kind is None:  # already a Log (or free-form): written as it is
        return payload
    kind = str(kind)
    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    out: dict[str, Any] = {
        "timestamp": {"sec": sec, "nsec": nsec},
        "level": _level_of(payload.get("level"), topic, kind),
        "message": str(payload.get("message", "")),
        "name": kind,
        "file": str(payload.get("file", "")),
        "line": int(payload.get("line", 0)),
    }
    t = payload.get("t")
    if t is not None:
        out["t"] = t
    return out


def _rows_as_objects(payload: Mapping[str, Any]) -> Mapping[str, Any]:
    """``/controller`` with its 3-row weight matrices as ``{"I": row, "P": row, "D": row}``."""
    # Written out for the 3 rows (no loop, no zip): this runs on every logged cycle.
    w = payload.get("w")
    w_next = payload.get("w_next")
    is_w = isinstance(w, list | tuple) and len(w) == 3
    is_next = isinstance(w_next, list | tuple) and len(w_next) == 3
    if not (is_w or is_next):
        return payload
    out = dict(payload)
    i, p, d = WEIGHT_ROWS
    if is_w:
        out["w"] = {i: w[0], p: w[1], d: w[2]}  # type: ignore[index]
    if is_next:
        out["w_next"] = {i: w_next[0], p: w_next[1], d: w_next[2]}  # type: ignore[index]
    return out


def _frames_to_ns(log_time_ns: int, payload: Mapping[str, Any]) -> Mapping[str, Any]:
    """``/can/rx`` or ``/can/tx`` with each frame's host time ``t`` to the nanosecond."""
    frames = payload.get("frames")
    if not frames:
        return payload
    out = []
    try:
        for frame in frames:
            t = frame["t"]
            if t.__class__ is float:
                frame = {**frame, "t": round(t * 1e9) / 1e9}
            out.append(frame)
    except (KeyError, TypeError, ValueError, OverflowError):
        # Not the frames the tap gives (no "t", not a dict, a non-finite time): written
        # as they are, and the encoder deals with the rest.
        return payload
    return {**payload, "frames": out}


def _timing_to_ns(log_time_ns: int, payload: Mapping[str, Any]) -> Mapping[str, Any]:
    """``/timing`` with ``late_us`` and ``compute_us`` to the nanosecond (both floats, as
    the loop writes them; anything else is written as it is)."""
    late = payload.get("late_us")
    compute = payload.get("compute_us")
    if late.__class__ is not float or compute.__class__ is not float:
        return payload
    try:
        return {
            **payload,
            "late_us": round(late * 1e3) / 1e3,
            "compute_us": round(compute * 1e3) / 1e3,
        }
    except (ValueError, OverflowError):  # not finite: left to the encoder
        return payload


Shaper = Callable[[int, Mapping[str, Any]], Mapping[str, Any]]
"""``shape(log_time_ns, payload)``: a payload in the shape it is written in (not copied
when it needs no change; the caller's payload is never modified)."""


def _as_event(topic: str) -> Shaper:
    def shape(log_time_ns: int, payload: Mapping[str, Any]) -> Mapping[str, Any]:
        return _as_log(topic, log_time_ns, payload)

    return shape


_SHAPERS: Final[Mapping[str, Shaper]] = {
    "/events": _as_event("/events"),
    "/sim/events": _as_event("/sim/events"),
    "/controller": lambda _ns, payload: _rows_as_objects(payload),
    "/can/rx": _frames_to_ns,
    "/can/tx": _frames_to_ns,
    "/timing": _timing_to_ns,
}


def shaper_for(topic: str) -> Shaper | None:
    """The function that puts ``topic``'s payloads in their file shape (module
    docstring), or None when they are written as they are."""
    return _SHAPERS.get(topic)


def file_shape(topic: str, log_time_ns: int, payload: Mapping[str, Any]) -> Mapping[str, Any]:
    """``payload`` of ``topic`` in the shape it is written in (module docstring).

    Events become ``foxglove.Log`` (``log_time_ns`` is its timestamp), ``/controller``'s
    weight matrices rows by node, the host clock readings of ``/can/*`` and ``/timing``
    are given to the nanosecond; any other payload is returned as it is (not copied).
    """
    shape = _SHAPERS.get(topic)
    return payload if shape is None else shape(log_time_ns, payload)

"""Crash-safe MCAP recording of a run, in the shapes Foxglove reads.

Every message is JSON (``message_encoding="json"``) with a ``jsonschema`` schema, so
Foxglove opens the file and plots any field. The well-known topics and their schemas are
in :data:`TOPICS`; any other topic is accepted with a permissive object schema.

Foxglove. Foxglove's MCAP loader parses each jsonschema with rules of its own
(foxglove/studio, packages/mcap-support/src/parseJsonSchema.ts) and drops the whole topic
when its schema does not parse. Every schema here therefore gives each field exactly one
type (number, integer, string, boolean, object, or an array of one of those), and the
messages are written to match:

* A value that is ``None``, or a float that is not finite, is left out of its object
  (JSON has no NaN, and a field Foxglove reads as a number must not be null); the
  schemas list such fields as optional. Inside an array a non-finite float is written as
  ``null`` so that the indices keep their meaning: only a computation that already
  failed produces one (the safety monitor trips on non-finite feedback and weights).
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

Crash safety. A chunked MCAP writer keeps the chunk in progress in memory, and the
chunk index / summary are only written by ``finish()``: a process that dies before
``finish()`` would otherwise leave nothing readable. :class:`McapRecorder` therefore calls
the writer's ``flush()`` (finalise the chunk in progress, write it and flush the stream to
the OS) whenever ``flush_interval_s`` has passed since the last flush, on every ``/events``
message (so a trip reason is on disk at once), after every metadata record and before
close. After a SIGKILL every message except those of the last flush interval is on disk
and :func:`hil.runlog.mcap_read.read_run` recovers it (the OS page cache survives the death of
the process; a *power* loss can still lose what the OS has not written back, since the
recorder does not ``fsync`` in the loop).

Sinks. A :class:`MessageSink` (the live view, :mod:`hil.runlog.live`) is handed every
message the recorder writes, already encoded, so a second consumer costs no second
JSON encode.

Cost. In the 200 Hz loop each write is one JSON encode (orjson; the stdlib's encoder only
for what orjson refuses, with the same values) plus an in-memory record append;
flushes cost a chunk CRC and two ``write()`` syscalls every ``flush_interval_s``. The MCAP
writer is mcap-python's own ``Writer``; its per-message cost (~5 µs) is the largest part
of the recorder's share of a cycle (see docs/benchmark.md).
``/can/rx`` and ``/can/tx`` hold *one message per cycle* with that cycle's frames, not one
message per frame: a cycle carries ~10 frames (SYNC, per-axis feedback, time, commands)
and each MCAP message costs a fixed ~1 µs of Python plus a record header and an index
entry, so per-frame messages would more than double the recorder's share of the cycle.

Not thread-safe: call a recorder from one thread (the loop's).
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from importlib import resources
from types import TracebackType
from typing import IO, Any, Final, Protocol

import orjson
from mcap.exceptions import McapError
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from firmware_protocol import FaultCode
from hil.control.loop import ROUTINE_EVENTS, TOLERATED_EVENTS
from hil.errors import ConfigError

__all__ = [
    "EVENT_TOPICS",
    "GENERIC_SCHEMA",
    "LIBRARY",
    "LOG_SCHEMA",
    "RUN_METADATA",
    "TOPICS",
    "WEIGHT_ROWS",
    "LogLevel",
    "McapRecorder",
    "MessageSink",
    "TopicSpec",
    "event_level",
    "sanitize_json",
    "spec_for",
]

logger = logging.getLogger(__name__)

LIBRARY: Final = "hil-recorder"
"""Written as the MCAP header's ``library`` (together with mcap-python's identifier)."""

RUN_METADATA: Final = "run"
"""Name of the metadata record holding the run configuration (JSON-encoded values)."""

EVENT_TOPICS: Final = frozenset({"/events", "/sim/events"})
"""Topics written as ``foxglove.Log``."""

WEIGHT_ROWS: Final = ("I", "P", "D")
"""Keys of the rows of ``/controller``'s ``w`` and ``w_next`` in the file, in row order
(the PIDNNC's hidden nodes i = 1, 2, 3; :data:`hil.control.controllers.pidnnc.NODE_ORDER`)."""

_WEIGHT_FIELDS: Final = ("w", "w_next")


def _load_log_schema() -> dict[str, Any]:
    text = resources.files(__package__).joinpath("schemas", "foxglove.Log.json").read_text()
    schema: dict[str, Any] = json.loads(text)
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
#: /events kinds that are no trip but worth a look: tolerated faults, an operator's stop.
_WARNING_EVENTS: Final = TOLERATED_EVENTS | {"card_fault_event", "interrupted"}
#: /sim/events kinds of the simulated card's routine steps.
_SIM_ROUTINE_EVENTS: Final = frozenset({"enable", "disable", "clear_fault"})
#: /sim/events kinds that are a latched card fault (the card disabled its drive).
_SIM_FAULT_EVENTS: Final = frozenset(f.name.lower() for f in FaultCode if f is not FaultCode.NONE)


def event_level(topic: str, kind: str) -> int:
    """The ``foxglove.Log`` level of an event of ``kind`` on ``topic``.

    ``/events``: a routine step of a run (handshake, enabled, disabled, start, stop,
    counterfactual) is INFO; a fault the policy tolerates (feedback_missed, bus_errors,
    card_fault_event) and an operator's stop (interrupted) are WARNING; anything else is
    what stopped the run (a trip: fallen, saturation, feedback_timeout, a card error,
    disable_failed, ...) and is ERROR. ``/sim/events``: enable, disable and clear_fault
    are INFO, a latched card fault (watchdog, limit_min, estop, ...) is ERROR, and the
    rest (an injected fault, a clock stall) WARNING.
    """
    if topic == "/sim/events":
        if kind in _SIM_ROUTINE_EVENTS:
            return int(LogLevel.INFO)
        return int(LogLevel.ERROR if kind in _SIM_FAULT_EVENTS else LogLevel.WARNING)
    if kind in _ROUTINE_EVENTS:
        return int(LogLevel.INFO)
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
_STR: Final[dict[str, Any]] = {"type": "string"}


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
        """The schema as UTF-8 JSON, as stored in the MCAP schema record."""
        return json.dumps(self.schema, separators=(",", ":"), sort_keys=True).encode()


_CAN_FRAMES: Final[dict[str, Any]] = {
    "type": "array",
    "description": "the frames of the cycle, in the order they crossed the bus",
    "items": {
        "type": "object",
        "properties": {
            "t": _num("host monotonic time of the frame, s"),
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
        "hil.Command",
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
                "late_us": _num("wake-up lateness, us"),
                "compute_us": _num("compute time of the cycle, us"),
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

GENERIC_SCHEMA: Final = TopicSpec("hil.Object", _object_schema("Free-form object", {}))
"""Schema used for a topic that is not in :data:`TOPICS`."""


def spec_for(topic: str) -> TopicSpec:
    """The schema of ``topic``: its :data:`TOPICS` entry or :data:`GENERIC_SCHEMA`."""
    return TOPICS.get(topic, GENERIC_SCHEMA)


class MessageSink(Protocol):
    """A second consumer of every message a :class:`McapRecorder` writes (the live view).

    :meth:`channel` is called once per topic, before the topic's first message; the
    function it returns is then called with each message's JSON bytes (exactly what goes
    into the MCAP file) and its log time in ns, from the recorder's thread. That function
    must return at once (never block the loop) and never raise.
    """

    def channel(self, topic: str, spec: TopicSpec) -> Callable[[bytes, int], None]: ...


# orjson with the stdlib encoder's acceptance rules: non-str keys converted as json does,
# dataclasses and datetimes handed to _jsonable (which refuses them, as json does) instead
# of serialised natively. numpy values go through _jsonable too (no OPT_SERIALIZE_NUMPY),
# so a float32 is stored as the same float64 value as with json.
_ORJSON_OPTIONS: Final = (
    orjson.OPT_NON_STR_KEYS | orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME
)


def _jsonable(obj: Any) -> Any:
    """``default`` hook of the encoder: numpy arrays and scalars without importing numpy."""
    if isinstance(obj, Mapping):
        return dict(obj)
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    item = getattr(obj, "item", None)
    if callable(item):
        return item()
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def sanitize_json(obj: Any) -> Any:
    """Return a copy of ``obj`` as the recorder writes it: JSON values Foxglove can type.

    An object's entry whose value is ``None`` or a non-finite float is left out; inside a
    list such a value becomes ``None`` (``null``), which keeps the indices. Also converts
    numpy arrays/scalars (anything with ``tolist()``/``item()``) and tuples to plain
    lists/values. Used on the slow path only, when a fast encode wrote a ``null``.

    Raises:
        TypeError: a value JSON cannot represent.
    """
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            clean = sanitize_json(value)
            if clean is not None:
                out[key] = clean
        return out
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, list | tuple):
        return [sanitize_json(v) for v in obj]
    if obj is None or isinstance(obj, str | int | bool):
        return obj
    return sanitize_json(_jsonable(obj))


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
    out: dict[str, Any] | None = None
    for name in _WEIGHT_FIELDS:
        w = payload.get(name)
        if isinstance(w, list | tuple) and len(w) == len(WEIGHT_ROWS):
            if out is None:
                out = dict(payload)
            out[name] = dict(zip(WEIGHT_ROWS, w, strict=True))
    return payload if out is None else out


class McapRecorder:
    """Records a run to an MCAP file, flushing complete chunks often enough to survive a kill.

    Use as a context manager; leaving the ``with`` block (also by an exception) finalises
    the file. The file is created (truncated) when the recorder is constructed.

    Args:
        path: output file.
        flush_interval_s: maximum age, in seconds of ``clock``, of data not yet handed to the
            OS. Checked on each write, so the actual interval is this plus one write period.
        profile: MCAP header profile (empty: none).
        clock: monotonic clock in seconds used only for the flush policy (injectable for
            tests).
        compression: chunk compression. ``NONE`` by default: zstd/lz4 are optional packages
            and compressing every small chunk costs CPU in the loop.
        chunk_size_bytes: a chunk is also finalised (in memory) when it grows past this.
        sinks: consumers handed every message too (e.g. :class:`hil.runlog.live.LiveView`);
            the recorder does not close them.

    Raises:
        OSError: the file cannot be created.
        ConfigError: the requested compression is not installed or the interval is not > 0.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        flush_interval_s: float = 0.25,
        profile: str = "",
        clock: Callable[[], float] = time.monotonic,
        compression: CompressionType = CompressionType.NONE,
        chunk_size_bytes: int = 1024 * 1024,
        sinks: Sequence[MessageSink] = (),
    ) -> None:
        if not flush_interval_s > 0.0:
            raise ConfigError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        self._path = str(path)
        self._flush_interval_s = float(flush_interval_s)
        self._clock = clock
        self._encoder = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_jsonable)
        self._channels: dict[str, tuple[int, tuple[Callable[[bytes, int], None], ...]]] = {}
        self._sinks = tuple(sinks)
        self._schemas: dict[str, int] = {}
        self._message_count = 0
        self._flush_count = 0
        self._closed = False
        self._last_flush_s = self._clock()
        self._stream: IO[bytes] = open(self._path, "wb")
        try:
            self._writer = Writer(
                self._stream, chunk_size=chunk_size_bytes, compression=compression
            )
            self._writer.start(profile=profile, library=f"{LIBRARY}; {LIBRARY_IDENTIFIER}")
            # Magic + header on disk at once: a kill before the first interval still leaves
            # a file that read_run recognises as a (truncated, empty) MCAP.
            self._flush()
        except McapError as err:
            self._stream.close()
            raise ConfigError(f"MCAP compression {compression.name} unavailable: {err}") from err
        except BaseException:
            self._stream.close()
            raise

    # -- properties -------------------------------------------------------------------

    @property
    def path(self) -> str:
        """The output file path."""
        return self._path

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._message_count

    @property
    def flush_count(self) -> int:
        """Number of flushes to the OS so far (including the one after the header)."""
        return self._flush_count

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    # -- writing ----------------------------------------------------------------------

    def _channel_for(self, topic: str) -> tuple[int, tuple[Callable[[bytes, int], None], ...]]:
        spec = spec_for(topic)
        schema_id = self._schemas.get(spec.schema_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=spec.schema_name, encoding="jsonschema", data=spec.schema_bytes()
            )
            self._schemas[spec.schema_name] = schema_id
        if topic not in TOPICS:
            logger.debug("topic %s is not in TOPICS; using the free-form schema", topic)
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding="json", schema_id=schema_id
        )
        entry = (channel_id, tuple(sink.channel(topic, spec) for sink in self._sinks))
        self._channels[topic] = entry
        return entry

    def _encode(self, payload: Mapping[str, Any]) -> bytes:
        # JSON encoding was the largest cost of a logged cycle (float formatting: ~14 µs for
        # a /controller message with the stdlib, ~1 µs with orjson). orjson writes the same
        # values (shortest round-trip floats, UTF-8 instead of \u escapes) but NaN/inf and
        # None as null; a null anywhere (one substring search) sends the payload the slow
        # way, which leaves such values out of their objects (sanitize_json). What orjson
        # refuses (ints beyond 64 bits, nesting deeper than 254, unserialisable objects)
        # goes the stdlib way, which accepts it or raises as before.
        try:
            data = orjson.dumps(payload, default=_jsonable, option=_ORJSON_OPTIONS)
        except TypeError:
            data = b"null"
        if b"null" not in data:
            return data
        clean = sanitize_json(payload)
        try:
            return orjson.dumps(clean, option=_ORJSON_OPTIONS)
        except TypeError:
            return self._encoder.encode(clean).encode()

    def write(self, topic: str, log_time_ns: int, payload: Mapping[str, Any]) -> None:
        """Append one message (and hand it to the sinks).

        Args:
            topic: channel topic (see :data:`TOPICS`; others get a free-form schema).
            log_time_ns: message log time in ns (>= 0), the run's time base.
            payload: JSON-serialisable mapping. ``None`` and non-finite floats are left
                out of objects and written as ``null`` inside arrays; numpy arrays/scalars
                are converted. On ``/events`` and ``/sim/events`` the payload is
                ``{t, kind, message}`` (optionally ``level``, ``file``, ``line``) and is
                written as ``foxglove.Log``; on ``/controller`` the weight matrices
                ``w``/``w_next`` are written as rows by node (module docstring). The key
                ``log_time_ns`` is reserved (:func:`hil.runlog.mcap_read.read_run` adds it
                on read).

        Raises:
            ValueError: the recorder is closed or ``log_time_ns`` is negative.
            TypeError: the payload holds a value JSON cannot represent.
            OSError: writing the file failed (on a flush).
        """
        if self._closed:
            raise ValueError(f"McapRecorder for {self._path} is closed")
        if log_time_ns < 0:
            raise ValueError(f"log_time_ns must be >= 0, got {log_time_ns}")
        entry = self._channels.get(topic)
        if entry is None:
            entry = self._channel_for(topic)
        channel_id, sinks = entry
        is_event = topic in EVENT_TOPICS
        if is_event:
            payload = _as_log(topic, log_time_ns, payload)
        elif topic == "/controller":
            payload = _rows_as_objects(payload)
        data = self._encode(payload)
        self._writer.add_message(
            channel_id=channel_id, log_time=log_time_ns, data=data, publish_time=log_time_ns
        )
        for sink in sinks:
            sink(data, log_time_ns)
        self._message_count += 1
        if is_event or self._clock() - self._last_flush_s >= self._flush_interval_s:
            self._flush()

    def event(self, t_s: float, kind: str, message: str, level: int | str | None = None) -> None:
        """Write an ``/events`` message (``foxglove.Log``) and flush it to the OS at once.

        Args:
            t_s: event time in seconds of the run's time base (>= 0); log time is
                ``round(t_s * 1e9)`` ns.
            kind: short machine-readable kind, e.g. ``"start"``, ``"trip"``, ``"stop"``
                (the Log's ``name``).
            message: human-readable text.
            level: a :class:`LogLevel` (or its name); None: :func:`event_level` of ``kind``.

        Raises:
            ValueError: the recorder is closed or ``t_s`` is negative or not finite.
        """
        if not math.isfinite(t_s):
            raise ValueError(f"event time must be finite, got {t_s!r}")
        payload: dict[str, Any] = {"t": t_s, "kind": kind, "message": message}
        if level is not None:
            payload["level"] = level
        self.write("/events", round(t_s * 1e9), payload)

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record and flush it to the OS.

        Raises:
            ValueError: the recorder is closed.
            TypeError: a key or value is not a ``str``.
        """
        if self._closed:
            raise ValueError(f"McapRecorder for {self._path} is closed")
        for key, value in data.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise TypeError(
                    f"metadata {name!r}: keys and values must be str, got "
                    f"{type(key).__name__}: {type(value).__name__}"
                )
        self._writer.add_metadata(name, dict(data))
        self._flush()

    def run_config(self, config: Mapping[str, Any]) -> None:
        """Store the run configuration as metadata ``"run"``, each value JSON-encoded.

        Values that JSON cannot represent (paths, enums, ...) are stored as ``str(value)``;
        non-finite floats as ``null``. Read back with
        :meth:`hil.runlog.mcap_read.RunLog.run_config`.

        Raises:
            ValueError: the recorder is closed.
        """
        encoded = {
            str(key): json.dumps(_sanitize_lenient(value), separators=(",", ":"))
            for key, value in config.items()
        }
        self.metadata(RUN_METADATA, encoded)

    def flush(self) -> None:
        """Finalise the chunk in progress and hand everything to the OS now.

        Raises:
            ValueError: the recorder is closed.
            OSError: writing the file failed.
        """
        if self._closed:
            raise ValueError(f"McapRecorder for {self._path} is closed")
        self._flush()

    def _flush(self) -> None:
        self._writer.flush()
        self._flush_count += 1
        self._last_flush_s = self._clock()

    # -- closing ----------------------------------------------------------------------

    def close(self) -> None:
        """Finalise the file (summary, indexes, footer) and close it. Idempotent.

        The file is closed even if finalising fails; everything flushed before is kept.

        Raises:
            OSError: writing the summary failed (only on the first call).
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._stream.flush()
        finally:
            self._stream.close()
        logger.debug(
            "closed %s: %d messages, %d flushes", self._path, self._message_count, self._flush_count
        )

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _sanitize_lenient(obj: Any) -> Any:
    """Like :func:`sanitize_json`, but anything else unknown becomes ``str(obj)``.

    For configuration metadata (paths, enums), where losing a run to a type error is worse
    than a stringly value.
    """
    try:
        return sanitize_json(obj)
    except TypeError:
        pass
    if isinstance(obj, Mapping):
        return {str(k): _sanitize_lenient(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [_sanitize_lenient(v) for v in obj]
    value = getattr(obj, "value", None)  # Enum members
    if isinstance(value, str | int | float | bool):
        return sanitize_json(value)
    return str(obj)

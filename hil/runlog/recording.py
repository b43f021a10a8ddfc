"""Crash-safe MCAP recording of a run.

Every message is JSON (``message_encoding="json"``) with a ``jsonschema`` schema, so
Foxglove opens the file and plots any field. The well-known topics and their schemas are
in :data:`TOPICS`; any other topic is accepted with a permissive object schema.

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
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import IO, Any, Final

import orjson
from mcap.exceptions import McapError
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from hil.errors import ConfigError

__all__ = [
    "GENERIC_SCHEMA",
    "LIBRARY",
    "RUN_METADATA",
    "SIM_FORMAT",
    "SIM_METADATA",
    "TOPICS",
    "McapRecorder",
    "TopicSpec",
    "sanitize_json",
]

logger = logging.getLogger(__name__)

LIBRARY: Final = "hil-recorder"
"""Written as the MCAP header's ``library`` (together with mcap-python's identifier)."""

RUN_METADATA: Final = "run"
"""Name of the metadata record holding the run configuration (JSON-encoded values)."""

SIM_METADATA: Final = "sim"
"""Name of the metadata record of a ``hil sim`` log (:mod:`hil.run.sim_log`)."""

SIM_FORMAT: Final = "hil-sim/1"
"""Value of ``format`` in the :data:`SIM_METADATA` record."""

_NUM: Final[dict[str, Any]] = {"type": ["number", "null"]}  # null: a sanitised NaN/inf
_INT: Final[dict[str, Any]] = {"type": "integer"}
_NUM_ARRAY: Final[dict[str, Any]] = {"type": "array", "items": _NUM}
_INT_ARRAY: Final[dict[str, Any]] = {"type": "array", "items": _INT}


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
    "items": {
        "type": "object",
        "properties": {
            "t": {"type": "number", "description": "host monotonic time of the frame, s"},
            "id": {"type": "integer", "description": "CAN arbitration id"},
            "data": {"type": "string", "description": "payload bytes as lower-case hex"},
            "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
        },
        "required": ["t", "id", "data"],
    },
}

TOPICS: Final[Mapping[str, TopicSpec]] = {
    "/feedback": TopicSpec(
        "hil.Feedback",
        _object_schema(
            "Card feedback of one cycle",
            {
                "k": _INT,
                "t": {"type": "number", "description": "host time, s"},
                "counts": _INT_ARRAY,
                "y": {**_NUM_ARRAY, "description": "outputs in SI: [x_m, theta_rad, ...]"},
                "card_time_s": _NUM,
                "seq": _INT,
                "status": _INT_ARRAY,
                "fault": _INT_ARRAY,
            },
            ("k", "t"),
        ),
    ),
    "/command": TopicSpec(
        "hil.Command",
        _object_schema(
            "Command sent this cycle",
            {
                "k": _INT,
                "t": {"type": "number"},
                "u": {**_NUM, "description": "commanded cart acceleration, m/s^2"},
                "u_raw": {**_NUM, "description": "controller output before limits, m/s^2"},
                "saturated": {"type": "boolean"},
            },
            ("k", "t"),
        ),
    ),
    "/controller": TopicSpec(
        "hil.Controller",
        _object_schema(
            "Controller internals (free-form)",
            {"k": _INT, "t": {"type": "number"}, "e": _NUM_ARRAY},
            ("k",),
        ),
    ),
    "/timing": TopicSpec(
        "hil.Timing",
        _object_schema(
            "Loop timing of one cycle",
            {
                "k": _INT,
                "late_us": {**_NUM, "description": "wake-up lateness, us"},
                "compute_us": {**_NUM, "description": "compute time of the cycle, us"},
            },
            ("k",),
        ),
    ),
    "/events": TopicSpec(
        "hil.Event",
        _object_schema(
            "Run event (start, trip, stop, ...)",
            {"t": {"type": "number"}, "kind": {"type": "string"}, "message": {"type": "string"}},
            ("t", "kind", "message"),
        ),
    ),
    "/can/rx": TopicSpec(
        "hil.CanFrames",
        _object_schema(
            "CAN frames received in one cycle",
            {"k": _INT, "t": {"type": "number"}, "frames": _CAN_FRAMES},
            ("k", "t", "frames"),
        ),
    ),
    "/can/tx": TopicSpec(
        "hil.CanFrames",
        _object_schema(
            "CAN frames sent in one cycle",
            {"k": _INT, "t": {"type": "number"}, "frames": _CAN_FRAMES},
            ("k", "t", "frames"),
        ),
    ),
    "/sim/truth": TopicSpec(
        "hil.SimTruth",
        _object_schema(
            "True simulated state (sim backend only)",
            {"k": _INT, "t": {"type": "number"}, "state": _NUM_ARRAY},
            ("k", "t"),
        ),
    ),
}
"""The well-known topics. ``/can/rx`` and ``/can/tx`` share one schema."""

GENERIC_SCHEMA: Final = TopicSpec("hil.Object", _object_schema("Free-form object", {}))
"""Schema used for a topic that is not in :data:`TOPICS`."""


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
    """Return a copy of ``obj`` with every non-finite float replaced by ``None``.

    Also converts numpy arrays/scalars (anything with ``tolist()``/``item()``) and tuples
    to plain lists/values. Used on the slow path only, after a fast encode failed.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: sanitize_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [sanitize_json(v) for v in obj]
    if obj is None or isinstance(obj, str | int | bool):
        return obj
    return sanitize_json(_jsonable(obj))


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
    ) -> None:
        if not flush_interval_s > 0.0:
            raise ConfigError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        self._path = str(path)
        self._flush_interval_s = float(flush_interval_s)
        self._clock = clock
        self._encoder = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_jsonable)
        self._channels: dict[str, int] = {}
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

    def _channel_for(self, topic: str) -> int:
        spec = TOPICS.get(topic, GENERIC_SCHEMA)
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
        self._channels[topic] = channel_id
        return channel_id

    def _encode(self, payload: Mapping[str, Any]) -> bytes:
        # JSON encoding was the largest cost of a logged cycle (float formatting: ~14 µs for
        # a /controller message with the stdlib, ~1 µs with orjson). orjson writes the same
        # values (shortest round-trip floats, NaN/inf as null, UTF-8 instead of \u escapes);
        # what it refuses (ints beyond 64 bits, nesting deeper than 254, unserialisable
        # objects) goes the stdlib way below, which accepts it or raises as before.
        try:
            return orjson.dumps(payload, default=_jsonable, option=_ORJSON_OPTIONS)
        except TypeError:
            pass
        try:
            return self._encoder.encode(payload).encode()
        except ValueError:
            # Slow path, rare: NaN/inf somewhere (allow_nan=False refuses them). Store null.
            return self._encoder.encode(sanitize_json(payload)).encode()

    def write(self, topic: str, log_time_ns: int, payload: Mapping[str, Any]) -> None:
        """Append one message.

        Args:
            topic: channel topic (see :data:`TOPICS`; others get a free-form schema).
            log_time_ns: message log time in ns (>= 0), the run's time base.
            payload: JSON-serialisable mapping; non-finite floats are stored as ``null``,
                numpy arrays/scalars are converted. The key ``log_time_ns`` is reserved
                (:func:`hil.runlog.mcap_read.read_run` adds it on read).

        Raises:
            ValueError: the recorder is closed or ``log_time_ns`` is negative.
            TypeError: the payload holds a value JSON cannot represent.
            OSError: writing the file failed (on a flush).
        """
        if self._closed:
            raise ValueError(f"McapRecorder for {self._path} is closed")
        if log_time_ns < 0:
            raise ValueError(f"log_time_ns must be >= 0, got {log_time_ns}")
        channel_id = self._channels.get(topic)
        if channel_id is None:
            channel_id = self._channel_for(topic)
        data = self._encode(payload)
        self._writer.add_message(
            channel_id=channel_id, log_time=log_time_ns, data=data, publish_time=log_time_ns
        )
        self._message_count += 1
        if topic == "/events" or self._clock() - self._last_flush_s >= self._flush_interval_s:
            self._flush()

    def event(self, t_s: float, kind: str, message: str) -> None:
        """Write an ``/events`` message ``{t, kind, message}`` and flush it to the OS at once.

        Args:
            t_s: event time in seconds of the run's time base (>= 0); log time is
                ``round(t_s * 1e9)`` ns.
            kind: short machine-readable kind, e.g. ``"start"``, ``"trip"``, ``"stop"``.
            message: human-readable text.

        Raises:
            ValueError: the recorder is closed or ``t_s`` is negative or not finite.
        """
        if not math.isfinite(t_s):
            raise ValueError(f"event time must be finite, got {t_s!r}")
        self.write("/events", round(t_s * 1e9), {"t": t_s, "kind": kind, "message": message})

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

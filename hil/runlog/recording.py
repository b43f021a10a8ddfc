"""Crash-safe MCAP recording of a run, in the shapes Foxglove reads.

Every message is JSON (``message_encoding="json"``) with a ``jsonschema`` schema (but the
3D scene's, foxglove-sdk's protobuf), so Foxglove opens the file and plots any field. The
topics and schemas are in :data:`TOPICS`; another topic gets a permissive object schema.

Foxglove. Each field has one JSON type, as Foxglove's schema parser requires; the
schemas and the shapes the payloads are put in (events as ``foxglove.Log``, the weight
matrices by row, host clock readings to the nanosecond) are in :mod:`hil.runlog.topics`.
A value that is ``None``, or a float that is not finite, is left out of its object (JSON
has no NaN, and a field Foxglove reads as a number must not be null). Inside an array a
non-finite float is written as ``null`` so that the indices keep their meaning: only a
computation that already failed produces one (the safety monitor trips on non-finite
feedback and weights).

Writer and compression. The MCAP writer is foxglove-sdk's (mcap-rust, through
``foxglove.open_mcap``), each recorder with its own ``foxglove.Context``. Chunks are
compressed with zstd at level :data:`ZSTD_LEVEL` by default (``compression=NONE`` writes
them uncompressed, ``LZ4`` with lz4): a run log is ~80-95 kB per second of run instead of
~400 (docs/benchmark.md). Every chunk has its CRC and the message indexes Foxglove's
indexed reader needs.

Crash safety. A chunked MCAP writer keeps the chunk in progress in memory, and the
chunk index / summary are only written on close: a process that dies before that would
otherwise leave nothing readable. :class:`McapRecorder` therefore calls the writer's
``flush()`` (finalise and compress the chunk in progress, write it with its CRC and
message indexes, and hand it to the OS) whenever ``flush_interval_s`` has passed since the
last flush, on every ``/events`` message (so a trip reason is on disk at once), after every
metadata record and before close. After a SIGKILL every message except those of the last
flush interval is on disk and :func:`hil.runlog.mcap_read.read_run` recovers it (the OS
page cache survives the death of the process; a *power* loss can still lose what the OS
has not written back, since the recorder does not ``fsync`` in the loop). The writer
writes into a :class:`hil.runlog.tail_file.TailFile`, which puts bytes on disk only
right after a flush: the file always ends on a record boundary (or inside a complete
record), never in the chunk in progress, whose record length is a placeholder until the
chunk is closed. That is what Foxglove's stream reader needs to open a killed run's log
(it throws on the placeholder; the module explains).

Sinks. A :class:`MessageSink` (the live view, :mod:`hil.runlog.live`) is handed every
message the recorder writes, already encoded, so a second consumer costs no second
JSON encode. The 3D scene (:mod:`hil.runlog.scene`) draws from what the recorder is given
(:meth:`McapRecorder.observe`), in foxglove-sdk's own protobuf (``typed_channel``).

Cost. In the 200 Hz loop each message is one JSON encode (orjson), one scan of its bytes
for an object's ``null`` and one call into foxglove-sdk that appends the record to the
chunk. The shaping is done where the payloads are built, in their file shape, and the
loop writes them through one :meth:`McapRecorder.writer` per topic
(:mod:`hil.runlog.topic_writer`; the flush policy checked once a cycle). A flush
compresses the chunk (zstd level 1) in the loop's thread, after the cycle's command is
out. ``/can/rx`` and ``/can/tx`` hold *one message per cycle* with its ~7-10 frames.

Not thread-safe: call a recorder from one thread (the loop's).
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from enum import Enum
from types import TracebackType
from typing import Any, Final, Protocol

import foxglove
import orjson
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from hil.errors import ConfigError
from hil.runlog.encode import ORJSON_FAST, encode_checked, jsonable, sanitize_json, sanitize_lenient
from hil.runlog.tail_file import TailFile
from hil.runlog.topic_writer import TopicWriter, cycle_writer, make_writer
from hil.runlog.topic_writer import create_channel as _create_channel
from hil.runlog.topics import (
    EVENT_TOPICS,
    GENERIC_SCHEMA,
    LOG_SCHEMA,
    TOPICS,
    WEIGHT_ROWS,
    LogLevel,
    Shaper,
    TopicSpec,
    event_level,
    shaper_for,
    spec_for,
    typed_schema,
)

__all__ = [
    "DEFAULT_COMPRESSION",
    "EVENT_TOPICS",
    "GENERIC_SCHEMA",
    "LOG_SCHEMA",
    "RUN_METADATA",
    "SIM_FORMAT",
    "SIM_METADATA",
    "TOPICS",
    "WEIGHT_ROWS",
    "ZSTD_LEVEL",
    "CompressionType",
    "LogLevel",
    "McapRecorder",
    "MessageSink",
    "TopicSpec",
    "event_level",
    "sanitize_json",
    "spec_for",
]

logger = logging.getLogger(__name__)


class CompressionType(Enum):
    """The chunk compression of a :class:`McapRecorder`: the members of mcap-python's
    ``mcap.writer.CompressionType``, whose members are accepted too (by name). hil's own,
    so that a run does not import mcap-python's writer and records for three names."""

    NONE = "none"
    LZ4 = "lz4"
    ZSTD = "zstd"


DEFAULT_COMPRESSION: Final = CompressionType.ZSTD
"""The chunk compression of :class:`McapRecorder` unless told otherwise."""

ZSTD_LEVEL: Final = 1
"""zstd level of the chunks. On these JSON chunks level 1 is both the cheapest level and
the smallest of the fast ones (a 10 s real-time double-rig log, 0.25 s chunks: level 1
~94 kB/s, 3 ~97, 5 ~95): the float digits that make up most of a payload do not compress
whatever the effort, and level 1 finds the repeated keys as well as the others. A flush
of a real-time run's 0.25 s chunk (~95 kB) costs ~0.25 ms at level 1, ~1.6 ms at 9."""

_COMPRESSIONS: Final[Mapping[str, MCAPCompression | None]] = {
    CompressionType.NONE.name: None,
    CompressionType.ZSTD.name: MCAPCompression.Zstd,
    CompressionType.LZ4.name: MCAPCompression.Lz4,
}


def _compression_name(compression: object) -> str | None:
    """The member name of a :class:`CompressionType` (hil's or mcap-python's), else None."""
    if isinstance(compression, Enum) and type(compression).__name__ == "CompressionType":
        return compression.name
    return None


RUN_METADATA: Final = "run"
"""Name of the metadata record holding the run configuration (JSON-encoded values)."""

SIM_METADATA: Final = "sim"
"""Name of the metadata record of a ``hil sim`` log (:mod:`hil.sim.sim_log`)."""

SIM_FORMAT: Final = "hil-sim/1"
"""Value of ``format`` in the :data:`SIM_METADATA` record."""


class MessageSink(Protocol):
    """A second consumer of every message a :class:`McapRecorder` writes (the live view).

    :meth:`channel` is called once per topic, before the topic's first message; the
    function it returns is then called with each message's JSON bytes (exactly what goes
    into the MCAP file) and its log time in ns, from the recorder's thread. That function
    must return at once (never block the loop) and never raise. A sink with a
    ``metadata(name, data)`` method is handed each metadata record too (the same rules).
    """

    def channel(self, topic: str, spec: TopicSpec) -> Callable[[bytes, int], None]: ...


Observer = Callable[[int, Mapping[str, Any]], None]
"""``fn(log_time_ns, payload)``, after each write of a topic (:meth:`McapRecorder.observe`)."""

_Channel = tuple[
    Callable[[bytes, int], None],
    Shaper | None,
    tuple[Callable[[bytes, int], None], ...],
    tuple[Observer, ...],
    bool,
]
"""A topic's channel: the SDK's ``log``, the topic's shaper, the sinks' functions, the
observers, and whether each message is flushed at once (the event topics)."""


class McapRecorder:
    """Records a run to an MCAP file, flushing complete chunks often enough to survive a kill.

    Use as a context manager; leaving the ``with`` block (also by an exception) finalises
    the file. The file is created (truncated) when the recorder is constructed.

    Args:
        path: output file.
        flush_interval_s: maximum age, in seconds of ``clock``, of data not yet handed to the
            OS. Checked on each write (a :meth:`writer`'s by :meth:`flush_if_due`), so the
            actual interval is this plus one write period (one cycle).
        profile: MCAP header profile (empty: none).
        clock: monotonic clock in seconds used only for the flush policy (injectable for
            tests).
        compression: chunk compression: :data:`DEFAULT_COMPRESSION` (zstd at
            :data:`ZSTD_LEVEL`) unless told; ``CompressionType.NONE`` turns it off (a file
            ~4x as large, for a tool that cannot decompress), ``LZ4`` is lz4.
        chunk_size_bytes: a chunk is also finalised (in memory) when its uncompressed
            records grow past this.
        sinks: consumers handed every message too (e.g. :class:`hil.runlog.live.LiveView`);
            the recorder does not close them.

    Raises:
        OSError: the file cannot be created.
        ConfigError: ``compression`` is not a :class:`CompressionType`, or the interval or
            the chunk size is not > 0.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        flush_interval_s: float = 0.25,
        profile: str = "",
        clock: Callable[[], float] = time.monotonic,
        compression: CompressionType = DEFAULT_COMPRESSION,
        chunk_size_bytes: int = 1024 * 1024,
        sinks: Sequence[MessageSink] = (),
    ) -> None:
        if not flush_interval_s > 0.0:
            raise ConfigError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        if not chunk_size_bytes > 0:
            raise ConfigError(f"chunk_size_bytes must be > 0, got {chunk_size_bytes!r}")
        compression_name = _compression_name(compression)
        if compression_name is None or compression_name not in _COMPRESSIONS:
            raise ConfigError(f"unknown MCAP compression {compression!r}")
        self._path = str(path)
        self._flush_interval_s = float(flush_interval_s)
        self._clock = clock
        self._channels: dict[str, _Channel] = {}
        self._observers: dict[str, tuple[tuple[Observer, list[int] | None], ...]] = {}
        self._sinks = tuple(sinks)
        self._declared: dict[str, TopicSpec] = {}
        self._message_count = 0
        #: the writers' message counts, and their view of whether the recorder is open
        self._counts: list[list[int]] = []
        self._open = [True]
        self._flush_count = 0
        self._closed = False
        # Python owns the file (a failure is an OSError with its errno and strerror;
        # foxglove-sdk's carry neither) and puts on disk only what a flush completed
        # (hil.runlog.tail_file: why Foxglove needs that of a killed run's log).
        self._file = TailFile(self._path)
        mcap_compression = _COMPRESSIONS[compression_name]
        options = MCAPWriteOptions(
            compression=mcap_compression,
            compression_level=ZSTD_LEVEL if mcap_compression is MCAPCompression.Zstd else 0,
            # No compression threads: a flush compresses in the calling thread and returns
            # with the chunk written (what crash safety needs), and no thread of the SDK
            # competes with the loop for a core.
            compression_threads=0,
            chunk_size=int(chunk_size_bytes),
            profile=profile or None,
        )
        # Each recorder its own context: its channels reach this file and nothing else.
        self._context = foxglove.Context()
        try:
            self._writer = foxglove.open_mcap(
                self._file, context=self._context, writer_options=options
            )
        except BaseException:
            self._file.close()
            raise
        self._last_flush_s = self._clock()
        try:
            # Magic + header on disk at once: a kill before the first interval still
            # leaves a file that read_run recognises as a (truncated, empty) MCAP.
            self._flush()
        except BaseException:
            self._closed = True
            try:
                self._writer.close()
            except RuntimeError as err:  # the write that failed, once more
                logger.debug("closing %s after a failed start: %s", self._path, err)
            finally:
                try:
                    self._file.close()
                except OSError as err:
                    logger.debug("closing %s after a failed start: %s", self._path, err)
            raise

    # -- properties -------------------------------------------------------------------

    @property
    def path(self) -> str:
        """The output file path."""
        return self._path

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._message_count + sum(c[0] for c in self._counts)

    @property
    def flush_count(self) -> int:
        """Number of flushes to the OS so far (including the one after the header)."""
        return self._flush_count

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    # -- writing ----------------------------------------------------------------------

    def declare(self, topic: str, spec: TopicSpec) -> None:
        """Use ``spec`` as the schema of ``topic`` (a controller's own ``/controller``
        schema); before the topic's first message.

        Raises:
            ValueError: the topic was already written.
        """
        if topic in self._channels:
            raise ValueError(f"{topic} already has a schema in {self._path}")
        self._declared[topic] = spec

    def observe(self, topic: str, fn: Observer, gate: list[int] | None = None) -> None:
        """Call ``fn(log_time_ns, payload)`` after each write of ``topic``; before its first.
        ``gate``: ``[ns]``, moved by ``fn``, before which a :meth:`writer` skips it."""
        self._observers[topic] = (*self._observers.get(topic, ()), (fn, gate))

    def typed_channel(self, topic: str) -> Callable[[bytes, int], None]:
        """``send(data, log_time_ns)`` of a TYPED_TOPICS topic (data: a message's encode())."""
        entry = self._channels.get(topic) or self._channel_for(topic)
        log, sinks = entry[0], entry[2]
        if not sinks:
            return log  # the SDK's own (no live view): one Python call an update less

        def send(data: bytes, log_time_ns: int) -> None:
            for out in (log, *sinks):
                out(data, log_time_ns)

        return send

    def _channel_for(self, topic: str) -> _Channel:
        if self._closed:
            # close() empties the channels: a write after it always comes here.
            raise ValueError(f"McapRecorder for {self._path} is closed")
        spec = self._declared.get(topic) or spec_for(topic)
        if topic not in TOPICS and typed_schema(topic) is None:
            logger.debug("topic %s is not in TOPICS; using the free-form schema", topic)
        schema = typed_schema(topic) or foxglove.Schema(
            name=spec.schema_name, encoding="jsonschema", data=spec.schema_bytes()
        )
        # The writer stores a schema once however many channels share it (by content).
        channel = _create_channel(self._context, topic, schema)
        entry = (
            channel.log,
            shaper_for(topic),
            tuple(sink.channel(topic, spec) for sink in self._sinks),
            tuple(fn for fn, _gate in self._observers.get(topic, ())),
            topic in EVENT_TOPICS,
        )
        self._channels[topic] = entry
        return entry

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
                ``w``/``w_next`` are written as rows by node; the host clock readings of
                ``/can/rx``, ``/can/tx`` (each frame's ``t``) and ``/timing`` are written
                to the nanosecond (:mod:`hil.runlog.topics`). The key ``log_time_ns`` is
                reserved (:func:`hil.runlog.mcap_read.read_run` adds it on read).

        Raises:
            ValueError: the recorder is closed or ``log_time_ns`` is negative.
            TypeError: the payload holds a value JSON cannot represent.
            OSError: writing the file failed (on a flush: foxglove-sdk reports a failed
                write there, and drops the messages of that interval with a warning).
        """
        # write_shaped()'s body with the shaper, written out (a call less a message).
        entry = self._channels.get(topic)
        if entry is None:
            entry = self._channel_for(topic)
        if log_time_ns < 0:
            raise ValueError(f"log_time_ns must be >= 0, got {log_time_ns}")
        log, shape, sinks, observers, flush_now = entry
        if shape is not None:
            payload = shape(log_time_ns, payload)
        try:
            data = orjson.dumps(payload, default=jsonable, option=ORJSON_FAST)
        except TypeError:
            data = encode_checked(payload)
        else:
            if data.find(b":null") >= 0:  # (not ``in``: hil.runlog.topic_writer's _NULL)
                data = encode_checked(payload)
        log(data, log_time_ns)
        for sink in sinks:
            sink(data, log_time_ns)
        self._message_count += 1
        for observer in observers:
            observer(log_time_ns, payload)
        if flush_now or self._clock() - self._last_flush_s >= self._flush_interval_s:
            self._flush()

    def write_shaped(self, topic: str, log_time_ns: int, payload: Mapping[str, Any]) -> None:
        """:meth:`write` of a payload its producer has already put in its file shape
        (:func:`hil.runlog.topics.file_shape` would return it as it is): nothing is
        shaped or copied. A null that orjson wrote as an object's value (a ``None``, a
        non-finite float) sends it the slow way, which leaves that value out as
        :meth:`write` does. A payload in another shape is written as it is.

        Raises:
            ValueError, TypeError, OSError: as :meth:`write`.
        """
        # (close() empties the channels: a closed recorder is refused in _channel_for)
        entry = self._channels.get(topic)
        if entry is None:
            entry = self._channel_for(topic)
        if log_time_ns < 0:
            raise ValueError(f"log_time_ns must be >= 0, got {log_time_ns}")
        try:
            data = orjson.dumps(payload, default=jsonable, option=ORJSON_FAST)
        except TypeError:
            data = encode_checked(payload)
        else:
            if data.find(b":null") >= 0:  # (not ``in``: hil.runlog.topic_writer's _NULL)
                data = encode_checked(payload)
        log, _shape, sinks, observers, flush_now = entry
        log(data, log_time_ns)
        for sink in sinks:
            sink(data, log_time_ns)
        self._message_count += 1
        for observer in observers:
            observer(log_time_ns, payload)
        if flush_now or self._clock() - self._last_flush_s >= self._flush_interval_s:
            self._flush()

    def writer(self, topic: str, *, finite: bool = False) -> TopicWriter:
        """``put(log_time_ns, payload)``: :meth:`write_shaped` of one topic, for a
        producer that builds each payload fresh, in its file shape, and does not touch it
        again (the 200 Hz loop; :mod:`hil.runlog.topic_writer`). ``/controller``'s weight
        rows are put in that payload itself; an event topic gets :meth:`write`. ``finite``:
        the payloads hold no None and no non-finite float by construction (not scanned).
        The flush policy is not checked by ``put``: the producer calls
        :meth:`flush_if_due` (the loop, once a cycle).

        Raises:
            ValueError: the recorder is closed (also raised by ``put`` after close).
        """
        entry = self._channels.get(topic) or self._channel_for(topic)
        if entry[4]:  # an event topic: shaped as a Log and flushed at once
            return lambda log_time_ns, payload: self.write(topic, log_time_ns, payload)
        self._counts.append(count := [0])
        rows, sinks, observed = topic == "/controller", entry[2], self._observers.get(topic, ())
        return make_writer(entry[0], sinks, observed, count, self._open, rows=rows, finite=finite)

    #: The loop's five writers of a cycle as one (:func:`hil.runlog.topic_writer.cycle_writer`).
    cycle_writer = staticmethod(cycle_writer)

    def flush_if_due(self) -> None:
        """Flush when ``flush_interval_s`` has passed since the last flush (what every
        :meth:`write` checks; a :meth:`writer`'s producer calls it).

        Raises:
            ValueError, OSError: as :meth:`flush`.
        """
        if self._clock() - self._last_flush_s >= self._flush_interval_s:
            self.flush()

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

        An empty ``data`` writes no record (foxglove-sdk's writer skips it).

        Raises:
            ValueError: the recorder is closed.
            TypeError: a key or value is not a ``str``.
            OSError: writing the file failed.
        """
        if self._closed:
            raise ValueError(f"McapRecorder for {self._path} is closed")
        for key, value in data.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise TypeError(
                    f"metadata {name!r}: keys and values must be str, got "
                    f"{type(key).__name__}: {type(value).__name__}"
                )
        try:
            self._writer.write_metadata(name, dict(data))
        except RuntimeError as err:
            raise self._write_error(err) from err
        self._flush()
        for sink in self._sinks:  # those that take metadata too (LiveView.metadata)
            take = getattr(sink, "metadata", None)
            if callable(take):
                take(name, dict(data))

    def run_config(self, config: Mapping[str, Any]) -> None:
        """Store the run configuration as metadata ``"run"``, each value JSON-encoded.

        Values that JSON cannot represent (paths, enums, ...) are stored as ``str(value)``;
        non-finite floats as ``null``. Read back with
        :meth:`hil.runlog.mcap_read.RunLog.run_config`.

        Raises:
            ValueError: the recorder is closed.
        """
        encoded = {
            str(key): json.dumps(sanitize_lenient(value), separators=(",", ":"))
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
        try:
            self._writer.flush()
        except RuntimeError as err:  # foxglove-sdk's FoxgloveError
            raise self._write_error(err) from err
        self._file.commit()  # the chunk is closed and its indexes written: to the OS now
        self._flush_count += 1
        self._last_flush_s = self._clock()

    def _write_error(self, err: RuntimeError) -> OSError:
        return OSError(f"writing the run log {self._path} failed: {err}")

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
        self._open[0] = False
        self._channels.clear()
        try:
            self._writer.close()  # the last chunk, the summary and the footer
        except RuntimeError as err:
            self._file.close()  # keeps what was committed
            raise self._write_error(err) from err
        self._file.close()
        logger.debug(
            "closed %s: %d messages, %d flushes", self._path, self.message_count, self._flush_count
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

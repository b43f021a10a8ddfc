"""Truncation-tolerant reader of the MCAP files written by :mod:`hil.runlog.recording`.

mcap's indexed readers need the summary at the end of the file, which a run killed
mid-write does not have; such a file usually ends in a partial record. This module reads
with mcap's :class:`~mcap.stream_reader.StreamReader` (records in file order, the data
section's CRC-32 checked) and catches what its last record raises when the file is cut
(``EndOfFile``, ``struct.error``, a length past the end of the file). Whether that is a
cut or corruption is decided by the record it failed on: one whose bytes all lie in the
file is corruption, one that runs past the end is the cut. A file cut at any byte
therefore yields every complete chunk (and so every message in it) before the cut, and
nothing after. The chunks' contents are walked here (:meth:`LogScanner._walk_chunk`)
with the corruption checks below; payloads are parsed by orjson (the stdlib's parser for
what orjson refuses or would round: NaN, integers past 64 bits), with the same values.

Policy:

* A file that is a proper prefix of a valid MCAP, including the empty file and a cut
  inside the 8-byte magic or the header, is a truncated run: it reads as
  ``truncated=True`` with whatever complete records it holds (possibly none). The
  recorder hands the magic and header to the OS on creation, so an empty file can only
  come from a recorder killed within microseconds of starting.
* A file that does not start with the MCAP magic raises :class:`RunLogError`
  ("not an MCAP file: PATH").
* A *complete* record that cannot be parsed (bad CRC, bad JSON, unknown channel, ...)
  is corruption, not truncation, and raises :class:`RunLogError`; so is a DataEnd record
  whose CRC-32 of the data section (every byte before it, the metadata records and the
  header included: they carry no CRC of their own) does not match. The one exception is a
  zero-filled tail (opcode 0 is reserved), which a filesystem can leave after a power
  loss: it is treated as the end of the data, with ``truncated=True``.
* Messages of channels whose encoding is not ``json`` are skipped (with a warning; the
  typed topics of :data:`hil.runlog.topics.TYPED_TOPICS`, the 3D scene, silently).

Shapes. Payloads are given back in the shape the run's code uses, for logs written before
and after the recorder adopted Foxglove's shapes (:mod:`hil.runlog.recording`):

* ``/events`` and ``/sim/events``: ``{"t", "kind", "message"}``, plus ``"level"`` (a
  lower-case ``foxglove.LogLevel`` name, e.g. ``"error"``) when the file has one. A
  ``foxglove.Log`` message gives ``kind`` from its ``name`` and ``t`` from its ``t`` (or,
  without one, from its ``timestamp``); a message of the old shape is left as it is.
* ``/controller``: ``w`` and ``w_next`` as lists of rows ``[I, P, D]``; the file's
  ``{"I": [...], "P": [...], "D": [...]}`` is turned back into that, the old list of
  lists is left as it is.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from io import BytesIO
from typing import Any, BinaryIO, Final

import orjson
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from hil.errors import HilError

__all__ = ["LogScanner", "RunLog", "RunLogError", "iter_messages", "read_run"]

logger = logging.getLogger(__name__)

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
_RECORD_HEADER: Final = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEADER: Final = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_RUN_METADATA: Final = (
    "run"  # same as hil.runlog.recording.RUN_METADATA (no import: reader stands alone)
)
#: The opcodes StreamReader parses (it skips any other, as the MCAP spec asks of readers).
_KNOWN_OPCODES: Final = frozenset(int(op) for op in Opcode)
#: A payload's bytes with digits as "0", ".", "e" and "E" as ".", "-" as itself, anything
#: else as " ": what :func:`_has_long_int` looks for integer literals in.
_NUMBER_SHAPE: Final = bytes(
    0x30 if 0x30 <= i <= 0x39 else 0x2E if i in b".eE" else 0x2D if i == 0x2D else 0x20
    for i in range(256)
)
_DIGITS_19: Final = b"0" * 19
#: hil.runlog.topics.WEIGHT_ROWS: the row keys of /controller's w and w_next, in order.
_WEIGHT_ROWS: Final = ("I", "P", "D")
_WEIGHT_FIELDS: Final = ("w", "w_next")
#: foxglove.LogLevel names by value (lower case, as RunLog gives them).
_LEVEL_NAMES: Final = ("unknown", "debug", "info", "warning", "error", "fatal")
#: hil.runlog.topics.TYPED_TOPICS's topics (the 3D scene): skipped without a warning.
_TYPED_TOPICS: Final = frozenset({"/rig/scene"})


def _event(payload: dict[str, Any]) -> dict[str, Any]:
    """A ``foxglove.Log`` event as ``{t, kind, message[, level, file, line]}``."""
    name = payload.get("name")
    if "kind" in payload or not isinstance(name, str):
        return payload  # the old shape (or not an event at all): as it is
    t = payload.get("t")
    if not isinstance(t, int | float) or isinstance(t, bool):
        stamp = payload.get("timestamp")
        stamp = stamp if isinstance(stamp, dict) else {}
        t = int(stamp.get("sec", 0)) + int(stamp.get("nsec", 0)) * 1e-9
    out: dict[str, Any] = {"t": t, "kind": name, "message": payload.get("message", "")}
    level = payload.get("level")
    if isinstance(level, int) and 0 <= level < len(_LEVEL_NAMES):
        out["level"] = _LEVEL_NAMES[level]
    if payload.get("file"):
        out["file"] = payload["file"]
        out["line"] = payload.get("line", 0)
    return out


def _controller(payload: dict[str, Any]) -> dict[str, Any]:
    """``w``/``w_next`` written as rows by node, back to lists of rows."""
    for field in _WEIGHT_FIELDS:
        rows = payload.get(field)
        if isinstance(rows, dict):
            width = max((len(r) for r in rows.values() if isinstance(r, list)), default=0)
            payload[field] = [rows.get(name, [0.0] * width) for name in _WEIGHT_ROWS]
    return payload


_SHAPES: Final = {"/events": _event, "/sim/events": _event, "/controller": _controller}
"""Per topic: the function that gives a file payload the run's shape (module docstring)."""


class RunLogError(HilError):
    """A file is not an MCAP file, or holds a complete record that is corrupt."""


@dataclass(frozen=True)
class RunLog:
    """Everything recovered from one recording.

    Attributes:
        path: the file read.
        messages_by_topic: decoded JSON payloads per topic, in file order and in the run's
            shapes (module docstring); each dict also has the message's log time under
            ``"log_time_ns"`` (int, ns).
        metadata: MCAP metadata records by name (a later record of the same name wins).
        truncated: True if the file does not end with a complete footer and magic (the
            recorder did not close it), whatever was recovered.
        message_count: number of messages recovered and decoded (the JSON topics).
        last_log_time_ns: largest log time recovered, ns; None if there are no messages.
        profile: the MCAP header's profile ("" if absent or not recovered).
        undecoded: messages recovered on channels not in JSON (the 3D scene's
            ``/rig/scene``), not decoded here: their number by topic.
    """

    path: str
    messages_by_topic: dict[str, list[dict[str, Any]]]
    metadata: dict[str, dict[str, str]]
    truncated: bool
    message_count: int
    last_log_time_ns: int | None
    profile: str = ""
    undecoded: dict[str, int] = dataclasses.field(default_factory=dict)

    @property
    def recovered_count(self) -> int:
        """Messages recovered, on every topic: the decoded and the undecoded ones."""
        return self.message_count + sum(self.undecoded.values())

    def topic(self, name: str) -> list[dict[str, Any]]:
        """The payloads of topic ``name`` (an empty list if it has none)."""
        return self.messages_by_topic.get(name, [])

    def run_config(self) -> dict[str, Any]:
        """The run configuration (metadata ``"run"``) with its JSON values decoded.

        Returns an empty dict if the file has no ``"run"`` metadata.

        Raises:
            RunLogError: a value is not valid JSON.
        """
        raw = self.metadata.get(_RUN_METADATA, {})
        try:
            return {key: json.loads(value) for key, value in raw.items()}
        except json.JSONDecodeError as err:
            raise RunLogError(f"run metadata in {self.path} is not JSON: {err}") from err


def _has_long_int(raw: bytes) -> bool:
    """Whether ``raw`` may hold an integer that orjson would give back as a float: one past
    64 bits, i.e. of 20 digits or more, or of 19 with a minus sign (below -2**63). One
    inside a string counts too: the stdlib then parses the payload, with the same values."""
    shape = b" " + raw.translate(_NUMBER_SHAPE) + b" "
    i = shape.find(_DIGITS_19)
    while i >= 0:
        j = i + len(_DIGITS_19)
        while shape[j] == 0x30:
            j += 1
        before, after = shape[i - 1], shape[j]
        # a run that starts after a digit or "." is a fraction's; one before "." or an
        # exponent is a float's integer part
        if before != 0x2E and after != 0x2E and (j - i >= 20 or before == 0x2D):
            return True
        i = shape.find(_DIGITS_19, j)
    return False


def _loads(data: bytes | memoryview) -> Any:
    """JSON by orjson, by the stdlib where orjson refuses (NaN, Infinity, a lone
    surrogate) or would round (an integer past 64 bits): the stdlib's values either way.

    Raises:
        ValueError: not JSON for either (JSONDecodeError, UnicodeDecodeError).
    """
    raw = bytes(data)
    if not _has_long_int(raw):
        try:
            return orjson.loads(raw)
        except orjson.JSONDecodeError:
            pass
    return json.loads(raw)


class LogScanner:
    """Reads the records of one file (:meth:`messages` or :meth:`records`, once); collects
    the metadata, the profile and the truncation state (set once the records are read).

    Raises (from its iterators):
        RunLogError: the file cannot be opened, is not an MCAP file or is corrupt.
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self.truncated = False
        self.profile = ""
        self.metadata: dict[str, dict[str, str]] = {}
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._skipped_channels: set[int] = set()
        #: Messages recovered but not decoded (a channel not in JSON, e.g. the 3D scene),
        #: counted by topic.
        self.undecoded: dict[str, int] = {}

    def _corrupt(self, offset: int, what: str) -> RunLogError:
        return RunLogError(f"corrupt MCAP file {self.path} at byte {offset}: {what}")

    def messages(self) -> Iterator[tuple[str, int, dict[str, Any]]]:
        """``(topic, log time ns, payload)`` of every message recovered, in file order."""
        for offset, record in self._top_level():
            yield from self._record(record, offset)

    def records(self) -> Iterator[Header | Schema | Channel | Message | Metadata | Attachment]:
        """The records that make up the log's content, chunks opened, in file order, under
        the same rules as :meth:`messages` (a message's channel checked, its payload not
        parsed); ``truncated``, ``metadata`` and ``profile`` are set as by it."""
        for offset, record in self._top_level():
            try:
                if isinstance(record, Chunk):
                    data = self._chunk_data(record, offset)
                    for opcode, start, stop in self._walk_chunk(data, offset):
                        sub = self._chunk_record(opcode, data, start, stop, offset)
                        if sub is not None:
                            yield sub
                    continue
                if isinstance(record, Message):
                    self._channel_of(record.channel_id, offset)
                elif isinstance(record, Schema | Channel | Metadata | Header):
                    self._remember(record)
                elif not isinstance(record, Attachment):
                    continue  # indexes, statistics, DataEnd: rebuilt by a writer
            except RunLogError:
                raise
            except Exception as err:
                name = type(record).__name__
                raise self._corrupt(offset, f"bad record ({name}): {err!r}") from err
            yield record

    def _chunk_record(
        self, opcode: int, data: bytes, start: int, stop: int, offset: int
    ) -> Schema | Channel | Message | None:
        if opcode == Opcode.MESSAGE:
            if stop - start < _MESSAGE_HEADER.size:
                raise self._corrupt(offset, "message record too short")
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEADER.unpack_from(data, start)
            self._channel_of(channel_id, offset)
            body = data[start + _MESSAGE_HEADER.size : stop]
            return Message(channel_id, log_time, body, publish_time, sequence)
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            cls = Schema if opcode == Opcode.SCHEMA else Channel
            sub = cls.read(ReadDataStream(BytesIO(data[start:stop])))
            self._remember(sub)
            return sub
        return None

    def _channel_of(self, channel_id: int, offset: int) -> Channel:
        channel = self._channels.get(channel_id)
        if channel is None:
            raise self._corrupt(offset, f"message on unknown channel {channel_id}")
        return channel

    def _remember(self, record: Schema | Channel | Metadata | Header) -> None:
        if isinstance(record, Schema):
            self._schemas[record.id] = record
        elif isinstance(record, Channel):
            self._channels[record.id] = record
        elif isinstance(record, Metadata):
            self.metadata[record.name] = record.metadata
        else:
            self.profile = record.profile

    def _top_level(self) -> Iterator[tuple[int, object]]:
        """``(offset, record)`` of the file's top-level records, chunks whole, up to the
        footer, a cut or a zero-filled tail; the policy of the module docstring."""
        try:
            stream: BinaryIO = open(self.path, "rb")
        except OSError as err:
            raise RunLogError(f"cannot open run log {self.path}: {err}") from err
        with stream:
            fd = stream.fileno()
            size = os.fstat(fd).st_size
            magic = stream.read(len(MCAP_MAGIC))
            if magic != MCAP_MAGIC:
                if MCAP_MAGIC.startswith(magic):
                    self.truncated = True
                    return
                raise RunLogError(f"not an MCAP file: {self.path}")
            stream.seek(0)
            # record_size_limit: a length past the end of the file (a cut, or garbage) is
            # refused before anything is read, so a garbage length cannot exhaust memory.
            # emit_chunks: a chunk is handed over whole, so that every record it reads is
            # seen here and `offset` is always where the next record starts.
            reader = StreamReader(
                stream, emit_chunks=True, validate_crcs=True, record_size_limit=size
            )
            records = iter(reader.records)
            offset = len(MCAP_MAGIC)
            while True:
                try:
                    record = next(records)
                except StopIteration:  # cannot happen before the footer, which ends here
                    return
                except CRCValidationError as err:
                    raise self._corrupt(offset, "data section CRC mismatch") from err
                except Exception as err:  # EndOfFile, struct.error, RecordLengthLimitExceeded, ...
                    self._failed(stream, offset, size, err)
                    return
                offset = self._start(fd, offset, stream.tell())
                if offset < 0:
                    return  # a zero-filled tail
                if isinstance(record, Footer):
                    tail = os.pread(fd, len(MCAP_MAGIC), stream.tell())
                    if tail != MCAP_MAGIC:
                        if not MCAP_MAGIC.startswith(tail):
                            raise self._corrupt(offset, "no magic after the footer")
                        self.truncated = True
                    return
                yield offset, record
                offset = stream.tell()

    def _start(self, fd: int, offset: int, end: int) -> int:
        """Where the record that StreamReader just read, from ``offset`` on up to ``end``,
        starts; -1 at a zero-filled tail (opcode 0, which StreamReader skips as unknown,
        ends the data here).

        Raises:
            RunLogError: its length is not what StreamReader read (a corrupt length).
        """
        while True:
            opcode, length = _RECORD_HEADER.unpack(os.pread(fd, _RECORD_HEADER.size, offset))
            if opcode == 0:
                self._zero_filled(offset)
                return -1
            stop = offset + _RECORD_HEADER.size + length
            if opcode in _KNOWN_OPCODES:
                if stop != end:
                    raise self._corrupt(offset, "record length does not match its contents")
                return offset
            offset = stop  # a record of an unknown opcode, which StreamReader skipped

    def _zero_filled(self, offset: int) -> None:
        logger.warning("%s: zero-filled data from byte %d; stopping", self.path, offset)
        self.truncated = True

    def _failed(self, stream: BinaryIO, offset: int, size: int, err: Exception) -> None:
        """StreamReader raised reading the records from ``offset`` on: a cut (or a
        zero-filled tail) if the record it failed on runs past the end of the file,
        corruption if all of it is there."""
        while True:
            if offset + _RECORD_HEADER.size > size:
                self.truncated = True
                return
            opcode, length = _RECORD_HEADER.unpack(os.pread(stream.fileno(), 9, offset))
            if opcode == 0:
                self._zero_filled(offset)
                return
            if offset + _RECORD_HEADER.size + length > size:
                self.truncated = True
                return
            if opcode in _KNOWN_OPCODES:
                raise self._corrupt(offset, f"bad record (opcode 0x{opcode:02x}): {err!r}") from err
            offset += _RECORD_HEADER.size + length  # skipped by StreamReader, as it should

    def _record(self, record: object, offset: int) -> Iterator[tuple[str, int, dict[str, Any]]]:
        try:
            if isinstance(record, Chunk):
                data = self._chunk_data(record, offset)
                yield from self._chunk_records(data, offset)
            elif isinstance(record, Message):
                message = self._message(
                    record.channel_id, record.log_time, memoryview(record.data), offset
                )
                if message is not None:
                    yield message
            elif isinstance(record, Schema | Channel | Metadata | Header):
                self._remember(record)
            # DataEnd: its CRC is StreamReader's (validate_crcs), a CRCValidationError.
            # Everything else (indexes, statistics, attachments) is not needed to recover
            # messages and is skipped.
        except RunLogError:
            raise
        except Exception as err:  # mcap's EndOfFile, struct.error, UnicodeDecodeError, ...
            name = type(record).__name__
            raise self._corrupt(offset, f"bad record ({name}): {err!r}") from err

    def _chunk_data(self, chunk: Chunk, offset: int) -> bytes:
        if chunk.compression == "":
            data = chunk.data
        elif chunk.compression == "zstd":
            try:
                import zstandard
            except ImportError as err:
                raise RunLogError(f"{self.path}: zstd chunks need 'zstandard'") from err
            data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            try:
                import lz4.frame
            except ImportError as err:
                raise RunLogError(f"{self.path}: lz4 chunks need 'lz4'") from err
            data = lz4.frame.decompress(chunk.data)
        else:
            raise self._corrupt(offset, f"unknown chunk compression {chunk.compression!r}")
        if len(data) != chunk.uncompressed_size:
            raise self._corrupt(offset, "chunk size does not match its header")
        if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
            raise self._corrupt(offset, "chunk CRC mismatch")
        return bytes(data)

    def _walk_chunk(self, data: bytes, offset: int) -> Iterator[tuple[int, int, int]]:
        """``(opcode, start, stop)`` of each record in a chunk's data (its body's bounds)."""
        pos = 0
        end = len(data)
        while pos < end:
            if pos + _RECORD_HEADER.size > end:
                raise self._corrupt(offset, "record header runs past the chunk end")
            opcode, length = _RECORD_HEADER.unpack_from(data, pos)
            start = pos + _RECORD_HEADER.size
            stop = start + length
            if stop > end:
                raise self._corrupt(offset, "record runs past the chunk end")
            yield opcode, start, stop
            pos = stop

    def _chunk_records(self, data: bytes, offset: int) -> Iterator[tuple[str, int, dict[str, Any]]]:
        view = memoryview(data)
        for opcode, start, stop in self._walk_chunk(data, offset):
            if opcode == Opcode.MESSAGE:
                if stop - start < _MESSAGE_HEADER.size:
                    raise self._corrupt(offset, "message record too short")
                channel_id, _seq, log_time_ns, _pub = _MESSAGE_HEADER.unpack_from(view, start)
                message = self._message(
                    channel_id, log_time_ns, view[start + _MESSAGE_HEADER.size : stop], offset
                )
                if message is not None:
                    yield message
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                self._chunk_record(opcode, data, start, stop, offset)

    def _message(
        self, channel_id: int, log_time_ns: int, data: memoryview, offset: int
    ) -> tuple[str, int, dict[str, Any]] | None:
        channel = self._channel_of(channel_id, offset)
        if channel.message_encoding != "json":
            self.undecoded[channel.topic] = self.undecoded.get(channel.topic, 0) + 1
            if channel_id not in self._skipped_channels:
                self._skipped_channels.add(channel_id)
                # A typed topic (the 3D scene) is for Foxglove; anything else is news.
                logger.log(
                    logging.DEBUG if channel.topic in _TYPED_TOPICS else logging.WARNING,
                    "%s: skipping topic %s (encoding %r, not json)",
                    self.path,
                    channel.topic,
                    channel.message_encoding,
                )
            return None
        try:
            payload = _loads(data)
        except ValueError as err:  # JSONDecodeError and UnicodeDecodeError
            raise self._corrupt(offset, f"message on {channel.topic} is not JSON: {err}") from err
        if not isinstance(payload, dict):
            raise self._corrupt(offset, f"message on {channel.topic} is not a JSON object")
        return channel.topic, log_time_ns, payload


def iter_messages(path: str | os.PathLike[str]) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, payload)`` for every message recoverable, in file order.

    Payloads are in the run's shapes (module docstring).

    Stops quietly at a truncation (see the module docstring for the policy).

    Raises:
        RunLogError: the file cannot be opened, is not an MCAP file or is corrupt.
    """
    for topic, log_time_ns, payload in LogScanner(os.fspath(path)).messages():
        shape = _SHAPES.get(topic)
        yield topic, log_time_ns, (payload if shape is None else shape(payload))


def read_run(path: str | os.PathLike[str]) -> RunLog:
    """Read every recoverable message and metadata record of a recording.

    Raises:
        RunLogError: the file cannot be opened, is not an MCAP file or is corrupt. A
            truncated file does not raise: it reads with ``truncated=True``.
    """
    scanner = LogScanner(os.fspath(path))
    by_topic: dict[str, list[dict[str, Any]]] = {}
    count = 0
    last: int | None = None
    for topic, log_time_ns, raw in scanner.messages():
        shape = _SHAPES.get(topic)
        payload = raw if shape is None else shape(raw)
        payload["log_time_ns"] = log_time_ns
        bucket = by_topic.get(topic)
        if bucket is None:
            bucket = by_topic[topic] = []
        bucket.append(payload)
        count += 1
        if last is None or log_time_ns > last:
            last = log_time_ns
    if scanner.truncated:
        logger.info("%s is truncated; recovered %d messages", scanner.path, count)
    return RunLog(
        path=scanner.path,
        messages_by_topic=by_topic,
        metadata=scanner.metadata,
        truncated=scanner.truncated,
        message_count=count,
        last_log_time_ns=last,
        profile=scanner.profile,
        undecoded=dict(scanner.undecoded),
    )

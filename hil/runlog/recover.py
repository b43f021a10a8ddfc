"""``hil recover LOG -o OUT``: a killed or cut run log rewritten whole, with its index and
summary.

A run killed with SIGKILL (or a power loss) leaves a log without its summary: hil's
reader (:mod:`hil.runlog.mcap_read`) and Foxglove's stream reader open it, but a tool
that needs the index does not (mcap-python's ``make_reader(...).iter_messages()`` reads
the summary first; an indexed reader seeks by the chunk indexes). :func:`recover_log`
reads every record that the cut-tolerant reader recovers (the same rules: a cut or a
zero-filled tail ends the data, a complete record that is corrupt is an error) and writes
them again with mcap-python's writer: the header's profile, every schema, channel,
message (its bytes, times and sequence as they were), metadata record and attachment, in
file order, in zstd chunks with their message indexes, then the summary (schemas,
channels, statistics, chunk and metadata indexes, summary offsets) and the data
section's CRC. Schema and channel ids are renumbered from 1 in the order they appear.

OUT is written beside itself under a temporary name and renamed at the end, so a failure
leaves no half-written OUT; LOG is only read (OUT may not be LOG).
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from hil.errors import ConfigError
from hil.runlog.mcap_read import LogScanner, RunLogError

__all__ = ["RecoverResult", "recover_log"]

log = logging.getLogger(__name__)

CHUNK_SIZE_BYTES: Final = 1 << 20
"""Uncompressed bytes per chunk of the rewritten log (mcap-python's default)."""


@dataclass(frozen=True)
class RecoverResult:
    """What :func:`recover_log` wrote.

    Attributes:
        path: the rewritten log.
        messages: messages written (all topics).
        truncated: whether LOG was cut (False: it was complete, and is rewritten anyway).
    """

    path: Path
    messages: int
    truncated: bool


def recover_log(src: str | os.PathLike[str], out: str | os.PathLike[str]) -> RecoverResult:
    """Rewrite the run log ``src`` with its index and summary as ``out``.

    Raises:
        RunLogError: ``src`` cannot be opened, is not an MCAP file, is corrupt, or holds
            no record at all (an empty file, or one cut inside its header).
        ConfigError: ``out`` is ``src``.
        OSError: ``out`` cannot be written.
    """
    src_path, out_path = Path(src), Path(out)
    if out_path.resolve() == src_path.resolve() or (
        out_path.exists() and src_path.exists() and out_path.samefile(src_path)
    ):
        raise ConfigError(f"hil recover: -o {out_path} is the log itself; give another file")
    scanner = LogScanner(os.fspath(src_path))
    records = scanner.records()
    first = next(records, None)  # opens src: its errors come before OUT is created
    if not isinstance(first, Header):
        if first is None:
            raise RunLogError(f"{src_path} holds no MCAP records to recover (not even a header)")
        raise RunLogError(f"{src_path}: the first record is a {type(first).__name__}, no header")
    try:
        return _write(scanner, records, first, out_path)
    except OSError as err:  # named as OUT, not as its temporary file
        raise OSError(err.errno, err.strerror, os.fspath(out_path)) from err


def _write(
    scanner: LogScanner,
    records: Iterator[Header | Schema | Channel | Message | Metadata | Attachment],
    first: Header,
    out_path: Path,
) -> RecoverResult:
    fd, tmp_name = tempfile.mkstemp(prefix=f".{out_path.name}.", suffix=".tmp", dir=out_path.parent)
    try:
        with os.fdopen(fd, "wb") as stream:
            writer = Writer(
                stream,
                chunk_size=CHUNK_SIZE_BYTES,
                compression=CompressionType.ZSTD,
                enable_data_crcs=True,
            )
            writer.start(profile=first.profile, library=_library(first.library))
            messages = _copy(records, writer)
            writer.finish()
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp_name, out_path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    log.info("%s: %d messages rewritten to %s", scanner.path, messages, out_path)
    return RecoverResult(path=out_path, messages=messages, truncated=scanner.truncated)


def _library(original: str) -> str:
    from hil.provenance import versions

    return f"{original}; rewritten by hil recover {versions()['hil']}".lstrip("; ")


def _copy(
    records: Iterator[Header | Schema | Channel | Message | Metadata | Attachment], writer: Writer
) -> int:
    """Write every record after the header; returns the number of messages."""
    schema_ids: dict[int, int] = {0: 0}  # 0: a channel without a schema
    channel_ids: dict[int, int] = {}
    count = 0
    for record in records:
        if isinstance(record, Message):
            writer.add_message(
                channel_ids[record.channel_id],
                record.log_time,
                record.data,
                record.publish_time,
                record.sequence,
            )
            count += 1
        elif isinstance(record, Schema):
            if record.id not in schema_ids:  # a chunk repeats what it needs
                schema_ids[record.id] = writer.register_schema(
                    record.name, record.encoding, record.data
                )
        elif isinstance(record, Channel):
            if record.id not in channel_ids:
                if record.schema_id not in schema_ids:
                    raise RunLogError(
                        f"channel {record.topic!r} names schema {record.schema_id}, "
                        "which the log does not hold before it"
                    )
                channel_ids[record.id] = writer.register_channel(
                    record.topic,
                    record.message_encoding,
                    schema_ids[record.schema_id],
                    dict(record.metadata),
                )
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            writer.add_attachment(
                record.create_time, record.log_time, record.name, record.media_type, record.data
            )
    return count

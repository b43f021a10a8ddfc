"""The run log's size and compression: real lockstep runs under 100 kB per second of run
(issue #13), zstd by default, compression off on request, the chunks' CRCs and indexes.

Sizes are deterministic for a lockstep run up to the wall-clock fields (each frame's host
time, /timing), so these are size tests, not timing tests.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from hil.runlog.mcap_read import read_run
from hil.runlog.recording import (
    DEFAULT_COMPRESSION,
    ZSTD_LEVEL,
    CompressionType,
    McapRecorder,
)

#: Issue #13: at most this many bytes of log per second of run.
MAX_BYTES_PER_S = 100_000
DURATION_S = 10.0


def _chunk_compressions(path: Path) -> set[str]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {chunk.compression for chunk in summary.chunk_indexes}


@pytest.fixture(scope="module")
def ten_second_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 10 s lockstep run of each rig preset, as ``hil run --lockstep`` records it."""
    from hil.run.runner import RunOptions, run_once

    d = tmp_path_factory.mktemp("size")
    out: dict[str, Path] = {}
    for rig in ("single", "double"):
        path = d / f"{rig}.mcap"
        res = run_once(
            RunOptions(backend="vcan", rig=rig, lockstep=True, duration_s=DURATION_S, log_path=path)
        )
        assert res.error is None, res.error
        out[rig] = path
    return out


@pytest.mark.parametrize("rig", ["single", "double"])
def test_a_real_lockstep_log_is_under_100_kB_per_second(
    ten_second_runs: dict[str, Path], rig: str
) -> None:
    path = ten_second_runs[rig]
    log = read_run(path)
    assert not log.truncated
    assert log.last_log_time_ns is not None
    seconds = log.last_log_time_ns / 1e9
    assert seconds == pytest.approx(DURATION_S, abs=0.05)
    per_s = os.path.getsize(path) / seconds
    assert per_s <= MAX_BYTES_PER_S, f"{rig}: {per_s / 1e3:.1f} kB/s"
    # nothing dropped to get there: every cycle of every per-cycle topic is in the file
    n_cycles = len(log.topic("/feedback"))
    assert n_cycles == round(DURATION_S / 0.005)
    for topic in ("/controller", "/command", "/timing", "/sim/truth", "/can/rx", "/can/tx"):
        assert len(log.topic(topic)) >= n_cycles, topic
    assert _chunk_compressions(path) == {"zstd"}


def test_the_default_is_zstd_and_none_turns_it_off(tmp_path: Path) -> None:
    assert DEFAULT_COMPRESSION is CompressionType.ZSTD and ZSTD_LEVEL == 1
    payload = {"k": 0, "t": 0.0, "y": [0.001, -0.25, 1.5], "note": "x" * 40}
    sizes: dict[str, int] = {}
    for name, kwargs in (
        ("default", {}),
        ("none", {"compression": CompressionType.NONE}),
        ("lz4", {"compression": CompressionType.LZ4}),
    ):
        path = tmp_path / f"{name}.mcap"
        with McapRecorder(path, **kwargs) as rec:  # type: ignore[arg-type]
            for k in range(400):
                rec.write("/feedback", k * 5_000_000, {**payload, "k": k, "t": k * 0.005})
        got = read_run(path).topic("/feedback")
        assert [m["k"] for m in got] == list(range(400))
        assert got[7] == {**payload, "k": 7, "t": 7 * 0.005, "log_time_ns": 35_000_000}
        sizes[name] = os.path.getsize(path)
        expected = {"default": "zstd", "none": "", "lz4": "lz4"}[name]
        assert _chunk_compressions(path) == {expected}
    assert sizes["default"] * 4 < sizes["none"]


def test_chunks_have_crcs_and_the_indexes_foxglove_reads(tmp_path: Path) -> None:
    """Foxglove's indexed reader refuses a chunk without message indexes; the reader's
    corruption check needs each chunk's CRC."""
    path = tmp_path / "run.mcap"
    with McapRecorder(path) as rec:
        for k in range(100):
            for topic in ("/feedback", "/command"):
                rec.write(topic, k * 5_000_000, {"k": k, "t": k * 0.005})
            if k % 25 == 24:
                rec.flush()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and len(summary.chunk_indexes) == 4
        for chunk in summary.chunk_indexes:
            assert len(chunk.message_index_offsets) == 2 and chunk.message_index_length > 0
        crcs = [chunk.uncompressed_crc for chunk in _chunks(path)]
        assert len(crcs) == 4 and all(crcs)  # every chunk carries one
        assert summary.statistics is not None and summary.statistics.message_count == 200
    # a schema shared by two topics is stored once
    with McapRecorder(tmp_path / "shared.mcap") as rec:
        rec.write("/can/rx", 0, {"k": 0, "frames": []})
        rec.write("/can/tx", 0, {"k": 0, "frames": []})
    with open(tmp_path / "shared.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert len(summary.channels) == 2 and len(summary.schemas) == 1


def _chunks(path: Path) -> list[Chunk]:
    with open(path, "rb") as f:
        return [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]


def test_frame_and_timing_clock_readings_are_written_to_the_ns(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    frames = [
        {"t": 2.512162981000074, "id": 257, "data": "d8ff"},
        {"t": 0.09397939399968891, "id": 33, "data": "f401", "dlc": 2},
        {"t": 3, "id": 1, "data": ""},  # an int is left as it is
    ]
    payload = {"k": 5, "frames": frames}
    timing = {"k": 5, "late_us": 0.10599978850223124, "compute_us": 42.40099951857701}
    with McapRecorder(path) as rec:
        rec.write("/can/rx", 0, payload)
        rec.write("/timing", 0, timing)
        rec.write("/can/tx", 0, {"k": 6, "frames": [{"id": 1, "data": "00"}]})  # no "t"
        rec.write("/can/tx", 1, {"k": 7, "frames": [{"t": math.inf, "id": 2, "data": ""}]})
        rec.write("/timing", 1, {"k": 6, "late_us": 0, "compute_us": 1.00000001})  # an int
        rec.write("/timing", 2, {"k": 7, "late_us": math.nan, "compute_us": 2.00000001})
    # the caller's payloads are not modified
    assert frames[0]["t"] == 2.512162981000074 and timing["late_us"] == 0.10599978850223124
    log = read_run(path)
    assert [fr["t"] for fr in log.topic("/can/rx")[0]["frames"]] == [2.512162981, 0.093979394, 3]
    assert log.topic("/can/rx")[0]["frames"][1]["dlc"] == 2
    assert log.topic("/timing")[0]["late_us"] == 0.106
    assert log.topic("/timing")[0]["compute_us"] == 42.401
    assert log.topic("/can/tx")[0]["frames"] == [{"id": 1, "data": "00"}]
    assert log.topic("/can/tx")[1]["frames"] == [{"id": 2, "data": ""}]  # inf: left out
    # not two floats: as it is (a NaN left out by the encoder, as everywhere)
    assert log.topic("/timing")[1:] == [
        {"k": 6, "late_us": 0, "compute_us": 1.00000001, "log_time_ns": 1},
        {"k": 7, "compute_us": 2.00000001, "log_time_ns": 2},
    ]
    with open(path, "rb") as f:
        raw = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages()]
    assert raw[0]["frames"][0]["t"] == 2.512162981


def test_a_failed_write_is_an_oserror(tmp_path: Path) -> None:
    if not os.path.exists("/dev/full"):
        pytest.skip("needs /dev/full")
    # The header is flushed on creation: a full disk fails there, as an OSError
    with pytest.raises(OSError, match="/dev/full"):
        McapRecorder("/dev/full")
    with pytest.raises(OSError):
        McapRecorder(tmp_path / "no" / "such" / "dir" / "run.mcap")


def test_recorders_do_not_pile_up_channels(tmp_path: Path) -> None:
    """foxglove.Channel keeps every channel in a module-level dict; the recorder's don't."""
    import foxglove.channel

    registry = foxglove.channel._channels_by_id
    before = len(registry)
    for i in range(5):
        with McapRecorder(tmp_path / f"{i}.mcap") as rec:
            rec.write("/feedback", 0, {"k": 0})
            rec.event(0.0, "start", "x")
    assert len(registry) == before


def test_channel_fallback_without_the_context_constructor(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A foxglove-sdk without ``Context._create_channel``: the public class is used."""
    import foxglove

    from hil.runlog import recording

    context = foxglove.Context()
    made: list[str] = []
    public = foxglove.Channel

    def channel(topic: str, **kwargs: Any) -> foxglove.Channel:
        made.append(topic)
        return public(topic, **kwargs)

    monkeypatch.setattr(foxglove, "Channel", channel)

    class OldContext:
        """What the fallback sees: a context without ``_create_channel``."""

    path = tmp_path / "fallback.mcap"
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=context)
    schema = foxglove.Schema(name="S", encoding="jsonschema", data=b'{"type":"object"}')
    recording._create_channel(context, "/a", schema).log(b'{"k":1}', 1)
    assert made == []
    # foxglove.Channel checks the context's type: hand it the real one
    monkeypatch.setattr(
        foxglove, "Channel", lambda topic, **kw: channel(topic, **{**kw, "context": context})
    )
    recording._create_channel(OldContext(), "/b", schema).log(b'{"k":2}', 2)  # type: ignore[arg-type]
    assert made == ["/b"]
    writer.close()
    got = read_run(path)
    assert got.topic("/a") == [{"k": 1, "log_time_ns": 1}]
    assert got.topic("/b") == [{"k": 2, "log_time_ns": 2}]

"""Tests of hil.runlog.recording (crash-safe MCAP writer) and hil.runlog.mcap_read
(tolerant reader)."""

from __future__ import annotations

import json
import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from hil.errors import ConfigError, HilError
from hil.runlog.mcap_read import RunLogError, iter_messages, read_run
from hil.runlog.recording import TOPICS, CompressionType, McapRecorder

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
WRITER_PROC = HERE.parent / "_writer_proc.py"


class FakeClock:
    """Manually advanced clock for the recorder's flush policy."""

    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def _sample_messages() -> list[tuple[str, int, dict[str, Any]]]:
    msgs: list[tuple[str, int, dict[str, Any]]] = []
    for k in range(20):
        t = k * 0.005
        ns = k * 5_000_000
        msgs.append(
            (
                "/feedback",
                ns,
                {
                    "k": k,
                    "t": t,
                    "counts": [k, -k, 0, 0],
                    "y": [0.001 * k, -0.01 * k],
                    "card_time_s": t + 1e-4,
                    "seq": k & 0xFFFF,
                    "status": [1, 1, 0, 0],
                },
            )
        )
        msgs.append(
            (
                "/command",
                ns,
                {"k": k, "t": t, "u": 0.1 * k, "u_raw": 0.2 * k, "saturated": k % 2 == 0},
            )
        )
        msgs.append(("/controller", ns, {"k": k, "e": [0.1, 0.2], "nn": {"w": [[1, 2], [3]]}}))
        msgs.append(("/timing", ns, {"k": k, "late_us": 12.5, "compute_us": 80.0}))
        msgs.append(
            (
                "/can/tx",
                ns,
                {"k": k, "t": t, "frames": [{"t": t, "id": 0x11, "data": "0500", "dlc": 2}]},
            )
        )
        msgs.append(("/sim/truth", ns, {"k": k, "t": t, "state": [0.0, 0.0, 0.01, 0.0]}))
        msgs.append(("/custom/topic", ns, {"anything": "goes", "k": k}))
    return msgs


def _expected_by_topic(
    msgs: list[tuple[str, int, dict[str, Any]]],
) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for topic, ns, payload in msgs:
        out.setdefault(topic, []).append({**payload, "log_time_ns": ns})
    return out


def test_round_trip_topics_metadata_events(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    msgs = _sample_messages()
    with McapRecorder(path, profile="hil") as rec:
        rec.run_config({"rig": "single", "period_s": 0.005, "gains": [1.5, 2.0], "where": path})
        rec.metadata("card", {"fw": "1.2.3", "node_id": "1"})
        rec.event(0.0, "start", "run started")
        for topic, ns, payload in msgs:
            rec.write(topic, ns, payload)
        rec.event(0.1, "stop", "done")
    log = read_run(path)

    expected = _expected_by_topic(msgs)
    expected["/events"] = [
        {"t": 0.0, "kind": "start", "message": "run started", "level": "info", "log_time_ns": 0},
        {"t": 0.1, "kind": "stop", "message": "done", "level": "info", "log_time_ns": 10**8},
    ]
    assert log.messages_by_topic == expected
    assert not log.truncated
    assert log.message_count == len(msgs) + 2
    assert log.last_log_time_ns == 100_000_000
    assert log.profile == "hil"
    assert log.metadata["card"] == {"fw": "1.2.3", "node_id": "1"}
    # run metadata values are JSON strings; a Path is stored as its str
    assert json.loads(log.metadata["run"]["gains"]) == [1.5, 2.0]
    assert log.run_config() == {
        "rig": "single",
        "period_s": 0.005,
        "gains": [1.5, 2.0],
        "where": str(path),
    }
    # iter_messages gives the same messages, in write order, without the added key
    assert [(t, ns) for t, ns, _ in iter_messages(path)][1:-1] == [(t, ns) for t, ns, _ in msgs]


def test_file_opens_with_mcap_standard_reader(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    msgs = _sample_messages()
    with McapRecorder(path) as rec:
        rec.metadata("card", {"fw": "1.2.3"})
        for topic, ns, payload in msgs:
            rec.write(topic, ns, payload)

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(msgs)
        for channel in summary.channels.values():
            assert channel.message_encoding == "json"
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        got = [
            (channel.topic, message.log_time, json.loads(message.data))
            for _schema, channel, message in reader.iter_messages(log_time_order=False)
        ]
        assert got == msgs
        assert [(m.name, m.metadata) for m in reader.iter_metadata()] == [("card", {"fw": "1.2.3"})]


def test_schemas_are_valid_json_schema_and_match_messages(tmp_path: Path) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    for spec in TOPICS.values():
        jsonschema.Draft202012Validator.check_schema(json.loads(spec.schema_bytes()))
    for topic, _ns, payload in _sample_messages():
        if topic in TOPICS:
            jsonschema.validate(payload, TOPICS[topic].schema)
    # null is no number (Foxglove types a field once): the recorder leaves such values out
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"k": 1, "t": 0.0, "u": None}, TOPICS["/command"].schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"t": 0.0, "kind": "trip"}, TOPICS["/events"].schema)


def _record_with_sizes(
    path: Path, n_cycles: int
) -> tuple[list[tuple[str, int]], list[int], list[int]]:
    """Record 3 messages per cycle with a flush every 4 cycles; return the written
    (topic, k), and the on-disk size and the number of messages written at each in-run
    flush. Clock values are exact binary fractions so the flush cycles are exact."""
    clock = FakeClock()
    written: list[tuple[str, int]] = []
    sizes: list[int] = []
    counts: list[int] = []
    with McapRecorder(path, flush_interval_s=1.0, clock=clock) as rec:
        for k in range(n_cycles):
            clock.now_s = k * 0.25
            for topic in ("/feedback", "/command", "/timing"):
                before = rec.flush_count
                rec.write(topic, k * 5_000_000, {"k": k, "t": clock.now_s, "x": [k] * 3})
                written.append((topic, k))
                if rec.flush_count != before:
                    sizes.append(os.path.getsize(path))
                    counts.append(len(written))
    return written, sizes, counts


def test_every_flush_point_holds_everything_written_so_far(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    written, sizes, counts = _record_with_sizes(path, 40)
    data = path.read_bytes()
    # 1 s interval at 0.25 s per cycle: the first write of cycles 4, 8, ..., 36 flushes,
    # when 3 k + 1 messages have been written
    assert counts == [3 * k + 1 for k in range(4, 40, 4)]
    cut = tmp_path / "cut.mcap"
    for size, count in zip(sizes, counts, strict=True):
        cut.write_bytes(data[:size])
        log = read_run(cut)
        got = [(t, p["k"]) for t, _ns, p in iter_messages(cut)]
        assert got == written[:count]
        assert log.truncated and log.message_count == count


def test_truncated_at_any_byte_gives_a_prefix(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    written, sizes, _counts = _record_with_sizes(path, 40)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cuts = sorted({*range(0, len(data), 97), *sizes, *(s - 1 for s in sizes), len(data) - 1})
    previous = 0
    for n in cuts:
        cut.write_bytes(data[:n])
        log = read_run(cut)  # must never raise: cuts inside the magic read as empty
        assert log.truncated
        got = [(t, p["k"]) for t, _ns, p in iter_messages(cut)]
        assert got == written[: len(got)], f"cut at {n}: not a prefix"
        assert len(got) >= previous, f"cut at {n}: fewer messages than a shorter cut"
        previous = len(got)
        if n < 40:  # inside magic + header: nothing to recover
            assert log.message_count == 0 and log.last_log_time_ns is None
    # a cut inside the trailing magic loses no message
    cut.write_bytes(data[:-1])
    assert read_run(cut).message_count == len(written)
    full = read_run(path)
    assert not full.truncated and full.message_count == len(written)


def test_flush_policy_interval_events_and_metadata(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    clock = FakeClock()
    with McapRecorder(path, flush_interval_s=0.25, clock=clock) as rec:
        for k in range(10):
            clock.now_s = 0.01 * k  # stays below the interval
            rec.write("/feedback", k, {"k": k})
        # still in the chunk builder: a kill now would lose these (one interval's worth)
        assert read_run(path).message_count == 0
        clock.now_s = 0.25
        rec.write("/feedback", 10, {"k": 10})
        log = read_run(path)
        assert [p["k"] for p in log.topic("/feedback")] == list(range(11))
        rec.write("/feedback", 11, {"k": 11})
        rec.event(0.26, "trip", "theta limit")  # an event is on disk at once
        log = read_run(path)
        assert log.topic("/events")[0]["kind"] == "trip"
        assert log.message_count == 13
        rec.metadata("note", {"a": "b"})
        assert read_run(path).metadata["note"] == {"a": "b"}
        assert read_run(path).truncated


def test_none_nan_and_inf_left_out_of_objects_null_in_arrays(tmp_path: Path) -> None:
    np = pytest.importorskip("numpy")
    path = tmp_path / "run.mcap"
    with McapRecorder(path) as rec:
        rec.write("/command", 0, {"k": 0, "u": math.nan, "y": [1.0, math.inf, -math.inf]})
        rec.write("/controller", 1, {"k": 1, "e": {"deep": [math.nan], "x": None}, "ok": 2.5})
        rec.write("/controller", 2, {"k": 2, "e": np.array([0.5, np.nan]), "g": np.float32(2)})
        rec.write("/feedback", 3, {"k": 3, "t": 0.0, "card_time_s": None, "note": "null"})
    log = read_run(path)
    assert log.topic("/command") == [{"k": 0, "y": [1.0, None, None], "log_time_ns": 0}]
    assert log.topic("/controller") == [
        {"k": 1, "e": {"deep": [None]}, "ok": 2.5, "log_time_ns": 1},
        {"k": 2, "e": [0.5, None], "g": 2.0, "log_time_ns": 2},
    ]
    # an absent value is absent; the text "null" in a string is kept
    assert log.topic("/feedback") == [{"k": 3, "t": 0.0, "note": "null", "log_time_ns": 3}]

    # the bytes on disk are strict JSON (no NaN/Infinity tokens)
    def _reject(token: str) -> None:
        raise AssertionError(f"non-standard JSON token {token}")

    with open(path, "rb") as f:
        for _s, _c, message in make_reader(f).iter_messages():
            json.loads(message.data, parse_constant=_reject)


def test_exception_in_with_block_finalises_and_close_is_idempotent(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError, match="boom"), McapRecorder(path) as rec:
        rec.write("/timing", 5, {"k": 0, "late_us": 1.0, "compute_us": 2.0})
        raise RuntimeError("boom")
    assert rec.closed
    rec.close()  # second close: no error, file unchanged
    log = read_run(path)
    assert not log.truncated
    assert log.topic("/timing") == [{"k": 0, "late_us": 1.0, "compute_us": 2.0, "log_time_ns": 5}]
    with pytest.raises(ValueError, match="closed"):
        rec.write("/timing", 6, {"k": 1})


def test_optional_zstd_compression_round_trips(tmp_path: Path) -> None:
    pytest.importorskip("zstandard")
    from mcap.writer import CompressionType

    path = tmp_path / "z.mcap"
    with McapRecorder(path, compression=CompressionType.ZSTD) as rec:
        for k in range(50):
            rec.write("/timing", k, {"k": k, "late_us": 1.0, "compute_us": 2.0})
    assert [p["k"] for p in read_run(path).topic("/timing")] == list(range(50))


def test_invalid_inputs_to_recorder(tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        McapRecorder(tmp_path / "never.mcap", flush_interval_s=0.0)
    with McapRecorder(tmp_path / "run.mcap") as rec:
        with pytest.raises(ValueError, match="log_time_ns"):
            rec.write("/timing", -1, {"k": 0})
        with pytest.raises(TypeError):
            rec.write("/timing", 0, {"k": object()})
        with pytest.raises(TypeError):
            rec.metadata("bad", {"x": 1})  # type: ignore[dict-item]


def test_not_mcap_and_empty_files(tmp_path: Path) -> None:
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"this is a text file, not MCAP\n")
    with pytest.raises(RunLogError, match="not an MCAP file") as info:
        read_run(bogus)
    assert isinstance(info.value, HilError)
    with pytest.raises(RunLogError, match="cannot open"):
        read_run(tmp_path / "missing.mcap")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    log = read_run(empty)
    assert log.truncated and log.message_count == 0 and log.messages_by_topic == {}


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.ZSTD])
def test_corrupt_chunk_raises_but_zero_filled_tail_is_truncation(
    tmp_path: Path, compression: CompressionType
) -> None:
    path = tmp_path / "run.mcap"
    with McapRecorder(path, compression=compression) as rec:
        rec.write("/feedback", 0, {"k": 0, "marker": "ABCDEFGH" * 8})
        rec.flush()
        good_size = os.path.getsize(path)
        rec.write("/feedback", 1, {"k": 1})
    data = bytearray(path.read_bytes())
    # a power loss can leave zeros after the last data the OS wrote back
    zeroed = tmp_path / "zeroed.mcap"
    zeroed.write_bytes(bytes(data[:good_size]) + bytes(4096))
    log = read_run(zeroed)
    assert log.truncated and [p["k"] for p in log.topic("/feedback")] == [0]
    # a flipped byte inside a complete chunk fails its CRC (or, compressed, its
    # decompression): corruption, not truncation
    if compression is CompressionType.NONE:
        i = data.index(b"ABCDEFGH")
    else:
        i = data.index(b"\x28\xb5\x2f\xfd") + 12  # inside the first chunk's zstd frame
        assert i < good_size
    data[i] ^= 0x01
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(data))
    with pytest.raises(RunLogError, match="corrupt MCAP file"):
        read_run(corrupt)
    if compression is CompressionType.NONE:
        with pytest.raises(RunLogError, match="CRC"):
            read_run(corrupt)


def _read_lines(proc: subprocess.Popen[bytes], buf: bytearray, timeout_s: float) -> list[str]:
    """Lines available from the child's stdout within timeout_s ([] on timeout or EOF)."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    ready, _, _ = select.select([fd], [], [], timeout_s)
    if not ready:
        return []
    chunk = os.read(fd, 65536)
    if not chunk:
        raise AssertionError(f"writer exited early (rc={proc.poll()})")
    buf.extend(chunk)
    *lines, rest = buf.split(b"\n")
    buf[:] = rest
    return [line.decode() for line in lines]


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL and select on pipes are POSIX")
def test_sigkill_loses_at_most_one_flush_interval(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    flush_interval_s = 0.25
    period_s = 0.005  # _writer_proc.PERIOD_S
    cycles_per_flush = round(flush_interval_s / period_s)  # 50: the writer's clock is sim time
    kill_after = 120
    proc = subprocess.Popen(
        [sys.executable, str(WRITER_PROC), str(path), str(flush_interval_s)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        bufsize=0,
    )
    buf = bytearray()
    last_k = -1
    try:
        deadline = time.monotonic() + 60.0  # only a hang guard; no timing is asserted
        while last_k < kill_after:
            assert time.monotonic() < deadline, "writer made no progress"
            lines = _read_lines(proc, buf, 1.0)
            if lines:
                last_k = int(lines[-1])
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        assert proc.stdout is not None and proc.stderr is not None
        proc.stdout.close()
        stderr = proc.stderr.read().decode()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL, stderr

    assert b"zstd" in path.read_bytes()  # the default: compressed chunks survive a kill too
    log = read_run(path)
    assert log.truncated
    ks = [p["k"] for p in log.topic("/feedback")]
    # a prefix: every cycle from 0, none missing, and /command in step with /feedback
    assert ks == list(range(len(ks)))
    assert [p["k"] for p in log.topic("/command")] == ks[: len(log.topic("/command"))]
    assert len(log.topic("/command")) >= len(ks) - 1
    # the writer had finished cycle last_k before the kill. Its flush clock is sim time,
    # so it flushed at some cycle c > last_k - (cycles_per_flush + 1) (the +1 allows for
    # float rounding of k * period_s), and a flush at c holds /feedback of cycle c; one
    # more cycle of margin on top
    assert ks[-1] >= last_k - cycles_per_flush - 1
    assert log.topic("/events")[0]["kind"] == "start"


def _raw_messages(path: Path) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as f:
        return [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages()]


def test_a_topic_writer_writes_what_write_writes(tmp_path: Path) -> None:
    # McapRecorder.writer (the loop's way in): the same bytes as write() for the loop's
    # payloads, /controller's weight rows included, nulls left out the slow way; the
    # messages counted; the flush policy left to flush_if_due; refused once closed.
    w = [[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]]
    payloads = [
        ("/controller", {"k": 1, "t": 0.005, "e": [0.1, -0.2], "w": w, "w_next": w, "eta": 0.1}),
        ("/controller", {"k": 2, "t": 0.01, "w": w[:2], "eta": math.nan, "p": None}),
        ("/feedback", {"k": 1, "t": 0.005, "seq": 1, "counts": [1, 2], "y": [0.1, math.inf]}),
        ("/command", {"k": 1, "t": 0.005, "u": 0.5, "u_raw": None, "saturated": False}),
        ("/timing", {"k": 1, "late_us": 1.5, "compute_us": 30.25}),
        ("/can/rx", {"k": 1, "frames": [{"t": 0.5, "id": 0x101, "data": "00ff"}]}),
    ]
    clock = [0.0]
    by_write, by_writer = tmp_path / "write.mcap", tmp_path / "writer.mcap"
    with McapRecorder(by_write) as rec:
        for i, (topic, payload) in enumerate(payloads):
            rec.write(topic, i, json.loads(json.dumps(payload)))
    seen: list[tuple[int, dict[str, Any]]] = []
    with McapRecorder(by_writer, clock=lambda: clock[0]) as rec:
        # An observer (the 3D scene's way in) on one topic: that writer's own path.
        rec.observe("/feedback", lambda t, p: seen.append((t, dict(p))))
        writers = {topic: rec.writer(topic) for topic, _p in payloads}
        flushes = rec.flush_count
        for i, (topic, payload) in enumerate(payloads):
            writers[topic](i, json.loads(json.dumps(payload)))
            clock[0] += 1.0
        assert rec.message_count == len(payloads)
        assert rec.flush_count == flushes  # a writer leaves the policy to flush_if_due
        rec.flush_if_due()
        assert rec.flush_count == flushes + 1
        put = writers["/command"]
        with pytest.raises(ValueError, match=">= 0"):
            put(-1, {"k": 1})
    with pytest.raises(ValueError, match="closed"):
        put(10, {"k": 1})
    assert _raw_messages(by_writer) == _raw_messages(by_write)
    assert seen == [(2, payloads[2][1])]  # the payload as given, its inf included
    rows = json.loads(_raw_messages(by_writer)[0][2])
    assert rows["w"] == {"I": w[0], "P": w[1], "D": w[2]}


def test_the_finite_writers_and_the_values_orjson_refuses(tmp_path: Path) -> None:
    # A writer encodes without orjson's default: a numpy number or a set makes orjson
    # raise, and the message is encoded the slow way, as write() does. A ``finite``
    # writer (the loop's /timing and frames: no None, no NaN by construction) skips the
    # scan for a null and writes the same bytes for such payloads; a null it is handed
    # all the same is written as orjson writes it (the producer's promise broken).
    np = pytest.importorskip("numpy")
    payloads = [
        ("/timing", {"k": 1, "late_us": 0.0, "compute_us": 30.25}),
        ("/can/rx", {"k": 1, "frames": [{"t": 0.5, "id": 0x101, "data": "00ff"}]}),
        ("/timing", {"k": 2, "late_us": np.float64(1.5), "compute_us": np.float32(2.0)}),
        ("/can/tx", {"k": 2, "frames": ({"t": 0.25, "id": 0x21, "data": "01"},)}),
        ("/command", {"k": 1, "t": 0.005, "u": np.float64(0.5), "u_raw": None, "x": {1, 2}}),
    ]
    by_write, by_writer = tmp_path / "write.mcap", tmp_path / "writer.mcap"
    with McapRecorder(by_write) as rec:
        for i, (topic, payload) in enumerate(payloads):
            rec.write(topic, i, payload)
    with McapRecorder(by_writer) as rec:
        finite = {t: rec.writer(t, finite=True) for t in ("/timing", "/can/rx", "/can/tx")}
        command = rec.writer("/command")
        for i, (topic, payload) in enumerate(payloads):
            (finite.get(topic) or command)(i, payload)
        finite["/timing"](9, {"k": 3, "late_us": math.nan})
    written = _raw_messages(by_writer)
    assert written[:-1] == _raw_messages(by_write)
    assert written[-1] == ("/timing", 9, b'{"k":3,"late_us":null}')


def test_a_gated_observer_is_called_from_its_gate_on(tmp_path: Path) -> None:
    # observe()'s gate: a writer calls the topic's one observer only for messages at or
    # after the gate's time, which the observer moves; write() calls it for every one.
    gate = [20]
    seen: list[int] = []

    def observer(t: int, payload: Any) -> None:
        seen.append(t)
        gate[0] = t + 20

    with McapRecorder(tmp_path / "run.mcap") as rec:
        rec.observe("/timing", observer, gate)
        put = rec.writer("/timing", finite=True)
        for t in range(0, 60, 5):
            put(t, {"k": t, "late_us": 0.0, "compute_us": 1.0})
        rec.write("/timing", 61, {"k": 61, "late_us": 0.0, "compute_us": 1.0})
        assert rec.message_count == 13
    assert seen == [20, 40, 61]


def _cycle_payloads(k: int) -> tuple[dict[str, Any], ...]:
    w = [[0.5, -1.0], [1.5, 2.0], [0.25, 0.125]]
    return (
        {"k": k, "t": k * 0.005, "seq": k, "card_time_s": None, "counts": [1, 2], "y": [0.1]},
        {"k": k, "t": k * 0.005, "w": [list(r) for r in w], "w_next": list(w), "p": 0.5},
        {"k": k, "t": k * 0.005, "u": 1.0, "u_raw": 1.5, "saturated": True},
        {"k": k, "late_us": 0.0, "compute_us": 12.5},
        {"k": k, "t": k * 0.005, "x_m": 0.0, "v_ref_mps": math.nan},
    )


def test_a_cycle_writer_writes_what_the_five_writers_write(tmp_path: Path) -> None:
    # McapRecorder.cycle_writer (the loop's five topics of a cycle in one call): the same
    # messages in the same order, the same nulls left out, /controller's rows put in,
    # the same gated observers called, the same count; a cycle without truth writes four.
    loop_topics = ("/feedback", "/controller", "/command", "/timing", "/sim/truth")
    seen: dict[str, list[tuple[str, int]]] = {}
    counts = []
    for joined in (False, True):
        path = tmp_path / f"{joined}.mcap"
        calls = seen[path.name] = []
        with McapRecorder(path) as rec:
            for topic, gate in (("/feedback", [10]), ("/command", [0]), ("/sim/truth", [15])):
                rec.observe(topic, lambda t, p, topic=topic, c=calls: c.append((topic, t)), gate)
            writers = [rec.writer(t, finite=t in ("/command", "/timing")) for t in loop_topics]
            put_cycle = rec.cycle_writer(*writers)
            assert put_cycle is not None
            for k in range(0, 30, 5):
                payloads = _cycle_payloads(k)
                truth = payloads[4] if k != 10 else None
                if joined:
                    put_cycle(k, *payloads[:4], truth)
                else:
                    for put, payload in zip(writers, (*payloads[:4], truth), strict=True):
                        if payload is not None:
                            put(k, payload)
            counts.append(rec.message_count)
            with pytest.raises(ValueError, match=">= 0"):
                put_cycle(-1, *_cycle_payloads(0))
    assert counts == [6 * 5 - 1] * 2
    assert _raw_messages(tmp_path / "True.mcap") == _raw_messages(tmp_path / "False.mcap")
    assert seen["True.mcap"] == seen["False.mcap"] != []
    fb = json.loads(_raw_messages(tmp_path / "True.mcap")[0][2])
    assert "card_time_s" not in fb
    with McapRecorder(tmp_path / "no-truth.mcap") as rec:  # a run without /sim/truth
        writers = [rec.writer(t, finite=t in ("/command", "/timing")) for t in loop_topics]
        assert rec.cycle_writer(*writers[:4], None) is not None
        # An observer without a gate, or flags of other topics: the loop calls each writer.
        rec.observe("/timing", lambda t, p: None)
        assert rec.cycle_writer(*writers[:3], rec.writer("/timing"), None) is None
        assert rec.cycle_writer(*writers[1:], writers[0]) is None

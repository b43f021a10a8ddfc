"""The cut-tolerant reader (hil.runlog.mcap_read) on a real run's log, against mcap's own
reading of the whole file: a cut at any byte gives exactly the messages of the chunks that
end before it, in file order; and its JSON parsing gives the stdlib parser's values."""

from __future__ import annotations

import json
import math
from io import BytesIO
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.records import Chunk, Footer, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from hil.run.runner import RunOptions, run_once
from hil.runlog import mcap_read
from hil.runlog.mcap_read import iter_messages, read_run
from hil.runlog.recording import McapRecorder


@pytest.fixture(scope="module")
def real_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A real 1.5 s lockstep run (a fault at 1 s: events, the shutdown) as bytes."""
    path = tmp_path_factory.mktemp("reader") / "run.mcap"
    res = run_once(
        RunOptions(
            backend="vcan",
            lockstep=True,
            duration_s=1.5,
            log_path=path,
            faults=("mute:t=1",),
        )
    )
    assert path.exists(), res.error
    return path.read_bytes()


def _chunks_by_mcap(data: bytes) -> list[tuple[int, list[tuple[str, int, Any]]]]:
    """(end offset of the chunk, its messages as (topic, log time, parsed JSON)), by
    mcap's StreamReader and breakup_chunk over the complete file."""
    stream = BytesIO(data)
    channels: dict[int, str] = {}
    out: list[tuple[int, list[tuple[str, int, Any]]]] = []
    for record in StreamReader(stream, emit_chunks=True, validate_crcs=True).records:
        if isinstance(record, Chunk):
            messages = []
            for sub in breakup_chunk(record, validate_crc=True):
                if isinstance(sub, Message):
                    if sub.channel_id in channels:  # read_run reads the JSON topics only
                        topic = channels[sub.channel_id]
                        messages.append((topic, sub.log_time, json.loads(sub.data)))
                elif hasattr(sub, "topic") and sub.message_encoding == "json":
                    channels[sub.id] = sub.topic
            out.append((stream.tell(), messages))
        elif hasattr(record, "topic") and record.message_encoding == "json":
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            raise AssertionError("the recorder writes every message in a chunk")
        elif isinstance(record, Footer):
            break
    return out


def _shaped(topic: str, payload: Any) -> Any:
    shape = mcap_read._SHAPES.get(topic)
    return payload if shape is None else shape(payload)


def test_a_real_log_cut_at_any_byte_holds_the_chunks_before_the_cut(
    real_log: bytes, tmp_path: Path
) -> None:
    chunks = _chunks_by_mcap(real_log)
    assert len(chunks) >= 3
    ends = [end for end, _ in chunks]
    step = max(1, len(real_log) // 150)
    cuts = sorted(
        {*range(0, len(real_log), step), *ends, *(e - 1 for e in ends), *(e + 5 for e in ends)}
        - {len(real_log)}
    )
    path = tmp_path / "cut.mcap"
    for n in cuts:
        path.write_bytes(real_log[:n])
        want = [
            (topic, t, _shaped(topic, payload))
            for end, messages in chunks
            if end <= n
            for topic, t, payload in messages
        ]
        got = list(iter_messages(path))
        assert got == want, f"cut at byte {n}"
        log = read_run(path)
        assert log.truncated and log.message_count == len(want), n
    path.write_bytes(real_log)
    log = read_run(path)
    assert not log.truncated
    assert log.message_count == sum(len(m) for _, m in chunks)
    assert log.topic("/events"), "the fault's events"


def test_a_zero_filled_tail_ends_the_data_even_with_records_after_it(
    real_log: bytes, tmp_path: Path
) -> None:
    """Zeros where a chunk was, then the rest of the file: nothing after the zeros."""
    chunks = _chunks_by_mcap(real_log)
    end0, first = chunks[0]
    end1, _ = chunks[1]
    bad = real_log[:end0] + bytes(end1 - end0) + real_log[end1:]
    path = tmp_path / "zeros.mcap"
    path.write_bytes(bad)
    log = read_run(path)
    assert log.truncated and log.message_count == len(first)


def test_payloads_parse_to_the_stdlib_parser_s_values(tmp_path: Path) -> None:
    """orjson for speed, the stdlib where orjson refuses or would round."""
    texts = [
        b'{"k": 1, "x": -0.00015361324497961665, "y": [0.1, 1e-300, 5e-324]}',
        b'{"big": 123456789012345678901234567890, "neg": -18446744073709551616}',
        b'{"u64": 18446744073709551615, "f": 1.2345678901234567e+29}',
        b'{"i64": -9223372036854775809, "ok": -9223372036854775808, "ns": 1766530000000000000}',
        b'{"nan": NaN, "inf": Infinity, "minf": -Infinity}',
        b'{"s": "\\ud800", "e": "12345678901234567890123"}',
        b'{"a": 1, "a": 2}',
    ]
    for text in texts:
        got = mcap_read._loads(text)
        want = json.loads(text)
        assert repr(got) == repr(want), text  # ints stay ints, nan stays nan
        assert all(type(got[k]) is type(want[k]) for k in want)
    assert math.isnan(mcap_read._loads(b'{"n": NaN}')["n"])
    with pytest.raises(ValueError):
        mcap_read._loads(b'{"k": ')


_JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(-(2**70), 2**70)
    | st.floats()
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner),
    max_leaves=12,
)


@settings(max_examples=400, deadline=None)
@given(value=st.dictionaries(st.text(max_size=4), _JSON, max_size=5), compact=st.booleans())
def test_any_payload_parses_to_the_stdlib_parser_s_values(
    value: dict[str, Any], compact: bool
) -> None:
    text = json.dumps(value, separators=(",", ":") if compact else None).encode()
    assert repr(mcap_read._loads(text)) == repr(json.loads(text))


def test_a_big_integer_in_a_log_reads_back_exactly(tmp_path: Path) -> None:
    path = tmp_path / "big.mcap"
    with McapRecorder(path) as rec:
        rec.write("/feedback", 0, {"k": 0, "n": 2**70, "m": -(2**64)})
    (msg,) = read_run(path).topic("/feedback")
    assert msg["n"] == 2**70 and msg["m"] == -(2**64) and isinstance(msg["n"], int)

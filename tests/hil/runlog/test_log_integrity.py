"""A run log's integrity (issue #19): a changed byte anywhere in a complete log, its
metadata included, is corruption (the MCAP DataEnd record's CRC-32 of the data section),
never a log that reads back as complete with other content; ``hil info`` never sends a
log's control characters (a NUL, an escape sequence) to the terminal.

A real lockstep run, mutated byte by byte (hypothesis, a bounded budget).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hil.cli.app import cli
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import RunLog, RunLogError, read_run
from hil.runlog.recording import McapRecorder

FUZZ = settings(
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


@pytest.fixture(scope="module")
def real_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, RunLog]:
    """A real 0.3 s lockstep run: its bytes and what it reads as."""
    path = tmp_path_factory.mktemp("integrity") / "run.mcap"
    res = run_once(RunOptions(backend="vcan", lockstep=True, duration_s=0.3, log_path=path))
    assert res.error is None, res.error
    runlog = read_run(path)
    assert not runlog.truncated
    return path.read_bytes(), runlog


def _content(runlog: RunLog) -> tuple[Any, ...]:
    return (runlog.messages_by_topic, runlog.metadata, runlog.profile)


def _metadata_offset(data: bytes, needle: bytes) -> int:
    i = data.rfind(needle)  # the Metadata record (the summary index also names it)
    assert i > 0
    return i


def test_a_changed_metadata_value_is_corruption(
    real_log: tuple[bytes, RunLog], tmp_path: Path
) -> None:
    """The backend name made of NUL bytes (same length): read as complete before."""
    data, _ = real_log
    i = _metadata_offset(data, b'"vcan"')
    bad = bytearray(data)
    bad[i + 1 : i + 5] = b"\x00" * 4
    path = tmp_path / "nul.mcap"
    path.write_bytes(bytes(bad))
    with pytest.raises(RunLogError, match="data section CRC mismatch"):
        read_run(path)
    res = CliRunner().invoke(cli, ["info", str(path)])
    assert res.exit_code == 2 and "\x00" not in res.output
    assert res.output.startswith("hil: error: corrupt MCAP file")


def test_info_escapes_control_characters(real_log: tuple[bytes, RunLog], tmp_path: Path) -> None:
    """A log written with a hostile backend name (valid CRCs): printed escaped."""
    _, runlog = real_log
    path = tmp_path / "hostile.mcap"
    meta = dict(runlog.metadata["run"])
    meta["backend"] = json.dumps("\x00\x00vcan\x1b[2J\u202e")
    with McapRecorder(path) as rec:
        rec.metadata("run", meta)
        for topic, msgs in runlog.messages_by_topic.items():
            for m in msgs:
                rec.write(
                    topic, m["log_time_ns"], {k: v for k, v in m.items() if k != "log_time_ns"}
                )
    res = CliRunner().invoke(cli, ["info", str(path)])
    assert res.exit_code == 0, res.output
    assert "\\x00\\x00vcan\\x1b[2J\\u202e" in res.output
    assert not any(ch in res.output for ch in "\x00\x1b\u202e")


def _mutate(data: bytes, offset: int, mask: int, count: int) -> bytes:
    bad = bytearray(data)
    for j in range(count):
        bad[(offset + 7919 * j) % len(bad)] ^= mask
    return bytes(bad)


@FUZZ
@given(offset=st.integers(0, 2**31), mask=st.integers(1, 255), count=st.integers(1, 3))
@example(offset=10, mask=0x01, count=1)  # the header
@example(offset=-200, mask=0x20, count=1)  # the summary, the footer
def test_fuzz_a_mutated_log_is_corrupt_truncated_or_unchanged(
    real_log: tuple[bytes, RunLog], tmp_path: Path, offset: int, mask: int, count: int
) -> None:
    data, reference = real_log
    path = tmp_path / "m.mcap"
    path.write_bytes(_mutate(data, offset % len(data), mask, count))
    try:
        runlog = read_run(path)
    except RunLogError as err:
        assert "\n" not in str(err)
        return
    if not runlog.truncated:
        assert _content(runlog) == _content(reference)


@settings(FUZZ, max_examples=40)
@given(offset=st.integers(0, 2**31), mask=st.integers(1, 255))
@example(offset=0, mask=0xFF)
def test_fuzz_info_of_a_mutated_log(
    real_log: tuple[bytes, RunLog], tmp_path: Path, offset: int, mask: int
) -> None:
    """``hil info``: exit 0 or 2, no traceback, no control character but the newline."""
    data, _ = real_log
    path = tmp_path / "i.mcap"
    path.write_bytes(_mutate(data, offset % len(data), mask, 1))
    res = CliRunner().invoke(cli, ["info", str(path)])
    assert res.exit_code in (0, 2), (res.exit_code, res.output, res.exception)
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert "Traceback" not in res.output
    assert all(ch == "\n" or ch.isprintable() for ch in res.output), repr(res.output)
    if res.exit_code == 2:
        assert len(res.output.strip().splitlines()) == 1


def test_an_error_line_never_carries_control_characters(tmp_path: Path) -> None:
    """The one error line escapes what a file name (or a log) holds."""
    res = CliRunner().invoke(cli, ["info", str(tmp_path / "a\x1b[2J\x07.mcap")])
    assert res.exit_code == 2
    assert "\x1b" not in res.output and "\x07" not in res.output
    assert "a\\x1b[2J\\x07.mcap" in res.output


METADATA_VALUES = [
    "5",
    '"x"',
    "null",
    "[]",
    "{}",
    "-1",
    "1e308",
    "true",
    '"\\u0000"',
    '{"tables": 5}',
    '{"tables": {}}',
    '{"type": "lqr"}',
    '{"kind": "observer"}',
    "not json",
]


@settings(FUZZ, max_examples=25)
@given(
    changes=st.lists(
        st.tuples(st.integers(0, 100), st.sampled_from(METADATA_VALUES)), min_size=1, max_size=2
    )
)
@example(changes=[(-1, "-1")])  # period_s = -1: a ValueError traceback in replay --verify
def test_fuzz_run_metadata_of_any_type(
    real_log: tuple[bytes, RunLog], tmp_path: Path, changes: list[tuple[int, str]]
) -> None:
    """A log with valid CRCs whose run metadata holds values of any type (another tool,
    an older hil): info, replay --verify and export end with 0, 1 or 2, one line."""
    _, runlog = real_log
    meta = dict(runlog.metadata["run"])
    keys = sorted(meta)
    for index, value in changes:
        meta["period_s" if index < 0 else keys[index % len(keys)]] = value
    path = tmp_path / "meta.mcap"
    with McapRecorder(path) as rec:
        rec.metadata("run", meta)
        for topic, msgs in runlog.messages_by_topic.items():
            for m in msgs:
                payload = {k: v for k, v in m.items() if k != "log_time_ns"}
                rec.write(topic, m["log_time_ns"], payload)
    for args in (
        ["info", str(path)],
        ["replay", str(path), "--verify"],
        ["export", str(path), "--format", "csv", "-o", str(tmp_path / "x.csv")],
    ):
        res = CliRunner().invoke(cli, args)
        assert res.exit_code in (0, 1, 2), (args, res.exit_code, res.output, res.exception)
        assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
        assert "Traceback" not in res.output

"""``hil recover`` (hil.runlog.recover): a real run's log, killed with SIGKILL, rewritten
with its index and summary, then opened by readers that need them: mcap-python's
``make_reader`` (its summary, its chunk indexes), Foxglove's ``McapIndexedReader``
(tests/js) and the ``mcap`` CLI's doctor where it is installed; and what hil reads from
it is what hil recovered from the killed log. Bad input: one line, exit 2 or 1."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from hil.cli.app import cli
from hil.runlog.mcap_read import RunLog, read_run
from tests.hil.rig_fixtures import LOOP_HEALTH_OFF
from tests.hil.runlog.killed_run import run_and_kill

REPO = Path(__file__).resolve().parents[3]
JS = REPO / "tests" / "js"
NODE = shutil.which("node")


@pytest.fixture(scope="module")
def killed_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real-time ``hil run`` killed with SIGKILL after a few flushes."""
    tmp = tmp_path_factory.mktemp("killed")
    log = tmp / "killed.mcap"
    sets = [arg for a in LOOP_HEALTH_OFF for arg in ("--set", a)]
    run_and_kill(["--no-live", "--duration", "60", *sets], log, min_bytes=60_000)
    return log


def _content(log: RunLog) -> tuple[Any, ...]:
    return (log.messages_by_topic, log.metadata, log.profile, log.message_count)


def _recover(src: Path, out: Path) -> tuple[int, str]:
    res = CliRunner().invoke(cli, ["recover", str(src), "-o", str(out)])
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    return res.exit_code, res.output


def test_a_killed_log_opens_indexed_after_recover(killed_log: Path, tmp_path: Path) -> None:
    with pytest.raises(Exception):  # noqa: B017 (mcap-python's errors vary by version)
        with killed_log.open("rb") as f:
            list(make_reader(f).iter_messages())  # the summary-less log: no index to read
    killed = read_run(killed_log)
    assert killed.truncated and killed.message_count > 0
    out = tmp_path / "recovered.mcap"
    code, output = _recover(killed_log, out)
    assert code == 0, output

    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        by_topic: dict[str, list[tuple[int, Any]]] = {}
        n_typed = 0  # the 3D scene's protobuf messages, which read_run leaves out
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding != "json":
                n_typed += 1
                continue
            by_topic.setdefault(channel.topic, []).append(
                (message.log_time, json.loads(message.data))
            )
    n_all = killed.message_count + n_typed
    assert summary.chunk_indexes and summary.statistics.message_count == n_all
    assert output.strip() == (
        f"wrote {out} ({n_all} messages; {killed_log} was cut; every complete chunk kept)"
    )
    assert {t: len(m) for t, m in by_topic.items()} == {
        t: len(m) for t, m in killed.messages_by_topic.items()
    }
    for topic, messages in by_topic.items():
        assert [t for t, _ in messages] == [m["log_time_ns"] for m in killed.topic(topic)]

    recovered = read_run(out)
    assert not recovered.truncated
    assert _content(recovered) == _content(killed)


def test_foxglove_s_indexed_reader_opens_the_recovered_log(
    killed_log: Path, tmp_path: Path
) -> None:
    if NODE is None or not (JS / "node_modules" / "@mcap" / "core").is_dir():
        pytest.skip("needs node and Foxglove's MCAP readers: npm ci --prefix tests/js")
    out = tmp_path / "recovered.mcap"
    assert _recover(killed_log, out)[0] == 0
    proc = subprocess.run(
        [NODE, str(JS / "read_mcap.mjs"), str(out)],
        cwd=JS,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    js = json.loads(proc.stdout)
    assert js["mode"] == "indexed" and js["compressions"] == ["zstd"]
    killed = read_run(killed_log)
    # read_run reads the JSON topics; Foxglove decodes the 3D scene's protobuf too
    json_topics = {t: e for t, e in js["topics"].items() if e["message_encoding"] == "json"}
    assert set(js["topics"]) - set(json_topics) <= {"/rig/scene"}
    assert {t: e["count"] for t, e in json_topics.items()} == {
        t: len(m) for t, m in killed.messages_by_topic.items()
    }
    for topic, entry in json_topics.items():
        assert int(entry["last_log_time_ns"]) == killed.topic(topic)[-1]["log_time_ns"]


@pytest.mark.skipif(shutil.which("mcap") is None, reason="the mcap CLI is not installed")
def test_the_mcap_cli_s_doctor_passes_the_recovered_log(killed_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "recovered.mcap"
    assert _recover(killed_log, out)[0] == 0
    mcap = shutil.which("mcap")
    assert mcap is not None
    proc = subprocess.run([mcap, "doctor", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_a_complete_log_is_rewritten_with_the_same_content(
    killed_log: Path, tmp_path: Path
) -> None:
    once = tmp_path / "once.mcap"
    twice = tmp_path / "twice.mcap"
    assert _recover(killed_log, once)[0] == 0
    code, output = _recover(once, twice)
    assert code == 0 and output.strip().endswith(f"{once} was complete)"), output
    assert _content(read_run(twice)) == _content(read_run(once))


def test_bad_input_is_one_line_and_a_documented_exit_code(killed_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    text = tmp_path / "notes.txt"
    text.write_text("not a log\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    data = bytearray(killed_log.read_bytes())
    i = data.index(b"\x28\xb5\x2f\xfd") + 40  # inside the first chunk's zstd frame
    data[i] ^= 0x10
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(data))
    cases = [
        (text, out, 2, "not an MCAP file"),
        (tmp_path / "missing.mcap", out, 2, "cannot open run log"),
        (empty, out, 2, "holds no MCAP records"),
        (corrupt, out, 2, "corrupt MCAP file"),
        (killed_log, killed_log, 2, "is the log itself"),
        (killed_log, tmp_path / "no" / "such" / "dir.mcap", 1, "No such file or directory"),
    ]
    before = killed_log.read_bytes()
    for src, dst, want, words in cases:
        code, output = _recover(src, dst)
        assert code == want, (src, output)
        assert len(output.strip().splitlines()) == 1 and output.startswith("hil: error: ")
        assert words in output and "Traceback" not in output
        assert not out.exists(), "nothing written for bad input"
    assert killed_log.read_bytes() == before  # the log itself is never touched
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary file left behind

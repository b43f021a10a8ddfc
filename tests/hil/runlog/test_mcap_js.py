"""Run logs open with Foxglove's own MCAP readers (zstd chunks included, issue #13).

README says a run log opens in Foxglove. Foxglove reads an MCAP file with the TypeScript
packages of foxglove/mcap: ``@mcap/core``'s ``McapIndexedReader`` for a finished file and
``McapStreamReader`` for one without a usable summary (a run killed with SIGKILL), with
the decompressors of ``@mcap/support``. ``tests/js/read_mcap.mjs`` runs exactly those on a
file; these tests hand it real logs (lockstep single and double, a trip, a real-time run
killed with SIGKILL, a log written before the recorder compressed its chunks) and compare
what it read with what the Python reader reads.

The packages are pinned by ``tests/js/package-lock.json``; ``.ci/run`` installs them with
``npm ci --prefix tests/js``. Without node or without them these tests are skipped.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from hil.runlog.mcap_read import read_run
from tests.hil.rig_fixtures import LOOP_HEALTH_OFF

LOOP_HEALTH_OFF_ARGS = [arg for a in LOOP_HEALTH_OFF for arg in ("--set", a)]

REPO = Path(__file__).resolve().parents[3]
JS = REPO / "tests" / "js"
NODE = shutil.which("node")
DATA = Path(__file__).resolve().parent / "data"
HIL = [sys.executable, "-m", "hil.cli"]

pytestmark = pytest.mark.skipif(
    NODE is None or not (JS / "node_modules" / "@mcap" / "core").is_dir(),
    reason="needs node and Foxglove's MCAP readers: npm ci --prefix tests/js",
)


def _read_js(path: Path) -> dict[str, Any]:
    assert NODE is not None
    proc = subprocess.run(
        [NODE, str(JS / "read_mcap.mjs"), str(path)],
        cwd=JS,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    result: dict[str, Any] = json.loads(proc.stdout)
    return result


def _read_python(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of every topic as (log time ns, parsed JSON), by mcap-python."""
    topics: dict[str, list[tuple[int, Any]]] = {}
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            topics.setdefault(channel.topic, []).append(
                (message.log_time, json.loads(message.data))
            )
    return topics


def _run(tmp_path: Path, name: str, *args: str) -> Path:
    log = tmp_path / name
    proc = subprocess.run(
        [*HIL, "run", "--no-live", "--log", str(log), *args],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert log.exists(), proc.stderr
    return log


def _assert_same(js: dict[str, Any], py: dict[str, list[tuple[int, Any]]]) -> None:
    assert set(js["topics"]) == set(py)
    for topic, messages in py.items():
        got = js["topics"][topic]
        assert got["count"] == len(messages), topic
        assert got["message_encoding"] == "json"
        assert got["schema_encoding"] == "jsonschema"
        assert int(got["first_log_time_ns"]) == messages[0][0], topic
        assert int(got["last_log_time_ns"]) == messages[-1][0], topic
        assert got["first"] == messages[0][1], topic
        assert got["last"] == messages[-1][1], topic


@pytest.mark.parametrize(
    ("name", "args"),
    [
        ("single.mcap", ("--lockstep", "--duration", "3")),
        ("double.mcap", ("--lockstep", "--duration", "3", "--rig", "double")),
        ("trip.mcap", ("--lockstep", "--duration", "3", "--fault", "mute:t=1")),
    ],
)
def test_a_finished_log_opens_indexed_with_zstd_chunks(
    tmp_path: Path, name: str, args: tuple[str, ...]
) -> None:
    log = _run(tmp_path, name, *args)
    js = _read_js(log)
    assert js["mode"] == "indexed"
    assert js["compressions"] == ["zstd"]
    _assert_same(js, _read_python(log))
    assert js["topics"]["/feedback"]["count"] >= 200  # at least 1 s of cycles either way


def test_a_counterfactual_s_schemas_have_names_of_their_own(tmp_path: Path) -> None:
    """Foxglove's reader on a ``hil replay --controller`` log: its /command and
    /original/command schemas differ, and so do their names."""
    log = _run(tmp_path, "run.mcap", "--lockstep", "--duration", "1")
    cf = tmp_path / "cf.mcap"
    proc = subprocess.run(
        [*HIL, "replay", str(log), "--controller", "lqr", "-o", str(cf)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    js = _read_js(cf)
    assert js["mode"] == "indexed"
    topics = js["topics"]
    assert topics["/command"]["schema"] == "hil.Command"
    assert topics["/original/command"]["schema"] == "hil.OriginalCommand"
    by_name: dict[str, set[str]] = {}
    for entry in topics.values():
        by_name.setdefault(entry["schema"], set()).add(entry["schema_data"])
    assert all(len(data) == 1 for data in by_name.values()), sorted(by_name)
    _assert_same(js, _read_python(cf))


def test_an_old_uncompressed_log_opens_too() -> None:
    log = DATA / "pre-foxglove-double.mcap"
    js = _read_js(log)
    assert js["mode"] == "indexed"
    assert js["compressions"] == [""]
    _assert_same(js, _read_python(log))


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")
def test_a_killed_run_opens_by_streaming_with_what_hil_recovers(tmp_path: Path) -> None:
    log = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [*HIL, "run", "--no-live", "--duration", "60", "--log", str(log), *LOOP_HEALTH_OFF_ARGS],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60.0  # a hang guard only: no timing is asserted
        # several flushes on disk (a flush every 0.25 s writes ~20-25 kB)
        while not (log.exists() and log.stat().st_size > 60_000):
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "the run wrote no log"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        if proc.stderr is not None:
            proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL

    js = _read_js(log)
    assert js["mode"].startswith("stream")
    assert b"zstd" in log.read_bytes()  # compressed chunks (the stream reader unpacks them)
    recovered = read_run(log)
    assert recovered.truncated
    for topic in ("/feedback", "/command", "/controller", "/can/rx"):
        messages = recovered.topic(topic)
        assert js["topics"][topic]["count"] == len(messages) > 0, topic
        assert js["topics"][topic]["last"]["k"] == messages[-1]["k"], topic

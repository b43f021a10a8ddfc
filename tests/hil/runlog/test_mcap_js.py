"""Run logs open with Foxglove's own MCAP readers (zstd chunks included, issue #13).

README says a run log opens in Foxglove. Foxglove reads an MCAP file with the TypeScript
packages of foxglove/mcap: ``@mcap/core``'s ``McapIndexedReader`` for a finished file and
``McapStreamReader`` for one without a usable summary (a run killed with SIGKILL), with
the decompressors of ``@mcap/support``. ``tests/js/read_mcap.mjs`` runs exactly those on a
file; these tests hand it real logs (lockstep single and double, a trip, a real-time run
killed with SIGKILL, a log written before the recorder compressed its chunks) and compare
what it read with what the Python reader reads. The 3D scene ``/rig/scene`` (protobuf,
foxglove-sdk's ``foxglove.SceneUpdate``) is decoded as Foxglove decodes it, with
protobufjs from the schema the log carries, and compared with the state it was drawn from.

The packages are pinned by ``tests/js/package-lock.json``; ``.ci/run`` installs them with
``npm ci --prefix tests/js``. Without node or without them these tests are skipped.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from hil.rig.config import load_rig
from hil.runlog.mcap_read import read_run
from hil.runlog.scene import GHOST_OFFSET_M, RigGeometry, link_segments
from hil.runlog.topics import TYPED_TOPICS
from tests.hil.rig_fixtures import LOOP_HEALTH_OFF, RELAXED_TIMING
from tests.hil.runlog.killed_run import run_and_kill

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


def _read_js(path: Path, *flags: str) -> dict[str, Any]:
    """What Foxglove's readers found in ``path``; a topic among ``flags``: its every message
    too, in ``all``; ``--order``: a finished log's records are streamed too, for
    ``backwards`` (messages whose log time is below one before them in the file: an MCAP
    doctor's NON_MONOTONIC_LOG_TIME)."""
    assert NODE is not None
    proc = subprocess.run(
        [NODE, str(JS / "read_mcap.mjs"), str(path), *flags],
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
            if channel.topic in TYPED_TOPICS:
                continue  # protobuf: see test_the_scene_decodes_as_foxglove_decodes_it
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
    assert set(js["topics"]) - set(TYPED_TOPICS) == set(py)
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
    js = _read_js(log, "--order")
    assert js["mode"] == "indexed"
    assert js["compressions"] == ["zstd"]
    assert js["backwards"] == []  # in log-time order, the card's events and the shutdown's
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


def test_a_killed_run_opens_by_streaming_with_what_hil_recovers(tmp_path: Path) -> None:
    log = tmp_path / "killed.mcap"
    # several flushes on disk (a flush every 0.25 s writes ~20-25 kB)
    run_and_kill(["--no-live", "--duration", "60", *LOOP_HEALTH_OFF_ARGS], log, min_bytes=60_000)

    js = _read_js(log)
    assert js["mode"].startswith("stream")
    assert b"zstd" in log.read_bytes()  # compressed chunks (the stream reader unpacks them)
    recovered = read_run(log)
    assert recovered.truncated
    for topic in ("/feedback", "/command", "/controller", "/can/rx"):
        messages = recovered.topic(topic)
        assert js["topics"][topic]["count"] == len(messages) > 0, topic
        assert js["topics"][topic]["last"]["k"] == messages[-1]["k"], topic


@pytest.mark.parametrize("rig", ["single", "double"])
def test_the_scene_decodes_as_foxglove_decodes_it(tmp_path: Path, rig: str) -> None:
    """/rig/scene of a real run, decoded by protobufjs from the schema in the file (as
    Foxglove's parseProtobufSchema does): the entities Foxglove's 3D panel draws, where the
    state logged at the same log time puts them."""
    log = _run(tmp_path, f"{rig}.mcap", "--lockstep", "--duration", "1", "--rig", rig)
    js = _read_js(log, "/rig/scene")
    entry = js["topics"]["/rig/scene"]
    assert entry["schema"] == "foxglove.SceneUpdate"
    assert entry["schema_encoding"] == entry["message_encoding"] == "protobuf"
    scenes = js["all"]["/rig/scene"]
    assert len(scenes) == entry["count"] == 2 * 25  # 25 per second, measured and truth
    run = read_run(log)
    feedback = {m["log_time_ns"]: m["y"] for m in run.topic("/feedback")}
    truth = {m["log_time_ns"]: m for m in run.topic("/sim/truth")}
    geometry = RigGeometry.of_rig(load_rig(rig))
    seen: dict[str, int] = {}
    for scene in scenes:
        t_ns = int(scene["log_time_ns"])
        for entity in scene["value"]["entities"]:
            seen[entity["id"]] = seen.get(entity["id"], 0) + 1
            assert entity["frame_id"] == "rig"
            assert entity["timestamp"]["sec"] * 10**9 + entity["timestamp"]["nsec"] == t_ns
            if entity["id"] == "track":
                xs = sorted(round(c["pose"]["position"]["x"], 9) for c in entity["cubes"])
                r = geometry
                for edge in (r.stop_m, r.limit_switch_m, r.soft_limit_m):
                    assert -edge in xs and edge in xs
                continue
            if entity["id"] == "measured":
                x, thetas, lengths, y_m = (
                    feedback[t_ns][0],
                    feedback[t_ns][1:],
                    geometry.link_lengths_m,
                    0.0,
                )
            else:
                assert entity["id"] == "truth"
                m = truth[t_ns]
                x, thetas, lengths = m["x_m"], m["theta_rad"], geometry.true_link_lengths_m
                y_m = GHOST_OFFSET_M
            (cart,) = entity["cubes"]
            assert cart["pose"]["position"]["x"] == pytest.approx(x, abs=1e-12)
            cylinders = entity["cylinders"]
            assert len(cylinders) == len(thetas) == (1 if rig == "single" else 2)
            for cyl, (x0, z0, x1, z1), length in zip(
                cylinders, link_segments(x, thetas, lengths), lengths, strict=True
            ):
                centre = cyl["pose"]["position"]
                assert (centre["x"], centre["y"], centre["z"]) == pytest.approx(
                    ((x0 + x1) / 2, y_m, (z0 + z1) / 2), abs=1e-12
                )
                assert cyl["size"]["z"] == pytest.approx(length)
                # the cylinder's axis (its z, turned by its quaternion) along the link
                q = cyl["pose"]["orientation"]
                axis = (
                    2 * (q["x"] * q["z"] + q["w"] * q["y"]),
                    1 - 2 * (q["x"] ** 2 + q["y"] ** 2),
                )
                assert axis == pytest.approx(((x1 - x0) / length, (z1 - z0) / length), abs=1e-12)
    # the static track with the first scene (and once a second after: a 1 s run, once)
    assert seen == {"measured": 25, "truth": 25, "track": 1}


def test_a_killed_lockstep_run_has_the_cards_events_up_to_the_kill_in_order(
    tmp_path: Path,
) -> None:
    # Issue #22: /sim/events was written after the run, so a killed log had none. Two card
    # events mid-run (a glitch at 1 s, a burst of lost frames at 2 s) that stop nothing.
    log = tmp_path / "killed-lockstep.mcap"
    faults = ("--fault", "glitch:t=1,axis=1,counts=3", "--fault", "burst:t=2,n=2")
    # ~86 kB of log a simulated second: past 3 s of the run
    args = ["--lockstep", "--no-live", "--duration", "3600", *faults]
    run_and_kill(args, log, min_bytes=300_000, hang_guard_s=120.0)

    js = _read_js(log)
    assert js["mode"].startswith("stream")
    assert js["backwards"] == []  # every message in log-time order, in file order
    recovered = read_run(log)
    assert recovered.truncated
    events = recovered.topic("/sim/events")
    assert js["topics"]["/sim/events"]["count"] == len(events)
    assert [e["kind"] for e in events[:4]] == ["enable", *["fault_injected"] * 3]
    assert [e["t"] for e in events[:4]] == [0.0, 1.0, 2.0, 2.0]
    # each at the log time of the cycle that saw it: on the run's clock (k * T)
    assert [e["log_time_ns"] for e in events[:4]] == [0, 10**9, 2 * 10**9, 2 * 10**9]
    assert js["topics"]["/sim/events"]["last"]["message"] == events[-1]["message"]
    # and the run went on after them (the kill came later)
    assert recovered.topic("/feedback")[-1]["t"] > 2.0


def test_a_real_time_run_with_events_mid_cycle_is_in_log_time_order(tmp_path: Path) -> None:
    # An event logged inside a real-time cycle (feedback_missed: after the feedback wait)
    # took the clock's log time, later than the cycle's own messages written after it.
    relaxed = [arg for a in (*RELAXED_TIMING, *LOOP_HEALTH_OFF) for arg in ("--set", a)]
    log = _run(
        tmp_path, "rt-drops.mcap", "--duration", "2", "--fault", "drop:p=0.02,t=0.2", *relaxed
    )
    js = _read_js(log, "--order")
    assert js["backwards"] == []
    events = read_run(log).topic("/events")
    assert any(e["kind"] == "feedback_missed" for e in events), events

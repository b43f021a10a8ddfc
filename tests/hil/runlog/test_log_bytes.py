"""A real run's messages are, byte for byte, what ``McapRecorder.write`` makes of their
content: the loop's shortcuts (payloads built in their file shape, one writer per topic,
the frames' items, ``/timing``'s rounding, the null check) change no byte.

With tests/hil/run/test_reference_run.py (the content of every deterministic topic, bit
for bit) this holds the bytes of a run log as they were before the shortcuts: the
recorder's ``write`` has always been one orjson encode of the shaped payload. Both rigs,
the 3D scene attached as ``hil run`` has it, the reference run's pulse. Payloads with
``None`` and non-finite values, which the writers leave out the slow way, are
tests/hil/runlog/test_recording.py's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from hil.cli.app import _parse_pulse
from hil.run.runner import RunOptions, configured_rig, run_once
from hil.runlog.recording import EVENT_TOPICS, McapRecorder
from hil.runlog.scene import SCENE_TOPIC, RigGeometry, attach_scene


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as f:
        return [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages()]


@pytest.mark.parametrize("rig", ["single", "double"])
def test_every_message_is_what_write_makes_of_its_content(tmp_path: Path, rig: str) -> None:
    opts = RunOptions(
        backend="vcan",
        rig=rig,
        lockstep=True,
        duration_s=1.0,
        seed=3,
        log_path=tmp_path / "run.mcap",
        pulses=(_parse_pulse("0.5,0.05,2"),),
    )
    rec = McapRecorder(tmp_path / "run.mcap")
    attach_scene(rec, RigGeometry.of_rig(configured_rig(opts)))
    result = run_once(opts, recorder=rec, run_versions={}, git_rev="test")
    assert result.error is None
    run = _messages(tmp_path / "run.mcap")
    topics = {topic for topic, _t, _d in run}
    loop_topics = {"/feedback", "/controller", "/command", "/timing", "/sim/truth"}
    assert loop_topics | {"/can/rx", "/can/tx", SCENE_TOPIC} <= topics
    # What write() makes of each message's decoded content (events are written by write()
    # itself, the scene is protobuf: neither goes through the loop's writers).
    again = tmp_path / "again.mcap"
    with McapRecorder(again) as ref:
        for topic, log_time, data in run:
            if topic not in EVENT_TOPICS and topic != SCENE_TOPIC:
                ref.write(topic, log_time, json.loads(data))
    expected = _messages(again)
    got = [m for m in run if m[0] not in EVENT_TOPICS and m[0] != SCENE_TOPIC]
    assert len(got) == len(expected) > 5 * 200
    for (topic, t, data), want in zip(got, expected, strict=True):
        assert (topic, t, data) == want, topic
    # The host clock readings to the ns, the frames' times too (shared or not).
    for topic, _t, data in got:
        if topic in ("/can/rx", "/can/tx"):
            for frame in json.loads(data)["frames"]:
                assert frame["t"] == round(frame["t"] * 1e9) / 1e9
        if topic == "/timing":
            timing = json.loads(data)
            assert all(math.isfinite(timing[key]) for key in ("late_us", "compute_us"))


def test_a_normal_run_takes_no_slow_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The loop's writers encode without orjson's ``default`` and do not scan /timing's
    # and the frames' bytes (hil.runlog.topic_writer): a value that needed jsonable (a
    # numpy number) or a null would send a message to encode_checked. A normal logged
    # cycle has neither, the PIDNNC's and the LQR's, single and double.
    import hil.runlog.topic_writer as topic_writer

    slow: list[Any] = []
    checked = topic_writer.encode_checked

    def counted(payload: Any) -> bytes:
        slow.append(payload)
        return checked(payload)

    monkeypatch.setattr(topic_writer, "encode_checked", counted)
    for rig, controller in (("single", "pidnnc"), ("double", "pidnnc"), ("single", "lqr")):
        path = tmp_path / f"{rig}-{controller}.mcap"
        opts = RunOptions(
            backend="vcan", rig=rig, lockstep=True, duration_s=0.5, controller=controller
        )
        rec = McapRecorder(path)
        attach_scene(rec, RigGeometry.of_rig(configured_rig(opts)))
        result = run_once(opts, recorder=rec, run_versions={}, git_rev="test")
        assert result.error is None
        assert len(_messages(path)) > 7 * 100
    assert slow == []

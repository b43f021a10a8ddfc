"""The run logs open in Foxglove as they are, and the live view serves them (issue #10).

Every check runs on *real* logs made here: lockstep runs of the single and double rig
(PIDNNC and LQR, one ending in a trip), a ``hil sim`` log (the simulated card in a process
of its own, driven by a host run over its pty), and a ``hil replay --controller``
counterfactual. Two logs written by the recorder *before* it adopted Foxglove's shapes
(``data/pre-foxglove-*.mcap``, made by the code of main at d62e489) show the readers still
accept the old shapes.
"""

from __future__ import annotations

import asyncio
import json
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from hil.rig.config import parse_assignment
from hil.runlog.live_state import STATE_TOPIC
from hil.runlog.mcap_read import read_run
from hil.runlog.recording import McapRecorder
from hil.runlog.topics import (
    GENERIC_SCHEMA,
    LOG_SCHEMA,
    RUN_TOPICS,
    SIM_TOPICS,
    TOPICS,
    TYPED_TOPICS,
    LogLevel,
    event_level,
)
from tests.hil.rig_fixtures import LOOP_HEALTH_OFF, RELAXED_ASSIGNMENTS, RELAXED_TIMING

jsonschema = pytest.importorskip("jsonschema")

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
DATA = HERE / "data"
OLD_LOGS = (DATA / "pre-foxglove-trip.mcap", DATA / "pre-foxglove-double.mcap")
HIL = [sys.executable, "-m", "hil.cli"]
WAIT_S = 30.0  # generous: only a failing test waits this long

# --- Foxglove's schema rules ------------------------------------------------------------

_SCALARS = ("boolean", "number", "integer")


def foxglove_schema_errors(schema: Mapping[str, Any], where: str = "") -> list[str]:
    """What Foxglove's MCAP loader would refuse in a ``jsonschema`` message schema.

    The rules are those of Foxglove's JSON-schema parser, ``parseJsonSchema`` in
    foxglove/studio ``packages/mcap-support/src/parseJsonSchema.ts`` (read, not copied;
    MPL-2.0). When it throws, Foxglove drops the topic:

    * an object schema must have ``"type": "object"``, and its ``properties`` are walked
      (the parser reads ``Object.entries(schema.properties)``, so they must be there);
    * a property with ``oneOf`` is an enum: every alternative needs a numeric ``const``;
    * otherwise its ``type`` is one string: ``boolean``, ``number`` (float64),
      ``integer`` (uint32), ``string`` (without ``contentEncoding``, or ``base64`` for
      bytes), ``object`` (walked the same way) or ``array``; anything else (a list of
      types such as ``["number", "null"]``, ``"null"``, no type) is refused;
    * an array's ``items`` have a ``type`` of ``boolean``, ``string`` (no
      ``contentEncoding``), ``number``, ``integer`` or ``object`` (walked): no array of
      arrays, no list of types.

    Returns one message per refusal (an empty list: Foxglove takes the schema).
    """
    name = where or "<root>"
    if schema.get("type") != "object":
        return [f'expected "type": "object" for {name}, got {schema.get("type")!r}']
    properties = schema.get("properties")
    if not isinstance(properties, Mapping):
        return [f"object {name} has no properties"]
    errors: list[str] = []
    for field, sub in properties.items():
        path = f"{where}.{field}" if where else field
        if not isinstance(sub, Mapping):
            errors.append(f"{path}: not a schema")
            continue
        if isinstance(sub.get("oneOf"), list):
            consts = [
                alt.get("const") if isinstance(alt, Mapping) else None for alt in sub["oneOf"]
            ]
            if not all(isinstance(c, int | float) and not isinstance(c, bool) for c in consts):
                errors.append(f"Unsupported type for {path}: oneOf alternatives need number values")
            continue
        kind = sub.get("type")
        if kind in _SCALARS:
            continue
        if kind == "string":
            if sub.get("contentEncoding") not in (None, "base64"):
                errors.append(f"Unsupported contentEncoding {sub['contentEncoding']!r} in {path}")
        elif kind == "object":
            errors += foxglove_schema_errors(sub, path)
        elif kind == "array":
            items = sub.get("items")
            item_kind = items.get("type") if isinstance(items, Mapping) else None
            if item_kind == "object":
                assert isinstance(items, Mapping)
                errors += foxglove_schema_errors(items, path)
            elif item_kind == "string":
                if items.get("contentEncoding") is not None:  # type: ignore[union-attr]
                    errors.append(f"Unsupported contentEncoding for array item {path}")
            elif item_kind not in _SCALARS:
                errors.append(f"Unsupported type {item_kind!r} for array item {path}")
        else:
            errors.append(f"Unsupported type {kind!r} for {path}")
    return errors


def test_checker_refuses_what_foxglove_refuses() -> None:
    ok = {
        "type": "object",
        "properties": {
            "a": {"type": "number"},
            "b": {"type": "string", "contentEncoding": "base64"},
            "c": {"type": "array", "items": {"type": "object", "properties": {}}},
            "d": {"oneOf": [{"const": 0}, {"const": 2.5}]},
            "e": {"type": "object", "properties": {"f": {"type": "boolean"}}},
        },
    }
    assert foxglove_schema_errors(ok) == []

    def errors(prop: dict[str, Any]) -> list[str]:
        return foxglove_schema_errors({"type": "object", "properties": {"x": prop}})

    # the issue's errors, word for word where Foxglove gives the type
    assert errors({"type": ["number", "null"]}) == ["Unsupported type ['number', 'null'] for x"]
    assert errors({"type": "array", "items": {"type": ["number", "null"]}}) == [
        "Unsupported type ['number', 'null'] for array item x"
    ]
    assert errors({"type": "array", "items": {"type": "array", "items": {"type": "number"}}})
    assert errors({"type": "null"}) and errors({}) and errors({"description": "no type"})
    assert errors({"oneOf": [{"const": "a"}, {"const": 1}]})
    assert errors({"type": "string", "contentEncoding": "hex"})
    assert errors({"type": "array", "items": {"type": "string", "contentEncoding": "base64"}})
    assert errors({"type": "object", "properties": {"deep": {"type": ["string", "null"]}}}) == [
        "Unsupported type ['string', 'null'] for x.deep"
    ]
    assert foxglove_schema_errors({"type": "object"}) == ["object <root> has no properties"]
    assert foxglove_schema_errors({"properties": {}})


def test_old_logs_had_the_schemas_foxglove_drops() -> None:
    """The checker finds issue #10's refusals in a log written before the change."""
    refused = {
        topic
        for topic, schema, _messages in _channels(OLD_LOGS[0])
        if foxglove_schema_errors(schema)
    }
    assert refused == {"/feedback", "/controller", "/command", "/timing", "/sim/truth"}


# --- real logs ----------------------------------------------------------------------------


def _run(path: Path, **options: Any) -> Path:
    from hil.run.runner import RunOptions, run_once

    run_once(RunOptions(backend="vcan", lockstep=True, log_path=path, **options))
    assert path.exists()
    return path


def _sim_logs(directory: Path) -> tuple[Path, Path]:
    """A ``hil sim`` log (lockstep, pty) and the log of the host run that drove it."""
    from hil.run.runner import RunOptions, run_once
    from hil.sim.sim_process import SimOptions, SimProcess

    sim_log = directory / "sim.mcap"
    host_log = directory / "host-serial.mcap"
    proc = SimProcess(SimOptions(transport="pty", lockstep=True, log_path=sim_log))
    stop = threading.Event()
    thread = threading.Thread(target=proc.run, args=(stop,), daemon=True)
    thread.start()
    try:
        run_once(
            RunOptions(
                backend=f"serial:{proc.endpoint}",
                duration_s=1.0,
                log_path=host_log,
                # a shared, loaded machine: this is about the log, not about deadlines
                assignments=(*RELAXED_ASSIGNMENTS, *(parse_assignment(a) for a in LOOP_HEALTH_OFF)),
            )
        )
    finally:
        stop.set()
        thread.join(30)
        proc.close()
    return sim_log, host_log


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Real logs of every kind the project writes."""
    d = tmp_path_factory.mktemp("foxglove")
    out = {
        "single": _run(d / "single.mcap", duration_s=1.5),
        "double": _run(d / "double.mcap", rig="double", duration_s=1.5),
        "lqr": _run(d / "lqr.mcap", controller="lqr", duration_s=0.5),
        # lost feedback frames, then a feedback timeout: warning and error events
        "trip": _run(
            d / "trip.mcap", duration_s=1.0, initial_angle_rad=0.3, faults=("drop:p=0.05",)
        ),
    }
    # live tuning (docs/live-tuning.md): /tuning, applied and refused, an LQR's K
    out["tuned"] = _run(
        d / "tuned.mcap", duration_s=0.5, tune=((20, "pidnnc.eta", 0.002), (30, "pidnnc.eta", "x"))
    )
    out["tuned_lqr"] = _run(
        d / "tuned-lqr.mcap", controller="lqr", duration_s=0.3, tune=((20, "lqr.r", 2.0),)
    )
    out["sim"], out["host_serial"] = _sim_logs(d)
    cf = d / "single-lqr-openloop.mcap"
    _hil("replay", str(out["single"]), "--controller", "lqr", "-o", str(cf))
    out["counterfactual"] = cf
    return out


def _channels(path: Path) -> Iterator[tuple[str, dict[str, Any], list[dict[str, Any]]]]:
    """``(topic, schema, payloads)`` per JSON channel, read with mcap's own reader (the
    typed topics, protobuf with foxglove-sdk's schema, are checked in test_scene.py and,
    decoded as Foxglove does, in test_mcap_js.py)."""
    by_topic: dict[str, tuple[dict[str, Any], list[dict[str, Any]]]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic in TYPED_TOPICS:
                assert schema is not None and schema.encoding == "protobuf"
                continue
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            entry = by_topic.setdefault(channel.topic, (json.loads(schema.data), []))
            entry[1].append(json.loads(message.data))
    for topic, (schema, payloads) in by_topic.items():
        yield topic, schema, payloads


def test_the_logs_hold_what_they_should(logs: dict[str, Path]) -> None:
    topics = {name: {t for t, _s, _m in _channels(p)} for name, p in logs.items()}
    run_topics = {"/feedback", "/controller", "/command", "/timing", "/events", "/can/rx"}
    for name in ("single", "double", "lqr", "trip"):
        assert run_topics | {"/can/tx", "/sim/truth", "/sim/events"} <= topics[name], name
    assert {"/sim/truth", "/sim/command", "/sim/events", "/events"} == topics["sim"]
    assert set(SIM_TOPICS) == topics["sim"]
    for name in ("single", "double", "lqr", "trip", "host_serial", "tuned", "tuned_lqr"):
        # the live view advertises RUN_TOPICS up front: a run writes no other
        assert topics[name] <= set(RUN_TOPICS), name
    assert "/tuning" in topics["tuned"] and "/tuning" in topics["tuned_lqr"]
    assert run_topics <= topics["host_serial"]
    for name in ("single", "double", "lqr", "trip", "host_serial"):
        assert "/rig/scene" in _summary_topics(logs[name]), name
    assert "/rig/scene" not in _summary_topics(logs["sim"])
    assert {"/original/command", "/command", "/feedback", "/events"} <= topics["counterfactual"]
    kinds = [e["kind"] for e in read_run(logs["trip"]).topic("/events")]
    assert "feedback_missed" in kinds and "feedback_timeout" in kinds


def _summary_topics(path: Path) -> set[str]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {channel.topic for channel in summary.channels.values()}


def test_every_schema_parses_with_foxglove_rules(logs: dict[str, Path]) -> None:
    for name, path in logs.items():
        for topic, schema, _messages in _channels(path):
            assert foxglove_schema_errors(schema) == [], (name, topic)
            # every topic the project writes has a schema of its own, not the free-form one
            assert schema != GENERIC_SCHEMA.schema, (name, topic)


def test_two_different_schemas_never_share_a_name(logs: dict[str, Path]) -> None:
    """Foxglove keys a schema by its name: two schema records of one name must be the same
    schema (a counterfactual's /command and /original/command were both hil.Command)."""
    for name, path in logs.items():
        by_name: dict[str, set[bytes]] = {}
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None
        for schema in summary.schemas.values():
            by_name.setdefault(schema.name, set()).add(schema.data)
        assert {n: len(d) for n, d in by_name.items() if len(d) > 1} == {}, name
    cf = {t: schema for t, schema, _ in _channels(logs["counterfactual"])}
    assert cf["/command"] != cf["/original/command"]
    with open(logs["counterfactual"], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert names["/command"] == "hil.Command"
    assert names["/original/command"] == "hil.OriginalCommand"


def test_every_message_validates_against_its_schema(logs: dict[str, Path]) -> None:
    checked = 0
    for name, path in logs.items():
        for topic, schema, messages in _channels(path):
            validator = jsonschema.Draft202012Validator(schema)
            for payload in messages:
                errors = [e.message for e in validator.iter_errors(payload)]
                assert errors == [], (name, topic, payload.get("k"), errors[:3])
                checked += 1
    assert checked > 5000


def test_no_value_is_null_and_weights_are_rows_by_node(logs: dict[str, Path]) -> None:
    def nulls(value: Any, path: str) -> Iterator[str]:
        if value is None:
            yield path
        elif isinstance(value, dict):
            for k, v in value.items():
                yield from nulls(v, f"{path}.{k}")
        elif isinstance(value, list):
            for i, v in enumerate(value):
                yield from nulls(v, f"{path}[{i}]")

    for name, path in logs.items():
        for topic, _schema, messages in _channels(path):
            for payload in messages:
                assert list(nulls(payload, topic)) == [], name
    (ctrl,) = [m for t, _s, m in _channels(logs["double"]) if t == "/controller"]
    assert set(ctrl[0]["w"]) == {"I", "P", "D"} and len(ctrl[0]["w"]["P"]) == 3
    # undefined bounds are left out, not null
    assert any("eta_bound" not in m for t, _s, ms in _channels(logs["single"]) for m in ms)


def test_events_are_foxglove_log_with_levels(logs: dict[str, Path]) -> None:
    expected_schema = json.loads(json.dumps(LOG_SCHEMA))
    expected_schema["properties"]["t"] = TOPICS["/events"].schema["properties"]["t"]
    levels: dict[str, set[int]] = {}
    with open(logs["trip"], "rb") as f:
        for schema, _channel, message in make_reader(f).iter_messages(
            topics=["/events", "/sim/events"]
        ):
            assert schema is not None and schema.name == "foxglove.Log"
            assert json.loads(schema.data) == expected_schema
            ev = json.loads(message.data)
            assert ev["timestamp"]["sec"] * 10**9 + ev["timestamp"]["nsec"] == message.log_time
            levels.setdefault(ev["name"], set()).add(ev["level"])
    assert levels["handshake"] == levels["disabled"] == {LogLevel.INFO}
    assert levels["feedback_missed"] == {LogLevel.WARNING}
    assert levels["feedback_timeout"] == {LogLevel.ERROR}
    assert levels["enable"] == {LogLevel.INFO} and levels["fault_injected"] == {LogLevel.WARNING}
    # the reader gives the run's shape back: kind and t, and the level by name
    ev = [e for e in read_run(logs["trip"]).topic("/events") if e["kind"] == "feedback_timeout"]
    assert ev[0]["level"] == "error" and ev[0]["t"] > 0 and "consecutive" in ev[0]["message"]


def test_event_levels() -> None:
    assert event_level("/events", "fallen") == LogLevel.ERROR
    assert event_level("/events", "disable_failed") == LogLevel.ERROR
    assert event_level("/events", "bus_errors") == LogLevel.WARNING
    assert event_level("/events", "interrupted") == LogLevel.WARNING
    assert event_level("/events", "start") == LogLevel.INFO
    assert event_level("/events", "estop") == LogLevel.WARNING
    assert event_level("/events", "estop_failed") == LogLevel.FATAL
    assert event_level("/events", "no_card") == LogLevel.ERROR
    assert event_level("/sim/events", "watchdog") == LogLevel.ERROR
    assert event_level("/sim/events", "limit_max") == LogLevel.ERROR
    assert event_level("/sim/events", "clear_fault") == LogLevel.INFO
    assert event_level("/sim/events", "clock_stall") == LogLevel.WARNING
    assert event_level("/events", "tune") == LogLevel.INFO
    assert event_level("/events", "tune_refused") == LogLevel.WARNING
    assert event_level("/events", "tune_failed") == LogLevel.WARNING


def test_log_schema_is_foxglove_sdks_log() -> None:
    """The vendored schema (from @foxglove/schemas) has the fields and levels of the
    ``foxglove.Log`` that foxglove-sdk ships (its protobuf definition)."""
    assert {alt["title"]: alt["const"] for alt in LOG_SCHEMA["properties"]["level"]["oneOf"]} == {
        m.name: m.value for m in LogLevel
    }
    messages = pytest.importorskip("foxglove.messages")
    sdk_levels = {
        name.upper(): int(getattr(messages.LogLevel, name))
        for name in dir(messages.LogLevel)
        if name[0].isupper()
    }
    assert sdk_levels == {m.name: m.value for m in LogLevel}
    fields = set(LOG_SCHEMA["properties"])
    assert fields == {"timestamp", "level", "message", "name", "file", "line"}
    descriptor = bytes(messages.Log.get_schema().data)  # a FileDescriptorSet
    for field in fields:
        assert field.encode() in descriptor, field
    # the SDK takes exactly these keywords
    messages.Log(
        timestamp=None, level=messages.LogLevel.Error, message="m", name="n", file="f", line=1
    ).encode()


def test_readers_accept_old_and_new_shapes(logs: dict[str, Path], tmp_path: Path) -> None:
    new = read_run(logs["double"])
    old = read_run(OLD_LOGS[1])
    for log in (new, old):
        w = log.topic("/controller")[0]["w"]
        assert isinstance(w, list) and len(w) == 3 and all(len(row) == 3 for row in w)
        assert [e["kind"] for e in log.topic("/events")][:2] == ["handshake", "enabled"]
        assert isinstance(log.topic("/events")[0]["t"], float)
    trip = read_run(OLD_LOGS[0])
    assert [e["kind"] for e in trip.topic("/events")][-2:] == ["feedback_timeout", "disabled"]
    assert "level" not in trip.topic("/events")[0]  # old logs have none; nothing is invented
    # the CLI's readers, in-process (click's runner): info, replay --verify, export, plot
    plot_dir = tmp_path / "plots"
    plot_dir.mkdir()
    for path in (*OLD_LOGS, logs["single"], logs["trip"]):
        info = _hil("info", str(path))
        assert "final weights: w1:" in info
        assert _hil("replay", "--verify", str(path)).startswith("OK")
        _hil("export", str(path), "--format", "csv", "-o", str(tmp_path / f"{path.stem}.csv"))
        _hil("plot", str(path), "-o", str(plot_dir / f"{path.stem}.png"))
    assert "stop:       feedback_timeout" in _hil("info", str(OLD_LOGS[0]))
    assert len(list(plot_dir.glob("*.png"))) == 4


def _hil(*args: str) -> str:
    """``hil ARGS`` in this process; its output (exit code 0 asserted)."""
    from click.testing import CliRunner

    from hil.cli.app import cli

    res = CliRunner().invoke(cli, list(args))
    assert res.exit_code == 0, (args, res.output, res.exception)
    return res.output


def test_rewriting_an_old_log_gives_the_new_shapes(tmp_path: Path) -> None:
    """An old log read and written again (what a counterfactual does) is Foxglove-clean."""
    old = read_run(OLD_LOGS[0])
    out = tmp_path / "rewritten.mcap"
    with McapRecorder(out) as rec:
        for topic, messages in old.messages_by_topic.items():
            for m in messages:
                rec.write(
                    topic, m["log_time_ns"], {k: v for k, v in m.items() if k != "log_time_ns"}
                )
    for topic, schema, messages in _channels(out):
        assert foxglove_schema_errors(schema) == [], topic
        validator = jsonschema.Draft202012Validator(schema)
        for payload in messages:
            assert not list(validator.iter_errors(payload)), (topic, payload)
    again = read_run(out)
    strip = lambda ms: [{k: v for k, v in m.items() if k != "level"} for m in ms]  # noqa: E731
    for topic in old.messages_by_topic:
        if topic in _NS_TIMES:
            continue
        assert strip(again.topic(topic)) == old.topic(topic), topic
    # the host clock readings come back to the nanosecond, and nothing else changed
    for topic, (path, scale) in _NS_TIMES.items():
        got, want = again.topic(topic), old.topic(topic)
        assert len(got) == len(want) and got, topic
        assert [_without(m, path) for m in got] == [_without(m, path) for m in want], topic
        for a, b in zip(_values(got, path), _values(want, path), strict=True):
            assert a == round(b * scale) / scale, (topic, a, b)
            assert abs(a - b) <= 0.5 / scale + 1e-12 * abs(b), (topic, a, b)


#: The fields the recorder writes to the ns: topic -> (path, 1 / (one ns in the unit)).
_NS_TIMES: dict[str, tuple[tuple[str, ...], float]] = {
    "/can/rx": (("frames", "t"), 1e9),
    "/can/tx": (("frames", "t"), 1e9),
    "/timing": (("late_us", "compute_us"), 1e3),
}


def _values(messages: list[dict[str, Any]], path: tuple[str, ...]) -> list[float]:
    if path[0] == "frames":
        return [fr["t"] for m in messages for fr in m["frames"]]
    return [m[key] for m in messages for key in path if key in m]


def _without(message: dict[str, Any], path: tuple[str, ...]) -> dict[str, Any]:
    if path[0] == "frames":
        frames = [{k: v for k, v in fr.items() if k != "t"} for fr in message["frames"]]
        return {**message, "frames": frames}
    return {k: v for k, v in message.items() if k not in path}


# --- the live view ------------------------------------------------------------------------


def _frames(
    url: str, topic: str, want: int, ready: threading.Event, done: threading.Event
) -> dict[str, Any]:
    """A Foxglove WebSocket client: subscribe to ``topic``, collect up to ``want`` messages.

    Stops with ``want`` messages, when the server closes the connection, 2 s after
    ``done`` is set, or after 60 s; ``got["error"]`` holds what ended it otherwise.
    """
    websockets = pytest.importorskip("websockets")
    from hil.runlog.live import SUBPROTOCOL

    got: dict[str, Any] = {"messages": [], "schema": None, "server": None, "error": None}

    async def client() -> None:
        async with websockets.connect(url, subprotocols=[SUBPROTOCOL]) as ws:
            got["subprotocol"] = ws.subprotocol
            got["server"] = json.loads(await ws.recv())  # serverInfo
            ready.set()
            subscription = 7
            deadline = time.monotonic() + 60
            done_at: float | None = None
            while len(got["messages"]) < want and time.monotonic() < deadline:
                if done.is_set():
                    done_at = done_at or time.monotonic()
                    if time.monotonic() > done_at + 2.0:
                        break
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        for ch in msg["channels"]:
                            if ch["topic"] == topic:
                                got["schema"] = ch
                                sub = {"id": subscription, "channelId": ch["id"]}
                                await ws.send(
                                    json.dumps({"op": "subscribe", "subscriptions": [sub]})
                                )
                    continue
                opcode, sub_id, log_time_ns = struct.unpack_from("<BIQ", frame)
                assert opcode == 1 and sub_id == subscription
                got["messages"].append((log_time_ns, json.loads(frame[13:])))

    try:
        asyncio.run(client())
    except websockets.ConnectionClosed as err:  # the view closed: the run is over
        got["error"] = err
    finally:
        ready.set()
    return got


def test_live_view_serves_recorded_messages(tmp_path: Path) -> None:
    """A real WebSocket client subscribes to /feedback and gets what the file gets."""
    pytest.importorskip("foxglove")
    from hil.runlog.live import LiveView

    with LiveView(port=0) as view:
        ready, done = threading.Event(), threading.Event()
        result: list[dict[str, Any]] = []
        client = threading.Thread(
            target=lambda: result.append(_frames(view.url, "/feedback", 20, ready, done))
        )
        client.start()
        assert ready.wait(WAIT_S)
        path = tmp_path / "live.mcap"
        with McapRecorder(path, sinks=[view]) as rec:
            k = 0
            deadline = time.monotonic() + WAIT_S
            # write until the client has subscribed and had its 20 (bounded in time)
            while client.is_alive() and time.monotonic() < deadline:
                rec.write("/feedback", k * 5_000_000, {"k": k, "t": k * 0.005, "y": [0.0, k]})
                rec.write("/timing", k * 5_000_000, {"k": k, "late_us": 1.0})
                k += 1
                time.sleep(0.002)
            done.set()
        client.join(WAIT_S)
    (got,) = result
    assert got["subprotocol"] == "foxglove.sdk.v1" and got["server"]["op"] == "serverInfo"
    assert got["schema"]["encoding"] == "json" and got["schema"]["schemaEncoding"] == "jsonschema"
    assert json.loads(got["schema"]["schema"]) == TOPICS["/feedback"].schema
    assert len(got["messages"]) == 20, got["error"]
    on_file = {m["k"]: m for m in read_run(path).topic("/feedback")}
    for log_time_ns, payload in got["messages"]:
        assert log_time_ns == on_file[payload["k"]]["log_time_ns"]
        assert {**payload, "log_time_ns": log_time_ns} == on_file[payload["k"]]


def test_live_view_during_a_real_time_run(tmp_path: Path) -> None:
    """``run_once`` with a live view: a WebSocket client subscribed to /feedback receives
    the run's feedback while it runs, in the schema the file has."""
    pytest.importorskip("foxglove")
    from hil.run.runner import RunOptions, run_once
    from hil.runlog.live import LiveView

    path = tmp_path / "rt.mcap"
    with LiveView(port=0) as view:
        ready, done = threading.Event(), threading.Event()
        result: list[dict[str, Any]] = []
        client = threading.Thread(
            target=lambda: result.append(_frames(view.url, "/feedback", 50, ready, done))
        )
        client.start()
        assert ready.wait(WAIT_S)
        try:
            run_once(
                RunOptions(
                    backend="vcan",
                    duration_s=2.0,
                    log_path=path,
                    # a shared, loaded machine: this is about the view, not about deadlines
                    assignments=(
                        *RELAXED_ASSIGNMENTS,
                        *(parse_assignment(a) for a in LOOP_HEALTH_OFF),
                    ),
                ),
                sinks=[view],
            )
        finally:
            done.set()
            client.join(WAIT_S)
    (got,) = result
    assert len(got["messages"]) == 50, got["error"]
    validator = jsonschema.Draft202012Validator(json.loads(got["schema"]["schema"]))
    on_file = {m["k"]: m for m in read_run(path).topic("/feedback")}
    ks = [payload["k"] for _ns, payload in got["messages"]]
    assert ks == sorted(ks) and len(set(ks)) == len(ks)
    for log_time_ns, payload in got["messages"]:
        assert not list(validator.iter_errors(payload))
        assert {**payload, "log_time_ns": log_time_ns} == on_file[payload["k"]]


def test_parse_address() -> None:
    from hil.errors import ConfigError
    from hil.runlog.live import parse_address

    assert parse_address("8765") == ("127.0.0.1", 8765)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_address("localhost:0") == ("localhost", 0)
    assert parse_address("[::1]:8765") == ("::1", 8765)
    for bad in ("", "port", "127.0.0.1:", "127.0.0.1:70000", "::1:8765", "[nope]:1", ":8765"):
        with pytest.raises(ConfigError, match="--foxglove"):
            parse_address(bad)


def test_live_view_errors_are_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("foxglove")
    from hil.errors import BackendUnavailable
    from hil.runlog.live import LiveView

    with LiveView(port=0) as view:
        with pytest.raises(BackendUnavailable, match=r"cannot serve the live view.*in use"):
            LiveView(port=view.port)
    monkeypatch.setitem(sys.modules, "foxglove", None)  # as if broken in this install
    with pytest.raises(BackendUnavailable, match=r"needs foxglove-sdk.*reinstall hil$"):
        LiveView(port=0)


def _resolves(schema: Mapping[str, Any], fields: str) -> bool:
    """Whether a Foxglove message path's field part (``.w.P[1]``) exists in ``schema``."""
    node: Mapping[str, Any] = schema
    for part in fields.strip(".").split("."):
        name, _bracket, index = part.partition("[")
        sub = node.get("properties", {}).get(name)
        if not isinstance(sub, Mapping):
            return False
        if index:
            if sub.get("type") != "array" or not index.rstrip("]").isdigit():
                return False
            sub = sub["items"]
        node = sub
    return node.get("type") in ("number", "integer", "boolean")


def test_layout_paths_exist_in_the_schemas() -> None:
    """docs/foxglove-layout.json plots fields the schemas have (file and live alike: the
    live view advertises the same schemas) and its Log panels show foxglove.Log topics."""
    layout = json.loads((REPO / "docs" / "foxglove-layout.json").read_text())
    paths = [p["value"] for c in layout["configById"].values() for p in c.get("paths", [])]
    assert "/controller.w.P[1]" in paths and "/controller.w.D[1]" in paths
    for path in paths:
        topic, dot, fields = path.partition(".")
        assert dot and topic in TOPICS, path
        assert _resolves(TOPICS[topic].schema, fields), path
    logs = [c["topicToRender"] for k, c in layout["configById"].items() if k.startswith("RosOut!")]
    assert sorted(logs) == ["/events", "/sim/events"]
    assert {TOPICS[t].schema_name for t in logs} == {"foxglove.Log"}
    assert not _resolves(TOPICS["/controller"].schema, ".w[1][1]")  # the old path is gone
    # the rig in 3D beside the plots: a 3D panel that shows /rig/scene
    scenes = [c for k, c in layout["configById"].items() if k.startswith("3D!")]
    assert [c["topics"] for c in scenes] == [{"/rig/scene": {"visible": True}}]
    assert any(k.startswith("3D!") for k in _panels(layout["layout"]))
    # live tuning (foxglove-sdk's parameters) and the latched /run/state of the live view
    panels = set(_panels(layout["layout"]))
    assert any(k.startswith("Parameters!") for k in panels)
    states = [k for k in panels if k.startswith("RawMessages!")]
    assert [layout["configById"][k]["topicPath"] for k in states] == [STATE_TOPIC]
    assert set(layout["configById"]) == panels  # every configured panel is in the tree


def _panels(node: Any) -> Iterator[str]:
    """The panel ids of a layout tree."""
    if isinstance(node, str):
        yield node
    elif isinstance(node, dict):
        yield from _panels(node.get("first"))
        yield from _panels(node.get("second"))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def test_hil_run_foxglove_serves_the_run_live(tmp_path: Path) -> None:
    """``hil run --foxglove 127.0.0.1:PORT --backend vcan``: a client that connects while
    the run starts gets every topic the run writes, /feedback for every cycle."""
    pytest.importorskip("foxglove")
    websockets = pytest.importorskip("websockets")
    from hil.runlog.live import SUBPROTOCOL

    port = _free_port()
    log = tmp_path / "live.mcap"
    relax = [arg for a in (*RELAXED_TIMING, *LOOP_HEALTH_OFF) for arg in ("--set", a)]
    proc = subprocess.Popen(
        [
            *HIL,
            "run",
            "--backend",
            "vcan",
            "--duration",
            "3",
            "--no-live",
            "--log",
            str(log),
            "--foxglove",
            f"127.0.0.1:{port}",
            *relax,
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    counts: dict[str, int] = {}

    async def client() -> None:
        deadline = time.monotonic() + 120  # the process' start (imports) on a loaded machine
        while True:
            try:
                ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL])
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < deadline
                await asyncio.sleep(0.05)
        try:  # not `async with ws`: websockets' connection supports it only from 14 on
            assert json.loads(await ws.recv())["op"] == "serverInfo"
            advertise = json.loads(await ws.recv())
            topics = {ch["id"]: ch["topic"] for ch in advertise["channels"]}
            # and the view's own /run/state (hil.runlog.live_state)
            assert set(topics.values()) == {*RUN_TOPICS, "/run/state"}
            scene = [ch for ch in advertise["channels"] if ch["topic"] == "/rig/scene"]
            assert [(c["encoding"], c["schemaName"], c.get("schemaEncoding")) for c in scene] == [
                ("protobuf", "foxglove.SceneUpdate", "protobuf")
            ]
            subs = [{"id": cid, "channelId": cid} for cid in topics]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            try:
                while True:
                    frame = await asyncio.wait_for(ws.recv(), 60)
                    if isinstance(frame, bytes):
                        topic = topics[struct.unpack_from("<I", frame, 1)[0]]
                        counts[topic] = counts.get(topic, 0) + 1
            except websockets.ConnectionClosed:
                pass  # the run is over
        finally:
            await ws.close()

    try:
        asyncio.run(client())
        _out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert f"hil: live view on ws://127.0.0.1:{port}" in err
    on_file = read_run(log)
    fb = on_file.topic("/feedback")
    # --duration is card time: 3 s of it (600 cycles less any slot a loaded machine skipped)
    assert fb[-1]["card_time_s"] - fb[0]["card_time_s"] + 0.005 == pytest.approx(3.0, abs=0.006)
    # The client connects while the process starts the backend, before the loop: it has
    # (nearly: a loaded machine may delay its subscription) every message of the file.
    assert counts["/feedback"] >= len(fb) - 50
    scenes = _summary_counts(log)["/rig/scene"]  # protobuf: read_run leaves it out
    for topic in set(RUN_TOPICS) - {"/tuning"}:  # /tuning: a tuned run's only
        in_file = scenes if topic in TYPED_TOPICS else len(on_file.topic(topic))
        assert 0 < counts.get(topic, 0) <= in_file, topic


def test_hil_run_foxglove_bad_address_and_busy_port(tmp_path: Path) -> None:
    pytest.importorskip("foxglove")
    from hil.runlog.live import LiveView

    args = ["run", "--backend", "vcan", "--lockstep", "--duration", "0.1"]
    bad = _hil_code(*args, "--log", str(tmp_path / "a.mcap"), "--foxglove", "127.0.0.1:99999")
    assert bad[0] == 2 and bad[1].startswith("hil: error: --foxglove '127.0.0.1:99999'")
    with LiveView(port=0) as view:
        busy = _hil_code(*args, "--log", str(tmp_path / "b.mcap"), "--foxglove", str(view.port))
    assert busy[0] == 3 and busy[1].startswith("hil: error: cannot serve the live view")
    assert not (tmp_path / "a.mcap").exists() and not (tmp_path / "b.mcap").exists()


def _summary_counts(path: Path) -> dict[str, int]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = summary.statistics.channel_message_counts
    return {ch.topic: counts.get(ch.id, 0) for ch in summary.channels.values()}


def _hil_code(*args: str) -> tuple[int, str]:
    """``hil ARGS`` in this process: exit code and stderr."""
    from click.testing import CliRunner

    from hil.cli.app import cli

    res = CliRunner().invoke(cli, list(args))
    return res.exit_code, res.stderr


def test_hil_sim_live_view_serves_the_true_state(tmp_path: Path) -> None:
    """``hil sim --foxglove``: SimProcess with a live view, driven by a host over its pty;
    a client subscribed to /sim/truth gets the plant's true state while it runs."""
    pytest.importorskip("foxglove")
    from hil.run.runner import RunOptions, run_once
    from hil.runlog.live import LiveView
    from hil.sim.sim_process import SimOptions, SimProcess

    sim_log = tmp_path / "sim.mcap"
    with LiveView(port=0, topics=SIM_TOPICS) as view:
        ready, done = threading.Event(), threading.Event()
        result: list[dict[str, Any]] = []
        client = threading.Thread(
            target=lambda: result.append(_frames(view.url, "/sim/truth", 50, ready, done))
        )
        client.start()
        assert ready.wait(WAIT_S)
        proc = SimProcess(
            SimOptions(transport="pty", lockstep=True, log_path=sim_log), sinks=[view]
        )
        stop = threading.Event()
        thread = threading.Thread(target=proc.run, args=(stop,), daemon=True)
        thread.start()
        try:
            run_once(
                RunOptions(
                    backend=f"serial:{proc.endpoint}",
                    duration_s=1.0,
                    log_path=tmp_path / "host.mcap",
                    assignments=(
                        *RELAXED_ASSIGNMENTS,
                        *(parse_assignment(a) for a in LOOP_HEALTH_OFF),
                    ),
                )
            )
        finally:
            stop.set()
            thread.join(30)
            proc.close()
            done.set()
            client.join(WAIT_S)
    (got,) = result
    assert len(got["messages"]) == 50, got["error"]
    assert json.loads(got["schema"]["schema"]) == TOPICS["/sim/truth"].schema
    on_file = {m["k"]: m for m in read_run(sim_log).topic("/sim/truth")}
    for log_time_ns, payload in got["messages"]:
        assert {**payload, "log_time_ns": log_time_ns} == on_file[payload["k"]]
        assert len(payload["state"]) == 4


def test_hil_sim_foxglove_bad_address() -> None:
    code, err = _hil_code("sim", "--duration", "1", "--foxglove", "host:port")
    assert code == 2 and err.startswith("hil: error: --foxglove 'host:port'"), err


def test_counterfactual_trip_levels(logs: dict[str, Path], tmp_path: Path) -> None:
    """A counterfactual's trip is an ERROR, one the open-loop replay carried on past a
    WARNING (real run and replay; the continued stop added to the replay's result)."""
    import dataclasses

    from hil.runlog.counterfactual import counterfactual, write_counterfactual
    from hil.runlog.rebuild import ReplayStop

    runlog = read_run(logs["single"])
    result = counterfactual(runlog, "lqr")
    k = result.cycles[10].k
    result = dataclasses.replace(
        result,
        stops=[ReplayStop(k, "saturation", "|u| at the limit", continued=True)],
    )
    out = write_counterfactual(runlog, result, tmp_path / "cf.mcap")
    events = {e["kind"]: e["level"] for e in read_run(out).topic("/events")}
    assert events == {"counterfactual": "info", "saturation": "warning"}
    trip = read_run(logs["counterfactual"]).topic("/events")
    assert trip[0]["level"] == "info"

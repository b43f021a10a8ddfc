"""The rig in 3D (``/rig/scene``, hil/runlog/scene.py): geometry, convention, rate, the log.

The decoded messages, as Foxglove decodes them, are checked in test_mcap_js.py; here the
pure geometry is held to the physics' angle convention, the drawer to its rate, and the
recorder's and the CLI's hooks to the file they write.
"""

from __future__ import annotations

import json
import logging
import math
import random
from pathlib import Path
from typing import Any

import foxglove.messages
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from hil.cli.app import cli
from hil.errors import ConfigError
from hil.rig.backends import sim_params
from hil.rig.config import load_rig
from hil.runlog import mcap_read
from hil.runlog.mcap_read import read_run
from hil.runlog.recording import McapRecorder
from hil.runlog.scene import (
    GHOST_OFFSET_M,
    SCENE_TOPIC,
    RigGeometry,
    SceneDrawer,
    _rig_values,
    _RigTemplate,
    attach_scene,
    link_segments,
    rig_entity,
    track_entity,
)
from hil.runlog.topics import RUN_TOPICS, TYPED_TOPICS, typed_schema
from sim_backend.physics import CartPendulum

PIVOT_Z = 0.05  # the cart's top (scene.CART_SIZE_M[2])


def test_geometry_comes_from_the_rig_files() -> None:
    single = RigGeometry.of_rig(load_rig("single"))
    rail = load_rig("single").rail
    assert (single.stop_m, single.limit_switch_m, single.soft_limit_m) == (
        rail.stop_m,
        rail.limit_switch_m,
        rail.soft_limit_m,
    )
    assert len(single.link_lengths_m) == 1
    double = RigGeometry.of_rig(load_rig("double"))
    assert double.link_lengths_m == double.true_link_lengths_m == (0.18, 0.54)
    assert (double.stop_m, double.limit_switch_m, double.soft_limit_m) == (0.40, 0.36, 0.30)


def test_links_are_drawn_with_the_projects_angle_convention() -> None:
    # upright, leaning counter-clockwise (+theta: tip towards -x), hanging
    ((x0, z0, x1, z1),) = link_segments(0.1, [0.0], [0.5])
    assert (x0, z0, x1, z1) == pytest.approx((0.1, PIVOT_Z, 0.1, PIVOT_Z + 0.5))
    ((_, _, x1, z1),) = link_segments(0.0, [0.3], [0.5])
    assert (x1, z1) == pytest.approx((-0.5 * math.sin(0.3), PIVOT_Z + 0.5 * math.cos(0.3)))
    ((_, _, x1, z1),) = link_segments(0.0, [math.pi], [0.5])
    assert (x1, z1) == pytest.approx((0.0, PIVOT_Z - 0.5))
    # double: absolute angles, the upper link from the lower one's tip
    lower, upper = link_segments(0.0, [0.2, -0.1], [0.18, 0.54])
    assert upper[:2] == lower[2:]
    assert upper[2] - upper[0] == pytest.approx(-0.54 * math.sin(-0.1))


def test_the_drawing_agrees_with_the_physics() -> None:
    """Accelerated to +x from upright, the simulated pole lags: drawn from the true state,
    its tip is behind the cart (-x of the pivot), as inertia has it; a mirrored drawing
    would show it ahead."""
    rig = CartPendulum.from_params(sim_params(load_rig("single")))
    rig.set_state(0.0, 0.0, [0.0], [0.0])
    for _ in range(20):  # 0.1 s at +3 m/s^2
        rig.step(0.005, 3.0)
    truth = rig.truth()
    assert truth.x_m > 0.005
    ((x0, _z0, x1, _z1),) = link_segments(truth.x_m, truth.theta_rad, [0.5])
    assert x1 < x0


def _drawer(rate_hz: float = 25.0) -> tuple[SceneDrawer, list[tuple[bytes, int]]]:
    sent: list[tuple[bytes, int]] = []
    drawer = SceneDrawer(
        RigGeometry.of_rig(load_rig("double")),
        lambda data, t_ns: sent.append((data, t_ns)),
        rate_hz=rate_hz,
    )
    return drawer, sent


def _cycle(drawer: SceneDrawer, k: int, y: list[float], truth: bool = True) -> None:
    t_ns = k * 5_000_000
    drawer.feedback(t_ns, {"k": k, "y": y})
    drawer.command(t_ns, {"k": k, "u": 0.0})
    if truth:
        drawer.truth(t_ns, {"k": k, "x_m": y[0], "theta_rad": y[1:]})


def test_the_drawer_draws_at_its_rate_and_the_track_once_a_second() -> None:
    drawer, sent = _drawer()
    for k in range(400):  # 2 s at 200 Hz
        _cycle(drawer, k, [0.01, 0.02, -0.01])
    times = [t for _data, t in sent]
    assert times[::2] == times[1::2] == [k * 40_000_000 for k in range(50)]
    measured = [d for d, _t in sent if b"measured" in d]
    ghosts = [d for d, _t in sent if b"truth" in d]
    tracks = [t for d, t in sent if b"track" in d]
    assert len(measured) == len(ghosts) == 50 == drawer.updates / 2
    assert tracks == [0, 1_000_000_000]  # with the first scene, then every second
    # only what moves: the measured rig alone is a few hundred bytes, the track's labels
    # and its nine boxes go with it once a second only
    assert max(len(d) for d in measured if b"track" not in d) < 400


def test_a_real_rig_has_no_ghost_and_bad_values_draw_nothing() -> None:
    drawer, sent = _drawer(rate_hz=200.0)
    _cycle(drawer, 0, [0.0, 0.1, 0.1], truth=False)
    _cycle(drawer, 1, [math.nan, 0.1, 0.1], truth=False)  # not drawn: waits for a good one
    _cycle(drawer, 2, [0.0, 0.1], truth=False)  # a single-link state on the double: drawn
    drawer.truth(15_000_000, {"x_m": math.inf, "theta_rad": [0.0, 0.0]})
    drawer.truth(15_000_000, {"x_m": 0.0})  # no angles
    assert [t for _d, t in sent] == [0, 10_000_000]
    assert not any(b"truth" in d for d, _t in sent)


def test_a_failed_drawing_never_reaches_the_loop(caplog: pytest.LogCaptureFixture) -> None:
    calls: list[int] = []

    def send(_data: bytes, t_ns: int) -> None:
        calls.append(t_ns)
        raise OSError("no space left")

    drawer = SceneDrawer(RigGeometry.of_rig(load_rig("single")), send)
    with caplog.at_level(logging.WARNING, logger="hil.runlog.scene"):
        for k in range(100):
            _cycle(drawer, k, [0.0, 0.05])
    assert drawer.failed and drawer.updates == 0 and calls == [0]  # tried once, then off
    (record,) = caplog.records
    assert "3D scene" in record.getMessage() and "no space left" in record.getMessage()


def test_bad_rates_are_config_errors() -> None:
    geometry = RigGeometry.of_rig(load_rig("single"))
    for rate in (0.0, -1.0, math.nan, 2000.0):
        with pytest.raises(ConfigError):
            SceneDrawer(geometry, lambda _u, _t: None, rate_hz=rate)
    assert typed_schema("/feedback") is None


def test_the_recorder_writes_the_scene_with_foxglove_sdks_schema(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "run.mcap"

    class Sink:  # a live view's part in this: the encoded messages of each topic
        def __init__(self) -> None:
            self.got: list[tuple[bytes, int]] = []

        def channel(self, topic: str, spec: Any) -> Any:
            if topic == SCENE_TOPIC:
                return lambda data, t_ns: self.got.append((data, t_ns))
            return lambda data, t_ns: None

    sink = Sink()
    with McapRecorder(path, sinks=[sink]) as rec:
        drawer = attach_scene(rec, RigGeometry.of_rig(load_rig("single")))
        for k in range(16):
            t_ns = k * 5_000_000
            rec.write("/feedback", t_ns, {"k": k, "y": [0.0, 0.05]})
            rec.write("/command", t_ns, {"k": k, "u": 0.0})
            rec.write("/sim/truth", t_ns, {"k": k, "x_m": 0.0, "theta_rad": [0.05]})
    assert drawer.updates == 4
    with open(path, "rb") as f:
        reader = make_reader(f)
        scenes = list(reader.iter_messages(topics=[SCENE_TOPIC]))
    assert [m.log_time for _s, _c, m in scenes] == [0, 0, 40_000_000, 40_000_000]
    # the same bytes in the file and to the live view, encoded once
    assert sink.got == [(m.data, m.log_time) for _s, _c, m in scenes]
    schema, channel, _message = scenes[0]
    expected = foxglove.messages.SceneUpdate.get_schema()
    assert channel.message_encoding == "protobuf"
    assert schema is not None
    assert (schema.name, schema.encoding, schema.data) == (
        expected.name,
        expected.encoding,
        expected.data,
    )
    # the run-log reader leaves the protobuf topic out, without a warning
    with caplog.at_level(logging.DEBUG, logger="hil.runlog.mcap_read"):
        log = read_run(path)
    assert SCENE_TOPIC not in log.messages_by_topic and len(log.topic("/feedback")) == 16
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_the_reader_knows_the_typed_topics() -> None:
    assert set(TYPED_TOPICS) == mcap_read._TYPED_TOPICS
    assert set(TYPED_TOPICS) <= set(RUN_TOPICS)  # the live view advertises it up front


def _topics(path: Path) -> dict[str, int]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = summary.statistics.channel_message_counts
    return {c.topic: counts.get(c.id, 0) for c in summary.channels.values()}


def test_hil_run_draws_the_scene_and_no_scene_turns_it_off(tmp_path: Path) -> None:
    args = ["run", "--lockstep", "--duration", "0.5", "--no-live", "--log"]
    on, off = tmp_path / "on.mcap", tmp_path / "off.mcap"
    for path, extra in ((on, []), (off, ["--no-scene"])):
        res = CliRunner().invoke(cli, [*args, str(path), *extra])
        assert res.exit_code == 0, res.output
    assert _topics(on)[SCENE_TOPIC] == 2 * 13  # 25/s for 0.5 s: t = 0, 40, ..., 480 ms
    assert SCENE_TOPIC not in _topics(off)
    # the rest of the log is the same with and without the scene
    a, b = read_run(on), read_run(off)
    for topic in ("/feedback", "/command", "/sim/truth", "/controller"):
        assert a.topic(topic) == b.topic(topic), topic


def test_hil_info_counts_the_scene_as_mcap_s_statistics_do(tmp_path: Path) -> None:
    """``hil info``'s topic list and message count hold the typed topic too (it is read,
    not decoded): the same numbers as the file's own statistics, by mcap-python."""
    path = tmp_path / "run.mcap"
    args = ["run", "--lockstep", "--duration", "0.5", "--no-live", "--log", str(path)]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    want = _topics(path)
    assert want[SCENE_TOPIC] > 0
    info = CliRunner().invoke(cli, ["info", "--json", str(path)])
    assert info.exit_code == 0, info.output
    got = json.loads(info.stdout)
    assert got["topics"] == want
    assert got["message_count"] == sum(want.values())


@pytest.mark.parametrize("rig", ["single", "double"])
def test_a_patched_scene_is_foxglove_sdks_own_encode_byte_for_byte(rig: str) -> None:
    # The drawer writes most updates by patching a template that foxglove-sdk encoded
    # once (scene._RigTemplate); each must be the bytes the SDK's encode of the same
    # entity gives, for any state: zeros (which proto3 leaves out) have templates of
    # their own, non-finite values are declined and built whole, so every update below
    # is compared.
    geometry = RigGeometry.of_rig(load_rig(rig))
    rng = random.Random(7)
    n_links = len(geometry.link_lengths_m)
    specials = [0.0, -0.0, 1e-300, -5e-324, 1e300, math.pi, math.nan, math.inf]  # sin(inf) raises
    patched = declined = zeros = 0
    for entity_id, y_m, lengths in (
        ("measured", 0.0, geometry.link_lengths_m),
        ("truth", GHOST_OFFSET_M, geometry.true_link_lengths_m),
    ):
        ghost = entity_id == "truth"
        template = _RigTemplate(entity_id, lengths, y_m, ghost)
        assert template.offsets, "the template found its values"
        for i in range(600):
            x = rng.choice(specials) if i % 7 == 0 else rng.uniform(-0.5, 0.5)
            thetas = [
                rng.choice(specials[:-1]) if i % 11 == 0 else rng.uniform(-4.0, 4.0)
                for _ in range(n_links)
            ]
            t_ns = (
                rng.choice([0, 1, 999_999_999, 10**9, 2**32 * 10**9 - 1])
                if i % 5 == 0
                else (rng.randrange(0, 10**14))
            )
            values = _rig_values(x, thetas, lengths)
            data = template.update(t_ns, values)
            if data is None:
                declined += 1
                assert not all(math.isfinite(v) for v in values)
                continue
            want = foxglove.messages.SceneUpdate(
                entities=[rig_entity(entity_id, x, thetas, lengths, t_ns, y_m=y_m, ghost=ghost)]
            ).encode()
            assert data == want, (entity_id, x, thetas, t_ns)
            patched += 1
            zeros += not all(values)
    assert patched > 1000 and declined > 50 and zeros > 50


def test_the_drawings_values_are_link_segments_to_the_bit() -> None:
    # _rig_values writes link_segments' arithmetic out (no zip on the scene's path): the
    # same operations in the same order, the same floats.
    rng = random.Random(11)
    for n_links, lengths in ((1, (0.5,)), (2, (0.18, 0.54))):
        for _ in range(300):
            x = rng.uniform(-0.5, 0.5)
            thetas = [rng.uniform(-4.0, 4.0) for _ in range(n_links)]
            want = [x]
            segments = link_segments(x, thetas, lengths)
            for (x0, z0, x1, z1), theta in zip(segments, thetas, strict=True):
                half = 0.5 * theta
                want += [0.5 * (x0 + x1), 0.5 * (z0 + z1), -math.sin(half), math.cos(half)]
            got = _rig_values(x, thetas, lengths)
            assert [v.hex() for v in got] == [v.hex() for v in want]
    # as many links as both have
    assert len(_rig_values(0.0, [0.1, 0.2], [0.5])) == 5


@pytest.mark.parametrize("rig", ["single", "double"])
def test_the_scenes_with_the_track_are_foxglove_sdks_own_encode(rig: str) -> None:
    # A scene that sends the static track again is the patched rig's record and the
    # track's, encoded once and stamped: the bytes of the SDK's encode of both entities,
    # whether the rig's values have zeros or not.
    geometry = RigGeometry.of_rig(load_rig(rig))
    n = len(geometry.link_lengths_m)
    sent: list[tuple[bytes, int]] = []
    drawer = SceneDrawer(geometry, lambda data, t: sent.append((data, t)), static_every_s=0.01)
    states = [[0.01, *[0.02] * n], [0.0] * (n + 1), [0.1, *[math.pi] * n]]
    states.append([0.2, 0.3, *[0.0] * (n - 1)])
    for i, y in enumerate(states * 3):
        t_ns = 1_040_000_000 * i + 7 * (i % 2)
        drawer.feedback(t_ns, {"y": y})
        drawer.command(t_ns, {"u": 0.0})
        data, t = sent[-1]
        assert t == t_ns
        lengths = geometry.link_lengths_m
        want = foxglove.messages.SceneUpdate(
            entities=[
                rig_entity("measured", y[0], y[1:], lengths, t_ns),
                track_entity(geometry, t_ns),
            ]
        ).encode()
        assert data == want, (i, y)
    assert len(sent) == len(states) * 3

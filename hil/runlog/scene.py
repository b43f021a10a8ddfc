"""The rig in 3D: ``/rig/scene``, a ``foxglove.SceneUpdate`` of the track and the pendulum.

What is drawn (metres, in the frame :data:`FRAME_ID`: x along the track, zero at its
centre, +x to the right; z up; y across the track):

* ``track`` (static): the rail between the end stops (``[rail] stop_m``), the end stops,
  the limit switches (``limit_switch_m``, yellow) and the soft limits (``soft_limit_m``,
  translucent red planes), each with a label.
* ``measured``: the cart at the measured ``x`` (``/feedback``'s ``y[0]``) and each link
  at its measured angle (``y[1:]``), with the nominal link lengths (``[model]``, else
  ``[plant]``: what the host knows).
* ``truth`` (simulated runs only): the same drawn from ``/sim/truth`` (``x_m``,
  ``theta_rad``) with the true lengths (``[plant]``), as a translucent ghost
  :data:`GHOST_OFFSET_M` behind the measured rig, so both stay visible where they agree.

Angles are those of the whole project (docs/architecture.md, sim_backend/rig_model.py):
absolute, from upright, counter-clockwise positive with +x to the right, so a link of
length ``L`` at ``theta`` reaches from its pivot by ``(-L sin theta, 0, L cos theta)``;
a hanging link (``theta = pi``) is drawn hanging. The second link starts at the first
link's tip.

Cost. A scene is drawn at :data:`DEFAULT_RATE_HZ` (every 8th cycle of the 200 Hz loop),
from the run's log time, so a lockstep run draws the same cycles every time. Only the
moving entities are sent per update; the static ``track`` goes with the first update and
again every :data:`STATIC_EVERY_S` (a player that seeks, and a live client that joins
late, then have it within that time; an entity with the same id replaces the earlier
one, and every entity lives until replaced). The message types, their protobuf schema and
its encoding are foxglove-sdk's own (``foxglove.messages``: ``SceneUpdate.encode()`` and
``SceneUpdate.get_schema()``, what its ``SceneUpdateChannel`` uses); each update is
encoded once, and the recorder (:meth:`hil.runlog.recording.McapRecorder.typed_channel`)
writes those bytes into the run log and hands them to the live view (the typed channel's
``log(message)`` costs several times an ``encode()`` and a write of the bytes, and would
convert the message again for each context). Building the message's objects costs more
than either; tools/bench_scene.py measures the parts and the whole per cycle (docs/benchmark.md).
"""

from __future__ import annotations

import functools
import logging
import math
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    Duration,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from hil.errors import ConfigError

if TYPE_CHECKING:
    from hil.rig.config import RigConfig

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_RATE_HZ",
    "FRAME_ID",
    "GHOST_OFFSET_M",
    "SCENE_TOPIC",
    "STATIC_EVERY_S",
    "RigGeometry",
    "SceneDrawer",
    "attach_scene",
    "link_segments",
    "rig_entity",
    "track_entity",
]

SCENE_TOPIC: Final = "/rig/scene"
"""The topic of the rig's 3D scene."""

FRAME_ID: Final = "rig"
"""The frame every entity is drawn in (Foxglove's 3D panel takes it as its root)."""

DEFAULT_RATE_HZ: Final = 25.0
"""Scenes per second: every 8th cycle at 200 Hz, smooth to the eye, a small cost."""

STATIC_EVERY_S: Final = 1.0
"""How often the static ``track`` entity is sent again, s of log time."""

GHOST_OFFSET_M: Final = 0.05
"""The true rig (``/sim/truth``) is drawn this far behind the measured one (+y), m."""

CART_SIZE_M: Final = (0.10, 0.06, 0.05)
"""The cart's box, x by y by z, m (a drawing: the rig file has no cart dimensions)."""

LINK_RADIUS_M: Final = 0.008
"""The links' radius, m (a drawing)."""

_NS: Final = 1_000_000_000
#: a gate that is never passed (a log time beyond any run's: 2**62 ns is ~146 years)
_NEVER_NS: Final = 1 << 62
#: Every entity lives until one with its id replaces it.
_FOREVER: Final = Duration(sec=0, nsec=0)
_IDENTITY: Final = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_CART_SIZE: Final = Vector3(x=CART_SIZE_M[0], y=CART_SIZE_M[1], z=CART_SIZE_M[2])
#: The links' pivot on the cart: the top of its box.
_PIVOT_Z_M: Final = CART_SIZE_M[2]


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


_CART: Final = _rgba(0.20, 0.45, 0.90)
_LINKS: Final = (_rgba(0.95, 0.55, 0.10), _rgba(0.90, 0.30, 0.15))
_GHOST: Final = _rgba(0.60, 0.85, 0.60, 0.35)
_RAIL: Final = _rgba(0.55, 0.55, 0.55)
_STOP: Final = _rgba(0.25, 0.25, 0.25)
_SWITCH: Final = _rgba(0.95, 0.85, 0.10)
_SOFT: Final = _rgba(0.90, 0.15, 0.15, 0.18)
_LABEL: Final = _rgba(0.85, 0.85, 0.85)


@dataclass(frozen=True)
class RigGeometry:
    """What the scene draws of a rig, from its rig file (m).

    Args:
        stop_m, limit_switch_m, soft_limit_m: ``[rail]``'s positions, symmetric about the
            track centre.
        link_lengths_m: the nominal link lengths, lower link first (the measured rig).
        true_link_lengths_m: the true ones (``[plant]``: the simulated rig's truth).
    """

    stop_m: float
    limit_switch_m: float
    soft_limit_m: float
    link_lengths_m: tuple[float, ...]
    true_link_lengths_m: tuple[float, ...]

    @classmethod
    def of_rig(cls, rig: RigConfig) -> RigGeometry:
        """The geometry of a parsed rig file (its values are checked there).

        Raises:
            ConfigError: the rig's tables have no link lengths for its links.
        """
        nominal = _lengths(rig.design_table(), rig.n_links)
        true = _lengths(rig.table("plant"), rig.n_links)
        r = rig.rail
        return cls(r.stop_m, r.limit_switch_m, r.soft_limit_m, nominal, true)


def _lengths(table: Mapping[str, Any], n_links: int) -> tuple[float, ...]:
    links = table.get("links", ())
    try:
        lengths = tuple(float(link["length_m"]) for link in links[:n_links])
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"the rig's links have no length_m to draw: {err}") from err
    if len(lengths) != n_links:
        raise ConfigError(f"the rig has {n_links} links but {len(lengths)} link lengths")
    return lengths


@functools.lru_cache(maxsize=8)
def _link_size(length_m: float) -> Vector3:
    """A link's cylinder box (one per link length: made once, not per scene)."""
    return Vector3(x=2.0 * LINK_RADIUS_M, y=2.0 * LINK_RADIUS_M, z=length_m)


def _stamp(log_time_ns: int) -> Timestamp:
    return Timestamp(sec=log_time_ns // _NS, nsec=log_time_ns % _NS)


def _cube(x: float, y: float, z: float, size: Vector3, color: Color) -> CubePrimitive:
    pose = Pose(position=Vector3(x=x, y=y, z=z), orientation=_IDENTITY)
    return CubePrimitive(pose=pose, size=size, color=color)


def _label(text: str, x: float, z: float) -> TextPrimitive:
    pose = Pose(position=Vector3(x=x, y=0.0, z=z), orientation=_IDENTITY)
    return TextPrimitive(
        pose=pose, billboard=True, font_size=14.0, scale_invariant=True, color=_LABEL, text=text
    )


def track_entity(geometry: RigGeometry, log_time_ns: int) -> SceneEntity:
    """The static ``track`` entity: rail, end stops, limit switches, soft limits."""
    g = geometry
    height_m = _PIVOT_Z_M + sum(g.true_link_lengths_m) + 0.05
    rail = Vector3(x=2.0 * g.stop_m, y=0.03, z=0.02)
    stop = Vector3(x=0.01, y=0.08, z=0.06)
    switch = Vector3(x=0.012, y=0.02, z=0.02)
    soft = Vector3(x=0.002, y=0.12, z=height_m)
    cubes = [_cube(0.0, 0.0, -0.01, rail, _RAIL)]
    texts = []
    for side in (-1.0, 1.0):
        cubes.append(_cube(side * g.stop_m, 0.0, 0.01, stop, _STOP))
        cubes.append(_cube(side * g.limit_switch_m, -0.04, 0.01, switch, _SWITCH))
        cubes.append(_cube(side * g.soft_limit_m, 0.0, height_m / 2.0, soft, _SOFT))
        sign = "+" if side > 0 else "-"
        texts.append(
            _label(f"soft limit {sign}{g.soft_limit_m:g} m", side * g.soft_limit_m, height_m)
        )
        texts.append(_label(f"switch {sign}{g.limit_switch_m:g} m", side * g.limit_switch_m, -0.05))
    return SceneEntity(
        timestamp=_stamp(log_time_ns),
        frame_id=FRAME_ID,
        id="track",
        lifetime=_FOREVER,
        cubes=cubes,
        texts=texts,
    )


def link_segments(
    x_m: float, theta_rad: Sequence[float], lengths_m: Sequence[float]
) -> list[tuple[float, float, float, float]]:
    """Each link's pivot and tip ``(x0, z0, x1, z1)`` in the scene's frame, m: the first
    pivot on top of the cart at ``x_m``, each next pivot the previous tip, a link of length
    ``L`` at the absolute angle ``theta`` from upright reaching ``(-L sin theta, L cos
    theta)`` from its pivot (docs/architecture.md's convention)."""
    px, pz = x_m, _PIVOT_Z_M
    segments = []
    for theta, length in zip(theta_rad, lengths_m, strict=False):
        tx, tz = px - length * math.sin(theta), pz + length * math.cos(theta)
        segments.append((px, pz, tx, tz))
        px, pz = tx, tz
    return segments


def rig_entity(
    entity_id: str,
    x_m: float,
    theta_rad: Sequence[float],
    lengths_m: Sequence[float],
    log_time_ns: int,
    *,
    y_m: float = 0.0,
    ghost: bool = False,
) -> SceneEntity:
    """The cart at ``x_m`` and each link at its absolute angle from upright (lower first),
    as :func:`link_segments` places them; ``ghost``: drawn translucent (the truth)."""
    values = _rig_values(x_m, theta_rad, lengths_m)
    n = len(values) // 4
    return _rig_from_values(entity_id, values, lengths_m[:n], _stamp(log_time_ns), y_m, ghost)


def _rig_values(x_m: float, theta_rad: Sequence[float], lengths_m: Sequence[float]) -> list[float]:
    """What moves in a drawing of the rig: the cart's x, then each link's centre (x, z)
    and its orientation's (y, w).

    :func:`link_segments`' pivots and tips, the same operations in the same order (the
    same floats: tests/hil/runlog/test_scene.py), written out: this runs for every scene,
    and a ``zip`` with ``strict=`` costs more than a link's arithmetic (CPython parses
    its keyword on every call)."""
    values = [x_m]
    sin, cos = math.sin, math.cos
    px, pz = x_m, _PIVOT_Z_M
    for i in range(min(len(theta_rad), len(lengths_m))):
        theta, length = theta_rad[i], lengths_m[i]
        tx, tz = px - length * sin(theta), pz + length * cos(theta)
        # A cylinder's axis is its z: turned about y by -theta it points along the link.
        half = 0.5 * theta
        values += (0.5 * (px + tx), 0.5 * (pz + tz), -sin(half), cos(half))
        px, pz = tx, tz
    return values


def _rig_from_values(
    entity_id: str,
    values: Sequence[float],
    lengths_m: Sequence[float],
    stamp: Timestamp,
    y_m: float,
    ghost: bool,
) -> SceneEntity:
    """The rig's entity of :func:`_rig_values`' numbers (one link per length)."""
    cylinders = []
    for i, length in enumerate(lengths_m):
        cx, cz, qy, qw = values[1 + 4 * i : 5 + 4 * i]
        pose = Pose(
            position=Vector3(x=cx, y=y_m, z=cz),
            orientation=Quaternion(x=0.0, y=qy, z=0.0, w=qw),
        )
        color = _GHOST if ghost else _LINKS[min(i, len(_LINKS) - 1)]
        cylinders.append(CylinderPrimitive(pose=pose, size=_link_size(length), color=color))
    cart = _cube(values[0], y_m, 0.5 * _PIVOT_Z_M, _CART_SIZE, _GHOST if ghost else _CART)
    return SceneEntity(
        timestamp=stamp,
        frame_id=FRAME_ID,
        id=entity_id,
        lifetime=_FOREVER,
        cubes=[cart],
        cylinders=cylinders,
    )


_DOUBLE: Final = struct.Struct("<d")


@functools.lru_cache(maxsize=1024)
def _varint(n: int) -> bytes:
    """Protobuf's base-128 varint of ``n`` >= 0. Cached: an update's four are its
    lengths (a few values a run), its nanoseconds (200 a second at 200 Hz) and its
    seconds; the loop below costs several cache lookups."""
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _stamped(log_time_ns: int, rest: bytes | bytearray) -> bytes:
    """A ``SceneUpdate``'s ``entities`` record (field 2) of an entity whose encode after
    its timestamp is ``rest``, stamped ``log_time_ns`` (the timestamp, field 1 of the
    entity, is varints: its length varies)."""
    sec, nsec = divmod(log_time_ns, _NS)
    stamp = (b"\x08" + _varint(sec) if sec else b"") + (b"\x10" + _varint(nsec) if nsec else b"")
    entity = b"\n" + _varint(len(stamp)) + stamp + rest
    return b"\x12" + _varint(len(entity)) + entity


def _unstamped(entity: SceneEntity) -> bytes | None:
    """``entity``'s encode after its (zero, so empty) timestamp, None: not in that form."""
    data = entity.encode()
    return data[2:] if data[:2] == b"\n\x00" else None


class _RigTemplate:
    """One rig entity's ``SceneUpdate`` bytes, encoded once by foxglove-sdk and patched
    per update (why: building the message's objects was ~15 µs a scene, several times
    the rest; tools/bench_scene.py).

    Protobuf writes a double as its 8 bytes at a fixed place, so the template is
    foxglove-sdk's encode of the entity with a distinct placeholder in each moving value
    (:func:`_rig_values`), and an update writes the real values over them. A value of
    0.0 (or -0.0) is one proto3 leaves out: the values that are zero have their own
    template, made the same way with those placeholders 0.0 (a hanging or upright link,
    a centred cart: a few forms a run). What a patch cannot give, :meth:`update` declines
    (None: build it whole): a non-finite value. The timestamp goes in front of the rest
    (:func:`_stamped`); tests/hil/runlog/test_scene.py holds the result equal to
    foxglove-sdk's own encode, byte for byte.
    """

    def __init__(self, entity_id: str, lengths_m: Sequence[float], y_m: float, ghost: bool) -> None:
        self._entity = (entity_id, tuple(lengths_m), y_m, ghost)
        n = 1 + 4 * len(lengths_m)
        # (no offsets: the encode was not of the expected form, and every update declines)
        self.offsets, self._rest = self._form((False,) * n) or ([], bytearray())
        #: the templates of the values that are zero, by which are (made when first met)
        self._zero_forms: dict[tuple[bool, ...], tuple[list[int], bytearray] | None] = {}

    def _form(self, zero: tuple[bool, ...]) -> tuple[list[int], bytearray] | None:
        """The offsets of the values that are not ``zero`` and the bytes they go into;
        None: the encode was not of the expected form (nothing can be patched)."""
        entity_id, lengths_m, y_m, ghost = self._entity
        marks = [0.0 if z else 1234.5 + 0.001 * i for i, z in enumerate(zero)]
        entity = _rig_from_values(entity_id, marks, lengths_m, Timestamp(sec=0, nsec=0), y_m, ghost)
        rest = _unstamped(entity)
        if rest is not None:
            packed = [_DOUBLE.pack(m) for m, z in zip(marks, zero, strict=True) if not z]
            found = [rest.find(m) for m in packed]
            if all(rest.count(m) == 1 for m in packed) and min(found, default=0) >= 0:
                return found, bytearray(rest)
        return None

    def update(self, log_time_ns: int, values: Sequence[float]) -> bytes | None:
        """The ``SceneUpdate`` of this entity alone at ``log_time_ns``, or None."""
        offsets, rest = self.offsets, self._rest
        if len(values) != len(offsets):
            return None
        isfinite = math.isfinite
        for v in values:  # (a loop, not all() of a generator: a third of its cost)
            if not v or not isfinite(v):
                return self._update_zero(log_time_ns, values)
        pack = _DOUBLE.pack_into
        # (the lengths were compared above: strict= would only parse its keyword again)
        for off, value in zip(offsets, values):  # noqa: B905
            pack(rest, off, value)
        return _stamped(log_time_ns, rest)

    def _update_zero(self, log_time_ns: int, values: Sequence[float]) -> bytes | None:
        """:meth:`update` of values of which some are zero (a non-finite one: None)."""
        if not all(math.isfinite(v) for v in values):
            return None
        zero = tuple(v == 0.0 for v in values)
        if zero not in self._zero_forms:
            self._zero_forms[zero] = self._form(zero)
        form = self._zero_forms[zero]
        if form is None:
            return None
        offsets, rest = form
        pack = _DOUBLE.pack_into
        for off, value in zip(offsets, [v for v in values if v], strict=True):
            pack(rest, off, value)
        return _stamped(log_time_ns, rest)


#: (a tuple of types: ``int | float`` would build a types.UnionType at every test)
_NUMBER: Final = (int, float)


def _finite(values: Sequence[Any]) -> bool:
    isfinite = math.isfinite
    for v in values:  # (a loop, not all() of a generator: a third of its cost)
        if not (isinstance(v, _NUMBER) and isfinite(v)):
            return False
    return True


class SceneDrawer:
    """Draws ``/rig/scene`` from what the loop logs: :meth:`feedback` and :meth:`command`
    (the measured rig, drawn once the cycle's command is logged), :meth:`truth`.

    A drawing that fails (what ``send`` or foxglove-sdk raises) never reaches the loop:
    it is logged once as a warning and the scene stops; the run and the rest of its log
    go on.

    Args:
        geometry: the rig's.
        send: called with each :class:`SceneUpdate`, encoded (its ``encode()``), and its
            log time, ns.
        rate_hz: scenes per second of log time (0 < rate <= 1000).
        static_every_s: how often the static ``track`` goes again, s (> 0).

    Raises:
        ConfigError: a rate or an interval out of range.
    """

    def __init__(
        self,
        geometry: RigGeometry,
        send: Callable[[bytes, int], None],
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        static_every_s: float = STATIC_EVERY_S,
    ) -> None:
        if not (math.isfinite(rate_hz) and 0.0 < rate_hz <= 1000.0):
            raise ConfigError(f"scene rate must be in (0, 1000] Hz, got {rate_hz!r}")
        if not (math.isfinite(static_every_s) and static_every_s > 0.0):
            raise ConfigError(f"static_every_s must be > 0, got {static_every_s!r}")
        self.geometry = geometry
        self._send = send
        self._period_ns = round(1e9 / rate_hz)
        self._static_ns = round(static_every_s * 1e9)
        # When the next measured and true rigs are due, and whether a measured one waits
        # for its /command: one-item lists, the gates of attach_scene's observers (a
        # recorder's writer calls an observer only once its gate has passed).
        self.feedback_gate = [0]
        self.command_gate = [_NEVER_NS]
        self.truth_gate = [0]
        self._next_static_ns = 0
        self._pending: tuple[int, Sequence[Any]] | None = None
        self._templates: dict[str, _RigTemplate] = {}
        self._track_rest: bytes | None = None
        self.updates = 0
        self.failed = False

    def _due(self, log_time_ns: int, next_ns: int) -> int | None:
        """The next due time after drawing at ``log_time_ns``, None: not due yet."""
        if log_time_ns < next_ns:
            return None
        nxt = next_ns + self._period_ns
        return nxt if nxt > log_time_ns else log_time_ns + self._period_ns  # after a gap

    def feedback(self, log_time_ns: int, payload: Mapping[str, Any]) -> None:
        """A ``/feedback`` message: keeps its ``y`` when a scene is due."""
        gate = self.feedback_gate
        if log_time_ns < gate[0]:
            return  # not due (7 cycles of 8 at 200 Hz): _due()'s test, without its call
        nxt = self._due(log_time_ns, gate[0])
        if nxt is not None:
            y = payload.get("y")
            if isinstance(y, Sequence) and len(y) >= 2 and _finite(y):
                gate[0] = nxt
                self._pending = (log_time_ns, y)
                self.command_gate[0] = 0

    def command(self, log_time_ns: int, payload: Mapping[str, Any]) -> None:
        """A ``/command`` message: draws the measured rig kept by :meth:`feedback`."""
        pending = self._pending
        if pending is None or self.failed:
            return
        self._pending = None
        self.command_gate[0] = _NEVER_NS
        t_ns, y = pending
        self._emit(t_ns, "measured", y[0], y[1:], self.geometry.link_lengths_m, 0.0)

    def truth(self, log_time_ns: int, payload: Mapping[str, Any]) -> None:
        """A ``/sim/truth`` message: draws the true rig when due."""
        gate = self.truth_gate
        if log_time_ns < gate[0]:
            return  # not due (as in feedback())
        nxt = self._due(log_time_ns, gate[0])
        if nxt is None or self.failed:
            return
        x, theta = payload.get("x_m"), payload.get("theta_rad")
        if not (isinstance(x, _NUMBER) and isinstance(theta, Sequence) and theta):
            return
        if not _finite([x, *theta]):
            return
        gate[0] = nxt
        lengths = self.geometry.true_link_lengths_m
        self._emit(log_time_ns, "truth", x, theta, lengths, GHOST_OFFSET_M)

    def _emit(
        self,
        t_ns: int,
        entity_id: str,
        x_m: float,
        theta_rad: Sequence[float],
        lengths_m: Sequence[float],
        y_m: float,
    ) -> None:
        try:
            ghost = entity_id == "truth"
            n = min(len(theta_rad), len(lengths_m))  # as many links as both have
            values = _rig_values(x_m, theta_rad, lengths_m)
            template = self._templates.get(entity_id)
            if template is None:
                template = _RigTemplate(entity_id, lengths_m[:n], y_m, ghost)
                self._templates[entity_id] = template
            data = template.update(t_ns, values)
            if t_ns >= self._next_static_ns:
                self._next_static_ns = t_ns + self._static_ns
                # The track's bytes after its timestamp, encoded once (the geometry's):
                # an update of two entities is their two records one after the other.
                if self._track_rest is None:
                    self._track_rest = _unstamped(track_entity(self.geometry, 0)) or b""
                if data is not None and self._track_rest:
                    data += _stamped(t_ns, self._track_rest)
                else:
                    stamp = _stamp(t_ns)
                    rig = _rig_from_values(entity_id, values, lengths_m[:n], stamp, y_m, ghost)
                    data = SceneUpdate(entities=[rig, track_entity(self.geometry, t_ns)]).encode()
            elif data is None:
                stamp = _stamp(t_ns)
                rig = _rig_from_values(entity_id, values, lengths_m[:n], stamp, y_m, ghost)
                data = SceneUpdate(entities=[rig]).encode()
            self._send(data, t_ns)
        except Exception as err:  # the scene is for the eye: the run goes on without it
            self.failed = True
            logger.warning("the 3D scene (%s) failed and is off for this run: %s", SCENE_TOPIC, err)
            return
        self.updates += 1


def attach_scene(
    recorder: Any, geometry: RigGeometry, rate_hz: float = DEFAULT_RATE_HZ
) -> SceneDrawer:
    """Draw ``/rig/scene`` into ``recorder`` (a :class:`hil.runlog.recording.McapRecorder`,
    before its first message) from the ``/feedback``, ``/command`` and ``/sim/truth`` it
    writes.

    Raises:
        ConfigError: a bad rate.
    """
    drawer = SceneDrawer(geometry, recorder.typed_channel(SCENE_TOPIC), rate_hz=rate_hz)
    recorder.observe("/feedback", drawer.feedback, drawer.feedback_gate)
    recorder.observe("/command", drawer.command, drawer.command_gate)
    recorder.observe("/sim/truth", drawer.truth, drawer.truth_gate)
    return drawer

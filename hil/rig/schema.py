"""The rig file's schema: every table, key, type and range, checked in one place.

:func:`validate` walks a parsed rig document (a TOML file, or one after ``--set``
overrides) against :data:`RIG_SCHEMA`: an unknown table or key is an error with a
``difflib`` "did you mean" hint, every value is checked for its type, for finiteness
and for its documented range, and then the keys that constrain each other are
checked together (:func:`_cross_checks`). The command-line values that ``hil run``
and ``hil sim`` share (``--duration``, ``--initial-angle``, ``--seed``, ``--eta``,
``--pulse``) have their ranges here too (:data:`OPTION_SPECS`), so the two commands
check them alike.

Why these bounds (docs/rig-file.md has the table, :func:`range_table_markdown`):
they are wide enough for any real rig of this family and narrow enough that the
simulated rig, the LQR design and the card's wire format stay numerically sound.
``u_max_mps2`` stays inside the Command's signed 32-bit setpoint in µm/s²
(±2147.48 m/s²); ``theta_max_rad`` <= pi/2 (past horizontal a pendulum is down,
not balancing); ``rk4_hz`` <= 100 kHz (beyond it a run takes hours per simulated
second); times are at most a day; seeds are numpy's 0..2**32-1.

Errors are :class:`RigFileError` (a :class:`~hil.errors.ConfigError`, exit code 2)
with one line naming the table and the key.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

from hil.errors import ConfigError

__all__ = [
    "DAY_S",
    "OPTION_SPECS",
    "RIG_SCHEMA",
    "Choice",
    "Num",
    "RigFileError",
    "Table",
    "check_option",
    "check_pulse",
    "default",
    "range_table_markdown",
    "spec_at",
    "suggest",
    "validate",
]

INT32_MIN: Final = -(2**31)
INT32_MAX: Final = 2**31 - 1
DAY_S: Final = 86400.0
#: The Command carries the setpoint as int32 µm/s² (PROTOCOL.md §3.6): ±2147.48 m/s².
U_WIRE_MAX_MPS2: Final = 2147.0
RK4_HZ_MAX: Final = 100_000.0
MAX_ITEMS: Final = 100  # pulses, faults: a bound on every size
MAX_TEXT: Final = 200


class RigFileError(ConfigError):
    """A rig-file value, or a combination of values, is invalid.

    Attributes:
        where: the table and key as the file spells them, e.g. ``[safety] max_step_m``.
        problem: what is wrong, e.g. ``must be a finite number, got nan``.
        paths: the dotted paths involved (``("safety", "max_step_m")``), for ``--set``.
    """

    def __init__(
        self, source: str, where: str, problem: str, paths: Sequence[tuple[Any, ...]]
    ) -> None:
        self.source = source
        self.where = where
        self.problem = problem
        self.paths = tuple(tuple(p) for p in paths)
        super().__init__(self.text(source))

    def text(self, prefix: str) -> str:
        """The one-line message with ``prefix`` (a file name, ``--set PATH``) first."""
        body = f"{self.where} {self.problem}" if self.where else self.problem
        return f"{prefix}: {body}"


# --- specifications -------------------------------------------------------------------


def _fmt(x: float) -> str:
    if isinstance(x, int) and not isinstance(x, bool):
        return str(x)
    return f"{x:.10g}"


def _show(value: Any) -> str:
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list | tuple):
        return "an array"
    if isinstance(value, float):
        return _fmt(value)
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass(frozen=True)
class Num:
    """A number in ``[lo, hi]`` (ends open where asked), finite, of ``unit``.

    ``integer``: an integer (TOML ``2``, not ``2.0``). ``default``: the value when the
    key is absent (None: the key is required, unless ``required`` is False).
    """

    lo: float
    hi: float
    unit: str = ""
    integer: bool = False
    lo_open: bool = False
    hi_open: bool = False
    default: float | None = None
    required: bool = True
    range_text: str = ""  # how the range reads when its ends are irrational (pi/2)
    doc: str = ""

    def __post_init__(self) -> None:
        if self.default is not None:
            object.__setattr__(self, "required", False)

    def bounds(self) -> str:
        """The range as text, e.g. ``(0, 1] m``."""
        text = self.range_text or (
            f"{'(' if self.lo_open else '['}{_fmt(self.lo)}, "
            f"{_fmt(self.hi)}{')' if self.hi_open else ']'}"
        )
        return f"{text} {self.unit}".rstrip()

    def kind(self) -> str:
        """``integer`` or ``number``."""
        return "integer" if self.integer else "number"

    def problem(self, value: Any) -> str | None:
        """What is wrong with ``value`` (None: nothing)."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            return f"must be {'an integer' if self.integer else 'a number'}, got {_show(value)}"
        if self.integer and not isinstance(value, int):
            return f"must be an integer, got {_show(value)}"
        if not math.isfinite(value):
            return f"must be a finite number, got {_show(value)}"
        low = value <= self.lo if self.lo_open else value < self.lo
        high = value >= self.hi if self.hi_open else value > self.hi
        if low or high:
            return f"must be in {self.bounds()}, got {_show(value)}"
        return None


@dataclass(frozen=True)
class Choice:
    """One of ``options`` (strings)."""

    options: tuple[str, ...]
    default: str | None = None
    required: bool = True
    doc: str = ""

    def __post_init__(self) -> None:
        if self.default is not None:
            object.__setattr__(self, "required", False)

    def bounds(self) -> str:
        """The options as text."""
        return " \\| ".join(f'`"{o}"`' for o in self.options)

    def problem(self, value: Any) -> str | None:
        """What is wrong with ``value`` (None: nothing)."""
        if value in self.options:
            return None
        hint = suggest(value, self.options) if isinstance(value, str) else ""
        return f"must be one of {', '.join(map(repr, self.options))}, got {_show(value)}{hint}"


@dataclass(frozen=True)
class Text:
    """A string of at most :data:`MAX_TEXT` characters."""

    required: bool = True
    default: str | None = None
    doc: str = ""

    def bounds(self) -> str:
        """The constraint as text."""
        return f"string, <= {MAX_TEXT} characters"

    def problem(self, value: Any) -> str | None:
        """What is wrong with ``value`` (None: nothing)."""
        if not isinstance(value, str):
            return f"must be a string, got {_show(value)}"
        if len(value) > MAX_TEXT:
            return f"must be at most {MAX_TEXT} characters, got {len(value)}"
        return None


@dataclass(frozen=True)
class NodeSet:
    """PIDNNC hidden nodes: a non-empty string of ``I``, ``P``, ``D`` (``"PD"``) or an
    array of them, each at most once."""

    required: bool = False
    default: str | None = None
    doc: str = ""

    def bounds(self) -> str:
        """The constraint as text."""
        return '`"I"`, `"P"`, `"D"` or any combination (`"PD"`, `["P", "D"]`)'

    def problem(self, value: Any) -> str | None:
        """What is wrong with ``value`` (None: nothing)."""
        if isinstance(value, str):
            items = list(value.upper())
        elif isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
            items = [v.upper() for v in value]
        else:
            return f"must be a string like 'PD' or an array of 'I', 'P', 'D', got {_show(value)}"
        if (
            not items
            or any(v not in ("I", "P", "D") for v in items)
            or len(set(items)) < len(items)
        ):
            return f"must name each of I, P, D at most once (and one at least), got {_show(value)}"
        return None


Leaf = Num | Choice | Text | NodeSet


@dataclass(frozen=True)
class Array:
    """An array of ``item`` values, ``min_len`` to ``max_len`` long (the exact length,
    where other keys fix it, is a cross-check)."""

    item: Num
    min_len: int = 1
    max_len: int = 16
    required: bool = True
    length_text: str = ""
    doc: str = ""

    def bounds(self) -> str:
        """The constraint as text."""
        return f"{self.length_text or 'array'} of {self.item.kind()}s in {self.item.bounds()}"


@dataclass(frozen=True)
class Table:
    """A TOML table with exactly these ``keys`` (none other)."""

    keys: Mapping[str, Spec]
    required: bool = True
    doc: str = ""


@dataclass(frozen=True)
class Tables:
    """An array of tables (``[[name]]``), each a ``table``; a single table is taken as an
    array of one where ``single_ok``."""

    table: Table | None  # None: any keys (checked by the owner of the tables)
    min_len: int = 0
    max_len: int = MAX_ITEMS
    required: bool = True
    single_ok: bool = False
    doc: str = ""


Spec = Leaf | Array | Table | Tables


# --- the schema -------------------------------------------------------------------------

_LINK = Table(
    {
        "mass_kg": Num(0.001, 100.0, "kg", doc="link mass"),
        "length_m": Num(0.01, 10.0, "m", doc="pivot to the next pivot (or the tip)"),
        "com_m": Num(0.001, 10.0, "m", doc="pivot to the centre of mass, <= `length_m`"),
        "inertia_kgm2": Num(0.0, 100.0, "kg m^2", doc="moment of inertia about the COM"),
        "joint_viscous_Nms_per_rad": Num(
            0.0, 100.0, "N m s/rad", default=0.0, doc="viscous friction of the lower joint"
        ),
    }
)


def _plant(required: bool) -> Table:
    return Table(
        {
            "cart_mass_kg": Num(0.01, 100.0, "kg", doc="cart mass M"),
            "cart_viscous_Ns_per_m": Num(
                0.0, 1000.0, "N s/m", default=0.0, doc="viscous cart friction"
            ),
            "cart_coulomb_N": Num(0.0, 1000.0, "N", default=0.0, doc="Coulomb cart friction"),
            "gravity_mps2": Num(0.1, 30.0, "m/s^2", default=9.81, doc="g"),
            "track_tilt_rad": Num(-0.2, 0.2, "rad", default=0.0, doc="track inclination"),
            "links": Tables(_LINK, 1, 2, doc="one table per link (1 single, 2 double)"),
        },
        required=required,
    )


RIG_SCHEMA: Final = Table(
    {
        "rig": Table(
            {
                "name": Text(required=False, doc="rig name (default: the file's stem)"),
                "kind": Choice(("single", "double"), doc="number of links"),
                "period_s": Num(0.0005, 0.1, "s", doc="control period T"),
                "node_id": Num(1, 15, integer=True, default=1, doc="the card's CAN node id"),
            }
        ),
        "plant": _plant(required=True),
        "model": _plant(required=False),
        "servo": Table(
            {
                "bandwidth_hz": Num(0.1, 10000.0, "Hz", doc="acceleration lag corner"),
                "accel_max_mps2": Num(0.01, 1000.0, "m/s^2", doc="setpoint clamp"),
                "vel_max_mps": Num(0.001, 100.0, "m/s", doc="velocity reference clamp"),
                "velocity_gain_Ns_per_m": Num(0.0, 1.0e5, "N s/m", doc="velocity gain K_v"),
                "force_max_N": Num(0.01, 1.0e5, "N", doc="drive force saturation"),
            }
        ),
        "rail": Table(
            {
                "stop_m": Num(0.0, 100.0, "m", lo_open=True, doc="hard end stops"),
                "limit_switch_m": Num(0.0, 100.0, "m", lo_open=True, doc="limit switches"),
                "soft_limit_m": Num(0.0, 100.0, "m", lo_open=True, doc="host soft limit"),
            }
        ),
        "encoders": Tables(
            Table(
                {
                    "name": Text(required=False, doc="signal name (default axis<i>)"),
                    "unit": Choice(("m", "rad"), doc="axis 0 `m`, the others `rad`"),
                    "counts_per_unit": Num(1.0, 1.0e9, "counts/unit", doc="counts per m/rad"),
                    "zero_count": Num(
                        INT32_MIN, INT32_MAX, "counts", integer=True, default=0, doc="zero"
                    ),
                }
            ),
            1,
            4,
            doc="one per output: x and one angle per link",
        ),
        "sim": Table(
            {
                "rk4_hz": Num(
                    1000.0, RK4_HZ_MAX, "Hz", default=1000.0, doc="a whole multiple of 1/period_s"
                ),
                "encoder_noise_counts": Num(
                    0.0, 1.0e6, "counts", default=0.0, doc="encoder noise standard deviation"
                ),
                # the sim wraps its counts to 32 bits, so any offset is sound; +-2**53 keeps
                # it exact as a float (a sweep may draw it from a float distribution)
                "encoder_offset_counts": Array(
                    Num(-(2**53), 2**53, "counts", integer=True),
                    1,
                    4,
                    required=False,
                    length_text="one per `[[encoders]]`",
                    doc="the sim encoders' zero error (counts wrap at 32 bits)",
                ),
            },
            required=False,
        ),
        "lqr": Table(
            {
                "q_diag": Array(
                    Num(0.0, 1.0e9),
                    1,
                    6,
                    length_text="one per state (4 single, 6 double)",
                    doc="diagonal of Q",
                ),
                "r": Num(1.0e-6, 1.0e6, doc="R, (m/s^2)^-2"),
            }
        ),
        "safety": Table(
            {
                "theta_max_rad": Num(
                    0.0,
                    math.pi / 2,
                    "rad",
                    lo_open=True,
                    range_text="(0, pi/2]",
                    doc="fallen beyond |theta|",
                ),
                "u_max_mps2": Num(
                    0.0, U_WIRE_MAX_MPS2, "m/s^2", lo_open=True, doc="command clamp (wire range)"
                ),
                "saturation_trip_s": Num(0.0, 60.0, "s", lo_open=True, doc="saturation trip"),
                # bounded by the card watchdog (a cross-check), not by a range of its own
                "feedback_timeout_periods": Num(
                    1,
                    INT32_MAX,
                    "periods",
                    integer=True,
                    default=2,
                    range_text=">= 1, and times `period_s` < `watchdog_ms`",
                    doc="missing feedback sets in a row that trip",
                ),
                "watchdog_ms": Num(10, 60_000, "ms", integer=True, default=50, doc="card watchdog"),
                "stop_ramp_s": Num(0.0, 10.0, "s", default=0.3, doc="controlled stop, at most"),
                "max_step_m": Num(
                    0.0, 1.0, "m", lo_open=True, default=0.02, doc="glitch: cart step a period"
                ),
                "max_step_rad": Num(
                    0.0,
                    math.pi,
                    "rad",
                    lo_open=True,
                    hi_open=True,
                    default=0.2,
                    range_text="(0, pi)",
                    doc="glitch: angle step a period",
                ),
            }
        ),
        "pidnnc": Table(
            {
                "nodes": NodeSet(default="PD", doc="active hidden nodes"),
                "eta_mode": Choice(("fixed", "adaptive"), default="fixed", doc="learning rate"),
                "eta": Num(-1.0e6, 1.0e6, default=0.0, doc="fixed learning rate"),
                "eta_max": Num(0.0, 1.0e6, lo_open=True, required=False, doc="adaptive cap"),
                "adaptive_fraction": Num(
                    0.0, 1.0, lo_open=True, default=0.5, doc="of the Theorem-1 bound"
                ),
                "weight_clamp": Num(0.0, 1.0e12, lo_open=True, default=1.0e5, doc="|w| bound"),
                "w_eps": Num(0.0, 1.0, default=1.0e-9, doc="Theorem 1: weights left out"),
                "history_init": Choice(
                    ("first-sample", "paper"),
                    default="paper",
                    doc="u(-1), e(-1), w3(-1), y(-1): the paper's zeros, or bumpless "
                    "(the presets: `first-sample`)",
                ),
            },
            required=False,
        ),
        "disturbance": Table(
            {
                "pulse": Tables(
                    Table(
                        {
                            "t_start_s": Num(0.0, DAY_S, "s", doc="start, simulation time"),
                            "width_s": Num(0.0, DAY_S, "s", lo_open=True, doc="duration"),
                            "force_N": Num(-1000.0, 1000.0, "N", doc="horizontal force"),
                            "target": Choice(("cart", "pole"), default="cart", doc="where"),
                        }
                    ),
                    0,
                    MAX_ITEMS,
                    required=False,
                    single_ok=True,
                    doc="force pulses on the simulated rig",
                )
            },
            required=False,
        ),
        "fault": Tables(
            None,
            0,
            MAX_ITEMS,
            required=False,
            single_ok=True,
            # Their kinds and keys belong to the simulated card (sim_backend.faults), which
            # checks them when hil run --backend vcan or hil sim builds it (exit 2 as well).
            doc="lab faults of the simulated card (docs/fault-policy.md)",
        ),
    }
)
"""The whole rig file. docs/rig-file.md has it as tables (:func:`range_table_markdown`)."""

#: The command-line values ``hil run`` and ``hil sim`` share, by option name.
OPTION_SPECS: Final[Mapping[str, Num]] = {
    "--duration": Num(0.0, DAY_S, "s", lo_open=True, doc="run length"),
    "--initial-angle": Num(
        -math.pi, math.pi, "rad", range_text="[-pi, pi]", doc="initial angle of every link"
    ),
    "--seed": Num(0, 2**32 - 1, integer=True, doc="encoder-noise seed (numpy)"),
    "--eta": Num(-1.0e6, 1.0e6, doc="PIDNNC fixed learning rate, as [pidnnc] eta"),
}


def spec_at(path: Sequence[str]) -> Spec | None:
    """The schema of a dotted path (``["safety", "u_max_mps2"]``), None if unknown."""
    node: Spec | None = RIG_SCHEMA
    for part in path:
        if isinstance(node, Tables):
            node = node.table
        if not isinstance(node, Table) or part not in node.keys:
            return None
        node = node.keys[part]
    return node


def default(table: str, key: str) -> Any:
    """The documented default of ``[table] key`` (None: none, the key is required).

    Raises:
        KeyError: no such key in the schema.
    """
    spec = spec_at([*table.split("."), key])
    if spec is None:
        raise KeyError(f"{table}.{key}")
    return getattr(spec, "default", None)


def check_option(name: str, value: Any) -> Any:
    """Check a command-line value against :data:`OPTION_SPECS`; returns it.

    Raises:
        ConfigError: out of range, not finite, wrong type (one line naming the option).
    """
    problem = OPTION_SPECS[name].problem(value)
    if problem is not None:
        raise ConfigError(f"{name} {problem}")
    return value


def check_pulse(pulse: Mapping[str, Any], label: str) -> None:
    """Check one ``[[disturbance.pulse]]`` table (e.g. from ``--pulse``).

    Raises:
        RigFileError: an unknown or missing key, or a bad value; ``label`` comes first.
    """
    spec = spec_at(["disturbance", "pulse"])
    assert isinstance(spec, Tables) and spec.table is not None
    _Walker(label)._table(spec.table, pulse, "", ("disturbance", "pulse", 0), "disturbance.pulse")


def suggest(name: str, candidates: Iterable[str], fmt: str = "'{}'") -> str:
    """`` (did you mean 'x'?)`` for the candidate closest to ``name``, or ``""``."""
    close = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean {fmt.format(close[0])}?)" if close else ""


# --- the walk -----------------------------------------------------------------------------


def _all_keys() -> Iterator[tuple[str, str]]:
    """(table label, key) of every key in the schema."""

    def walk(spec: Spec, name: str, array: bool) -> Iterator[tuple[str, str]]:
        if isinstance(spec, Tables) and spec.table is not None:
            yield from walk(spec.table, name, True)
        elif isinstance(spec, Table):
            for key, sub in spec.keys.items():
                if isinstance(sub, Table | Tables):
                    yield from walk(sub, f"{name}.{key}" if name else key, False)
                elif name:
                    yield (f"[[{name}]]" if array else f"[{name}]", key)

    yield from walk(RIG_SCHEMA, "", False)


@dataclass
class _Walker:
    source: str
    errors: list[RigFileError] = field(default_factory=list)

    def fail(self, where: str, problem: str, *paths: tuple[Any, ...]) -> RigFileError:
        return RigFileError(self.source, where, problem, paths)

    def root(self, doc: Any) -> None:
        if not isinstance(doc, Mapping):
            raise self.fail("", f"a rig file must be a TOML table, got {_show(doc)}", ())
        for name, value in doc.items():
            if name in RIG_SCHEMA.keys:
                continue
            hint = suggest(name, RIG_SCHEMA.keys, "[{}]")
            if not hint:
                keys: dict[str, str] = {}
                for label, key in _all_keys():
                    keys.setdefault(key, label)
                close = difflib.get_close_matches(name, list(keys), n=1, cutoff=0.6)
                if close:
                    hint = f" (did you mean {close[0]!r} in {keys[close[0]]}?)"
            what = "table" if isinstance(value, Mapping | list) else "key"
            shown = f"[{name}]" if what == "table" else repr(name)
            raise self.fail("", f"unknown {what} {shown} at the top level{hint}", (name,))
        for name, spec in RIG_SCHEMA.keys.items():
            self._value(spec, doc.get(name), name, (name,), name, top=True, present=name in doc)

    def _value(
        self,
        spec: Spec,
        value: Any,
        where: str,
        path: tuple[Any, ...],
        tname: str,
        *,
        top: bool = False,
        present: bool = True,
    ) -> None:
        if not present:
            if spec.required:
                label = f"[[{tname}]]" if isinstance(spec, Tables) else f"[{tname}]"
                raise self.fail("", f"missing the table {label}", path)
            return
        if isinstance(spec, Table):
            self._table(spec, value, f"[{tname}]", path, tname)
        elif isinstance(spec, Tables):
            self._tables(spec, value, path, tname)
        elif isinstance(spec, Array):
            self._array(spec, value, where, path)
        else:
            problem = spec.problem(value)
            if problem is not None:
                raise self.fail(where, problem, path)

    def _table(
        self, spec: Table, value: Any, label: str, path: tuple[Any, ...], tname: str
    ) -> None:
        if not isinstance(value, Mapping):
            raise self.fail(label, f"must be a table, got {_show(value)}", path)
        for key in value:
            if key not in spec.keys:
                raise self.fail(
                    label, f"has no key {key!r}{suggest(str(key), spec.keys)}", (*path, key)
                )
        for key, sub in spec.keys.items():
            here = (*path, key)
            where = f"{label} {key}".strip()
            if key not in value:
                if isinstance(sub, Table | Tables):
                    self._value(sub, None, where, here, f"{tname}.{key}", present=False)
                elif sub.required:
                    raise self.fail(label, f"is missing the key {key!r}", here)
                continue
            if isinstance(sub, Table):
                self._table(sub, value[key], f"[{tname}.{key}]", here, f"{tname}.{key}")
            elif isinstance(sub, Tables):
                self._tables(sub, value[key], here, f"{tname}.{key}")
            else:
                self._value(sub, value[key], where, here, tname)

    def _tables(self, spec: Tables, value: Any, path: tuple[Any, ...], tname: str) -> None:
        label = f"[[{tname}]]"
        if spec.single_ok and isinstance(value, Mapping):
            value = [value]
        if not isinstance(value, list | tuple) or not all(isinstance(v, Mapping) for v in value):
            raise self.fail(label, f"must be an array of tables, got {_show(value)}", path)
        if not spec.min_len <= len(value) <= spec.max_len:
            raise self.fail(
                label,
                f"must have {spec.min_len} to {spec.max_len} tables, got {len(value)}",
                path,
            )
        for i, item in enumerate(value):
            item_label = f"{label} #{i}"
            if spec.table is not None:
                self._table(spec.table, item, item_label, (*path, i), tname)

    def _array(self, spec: Array, value: Any, where: str, path: tuple[Any, ...]) -> None:
        if not isinstance(value, list | tuple):
            raise self.fail(where, f"must be an array, got {_show(value)}", path)
        if not spec.min_len <= len(value) <= spec.max_len:
            raise self.fail(
                where,
                f"must have {spec.min_len} to {spec.max_len} entries, got {len(value)}",
                path,
            )
        for i, item in enumerate(value):
            problem = spec.item.problem(item)
            if problem is not None:
                raise self.fail(f"{where}[{i}]", problem, (*path, i))


def _cross_checks(doc: Mapping[str, Any], w: _Walker) -> None:
    """The keys that constrain each other (every single value is already in range)."""
    rig = doc["rig"]
    kind = rig["kind"]
    n_links = 1 if kind == "single" else 2
    n_out = 1 + n_links
    period_s = float(rig["period_s"])
    for tname in ("plant", "model"):
        if tname not in doc:
            continue
        links = doc[tname]["links"]
        links = [links] if isinstance(links, Mapping) else links
        if len(links) != n_links:
            raise w.fail(
                f"[[{tname}.links]]",
                f"must have {n_links} table(s) for [rig] kind = {kind!r}, got {len(links)}",
                (tname, "links"),
                ("rig", "kind"),
            )
        for i, link in enumerate(links):
            if link["com_m"] > link["length_m"]:
                raise w.fail(
                    f"[[{tname}.links]] #{i} com_m",
                    f"= {_fmt(link['com_m'])} m must not exceed length_m = "
                    f"{_fmt(link['length_m'])} m",
                    (tname, "links", i, "com_m"),
                    (tname, "links", i, "length_m"),
                )

    encoders = doc["encoders"]
    if len(encoders) != n_out:
        raise w.fail(
            "[[encoders]]",
            f"must have {n_out} tables for [rig] kind = {kind!r} (x and one angle per link), "
            f"got {len(encoders)}",
            ("encoders",),
            ("rig", "kind"),
        )
    names = [str(e.get("name", f"axis{i}")) for i, e in enumerate(encoders)]
    for i, e in enumerate(encoders):
        want = "m" if i == 0 else "rad"
        if e["unit"] != want:
            axis = "the cart (axis 0)" if i == 0 else f"an angle (axis {i})"
            raise w.fail(
                f"[[encoders]] #{i} unit",
                f"must be {want!r} for {axis}, got {e['unit']!r}",
                ("encoders", i, "unit"),
            )
        if names.index(names[i]) != i:
            raise w.fail(
                f"[[encoders]] #{i} name",
                f"{names[i]!r} is already the name of axis {names.index(names[i])}",
                ("encoders", i, "name"),
            )

    rail = doc["rail"]
    if not rail["soft_limit_m"] < rail["limit_switch_m"] < rail["stop_m"]:
        raise w.fail(
            "[rail]",
            "needs soft_limit_m < limit_switch_m < stop_m, got "
            f"{_fmt(rail['soft_limit_m'])} / {_fmt(rail['limit_switch_m'])} / "
            f"{_fmt(rail['stop_m'])}",
            ("rail", "soft_limit_m"),
            ("rail", "limit_switch_m"),
            ("rail", "stop_m"),
        )

    q_diag = doc["lqr"]["q_diag"]
    if len(q_diag) != 2 * n_out:
        raise w.fail(
            "[lqr] q_diag",
            f"must list {2 * n_out} numbers (one per state of a {kind} rig), got {len(q_diag)}",
            ("lqr", "q_diag"),
            ("rig", "kind"),
        )

    sim = doc.get("sim", {})
    offsets = sim.get("encoder_offset_counts")
    if offsets is not None and len(offsets) != len(encoders):
        raise w.fail(
            "[sim] encoder_offset_counts",
            f"must have one entry per [[encoders]] table ({len(encoders)}), got {len(offsets)}",
            ("sim", "encoder_offset_counts"),
        )
    rk4_hz = float(sim.get("rk4_hz", default("sim", "rk4_hz")))
    n_sub = rk4_hz * period_s
    if abs(n_sub - round(n_sub)) > 1e-9 * max(1.0, n_sub):
        raise w.fail(
            "[sim] rk4_hz",
            f"= {_fmt(rk4_hz)} Hz times [rig] period_s = {_fmt(period_s)} s must be a whole "
            f"number of sub-steps, got {_fmt(n_sub)}",
            ("sim", "rk4_hz"),
            ("rig", "period_s"),
        )

    # Fixed-step RK4 is stable for real eigenvalues up to ~2.78 per sub-step; the sim
    # refuses more than 2 for its stiffest cart mode (sim_backend.physics.CartPendulum).
    from sim_backend.physics import COULOMB_SMOOTHING_MPS

    plant, servo = doc["plant"], doc["servo"]
    stiff_per_s = (
        plant.get("cart_coulomb_N", default("plant", "cart_coulomb_N")) / COULOMB_SMOOTHING_MPS
        + plant.get("cart_viscous_Ns_per_m", default("plant", "cart_viscous_Ns_per_m"))
        + servo["velocity_gain_Ns_per_m"]
    ) / plant["cart_mass_kg"]
    if stiff_per_s / rk4_hz > 2.0:
        raise w.fail(
            "[sim] rk4_hz",
            f"= {_fmt(rk4_hz)} Hz is too coarse for the cart: (cart_coulomb_N / "
            f"{_fmt(COULOMB_SMOOTHING_MPS)} m/s + cart_viscous_Ns_per_m + [servo] "
            f"velocity_gain_Ns_per_m) / [plant] cart_mass_kg = {stiff_per_s:.0f} 1/s needs "
            f"rk4_hz >= {_fmt(math.ceil(stiff_per_s / 2.0))} Hz",
            ("sim", "rk4_hz"),
            ("plant", "cart_mass_kg"),
            ("plant", "cart_coulomb_N"),
            ("plant", "cart_viscous_Ns_per_m"),
            ("servo", "velocity_gain_Ns_per_m"),
        )

    _rk4_stiffness_check(doc, w, rk4_hz)

    safety = doc["safety"]
    periods = safety.get("feedback_timeout_periods", default("safety", "feedback_timeout_periods"))
    watchdog_ms = safety.get("watchdog_ms", default("safety", "watchdog_ms"))
    blind_ms = periods * period_s * 1000.0
    # The host holds its last command while feedback is missing, and those Commands feed
    # the card's watchdog: the host's own timeout must come first, or nothing bounds it.
    if not blind_ms < watchdog_ms:
        raise w.fail(
            "[safety]",
            f"feedback_timeout_periods = {periods} times [rig] period_s = {_fmt(period_s)} s = "
            f"{_fmt(blind_ms)} ms without feedback must be shorter than the card watchdog, "
            f"[safety] watchdog_ms = {watchdog_ms} ms",
            ("safety", "feedback_timeout_periods"),
            ("safety", "watchdog_ms"),
            ("rig", "period_s"),
        )


def _rk4_stiffness_check(doc: Mapping[str, Any], w: _Walker, rk4_hz: float) -> None:
    """The simulated rig must be numerically sound at its RK4 step: every eigenvalue of
    its dynamics (the drive's velocity loop closed, linearised at rest at a few link
    angles) within the 2 / h that the sim allows its cart mode. Tiny inertias with
    joint friction, say, make a mode too fast for the step, and the sim then blows up to
    NaN counts in the middle of a run."""
    import numpy as np

    from sim_backend.params import SimParams
    from sim_backend.physics import CartPendulum

    try:
        params = SimParams.from_dict(doc)
        phys = CartPendulum(params.plant, params.servo, params.rail, params.encoders, rk4_hz)
    except ValueError as err:  # every value passed the schema; the sim disagrees
        raise w.fail("", str(err), ("plant",), ("servo",), ("sim",)) from None
    n_links = params.plant.n_links
    kv = params.servo.velocity_gain_Ns_per_m
    grid = (0.0, math.pi / 2, math.pi)
    configs = [(a,) for a in grid] if n_links == 1 else [(a, b) for a in grid for b in grid]
    worst = 0.0
    for angles in configs:
        s0 = np.zeros(2 + 2 * n_links)
        s0[2::2] = angles

        def rate(s: Any) -> Any:
            return np.asarray(phys.force_derivative(s, -kv * s[1]))

        jac = np.empty((s0.size, s0.size))
        for i in range(s0.size):
            step = np.zeros(s0.size)
            step[i] = 1e-7
            jac[:, i] = (rate(s0 + step) - rate(s0 - step)) / 2e-7
        worst = max(worst, float(np.max(np.abs(np.linalg.eigvals(jac)))))
    if not worst / rk4_hz <= 2.0:
        raise w.fail(
            "[sim] rk4_hz",
            f"= {_fmt(rk4_hz)} Hz is too coarse for this rig: its fastest mode, from the "
            f"[plant] masses, inertias and frictions and [servo] velocity_gain_Ns_per_m, is "
            f"{worst:.0f} 1/s and needs rk4_hz >= {_fmt(math.ceil(worst / 2.0))} Hz",
            ("sim", "rk4_hz"),
            ("plant",),
            ("servo", "velocity_gain_Ns_per_m"),
        )


def validate(doc: Any, source: str) -> None:
    """Check a parsed rig document against :data:`RIG_SCHEMA` and the cross-checks.

    Raises:
        RigFileError: the first problem found, one line naming ``source``, the table
            and the key (with a "did you mean" hint for an unknown name).
    """
    w = _Walker(source)
    w.root(doc)
    _cross_checks(doc, w)


# --- documentation ------------------------------------------------------------------------


def range_table_markdown() -> str:
    """Every key of the rig file with its type, range and default, as a markdown table
    (docs/rig-file.md carries it; a test keeps the two equal)."""
    rows = ["| key | type | range | default | meaning |", "|---|---|---|---|---|"]

    def leaf(sub: Spec, label: str) -> None:
        if isinstance(sub, Num):
            kind = sub.kind()
        elif isinstance(sub, Array):
            kind = "array"
        else:
            kind = "string"
        assert not isinstance(sub, Table | Tables)
        dflt = getattr(sub, "default", None)
        if dflt is not None:
            dflt_text = f"`{_fmt(dflt) if isinstance(dflt, int | float) else dflt}`"
        else:
            dflt_text = "required" if sub.required else "none"
        rows.append(f"| `{label}` | {kind} | {sub.bounds()} | {dflt_text} | {sub.doc} |")

    def table(spec: Table, name: str, label: str) -> None:
        for key, sub in spec.keys.items():
            full = f"{name}.{key}" if name else key
            if isinstance(sub, Table):
                table(sub, full, f"[{full}]")
            elif isinstance(sub, Tables):
                if sub.table is None:
                    sim = "checked by the sim"
                    rows.append(f"| `[[{full}]]` | tables | {sim} | none | {sub.doc} |")
                else:
                    table(sub.table, full, f"[[{full}]]")
            else:
                leaf(sub, f"{label} {key}")

    table(RIG_SCHEMA, "", "")
    return "\n".join(rows) + "\n"

"""The building blocks of the rig file's schema: one class a kind of value or table.

:class:`Num`, :class:`Choice`, :class:`Text`, :class:`NodeSet` and :class:`Array` check one
value (type, finiteness, range) and describe it for docs/rig-file.md; :class:`Table` and
:class:`Tables` hold the keys of a table or an array of tables. :mod:`hil.rig.schema`
builds the rig file's schema from them and :mod:`hil.rig.validate` walks a document with it.
Errors are :class:`RigFileError` (a :class:`~hil.errors.ConfigError`, exit code 2).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

from hil.errors import ConfigError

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
    default: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.default is not None:
            object.__setattr__(self, "required", False)

    def bounds(self) -> str:
        """The constraint as text."""
        return f"{self.length_text or 'array'} of {self.item.kind()}s in {self.item.bounds()}"


@dataclass(frozen=True)
class Table:
    """A TOML table with exactly these ``keys`` (none other); with ``open_tables``, also
    sub-tables of any name, each checked by its owner (``[controller.<name>]``: the
    controller's declared settings, :func:`hil.rig.validate.check_settings`)."""

    keys: Mapping[str, Spec]
    required: bool = True
    doc: str = ""
    open_tables: bool = False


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


def suggest(name: str, candidates: Iterable[str], fmt: str = "'{}'") -> str:
    """`` (did you mean 'x'?)`` for the candidate closest to ``name``, or ``""``."""
    import difflib  # only for a bad name: every run's start-up would pay for its import

    close = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean {fmt.format(close[0])}?)" if close else ""

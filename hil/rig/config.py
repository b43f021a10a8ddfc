"""Rig configuration: TOML rig files loaded into frozen dataclasses.

The schema is documented in ``docs/rig-file.md`` and checked, every table, key and
value, by :mod:`hil.rig.schema`. Presets ship in ``hil/rig/rigs/`` and are selected by
name (``--rig single``); any other value is a path to a TOML file. ``--set
TABLE.KEY=VALUE`` overrides go through :func:`with_assignments`, validated like a file.
"""

from __future__ import annotations

import copy
import functools
import logging
import pkgutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal, TypeVar

from hil.errors import ConfigError
from hil.rig import doc_store, schema, specs, validate

log = logging.getLogger(__name__)

RigKind = Literal["single", "double"]
_T = TypeVar("_T")
PRESETS = ("single", "double")


@dataclass(frozen=True)
class EncoderAxis:
    """One card axis as the host sees it (``[[encoders]]``).

    Attributes:
        name: signal name (``x``, ``theta``, ``theta1`` ...).
        unit: ``"m"`` or ``"rad"``.
        counts_per_unit: encoder counts per metre or per radian.
        zero_count: the count that reads as 0 (host calibration).
    """

    name: str
    unit: Literal["m", "rad"]
    counts_per_unit: float
    zero_count: int = 0


@dataclass(frozen=True)
class RailConfig:
    """Track geometry (``[rail]``), metres from the centre."""

    stop_m: float
    limit_switch_m: float
    soft_limit_m: float


@dataclass(frozen=True)
class SafetyConfig:
    """Host-side safety limits (``[safety]``)."""

    theta_max_rad: float
    u_max_mps2: float
    saturation_trip_s: float
    feedback_timeout_periods: int
    watchdog_ms: int
    stop_ramp_s: float = 0.3
    max_step_m: float = 0.02
    max_step_rad: float = 0.2
    #: loop health (:mod:`hil.control.loop_health`)
    late_limit_us: float = 2500.0
    late_cycles_in_a_row: int = 10
    late_share_max: float = 0.2
    late_window_s: float = 1.0
    interval_slack_periods: float = 0.7


@dataclass(frozen=True)
class LqrConfig:
    """LQR weights (``[lqr]``): diagonal of Q (paper state ordering) and R."""

    q_diag: tuple[float, ...]
    r: float


@dataclass(frozen=True)
class RigConfig:
    """A whole rig file.

    ``tables`` keeps the raw TOML tables (read-only) for the parts owned by
    other packages: ``plant``/``model`` (physics and design parameters),
    ``servo``, ``sim``, ``pidnnc``, ``disturbance``.
    """

    name: str
    kind: RigKind
    period_s: float
    node_id: int
    encoders: tuple[EncoderAxis, ...]
    rail: RailConfig
    safety: SafetyConfig
    lqr: LqrConfig
    tables: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    source: str = ""

    @property
    def n_links(self) -> int:
        """Number of pendulum links (1 or 2)."""
        return 1 if self.kind == "single" else 2

    @property
    def n_outputs(self) -> int:
        """Number of measured outputs s (x plus one angle per link)."""
        return 1 + self.n_links

    @property
    def n_states(self) -> int:
        """Number of states in the paper ordering."""
        return 2 * self.n_outputs

    @property
    def output_names(self) -> tuple[str, ...]:
        """Names of the measured outputs, in order."""
        return tuple(e.name for e in self.encoders[: self.n_outputs])

    def derived(self, name: str, make: Callable[[RigConfig], _T]) -> _T:
        """``make(self)``, made at the first call for ``name`` and kept with this rig.

        For a value that depends on the rig alone (a RigConfig never changes) and that
        its users do not change (immutable: the sim's frozen parameters, the designed
        gains, a JSON text): a rig loaded once per process (:func:`load_rig`) so gets it
        made once, not every run. What ``make`` raises is not kept. A copy made by
        ``dataclasses.replace`` starts without the kept values.

        Raises:
            Exception: what ``make`` raises.
        """
        key = "_derived:" + name
        kept = self.__dict__  # beside the fields: no part of eq, hash or repr
        if key in kept:
            value: _T = kept[key]
            return value
        value = make(self)
        kept[key] = value
        return value

    def table(self, name: str) -> dict[str, Any]:
        """A plain (mutable) copy of a raw TOML table by name ({} when absent)."""
        value = self.tables.get(name, {})
        return _plain(value) if isinstance(value, Mapping) else {}

    def design_table(self) -> dict[str, Any]:
        """The nominal parameters for the controller design: ``[model]``,
        falling back to ``[plant]`` when the file has no ``[model]``
        (:func:`with_assignments` keeps the nominal ``[plant]`` as ``[model]``
        when it changes ``[plant]``)."""
        model = self.table("model")
        return model if model else self.table("plant")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form, for the run's MCAP metadata."""
        return {
            "name": self.name,
            "kind": self.kind,
            "period_s": self.period_s,
            "node_id": self.node_id,
            "source": self.source,
            "tables": _plain(self.tables),
        }


def _plain(value: Any) -> Any:
    # A rig's tables are read-only mappings, tuples and TOML's scalars (_freeze): those
    # types are tried first, without the ABC's isinstance (a run copies ~16 tables).
    kind = type(value)
    if kind is MappingProxyType or kind is dict:
        return {str(k): _plain(v) for k, v in value.items()}
    if kind is tuple or kind is list:
        return [_plain(v) for v in value]
    if kind is str or kind is float or kind is int or kind is bool:
        return value
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _freeze(value: Any) -> Any:
    if isinstance(value, Mapping):
        return MappingProxyType({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def _opt(table: Mapping[str, Any], tname: str, key: str) -> Any:
    """``table[key]``, else the schema's documented default."""
    return table[key] if key in table else schema.default(tname, key)


def parse_rig(doc: Mapping[str, Any], source: str = "<string>") -> RigConfig:
    """Build a :class:`RigConfig` from a parsed TOML document, after checking it against
    the schema (:func:`hil.rig.validate.validate`: every table, key, type and range).

    Raises:
        ConfigError: an unknown table or key, a missing key or a bad value (a
            :class:`~hil.rig.specs.RigFileError`, one line naming the file, the table
            and the key).
    """
    validate.validate(doc, source)
    rig = doc["rig"]
    kind: RigKind = rig["kind"]
    encoders = tuple(
        EncoderAxis(
            name=str(e.get("name", f"axis{i}")),
            unit=e["unit"],
            counts_per_unit=float(e["counts_per_unit"]),
            zero_count=_opt(e, "encoders", "zero_count"),
        )
        for i, e in enumerate(doc["encoders"])
    )
    r = doc["rail"]
    rail = RailConfig(
        stop_m=float(r["stop_m"]),
        limit_switch_m=float(r["limit_switch_m"]),
        soft_limit_m=float(r["soft_limit_m"]),
    )
    s = doc["safety"]
    safety = SafetyConfig(
        theta_max_rad=float(s["theta_max_rad"]),
        u_max_mps2=float(s["u_max_mps2"]),
        saturation_trip_s=float(s["saturation_trip_s"]),
        feedback_timeout_periods=_opt(s, "safety", "feedback_timeout_periods"),
        watchdog_ms=_opt(s, "safety", "watchdog_ms"),
        stop_ramp_s=float(_opt(s, "safety", "stop_ramp_s")),
        max_step_m=float(_opt(s, "safety", "max_step_m")),
        max_step_rad=float(_opt(s, "safety", "max_step_rad")),
        late_limit_us=float(_opt(s, "safety", "late_limit_us")),
        late_cycles_in_a_row=int(_opt(s, "safety", "late_cycles_in_a_row")),
        late_share_max=float(_opt(s, "safety", "late_share_max")),
        late_window_s=float(_opt(s, "safety", "late_window_s")),
        interval_slack_periods=float(_opt(s, "safety", "interval_slack_periods")),
    )
    q = doc["lqr"]
    lqr = LqrConfig(q_diag=tuple(float(v) for v in q["q_diag"]), r=float(q["r"]))
    return RigConfig(
        name=str(rig.get("name", Path(source).stem)),
        kind=kind,
        period_s=float(rig["period_s"]),
        node_id=_opt(rig, "rig", "node_id"),
        encoders=encoders,
        rail=rail,
        safety=safety,
        lqr=lqr,
        tables=_freeze(dict(doc)),
        source=source,
    )


def _package_text(package: str, resource: str) -> str:
    """A data file of ``package`` as UTF-8 text, read through the package's loader
    (:func:`pkgutil.get_data`): importlib.resources would import tempfile and zipfile
    into every run's start-up.

    Raises:
        OSError: the file cannot be read.
    """
    raw = pkgutil.get_data(package, resource)
    if raw is None:
        raise OSError(f"the loader of {package} reads no data files")
    return raw.decode("utf-8")


def load_rig(name_or_path: str) -> RigConfig:
    """Load a preset by name (``single``, ``double``) or a rig TOML file by path.

    Raises:
        ConfigError: unknown preset, unreadable file, invalid TOML or values.
    """
    if name_or_path in PRESETS:
        text = _package_text("hil.rig", f"rigs/{name_or_path}.toml")
        source = f"preset:{name_or_path}"
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ConfigError(
                f"rig '{name_or_path}' is neither a preset ({', '.join(PRESETS)}) nor a file"
            )
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as err:
            raise ConfigError(f"cannot read rig file {path}: {err.strerror}") from err
        source = str(path)
    return _parsed(text, source)


@functools.lru_cache(maxsize=32)
def _parsed(text: str, source: str) -> RigConfig:
    """The rig of a file's text, parsed and validated (:func:`parse_rig`); kept for the
    process by the text and source, which are all it depends on. The same object is
    returned to every caller: a :class:`RigConfig` is immutable all the way down (frozen
    dataclasses, tuples, read-only mappings of TOML's immutable values), and what raises
    is not kept (a bad file is reported every time). A campaign's or a test's runs of
    one rig file so parse and check it once (~5 ms a run: tomllib and the validation's
    stiffness check); an edited file is new text, parsed afresh. The TOML document is
    tomllib's, kept on disk for the next process (:mod:`hil.rig.doc_store`).

    Raises:
        ConfigError: invalid TOML or values.
    """
    try:
        doc = doc_store.document(text)  # tomllib's, kept on disk for the next process
    except ValueError as err:  # tomllib.TOMLDecodeError, without importing tomllib here
        raise ConfigError(f"{source}: invalid TOML: {err}") from err
    return parse_rig(doc, source)


def with_table_overrides(rig: RigConfig, overrides: Mapping[str, Mapping[str, Any]]) -> RigConfig:
    """A copy of ``rig`` with keys of its raw tables replaced (CLI overrides of
    sim/disturbance settings). Nested ``{table: {key: value}}``; validated like a file.

    Raises:
        ConfigError: the result is invalid.
    """
    return with_assignments(
        rig, [(f"{t}.{k}", v) for t, values in overrides.items() for k, v in values.items()]
    )


def parse_assignment(text: str) -> tuple[str, Any]:
    """Parse ``TABLE.KEY=VALUE`` (``--set``); VALUE is read as a TOML value
    (number, bool, array, quoted string), or taken as a bare string.

    Raises:
        ConfigError: no ``=`` or an empty path.
    """
    path, sep, raw = text.partition("=")
    path = path.strip()
    if not sep or not path:
        raise ConfigError(f"--set expects TABLE.KEY=VALUE, got {text!r}")
    import tomllib  # only for --set: a run's rig file is read through doc_store

    try:
        value: Any = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def _touches(assigned: str, paths: tuple[tuple[Any, ...], ...]) -> bool:
    parts = tuple(assigned.split("."))
    for path in paths:
        p = tuple(str(v) for v in path)
        n = min(len(p), len(parts))
        if p[:n] == parts[:n]:
            return True
    return False


def with_assignments(rig: RigConfig, assignments: list[tuple[str, Any]]) -> RigConfig:
    """A copy of ``rig`` with dotted paths set, e.g. ``plant.cart_mass_kg`` or
    ``plant.links.0.mass_kg`` (integer parts index arrays). Missing tables are
    created; the result is validated like a file.

    Model mismatch: when the rig has no ``[model]`` and a path sets ``plant.*`` or
    ``model.*``, ``[model]`` is first made a copy of the rig's own (nominal)
    ``[plant]``. So ``plant.*`` changes the simulated rig only (the design keeps the
    nominal plant) and ``model.*`` the design only.

    Raises:
        ConfigError: a path runs through a value that is not a table or array,
            an index is out of range, or the result is invalid (the message starts
            with ``--set PATH`` when that assignment is to blame).
    """
    doc: dict[str, Any] = {k: _plain(v) for k, v in rig.tables.items()}
    if "model" not in doc and isinstance(doc.get("plant"), dict):
        if any(path.split(".", 1)[0] in ("plant", "model") for path, _ in assignments):
            doc["model"] = copy.deepcopy(doc["plant"])
    for path, value in assignments:
        parts = path.split(".")
        node: Any = doc
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            if isinstance(node, list):
                if not (part.isascii() and part.isdigit()) or int(part) >= len(node):
                    raise ConfigError(f"--set {path}: no element {part!r} in that array")
                if last:
                    node[int(part)] = value
                else:
                    node = node[int(part)]
            elif isinstance(node, dict):
                if last:
                    node[part] = value
                else:
                    node = node.setdefault(part, {})
            else:
                raise ConfigError(f"--set {path}: {'.'.join(parts[:i])} is not a table")
    try:
        return parse_rig(doc, rig.source)
    except specs.RigFileError as err:
        for path, _value in reversed(assignments):
            if _touches(path, err.paths):
                raise ConfigError(err.text(f"--set {path}")) from err
        raise


def dump_toml(doc: Mapping[str, Any]) -> str:
    """A TOML document of plain tables (e.g. ``RigConfig.to_dict()["tables"]``), by tomlkit
    (the rig-file editor's library: scalars first, then tables, in the document's order).

    Raises:
        ConfigError: a value TOML cannot hold (None, an object).
    """
    import tomlkit

    try:
        return tomlkit.dumps(_plain(doc))
    except (TypeError, ValueError) as err:  # tomlkit's ConvertError is both
        raise ConfigError(f"cannot write to TOML: {err}") from err

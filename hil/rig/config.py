"""Rig configuration: TOML rig files loaded into frozen dataclasses.

The schema is documented in ``docs/rig-file.md``. Presets ship in
``hil/rig/rigs/`` and are selected by name (``--rig single``); any other value is a
path to a TOML file. CLI flags override the file through
:func:`dataclasses.replace`.
"""

from __future__ import annotations

import logging
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from hil.errors import ConfigError

log = logging.getLogger(__name__)

RigKind = Literal["single", "double"]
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

    def table(self, name: str) -> dict[str, Any]:
        """A plain (mutable) copy of a raw TOML table by name ({} when absent)."""
        value = self.tables.get(name, {})
        return _plain(value) if isinstance(value, Mapping) else {}

    def design_table(self) -> dict[str, Any]:
        """The nominal parameters for the controller design: ``[model]``,
        falling back to ``[plant]`` when the file has no ``[model]``."""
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


def _num(table: Mapping[str, Any], key: str, where: str, *, positive: bool = True) -> float:
    try:
        value = table[key]
    except KeyError:
        raise ConfigError(f"{where}: missing key '{key}'") from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}.{key}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or (positive and value <= 0):
        raise ConfigError(f"{where}.{key}: must be a positive finite number, got {value!r}")
    return value


def _int(table: Mapping[str, Any], key: str, where: str, default: int | None = None) -> int:
    value = table.get(key, default)
    if value is None:
        raise ConfigError(f"{where}: missing key '{key}'")
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{where}.{key}: expected an integer, got {value!r}")
    return value


def _table(doc: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    value = doc.get(key)
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: missing table [{key}]")
    return value


def parse_rig(doc: Mapping[str, Any], source: str = "<string>") -> RigConfig:
    """Build a :class:`RigConfig` from a parsed TOML document.

    Raises:
        ConfigError: on a missing key or a bad value (one-line message naming
            the file and the key).
    """
    where = source
    rig = _table(doc, "rig", where)
    kind = rig.get("kind")
    if kind not in PRESETS:
        raise ConfigError(f"{where}: [rig].kind must be 'single' or 'double', got {kind!r}")
    period_s = _num(rig, "period_s", f"{where} [rig]")
    node_id = _int(rig, "node_id", f"{where} [rig]", default=1)
    if not 1 <= node_id <= 15:
        raise ConfigError(f"{where} [rig].node_id must be 1..15, got {node_id}")

    enc_list = doc.get("encoders")
    if not isinstance(enc_list, list) or not enc_list:
        raise ConfigError(f"{where}: missing [[encoders]] tables")
    encoders = []
    for i, e in enumerate(enc_list):
        w = f"{where} [[encoders]] #{i}"
        unit = e.get("unit")
        if unit not in ("m", "rad"):
            raise ConfigError(f"{w}.unit must be 'm' or 'rad', got {unit!r}")
        encoders.append(
            EncoderAxis(
                name=str(e.get("name", f"axis{i}")),
                unit=unit,
                counts_per_unit=_num(e, "counts_per_unit", w),
                zero_count=_int(e, "zero_count", w, default=0),
            )
        )
    n_outputs = 2 if kind == "single" else 3
    if len(encoders) < n_outputs:
        raise ConfigError(
            f"{where}: a {kind} rig needs {n_outputs} [[encoders]], got {len(encoders)}"
        )

    r = _table(doc, "rail", where)
    rail = RailConfig(
        stop_m=_num(r, "stop_m", f"{where} [rail]"),
        limit_switch_m=_num(r, "limit_switch_m", f"{where} [rail]"),
        soft_limit_m=_num(r, "soft_limit_m", f"{where} [rail]"),
    )
    if not rail.soft_limit_m < rail.limit_switch_m < rail.stop_m:
        raise ConfigError(f"{where} [rail]: need soft_limit_m < limit_switch_m < stop_m")

    s = _table(doc, "safety", where)
    w = f"{where} [safety]"
    safety = SafetyConfig(
        theta_max_rad=_num(s, "theta_max_rad", w),
        u_max_mps2=_num(s, "u_max_mps2", w),
        saturation_trip_s=_num(s, "saturation_trip_s", w),
        feedback_timeout_periods=_int(s, "feedback_timeout_periods", w, default=2),
        watchdog_ms=_int(s, "watchdog_ms", w, default=50),
        stop_ramp_s=float(s.get("stop_ramp_s", 0.3)),
        max_step_m=float(s.get("max_step_m", 0.02)),
        max_step_rad=float(s.get("max_step_rad", 0.2)),
    )
    if safety.feedback_timeout_periods < 1:
        raise ConfigError(f"{w}.feedback_timeout_periods must be >= 1")
    if not 10 <= safety.watchdog_ms <= 60000:
        raise ConfigError(f"{w}.watchdog_ms must be 10..60000")

    q = _table(doc, "lqr", where)
    q_diag = q.get("q_diag")
    if not isinstance(q_diag, list) or len(q_diag) != 2 * n_outputs:
        raise ConfigError(f"{where} [lqr].q_diag must list {2 * n_outputs} numbers")
    try:
        q_tuple = tuple(float(v) for v in q_diag)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where} [lqr].q_diag: {err}") from err
    if any(v < 0 or not math.isfinite(v) for v in q_tuple):
        raise ConfigError(f"{where} [lqr].q_diag must be finite and >= 0")
    lqr = LqrConfig(q_diag=q_tuple, r=_num(q, "r", f"{where} [lqr]"))

    _table(doc, "plant", where)
    return RigConfig(
        name=str(rig.get("name", Path(source).stem)),
        kind=kind,
        period_s=period_s,
        node_id=node_id,
        encoders=tuple(encoders),
        rail=rail,
        safety=safety,
        lqr=lqr,
        tables=_freeze(dict(doc)),
        source=source,
    )


def load_rig(name_or_path: str) -> RigConfig:
    """Load a preset by name (``single``, ``double``) or a rig TOML file by path.

    Raises:
        ConfigError: unknown preset, unreadable file, invalid TOML or values.
    """
    if name_or_path in PRESETS:
        res = resources.files("hil.rig") / "rigs" / f"{name_or_path}.toml"
        text = res.read_text(encoding="utf-8")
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
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: invalid TOML: {err}") from err
    return parse_rig(doc, source)


def with_table_overrides(rig: RigConfig, overrides: Mapping[str, Mapping[str, Any]]) -> RigConfig:
    """A copy of ``rig`` with keys of its raw tables replaced (CLI overrides of
    sim/disturbance settings). Nested ``{table: {key: value}}``."""
    tables = {k: _plain(v) for k, v in rig.tables.items()}
    for tname, values in overrides.items():
        merged = dict(tables.get(tname, {}))
        merged.update(values)
        tables[tname] = merged
    return parse_rig(tables, rig.source)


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
    try:
        value: Any = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def with_assignments(rig: RigConfig, assignments: list[tuple[str, Any]]) -> RigConfig:
    """A copy of ``rig`` with dotted paths set, e.g. ``plant.cart_mass_kg`` or
    ``plant.links.0.mass_kg`` (integer parts index arrays). Missing tables are
    created; the result is validated like a file.

    Raises:
        ConfigError: a path runs through a value that is not a table or array,
            an index is out of range, or the result is invalid.
    """
    doc: dict[str, Any] = {k: _plain(v) for k, v in rig.tables.items()}
    for path, value in assignments:
        parts = path.split(".")
        node: Any = doc
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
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
    return parse_rig(doc, rig.source)


def dump_toml(doc: Mapping[str, Any]) -> str:
    """A TOML document of plain tables (e.g. ``RigConfig.to_dict()["tables"]``), by tomli-w.

    Raises:
        ConfigError: a value TOML cannot hold (None, an object).
    """
    import tomli_w

    try:
        return tomli_w.dumps(_plain(doc))
    except TypeError as err:
        raise ConfigError(f"cannot write to TOML: {err}") from err

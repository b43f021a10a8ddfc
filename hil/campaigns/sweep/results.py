"""The results file: one Parquet row per run, a fixed schema, the campaign in its metadata.

Holds :func:`results_table` (rows to a ``pyarrow.Table`` sorted by ``run_id``),
:func:`write_atomic` (temporary file, ``fsync``, :func:`os.replace`), :func:`read_results`
and :func:`require`, the import of an optional dependency (``pyarrow``, ``distributed``,
``matplotlib``) that fails with the ``pip install 'hil[sweep]'`` hint.

A parameter's column is its name with each dot turned into ``__`` (:func:`param_column`:
``controller.eta`` -> ``controller__eta``), so that it works unquoted in SQL and in
``pandas.DataFrame.query``; the metadata's ``parameter_columns`` maps each such column
back to the dotted name (:func:`param_name`). Files written before this naming (dotted
columns) are read with their columns renamed, so ``resume`` continues them.

Like ``hil export``'s Parquet, the file's key-value metadata names the rig, the controller,
the git revision, the versions and every column's unit (:func:`provenance_metadata`), and
each field's metadata has its ``unit`` (:func:`column_units`).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Final

from hil.campaigns.sweep.campaign import FORMAT, Campaign
from hil.campaigns.sweep.runs import metric_columns
from hil.campaigns.sweep.sampling import param_column, param_name
from hil.errors import ConfigError, HilError

__all__ = [
    "SWEEP_EXTRA_HINT",
    "column_units",
    "param_column",
    "param_name",
    "provenance_metadata",
    "read_results",
    "require",
    "results_table",
    "row_digest",
    "write_atomic",
]

SWEEP_EXTRA_HINT = "pip install 'hil[sweep]'"
# The module path before the split into a package; kept so that old files stay readable.
_META_KEY = b"hil.campaigns.sweep"


def require(module: str, what: str) -> Any:
    """Import an optional dependency or fail with a one-line install hint."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise HilError(f"{what} needs '{module}': {SWEEP_EXTRA_HINT}") from err


def _column_types(campaign: Campaign) -> list[tuple[str, str]]:
    """(column, dtype) of every column, in file order."""
    cols = [("run_id", "int"), ("seed", "int")]
    cols += [(p.column, p.dtype) for p in campaign.parameters]
    return cols + metric_columns(campaign)


_NORMAL = {"float": float, "int": int, "str": str, "bool": bool}


def row_digest(columns: list[tuple[str, str]], row: Mapping[str, Any]) -> str:
    """A digest of one row's values (as the file stores them: each by its column's type),
    kept in the metadata (``row_digests``) so that ``--resume`` tells a row as the sweep
    wrote it from one changed since. Values of the wrong type digest as their ``repr``.
    """
    values = []
    for col, dtype in columns:
        v = row.get(col)
        if v is not None and not (isinstance(v, bool) and dtype != "bool"):
            try:
                v = _NORMAL[dtype](v)
            except (TypeError, ValueError, OverflowError):
                v = repr(v)
        values.append(v if v is None or isinstance(v, str | bool | int) else repr(v))
    text = json.dumps(values, separators=(",", ":"), default=repr)
    return hashlib.blake2b(text.encode(), digest_size=8).hexdigest()


#: Units of the metric columns that are always the same (``"1"``: a count or index,
#: ``"bool"``: true/false, ``""``: none), as hil export's (:mod:`hil.runlog.export`).
_METRIC_UNITS: Final = {
    "run_id": "1",
    "seed": "1",
    "stable": "bool",
    "stop_kind": "",
    "error": "",
    "max_abs_x_m": "m",
    "final_x_m": "m",
    "max_abs_theta_rad": "rad",
    "recovery_time_s": "s",
    "cycles": "1",
    "saturated_cycles": "1",
}
#: Units of the parameters that are not rig-file values (``hil run`` options, the pulse).
_OPTION_UNITS: Final = {
    "initial_angle_rad": "rad",
    "disturbance.t_start_s": "s",
    "disturbance.width_s": "s",
    "disturbance.force_N": "N",
}


def _parameter_unit(name: str) -> str:
    """A parameter's unit: the rig schema's for a rig-file value (array indices skipped),
    else :data:`_OPTION_UNITS`'; ``""`` for none (``controller.eta``, a string)."""
    if name in _OPTION_UNITS:
        return _OPTION_UNITS[name]
    from hil.rig.schema import spec_at

    spec = spec_at([part for part in name.split(".") if not part.isdigit()])
    return str(getattr(spec, "unit", "") or "")


def column_units(campaign: Campaign) -> dict[str, str]:
    """The unit of every results column, in file order (``"1"``: a count or index,
    ``"bool"``: true/false, ``""``: none: a PIDNNC weight, ``controller.eta``, a string)."""
    units = {"run_id": "1", "seed": "1"}
    units.update({p.column: _parameter_unit(p.name) for p in campaign.parameters})
    for column, _ in metric_columns(campaign):
        units[column] = _METRIC_UNITS.get(column, "rad" if column.startswith("rms_") else "")
    return units


def provenance_metadata(campaign: Campaign, units: Mapping[str, str]) -> dict[str, str]:
    """The key-value metadata a results file shares with ``hil export``'s Parquet
    (:func:`hil.runlog.export.parquet_metadata`): ``format`` (``hil-sweep/1``), ``rig``
    and ``controller`` (names), ``rig_config`` (JSON: the base rig document),
    ``git_revision`` (left out outside a checkout), ``versions`` (JSON: Python and the
    libraries the runs ran with, :func:`hil.provenance.versions`) and ``units`` (JSON:
    column -> unit, :func:`column_units`). Nothing that differs between two runs of the
    same campaign in the same checkout: the file stays reproducible byte for byte."""
    from hil.provenance import git_revision, versions

    rig = campaign.rig_doc()
    out = {
        "format": FORMAT,
        "rig": str(rig.get("rig", {}).get("name") or campaign.rig_label),
        "controller": campaign.controller,
        "rig_config": json.dumps(rig, sort_keys=True),
    }
    revision = git_revision()
    if revision is not None:
        out["git_revision"] = revision
    out["versions"] = json.dumps(versions(), sort_keys=True)
    out["units"] = json.dumps(dict(units))
    return out


def _arrow_schema(campaign: Campaign, digests: Mapping[str, str] | None = None) -> Any:
    pa = require("pyarrow", "writing campaign results")
    types = {"float": pa.float64(), "int": pa.int64(), "str": pa.string(), "bool": pa.bool_()}
    units = column_units(campaign)

    def unit(column: str) -> dict[str, str]:
        return {"unit": units[column]}

    fields = [
        pa.field("run_id", pa.int64(), nullable=False, metadata=unit("run_id")),
        pa.field("seed", pa.int64(), metadata=unit("seed")),
    ]
    fields += [
        pa.field(p.column, types[p.dtype], metadata=unit(p.column)) for p in campaign.parameters
    ]
    fields += [pa.field(c, types[t], metadata=unit(c)) for c, t in metric_columns(campaign)]
    meta = {
        "format": FORMAT,
        "fingerprint": campaign.fingerprint(),
        "campaign": campaign.to_dict(),
        "parameter_columns": {p.column: p.name for p in campaign.parameters},
    }
    if digests is not None:
        meta["row_digests"] = dict(digests)
    kv: dict[bytes, bytes] = {
        k.encode(): v.encode() for k, v in provenance_metadata(campaign, units).items()
    }
    kv[_META_KEY] = json.dumps(meta, sort_keys=True).encode()
    return pa.schema(fields, metadata=kv)


def results_table(campaign: Campaign, rows: Iterable[Mapping[str, Any]]) -> Any:
    """The ``pyarrow.Table`` of some rows: fixed schema, sorted by ``run_id``, one row per id.

    Raises:
        HilError: pyarrow is not installed; ValueError: a duplicated ``run_id``.
    """
    pa = require("pyarrow", "writing campaign results")
    by_id: dict[int, Mapping[str, Any]] = {}
    for row in rows:
        rid = int(row["run_id"])
        if rid in by_id:
            raise ValueError(f"run_id {rid} appears twice")
        by_id[rid] = row
    ordered = [dict(by_id[k]) for k in sorted(by_id)]
    columns = _column_types(campaign)
    digests = {str(r["run_id"]): row_digest(columns, r) for r in ordered}
    return pa.Table.from_pylist(ordered, schema=_arrow_schema(campaign, digests))


def write_atomic(table: Any, path: Path) -> None:
    """Write ``table`` to ``path`` (Parquet) through a temporary file, ``fsync`` and
    :func:`os.replace`: a reader sees the old file or the new one, never half of one."""
    pq = require("pyarrow.parquet", "writing campaign results")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def one_line_text(err: BaseException) -> str:
    """The first line of an error's text (pyarrow's may run over several)."""
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def read_results(path: str | os.PathLike[str]) -> tuple[Any, dict[str, Any]]:
    """Read a results file: ``(pyarrow.Table, metadata)`` where the metadata holds
    ``format``, ``fingerprint``, ``campaign`` (see :meth:`Campaign.to_dict`) and
    ``parameter_columns`` (results column -> dotted parameter name).

    A file written with dotted parameter columns (before :func:`param_column`) comes back
    with them renamed, and ``parameter_columns`` filled in.

    Raises:
        ConfigError: not a results file of this tool, unreadable, or its metadata is
            damaged (one line; exit code 2).
    """
    pq = require("pyarrow.parquet", "reading campaign results")
    pa = require("pyarrow", "reading campaign results")
    try:
        table = pq.read_table(path)
        table.column_names  # noqa: B018 - a damaged schema fails here, not later
    except (OSError, ValueError, pa.ArrowException) as err:  # ValueError: UnicodeDecodeError
        raise ConfigError(f"cannot read results file {path}: {one_line_text(err)}") from err
    raw = (table.schema.metadata or {}).get(_META_KEY)
    if raw is None:
        raise ConfigError(f"{path} is not a results file of hil sweep")
    try:
        meta = json.loads(raw)
    except ValueError as err:  # JSONDecodeError, UnicodeDecodeError
        raise ConfigError(f"{path}: its hil sweep metadata is damaged ({err})") from err
    if not isinstance(meta, dict):
        raise ConfigError(f"{path}: its hil sweep metadata is damaged (not an object)")
    if meta.get("format") != FORMAT:
        raise ConfigError(f"{path}: unsupported results format {meta.get('format')!r}")
    camp = meta.get("campaign")
    params = camp.get("parameters") if isinstance(camp, dict) else None
    if not isinstance(params, list):
        params = []
    names = [str(p["name"]) for p in params if isinstance(p, dict) and "name" in p]
    if not isinstance(meta.get("parameter_columns", {}), dict):
        raise ConfigError(f"{path}: its hil sweep metadata is damaged (parameter_columns)")
    if "parameter_columns" not in meta:
        dotted = set(names) & set(table.column_names)
        table = table.rename_columns(
            [param_column(c) if c in dotted else c for c in table.column_names]
        )
        meta["parameter_columns"] = {param_column(n): n for n in names}
    return table, meta

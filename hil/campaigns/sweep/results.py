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
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from hil.campaigns.sweep.campaign import FORMAT, Campaign
from hil.campaigns.sweep.runs import metric_columns
from hil.campaigns.sweep.sampling import param_column, param_name
from hil.errors import ConfigError, HilError

__all__ = [
    "SWEEP_EXTRA_HINT",
    "param_column",
    "param_name",
    "read_results",
    "require",
    "results_table",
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


def _arrow_schema(campaign: Campaign) -> Any:
    pa = require("pyarrow", "writing campaign results")
    types = {"float": pa.float64(), "int": pa.int64(), "str": pa.string(), "bool": pa.bool_()}
    fields = [pa.field("run_id", pa.int64(), nullable=False), pa.field("seed", pa.int64())]
    fields += [pa.field(p.column, types[p.dtype]) for p in campaign.parameters]
    fields += [pa.field(c, types[t]) for c, t in metric_columns(campaign)]
    meta = {
        "format": FORMAT,
        "fingerprint": campaign.fingerprint(),
        "campaign": campaign.to_dict(),
        "parameter_columns": {p.column: p.name for p in campaign.parameters},
    }
    return pa.schema(fields, metadata={_META_KEY: json.dumps(meta, sort_keys=True).encode()})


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
    return pa.Table.from_pylist(ordered, schema=_arrow_schema(campaign))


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


def read_results(path: str | os.PathLike[str]) -> tuple[Any, dict[str, Any]]:
    """Read a results file: ``(pyarrow.Table, metadata)`` where the metadata holds
    ``format``, ``fingerprint``, ``campaign`` (see :meth:`Campaign.to_dict`) and
    ``parameter_columns`` (results column -> dotted parameter name).

    A file written with dotted parameter columns (before :func:`param_column`) comes back
    with them renamed, and ``parameter_columns`` filled in.

    Raises:
        ConfigError: not a results file of this tool, or unreadable.
    """
    pq = require("pyarrow.parquet", "reading campaign results")
    pa = require("pyarrow", "reading campaign results")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as err:
        raise ConfigError(f"cannot read results file {path}: {err}") from err
    raw = (table.schema.metadata or {}).get(_META_KEY)
    if raw is None:
        raise ConfigError(f"{path} is not a results file of hil sweep")
    meta: dict[str, Any] = json.loads(raw)
    if meta.get("format") != FORMAT:
        raise ConfigError(f"{path}: unsupported results format {meta.get('format')!r}")
    params = meta.get("campaign", {}).get("parameters", [])
    names = [str(p["name"]) for p in params if isinstance(p, dict) and "name" in p]
    if "parameter_columns" not in meta:
        dotted = set(names) & set(table.column_names)
        table = table.rename_columns(
            [param_column(c) if c in dotted else c for c in table.column_names]
        )
        meta["parameter_columns"] = {param_column(n): n for n in names}
    return table, meta

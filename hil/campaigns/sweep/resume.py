"""``hil sweep --resume``: which rows of an earlier results file are kept.

:func:`kept_rows` checks every row against the campaign before it is kept: its
``run_id`` is one of the campaign's and appears once, its seed and each parameter
value are the ones the campaign gives that run, every column is there with its type,
its metrics are not all null, and (files with ``row_digests``) it is bit for bit the
row the sweep wrote. A row that fails is dropped, its run is run again,
and the reason is returned (the CLI says so). A file whose rows cannot be read at all
is re-run as a whole; nothing here raises on a damaged row.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Mapping
from typing import Any

from hil.campaigns.sweep.campaign import Campaign
from hil.campaigns.sweep.results import row_digest
from hil.campaigns.sweep.runs import metric_columns
from hil.campaigns.sweep.sampling import param_column

__all__ = ["kept_rows"]

log = logging.getLogger(__name__)

_TYPES: dict[str, tuple[type, ...]] = {
    "float": (float, int),
    "int": (int,),
    "str": (str,),
    "bool": (bool,),
}


def _of_type(value: Any, dtype: str) -> bool:
    if value is None:
        return True
    if dtype != "bool" and isinstance(value, bool):
        return False
    return isinstance(value, _TYPES[dtype])


def _same(stored: Any, wanted: Any, dtype: str) -> bool:
    if not _of_type(stored, dtype) or stored is None:
        return False
    if dtype == "float":
        return math.isfinite(stored) and float(stored) == float(wanted)
    return bool(stored == wanted)


def _row_problem(campaign: Campaign, row: Mapping[str, Any], count: int) -> str | None:
    """What is wrong with one row (None: nothing); ``count``: rows with its run_id."""
    rid = row["run_id"]
    if count > 1:
        return f"appears {count} times"
    spec = campaign.run_spec(rid)
    if not _same(row["seed"], spec.seed, "int"):
        return f"seed {row['seed']!r}, the campaign's is {spec.seed}"
    dtypes = {p.name: p.dtype for p in campaign.parameters}
    for name, value in spec.values:
        stored = row[param_column(name)]
        if not _same(stored, value, dtypes[name]):
            return f"{name} = {stored!r}, the campaign's is {value!r}"
    metrics = metric_columns(campaign)
    for col, dtype in metrics:
        if not _of_type(row[col], dtype):
            return f"{col} = {row[col]!r} is not of type {dtype}"
    if all(row[col] is None for col, _ in metrics):
        return "every metric is null"
    if row["stable"] is None:
        return "'stable' is null"
    ran = not str(row["stop_kind"] or "").startswith("error:")
    if ran and "cycles" in row and row["cycles"] is None:
        return "'cycles' is null for a run that ran"
    return None


def kept_rows(
    campaign: Campaign, table: Any, meta: Mapping[str, Any] | None = None
) -> tuple[dict[int, dict[str, Any]], list[str]]:
    """The rows of ``table`` (a ``pyarrow.Table`` read from the results file, ``meta`` its
    metadata) that pass the check against ``campaign``, by run_id; and one note per row
    (or column) that did not, e.g. ``run_id 3: seed 12, the campaign's is 7``. With the
    metadata's ``row_digests`` (files written since they exist) a row must also be the
    one the sweep wrote, to the bit.
    """
    columns = ["run_id", "seed", *(p.column for p in campaign.parameters)]
    columns += [c for c, _ in metric_columns(campaign)]
    try:
        missing = [c for c in columns if c not in table.column_names]
        if missing:
            return {}, [f"column {', '.join(missing)} missing: every run is run again"]
        rows = table.select(columns).to_pylist()
    except Exception as err:  # any unreadable column means: run them all again
        return {}, [f"rows unreadable ({type(err).__name__}: {err}): every run is run again"]
    digests = (meta or {}).get("row_digests")
    if digests is not None and not isinstance(digests, Mapping):
        return {}, ["the metadata's row digests are damaged: every run is run again"]
    types = [("run_id", "int"), ("seed", "int")]
    types += [(p.column, p.dtype) for p in campaign.parameters] + metric_columns(campaign)
    n = campaign.n_runs
    ids = [r["run_id"] for r in rows]
    counts = Counter(i for i in ids if isinstance(i, int) and not isinstance(i, bool))
    kept: dict[int, dict[str, Any]] = {}
    notes: list[str] = []
    dropped: set[int] = set()
    for row in rows:
        rid = row["run_id"]
        if not isinstance(rid, int) or isinstance(rid, bool):
            notes.append(f"run_id {rid!r}: not an integer")
            continue
        if not 0 <= rid < n:
            notes.append(f"run_id {rid}: not one of the campaign's 0..{n - 1}")
            continue
        if counts[rid] > 1 and rid in dropped:
            continue  # a duplicate: said once
        problem = _row_problem(campaign, row, counts[rid])
        if problem is None and digests is not None:
            if digests.get(str(rid)) != row_digest(types, row):
                problem = "its values are not the ones the sweep wrote (row digest)"
        if problem is not None:
            notes.append(f"run_id {rid}: {problem}")
            dropped.add(rid)
            continue
        kept[rid] = row
    for note in notes:
        log.info("resume: %s", note)
    return kept, notes

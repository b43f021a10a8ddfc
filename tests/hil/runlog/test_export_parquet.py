"""Parquet and CSV exports with provenance and matching types (issue #10, item 7)."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import pytest

from hil.runlog.contents import run_metadata
from hil.runlog.export import EXPORT_FORMAT, column_units, export_run
from hil.runlog.mcap_read import read_run

pq = pytest.importorskip("pyarrow.parquet")


def test_parquet_carries_the_runs_provenance_and_units(
    real_runs: dict[str, Path], tmp_path: Path
) -> None:
    runlog = read_run(real_runs["pidnnc"])
    meta = run_metadata(runlog)
    out = export_run(runlog, "parquet", tmp_path / "s.parquet").path
    schema = pq.read_schema(out)
    kv = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
    assert kv["format"] == EXPORT_FORMAT
    assert kv["source"] == str(real_runs["pidnnc"].resolve())
    assert kv["source_sha256"] == hashlib.sha256(real_runs["pidnnc"].read_bytes()).hexdigest()
    assert "run_id" not in kv  # not a sweep run's log
    assert kv["rig"] == "single" and kv["controller"] == "pidnnc"
    assert json.loads(kv["rig_config"]) == meta["rig"]
    assert json.loads(kv["controller_config"]) == meta["controller"]
    assert kv["git_revision"] == meta["git_revision"]
    assert json.loads(kv["versions"]) == meta["versions"]
    assert kv["lockstep"] == "true" and float(kv["period_s"]) == 0.005
    units = json.loads(kv["units"])
    assert list(units) == schema.names  # every column, in order
    assert units == column_units(runlog)
    assert units["x_m"] == "m" and units["theta_rad"] == "rad"
    assert units["u_mps2"] == "m/s^2" and units["late_us"] == "us" and units["t_s"] == "s"
    # The unit is in each field's metadata too.
    for field in schema:
        assert field.metadata[b"unit"].decode() == units[field.name]


def test_sweep_run_log_names_its_run_id(real_runs: dict[str, Path], tmp_path: Path) -> None:
    # hil sweep --keep-mcap names each log run_NNNNNN.mcap after its run id.
    kept = tmp_path / "run_000042.mcap"
    kept.write_bytes(real_runs["lqr"].read_bytes())
    out = export_run(read_run(kept), "parquet", tmp_path / "s.parquet").path
    assert (pq.read_schema(out).metadata or {})[b"run_id"] == b"42"


def test_saturated_is_a_bool_in_csv_and_parquet(real_runs: dict[str, Path], tmp_path: Path) -> None:
    runlog = read_run(real_runs["lqr"])
    table = pq.read_table(export_run(runlog, "parquet", tmp_path / "s.parquet").path)
    assert str(table.schema.field("saturated").type) == "bool"
    with export_run(runlog, "csv", tmp_path / "s.csv").path.open(newline="") as fh:
        cells = [r["saturated"] for r in csv.DictReader(fh)]
    assert set(cells) <= {"true", "false", ""}
    parsed = [None if c == "" else c == "true" for c in cells]
    assert parsed == table.column("saturated").to_pylist()
    # pyarrow's own CSV reader infers the same type from true/false.
    from pyarrow import csv as pa_csv

    read_back = pa_csv.read_csv(tmp_path / "s.csv")
    assert read_back.schema.field("saturated").type == table.schema.field("saturated").type
    for name in ("k", "seq"):
        assert read_back.schema.field(name).type == table.schema.field(name).type


def test_pandas_reads_the_same_types_from_csv_and_parquet(
    real_runs: dict[str, Path], tmp_path: Path
) -> None:
    pd = pytest.importorskip("pandas")
    runlog = read_run(real_runs["lqr"])
    from_pq = pd.read_parquet(export_run(runlog, "parquet", tmp_path / "s.parquet").path)
    from_csv = pd.read_csv(export_run(runlog, "csv", tmp_path / "s.csv").path)
    assert from_csv["saturated"].dtype == from_pq["saturated"].dtype == bool
    assert list(from_csv.columns) == list(from_pq.columns)

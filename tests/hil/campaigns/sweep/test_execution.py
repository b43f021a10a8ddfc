"""hil.campaigns.sweep.execution: batches, a local process pool, a real Dask LocalCluster,
deterministic Parquet, refusing an existing file, kill-and-resume."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib
import urllib.request
from pathlib import Path

import pytest

from hil.campaigns.sweep.campaign import Campaign
from hil.campaigns.sweep.execution import plan_batches, run_campaign
from hil.campaigns.sweep.results import param_column, param_name, read_results
from hil.campaigns.sweep.sampling import run_seed
from hil.errors import ConfigError
from tests.hil.campaigns.sweep.common import BASE, CAMPAIGN_20, REPO, campaign_from_file, parse_text

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")


def test_a_campaign_built_by_hand_is_bounded_too(tmp_path: Path) -> None:
    # parse_campaign refuses runs > MAX_RUNS; run_campaign checks again before it lists
    # the run ids (10**12 of them took 24 GB).
    huge = dataclasses.replace(parse_text(BASE.format(campaign="runs = 1")), runs=10**12)
    with pytest.raises(ConfigError, match="1,000,000,000,000 runs, more than the 100,000"):
        run_campaign(huge, tmp_path / "o.parquet", workers=1)
    assert not (tmp_path / "o.parquet").exists()


def test_plan_batches() -> None:
    assert plan_batches([0, 1, 2, 5, 6], 2) == [[0, 1], [2, 5], [6]]
    with pytest.raises(ValueError):
        plan_batches([0], 0)


@pytest.fixture(scope="module")
def pool_result(tmp_path_factory: pytest.TempPathFactory) -> tuple[Campaign, Path]:
    """The 20-run campaign on a local process pool of 2 workers."""
    tmp = tmp_path_factory.mktemp("pool")
    campaign = campaign_from_file(tmp, CAMPAIGN_20)
    out = tmp / "pool.parquet"
    outcome = run_campaign(campaign, out, workers=2)
    assert outcome.executor == "process-pool(2)"
    assert outcome.n_run == 20
    return campaign, out


def test_local_pool_results_are_complete_and_physical(pool_result: tuple[Campaign, Path]) -> None:
    campaign, out = pool_result
    table, meta = read_results(out)
    assert meta["fingerprint"] == campaign.fingerprint()
    rows = table.to_pylist()
    assert [r["run_id"] for r in rows] == list(range(20))
    assert [r["seed"] for r in rows] == [run_seed(7, i) for i in range(20)]
    for r in rows:
        spec = campaign.run_spec(r["run_id"]).value_map()
        assert {k: r[param_column(k)] for k in spec} == spec
        if r["disturbance__force_N"] == 0.0:
            assert r["stable"], r
            assert r["stop_kind"] is None and r["cycles"] == 300
            assert r["recovery_time_s"] is not None and r["recovery_time_s"] >= 0.0
        else:
            assert not r["stable"], r
            assert r["stop_kind"] is not None and r["recovery_time_s"] is None
        assert r["w2_theta"] is not None and math.isfinite(r["w2_theta"])
    # eta = 0 turns learning off: the final weights are the initial ones of every run.
    frozen = {
        (r["w2_x"], r["w2_theta"], r["w3_x"], r["w3_theta"])
        for r in rows
        if r["controller__eta"] == 0
    }
    assert len(frozen) == 1
    assert not list(out.parent.glob(".pool.parquet.tmp-*"))


def test_a_sweep_s_parquet_carries_units_rig_versions_and_git_revision(
    pool_result: tuple[Campaign, Path],
) -> None:
    """The same provenance keys as hil export's Parquet, read back as pyarrow gives them."""
    from hil.provenance import git_revision, versions

    campaign, out = pool_result
    schema = pq.read_schema(out)
    kv = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
    assert kv["format"] == "hil-sweep/1"
    assert kv["rig"] == "single" and kv["controller"] == "pidnnc"
    assert json.loads(kv["rig_config"]) == campaign.rig_doc()
    assert kv.get("git_revision") == git_revision()
    assert json.loads(kv["versions"]) == versions() and "hil" in json.loads(kv["versions"])
    units = json.loads(kv["units"])
    assert list(units) == schema.names
    assert {name: schema.field(name).metadata[b"unit"].decode() for name in schema.names} == units
    assert units["max_abs_x_m"] == units["final_x_m"] == "m"
    assert units["max_abs_theta_rad"] == units["rms_theta_rad"] == "rad"
    assert units["recovery_time_s"] == "s" and units["stable"] == "bool"
    assert units["run_id"] == units["cycles"] == units["saturated_cycles"] == "1"
    assert units["disturbance__force_N"] == "N" and units["initial_angle_rad"] == "rad"
    assert units["controller__eta"] == ""  # a learning rate: no SI unit of its own


def test_a_rig_parameter_s_unit_is_the_rig_schema_s() -> None:
    from hil.campaigns.sweep.results import column_units
    from tests.hil.campaigns.sweep.common import random_campaign

    c = random_campaign(
        '[[parameter]]\nname = "plant.links.0.com_m"\ndistribution = "uniform"\n'
        "low = 0.2\nhigh = 0.3\n"
        '[[parameter]]\nname = "plant.cart_mass_kg"\ndistribution = "uniform"\n'
        "low = 1.0\nhigh = 2.0\n",
        runs=1,
    )
    units = column_units(c)
    assert units["plant__links__0__com_m"] == "m" and units["plant__cart_mass_kg"] == "kg"


def test_dask_local_cluster_gives_the_identical_file(
    pool_result: tuple[Campaign, Path], tmp_path: Path
) -> None:
    distributed = pytest.importorskip("distributed")
    campaign, pool_out = pool_result
    out = tmp_path / "dask.parquet"
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        outcome = run_campaign(campaign, out, scheduler=cluster.scheduler_address, batch_size=3)
    assert outcome.executor.startswith("dask(")
    assert pq.read_table(out).equals(pq.read_table(pool_out), check_metadata=True)
    assert out.read_bytes() == pool_out.read_bytes()


def test_existing_file_needs_resume_or_force(
    pool_result: tuple[Campaign, Path], tmp_path: Path
) -> None:
    campaign, pool_out = pool_result
    out = tmp_path / "r.parquet"
    out.write_bytes(pool_out.read_bytes())
    with pytest.raises(ConfigError, match="--resume"):
        run_campaign(campaign, out, workers=1)
    outcome = run_campaign(campaign, out, workers=1, resume=True)  # complete: nothing to run
    assert (outcome.n_run, outcome.n_skipped) == (0, 20)
    assert out.read_bytes() == pool_out.read_bytes()
    other = parse_text(BASE.format(campaign="runs = 1"))
    with pytest.raises(ConfigError, match="different campaign"):
        run_campaign(other, out, workers=1, resume=True)


def _rows_in(path: Path) -> int:
    try:
        return pq.read_metadata(path).num_rows
    except (OSError, pa.ArrowException):
        return 0


def test_killed_campaign_resumes_without_gaps_or_duplicates(
    pool_result: tuple[Campaign, Path], tmp_path: Path
) -> None:
    campaign, pool_out = pool_result
    camp_file = tmp_path / "c.toml"
    camp_file.write_text(CAMPAIGN_20, encoding="utf-8")
    out = tmp_path / "res.parquet"
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    env = {**os.environ, "PYTHONPATH": str(REPO), "TMPDIR": str(scratch)}
    cmd = [sys.executable, "-m", "hil.cli.sweep", str(camp_file), "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--workers", "1", "--batch-size", "2"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60.0
        while _rows_in(out) < 2 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        still_running = proc.poll() is None
        rows_at_kill = _rows_in(out)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=30)
    assert still_running, f"the campaign ended before it could be killed: {err.decode()}"
    assert 2 <= rows_at_kill < 20
    before = pq.read_table(out).column("run_id").to_pylist()
    assert before == sorted(set(before)) and len(before) % 2 == 0  # whole batches only

    outcome = run_campaign(campaign, out, workers=1, resume=True)
    assert outcome.n_skipped == len(before) and outcome.n_run == 20 - len(before)
    ids = pq.read_table(out).column("run_id").to_pylist()
    assert ids == list(range(20))
    assert out.read_bytes() == pool_out.read_bytes()


def test_parameter_columns_work_unquoted_in_pandas_and_sql(
    pool_result: tuple[Campaign, Path],
) -> None:
    campaign, out = pool_result
    _, meta = read_results(out)
    columns = meta["parameter_columns"]
    assert columns == {
        "controller__eta": "controller.eta",
        "disturbance__force_N": "disturbance.force_N",
        "initial_angle_rad": "initial_angle_rad",
    }
    assert [param_name(c, columns) for c in columns] == [p.name for p in campaign.parameters]
    pd = pytest.importorskip("pandas")
    df = pd.read_parquet(out)
    quiet = df.query("controller__eta == 0 and disturbance__force_N == 0")
    assert len(quiet) == 5 and quiet["stable"].all()
    try:
        import duckdb  # optional: not a dependency, used only where it is installed
    except ImportError:
        return
    n = duckdb.sql(f"SELECT count(*) FROM '{out}' WHERE controller__eta = 30 AND stable").fetchone()
    assert n is not None and n[0] == int(df.query("controller__eta == 30")["stable"].sum())


def test_resume_continues_a_file_with_the_old_dotted_columns(
    pool_result: tuple[Campaign, Path], tmp_path: Path
) -> None:
    # A results file as hil sweep wrote it before the columns were renamed: dotted
    # parameter columns, no parameter_columns in its metadata; 8 of the 20 runs done.
    campaign, pool_out = pool_result
    new = pq.read_table(pool_out)
    key = b"hil.campaigns.sweep"
    meta = json.loads(new.schema.metadata[key])
    del meta["parameter_columns"]
    old = new.slice(0, 8).rename_columns(
        [param_name(c) if "__" in c else c for c in new.column_names]
    )
    old = old.replace_schema_metadata({key: json.dumps(meta, sort_keys=True).encode()})
    assert "controller.eta" in old.column_names
    out = tmp_path / "old.parquet"
    pq.write_table(old, out)
    table, _ = read_results(out)
    assert table.column_names == new.column_names  # read back under the new names
    eta = table.column("controller__eta").to_pylist()
    assert eta == new.column("controller__eta").to_pylist()[:8]
    outcome = run_campaign(campaign, out, workers=1, resume=True)
    assert (outcome.n_skipped, outcome.n_run) == (8, 12)
    # The continued file is the one an uninterrupted campaign writes, new names and all.
    assert out.read_bytes() == pool_out.read_bytes()


def test_sweep_extra_brings_the_dask_dashboard() -> None:
    extras = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"][
        "optional-dependencies"
    ]
    assert any(req.startswith("bokeh") for req in extras["sweep"])
    distributed = pytest.importorskip("distributed")
    pytest.importorskip("bokeh")
    with distributed.LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
    ) as cluster:
        with urllib.request.urlopen(cluster.dashboard_link, timeout=30) as page:
            body = page.read()
    # Without bokeh, distributed serves a page "Dask needs bokeh>=3.1.0 for the dashboard".
    assert page.status == 200 and b"Dask needs" not in body and b"bokeh" in body.lower()

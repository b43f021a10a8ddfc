"""hil.campaigns.sweep: campaign parsing, per-run sampling, metrics, execution (inline, local
process pool, a real Dask LocalCluster), deterministic Parquet, kill-and-resume, CLI."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from hil.campaigns.sweep import (
    Campaign,
    load_campaign,
    parse_campaign,
    plan_batches,
    read_results,
    results_table,
    run_campaign,
    run_seed,
    stability_summary,
    toml_dumps,
)
from hil.errors import ConfigError, HilError
from hil.rig.config import load_rig

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

REPO = Path(__file__).resolve().parents[3]

# 2 x 2 grid x 5 runs = 20 runs of 1.5 s. The zero-force runs start within 0.05 rad of
# upright on the nominal plant, which the designed LQR gains settle (rig comment: 0.05 rad
# settles to < 0.01 rad in ~0.7 s): all stable. 3 N for 50 ms at the pole tip is an
# impulse of 0.15 N s, three times the 0.05 N s that already drops the preset pendulum:
# none stable.
CAMPAIGN_20 = """
[campaign]
name = "t20"
seed = 7
runs = 5
batch_size = 2

[base]
rig = "single"
controller = "pidnnc"
eta_mode = "fixed"
duration_s = 1.5
initial_angle_rad = 0.05

[disturbance]
t_start_s = 0.4
width_s = 0.05
force_N = 0.0
target = "pole"

[[parameter]]
name = "controller.eta"
values = [0.0, 30.0]

[[parameter]]
name = "disturbance.force_N"
values = [0.0, 3.0]

[[parameter]]
name = "initial_angle_rad"
distribution = "uniform"
low = -0.05
high = 0.05
"""


def _campaign(tmp_path: Path, text: str, name: str = "c.toml") -> Campaign:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return load_campaign(path)


def _parse(text: str) -> Campaign:
    return parse_campaign(tomllib.loads(text), "test.toml")


BASE = """
[campaign]
seed = 11
{campaign}
[base]
rig = "single"
duration_s = 1.0
"""


def _random_campaign(params: str, runs: int = 10, extra: str = "") -> Campaign:
    return _parse(BASE.format(campaign=f"runs = {runs}") + extra + params)


# -- parsing and sampling ---------------------------------------------------------------


def test_grid_size_and_point_major_order() -> None:
    c = _parse(
        BASE.format(campaign="runs = 2")
        + """
[[parameter]]
name = "controller.eta"
values = [0.0, 1.0, 2.0]
[[parameter]]
name = "plant.cart_mass_kg"
values = [1.0, 1.2]
"""
    )
    assert c.n_runs == 3 * 2 * 2
    got = [c.run_spec(i).value_map() for i in range(c.n_runs)]
    # run_id // runs = grid point, row-major with the first parameter slowest.
    expected = [
        {"controller.eta": e, "plant.cart_mass_kg": m}
        for e in (0.0, 1.0, 2.0)
        for m in (1.0, 1.2)
        for _ in range(2)
    ]
    assert got == expected


def test_linear_and_log_grids() -> None:
    c = _parse(
        BASE.format(campaign="")
        + """
[[parameter]]
name = "plant.cart_mass_kg"
low = 1.0
high = 2.0
num = 5
[[parameter]]
name = "controller.eta"
low = 1.0
high = 100.0
num = 3
spacing = "log"
"""
    )
    assert c.parameters[0].values == (1.0, 1.25, 1.5, 1.75, 2.0)
    assert c.parameters[1].values == pytest.approx((1.0, 10.0, 100.0))
    assert c.parameters[1].log_scale
    assert c.n_runs == 15  # runs defaults to 1 per grid point


def test_random_campaign_needs_runs() -> None:
    with pytest.raises(ConfigError, match="runs"):
        _parse(
            BASE.format(campaign="")
            + '[[parameter]]\nname = "plant.cart_mass_kg"\n'
            + 'distribution = "uniform"\nlow = 1.0\nhigh = 1.2\n'
        )


@pytest.mark.parametrize(
    ("param", "match"),
    [
        ('name = "plant.cart_mas_kg"\nvalues = [1.0]', "no plant.cart_mas_kg"),
        ('name = "plant.links.3.mass_kg"\nvalues = [1.0]', "not an element"),
        ('name = "plant.links"\nvalues = [1.0]', "table or array"),
        ('name = "controller.weight_clamp"\nvalues = [1.0]', "rig paths"),
        ('name = "disturbance.force_N"\nvalues = [1.0]', "no \\[disturbance\\]"),
        ('name = "controller.eta_mode"\nvalues = ["fast"]', "not one of"),
        ('name = "controller.eta"\ndistribution = "gamma"\nlow = 0\nhigh = 1', "distribution"),
        ('name = "controller.eta"\ndistribution = "uniform"\nlow = 1\nhigh = 1', "low < high"),
        ('name = "controller.eta"\ndistribution = "loguniform"\nlow = 0\nhigh = 1', "low > 0"),
        ('name = "controller.eta"\nvalues = [1.0]\nmean = 3', "unknown key"),
    ],
)
def test_bad_parameters_are_config_errors(param: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        _parse(BASE.format(campaign="runs = 2") + "[[parameter]]\n" + param + "\n")


def test_unknown_tables_and_keys() -> None:
    with pytest.raises(ConfigError, match="unknown key"):
        _parse(BASE.format(campaign="runs = 1") + "[parameters]\n")
    with pytest.raises(ConfigError, match="unknown key"):
        _parse(BASE.format(campaign="runs = 1\nsed = 3"))


def test_first_run_is_configured_up_front() -> None:
    # A negative cart mass is only rejected by the sim's parameter check: the dry run of
    # run 0 must find it at parse time rather than on every worker.
    with pytest.raises(ConfigError, match="run 0"):
        _parse(BASE.format(campaign="runs = 1") + "[set]\nplant.cart_mass_kg = -1.0\n")


def test_encoder_offset_is_an_integer_parameter() -> None:
    c = _random_campaign(
        '[[parameter]]\nname = "sim.encoder_offset_counts.1"\n'
        'distribution = "uniform"\nlow = -20\nhigh = 20\n',
        runs=50,
    )
    assert c.parameters[0].dtype == "int"
    values = [c.run_spec(i).value_map()["sim.encoder_offset_counts.1"] for i in range(50)]
    assert all(isinstance(v, int) and -20 <= v <= 20 for v in values)
    doc = c.run_doc(c.run_spec(3))
    assert doc["sim"]["encoder_offset_counts"] == [0, values[3]]
    assert c.rig_doc()["sim"]["encoder_offset_counts"] == [0, 0]  # base untouched


def test_distributions_stay_in_their_support_and_have_the_right_mean() -> None:
    n = 4000
    c = _random_campaign(
        """
[[parameter]]
name = "plant.cart_mass_kg"
distribution = "uniform"
low = 1.0
high = 2.0
[[parameter]]
name = "plant.links.0.mass_kg"
distribution = "normal"
mean = 0.1
std = 0.05
low = 0.05
high = 0.2
[[parameter]]
name = "controller.eta"
distribution = "loguniform"
low = 1.0
high = 10000.0
[[parameter]]
name = "controller.gains"
distribution = "choice"
values = ["designed", "paper"]
weights = [1.0, 0.0]
""",
        runs=n,
    )
    specs = [c.run_spec(i).value_map() for i in range(n)]
    mass = np.array([s["plant.cart_mass_kg"] for s in specs])
    link = np.array([s["plant.links.0.mass_kg"] for s in specs])
    eta = np.array([s["controller.eta"] for s in specs])
    assert mass.min() >= 1.0 and mass.max() <= 2.0
    # Mean of U(1, 2) is 1.5, standard error 1/sqrt(12 n) = 0.0046: 5 sigma.
    assert abs(mass.mean() - 1.5) < 0.023
    assert link.min() >= 0.05 and link.max() <= 0.2  # truncated, not clipped:
    assert np.count_nonzero(link == 0.05) == 0
    # log10 of a loguniform on [1, 1e4] is U(0, 4): mean 2, standard error 4/sqrt(12 n).
    assert eta.min() >= 1.0 and eta.max() <= 1e4
    assert abs(np.log10(eta).mean() - 2.0) < 5 * 4 / math.sqrt(12 * n)
    assert {s["controller.gains"] for s in specs} == {"designed"}  # weight 0 is never drawn


def test_sampling_depends_only_on_seed_run_id_and_name() -> None:
    a = """
[[parameter]]
name = "plant.cart_mass_kg"
distribution = "uniform"
low = 1.0
high = 2.0
"""
    b = """
[[parameter]]
name = "initial_angle_rad"
distribution = "normal"
mean = 0.0
std = 0.01
"""
    c1 = _random_campaign(a + b, runs=30)
    c2 = _random_campaign(b + a, runs=30)  # parameters listed the other way round
    forward = [c1.run_spec(i) for i in range(30)]
    backward = [c1.run_spec(i) for i in reversed(range(30))][::-1]
    assert forward == backward  # no shared stream: order of evaluation does not matter
    for i in range(30):
        assert c1.run_spec(i).value_map() == c2.run_spec(i).value_map()
        assert c1.run_spec(i).seed == run_seed(11, i)
    assert len({s.seed for s in forward}) == 30
    other_seed = _parse(BASE.format(campaign="runs = 30").replace("seed = 11", "seed = 12") + a)
    assert other_seed.run_spec(0).value_map() != c1.run_spec(0).value_map()


def test_design_is_frozen_on_the_base_plant() -> None:
    nominal = _random_campaign(
        '[[parameter]]\nname = "plant.cart_mass_kg"\nvalues = [2.0]\n', runs=1
    )
    doc = nominal.run_doc(nominal.run_spec(0))
    assert doc["plant"]["cart_mass_kg"] == 2.0
    assert doc["model"]["cart_mass_kg"] == load_rig("single").table("plant")["cart_mass_kg"]
    sampled = _parse(
        BASE.format(campaign="").replace("duration_s = 1.0", 'duration_s = 1.0\ndesign = "sampled"')
        + '[[parameter]]\nname = "plant.cart_mass_kg"\nvalues = [2.0]\n'
    )
    assert "model" not in sampled.run_doc(sampled.run_spec(0))


def test_set_applies_fixed_overrides_after_the_freeze() -> None:
    c = _parse(BASE.format(campaign="runs = 1") + "[set]\nplant.links.0.mass_kg = 0.2\n")
    doc = c.rig_doc()
    assert doc["plant"]["links"][0]["mass_kg"] == 0.2
    assert doc["model"]["links"][0]["mass_kg"] == 0.109


def test_fingerprint_ignores_execution_settings_only() -> None:
    c1 = _random_campaign('[[parameter]]\nname = "controller.eta"\nvalues = [1.0]\n', runs=1)
    c2 = _parse(
        BASE.format(campaign="runs = 1\nbatch_size = 99")
        + '[[parameter]]\nname = "controller.eta"\nvalues = [1.0]\n'
    )
    c3 = _random_campaign('[[parameter]]\nname = "controller.eta"\nvalues = [2.0]\n', runs=1)
    assert c1.fingerprint() == c2.fingerprint()
    assert c1.fingerprint() != c3.fingerprint()


@pytest.mark.parametrize("preset", ["single", "double"])
def test_toml_dumps_round_trips_the_presets(preset: str) -> None:
    doc = load_rig(preset).to_dict()["tables"]
    assert tomllib.loads(toml_dumps(doc)) == doc


def test_toml_dumps_scalars() -> None:
    doc = {"a": {"s": 'q"\\x\n', "f": 0.1, "i": -3, "b": True, "l": [1.5, 2], "k.y": 1}}
    assert tomllib.loads(toml_dumps(doc)) == doc


def test_plan_batches() -> None:
    assert plan_batches([0, 1, 2, 5, 6], 2) == [[0, 1], [2, 5], [6]]
    with pytest.raises(ValueError):
        plan_batches([0], 0)


def test_missing_optional_dependency_names_the_extra() -> None:
    from hil.campaigns.sweep import _require

    with pytest.raises(HilError, match=r"pip install 'hil\[sweep\]'"):
        _require("hil_no_such_module_xyz", "this feature")


# -- metrics ----------------------------------------------------------------------------


def test_recovery_time_and_stability_by_hand() -> None:
    from hil.campaigns.sweep import _run_metrics

    c = _parse(
        BASE.format(campaign="runs = 1")
        + "[disturbance]\nt_start_s = 0.2\nwidth_s = 0.05\nforce_N = 1.0\n"
    )
    period = 0.005
    n = 200  # 1.0 s
    feedback = []
    for k in range(n):
        t = k * period
        theta = 0.1 if 0.2 <= t < 0.4 - 1e-9 else 0.001
        feedback.append({"t": t, "y": [0.0, theta]})
    summary = SimpleNamespace(
        cycles=n,
        max_abs_x_m=0.0,
        final_x_m=0.0,
        rms_theta_rad=(0.0,),
        saturated_cycles=0,
    )
    m = _run_metrics(c, c.run_spec(0), summary, None, feedback, None)
    # Final-window mean 0.001 rad; the last sample outside the 0.02 rad band is at
    # t = 0.395 s, so the angle stays in the band from 0.400 s: 0.400 - 0.2 = 0.2 s.
    assert m["stable"] is True
    assert m["recovery_time_s"] == pytest.approx(0.2)
    assert m["max_abs_theta_rad"] == pytest.approx(0.1)
    assert m["w2_theta"] is None  # no /controller message: no weights
    tripped = _run_metrics(c, c.run_spec(0), summary, "fallen", feedback, None)
    assert tripped["stable"] is False and tripped["recovery_time_s"] is None
    short = SimpleNamespace(**{**vars(summary), "cycles": n - 1})
    assert _run_metrics(c, c.run_spec(0), short, None, feedback, None)["stable"] is False


def test_stability_summary_counts_by_hand() -> None:
    c = _random_campaign(
        """
[[parameter]]
name = "controller.eta"
distribution = "choice"
values = [0.0, 10.0]
[[parameter]]
name = "plant.cart_mass_kg"
distribution = "uniform"
low = 1.0
high = 2.0
""",
        runs=10,
    )
    eta = [0.0, 0.0, 0.0, 10.0, 10.0, 10.0, 10.0, 0.0, 10.0, 0.0]
    mass = [1.05, 1.15, 1.25, 1.35, 1.45, 1.55, 1.65, 1.75, 1.85, 1.95]
    stable = [True, True, False, False, True, False, False, True, False, True]
    rows = [
        {"run_id": i, "controller.eta": e, "plant.cart_mass_kg": m, "stable": s}
        for i, (e, m, s) in enumerate(zip(eta, mass, stable, strict=True))
    ]
    out = stability_summary(c, results_table(c, rows), n_bins=5)
    assert (out[0].runs, out[0].stable) == (10, 5)
    by = {(r.parameter, r.label): (r.runs, r.stable) for r in out[1:]}
    assert by[("controller.eta", "0")] == (5, 4)
    assert by[("controller.eta", "10")] == (5, 1)
    # Bins of width (1.95 - 1.05) / 5 = 0.18 from 1.05: two masses in each.
    mass_bins = [v for (p, _), v in by.items() if p == "plant.cart_mass_kg"]
    assert mass_bins == [(2, 2), (2, 0), (2, 1), (2, 1), (2, 1)]


# -- execution --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pool_result(tmp_path_factory: pytest.TempPathFactory) -> tuple[Campaign, Path]:
    """The 20-run campaign on a local process pool of 2 workers."""
    tmp = tmp_path_factory.mktemp("pool")
    campaign = _campaign(tmp, CAMPAIGN_20)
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
        assert {k: r[k] for k in spec} == spec
        if r["disturbance.force_N"] == 0.0:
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
        if r["controller.eta"] == 0
    }
    assert len(frozen) == 1
    assert not list(out.parent.glob(".pool.parquet.tmp-*"))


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
    other = _parse(BASE.format(campaign="runs = 1"))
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


def test_cli_runs_summarises_and_plots(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from hil.cli.sweep import register, sweep

    text = CAMPAIGN_20.replace("runs = 5", "runs = 1").replace(
        "duration_s = 1.5", "duration_s = 0.5"
    )
    (tmp_path / "c.toml").write_text(text, encoding="utf-8")
    runner = CliRunner()
    args = [str(tmp_path / "c.toml"), "--out", str(tmp_path / "o.parquet"), "--workers", "1"]
    res = runner.invoke(sweep, [*args, "--plot", str(tmp_path / "map.png")])
    assert res.exit_code == 0, res.output
    assert "stable fraction per parameter bin" in res.output
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert pq.read_metadata(tmp_path / "o.parquet").num_rows == 4
    again = runner.invoke(sweep, args)
    assert again.exit_code == 2 and "hil: error:" in again.output
    bad = runner.invoke(sweep, [str(tmp_path / "missing.toml")])
    assert bad.exit_code == 2 and "cannot read campaign file" in bad.output

    import click

    group = click.Group()
    register(group)
    assert "sweep" in group.commands


def test_results_table_rejects_duplicates() -> None:
    c = _random_campaign("", runs=2)
    with pytest.raises(ValueError, match="twice"):
        results_table(c, [{"run_id": 1, "stable": True}, {"run_id": 1, "stable": False}])

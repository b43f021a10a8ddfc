"""``hil sweep --resume`` checks every kept row against the campaign and runs again what
fails (issue #19): a wrong seed or parameter value, a duplicated run_id, all-null
metrics, a dropped column. A damaged results file or its metadata is one line and exit
2, never a traceback; a campaign's values are range-checked; a sweep whose runs all
failed exits 1.

The campaign is real (6 lockstep runs of 0.3 s); the fuzzers damage its results file.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hil.campaigns.sweep.campaign import Campaign
from hil.campaigns.sweep.execution import run_campaign
from hil.campaigns.sweep.results import read_results
from hil.campaigns.sweep.resume import kept_rows
from hil.cli.app import cli
from hil.errors import ConfigError
from tests.hil.campaigns.sweep.common import campaign_from_file

KEY = b"hil.campaigns.sweep"
SMALL = """
[campaign]
name = "small"
seed = 3
runs = 3
batch_size = 2

[base]
rig = "single"
controller = "lqr"
duration_s = 0.3

[[parameter]]
name = "initial_angle_rad"
distribution = "uniform"
low = -0.05
high = 0.05

[[parameter]]
name = "plant.cart_mass_kg"
values = [0.4, 0.6]
"""
FUZZ = settings(
    max_examples=120,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


@pytest.fixture(scope="module")
def done(tmp_path_factory: pytest.TempPathFactory) -> tuple[Campaign, Path, Path]:
    """The campaign, its file, and its complete results (run uninterrupted)."""
    tmp = tmp_path_factory.mktemp("resume")
    campaign = campaign_from_file(tmp, SMALL)
    out = tmp / "full.parquet"
    outcome = run_campaign(campaign, out, workers=1)
    assert outcome.n_run == campaign.n_runs == 6
    return campaign, tmp / "c.toml", out


def _rewrite(src: Path, dst: Path, edit: Callable[[list[dict[str, Any]]], Any]) -> Path:
    """Copy the results with the rows edited by ``edit`` (which may return a table)."""
    table = pq.read_table(src)
    rows = table.to_pylist()
    new = edit(rows)
    if new is None:
        new = pa.Table.from_pylist(rows, schema=table.schema)
    pq.write_table(new, dst)
    return dst


def _seed(rows: list[dict[str, Any]]) -> None:
    rows[2]["seed"] += 1


def _param(rows: list[dict[str, Any]]) -> None:
    rows[3]["initial_angle_rad"] = 0.0


def _duplicate(rows: list[dict[str, Any]]) -> None:
    rows[4] = {**rows[1]}


def _null_metrics(rows: list[dict[str, Any]]) -> None:
    for key in rows[5]:
        if key not in ("run_id", "seed", "initial_angle_rad", "plant__cart_mass_kg"):
            rows[5][key] = None


def _drop_column(rows: list[dict[str, Any]]) -> Any:
    table = pa.Table.from_pylist(rows)
    return table.drop_columns(["max_abs_x_m"]).replace_schema_metadata(
        pq.read_schema(_drop_column.src).metadata  # type: ignore[attr-defined]
    )


DAMAGE = {
    "wrong seed": (_seed, ["run_id 2: seed"]),
    "wrong parameter value": (_param, ["run_id 3: initial_angle_rad = 0.0"]),
    "duplicated run_id": (_duplicate, ["run_id 1: appears 2 times"]),
    "all-null metrics": (_null_metrics, ["run_id 5:"]),
    "dropped column": (_drop_column, ["column max_abs_x_m missing"]),
}


@pytest.mark.parametrize("case", list(DAMAGE))
def test_resume_runs_damaged_rows_again_and_says_so(
    done: tuple[Campaign, Path, Path], tmp_path: Path, case: str
) -> None:
    campaign, _file, full = done
    edit, needles = DAMAGE[case]
    _drop_column.src = full  # type: ignore[attr-defined]
    out = _rewrite(full, tmp_path / "r.parquet", edit)
    outcome = run_campaign(campaign, out, workers=1, resume=True)
    text = " | ".join(outcome.rejected)
    for needle in needles:
        assert needle in text, text
    assert outcome.n_run == campaign.n_runs - outcome.n_skipped > 0
    # the same results as the uninterrupted campaign, to the byte
    assert out.read_bytes() == full.read_bytes()


def test_cli_resume_note(done: tuple[Campaign, Path, Path], tmp_path: Path) -> None:
    _campaign, file, full = done
    out = _rewrite(full, tmp_path / "r.parquet", _seed)
    res = CliRunner().invoke(
        cli, ["sweep", str(file), "--out", str(out), "--resume", "--workers", "1"]
    )
    assert res.exit_code == 0, res.output
    assert "hil: note: --resume: rows of" in res.output and "run_id 2: seed" in res.output


def _with_metadata(full: Path, dst: Path, raw: bytes) -> Path:
    table = pq.read_table(full)
    pq.write_table(table.replace_schema_metadata({KEY: raw}), dst)
    return dst


DAMAGED_METADATA = [
    b"{not json",
    b"\xff\xfe\x00",
    b"[1, 2]",
    b"null",
    json.dumps({"format": 1, "campaign": 5}).encode(),
    json.dumps({"format": 1, "campaign": {"parameters": "x"}, "parameter_columns": 3}).encode(),
]


@pytest.mark.parametrize("raw", DAMAGED_METADATA)
def test_damaged_metadata_is_one_line_exit_2(
    done: tuple[Campaign, Path, Path], tmp_path: Path, raw: bytes
) -> None:
    _campaign, file, full = done
    out = _with_metadata(full, tmp_path / "m.parquet", raw)
    res = CliRunner().invoke(
        cli, ["sweep", str(file), "--out", str(out), "--resume", "--workers", "1"]
    )
    assert res.exit_code == 2, (res.output, res.exception)
    assert isinstance(res.exception, SystemExit) and "Traceback" not in res.output
    assert res.output.count("hil: error:") == 1 and len(res.output.strip().splitlines()) == 1


# -- the campaign's ranges, and a sweep whose runs all fail ---------------------------------

OUT_OF_RANGE = [
    ('[base]\nrig = "single"\ninitial_angle_rad = 1e300\n', "initial_angle_rad must be in"),
    (
        '[base]\nrig = "single"\n[disturbance]\nt_start_s = 0.1\nwidth_s = 0.1\nforce_N = 1e300\n',
        "force_N must be in [-1000, 1000] N",
    ),
    (
        '[base]\nrig = "single"\n[[parameter]]\nname = "initial_angle_rad"\n'
        'distribution = "uniform"\nlow = -1e300\nhigh = 0.0\n',
        "low must be in [-pi, pi]",
    ),
    (
        '[base]\nrig = "single"\n[[parameter]]\nname = "initial_angle_rad"\n'
        'distribution = "normal"\nmean = 0.0\nstd = 1.0\n',
        "low (mean -+ 10 std) must be in [-pi, pi]",
    ),
    ('[base]\nrig = "single"\neta = 1e300\n', "eta must be in"),
    ("[stability]\ntheta_max_rad = 1e300\n", "theta_max_rad must be in"),
]


@pytest.mark.parametrize(("text", "needle"), OUT_OF_RANGE)
def test_campaign_values_are_range_checked(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[campaign]\nname = "r"\nruns = 1\n' + text, encoding="utf-8")
    res = CliRunner().invoke(cli, ["sweep", str(path), "--out", str(tmp_path / "o.parquet")])
    assert res.exit_code == 2, res.output
    assert needle in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "o.parquet").exists()


def test_a_sweep_whose_runs_all_fail_exits_1(
    done: tuple[Campaign, Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every run refused by the simulation ("math domain error", as force_N = 1e300 did)."""
    import hil.run.runner

    def refuse(*_a: Any, **_k: Any) -> Any:
        raise ValueError("math domain error")

    monkeypatch.setattr(hil.run.runner, "run_once", refuse)
    _campaign, file, _full = done
    out = tmp_path / "o.parquet"
    res = CliRunner().invoke(cli, ["sweep", str(file), "--out", str(out), "--workers", "1"])
    assert res.exit_code == 1, res.output
    assert "hil: error: all 6 runs failed" in res.output and "math domain error" in res.output
    assert out.exists()  # the rows say why, for --resume and for the record


# -- fuzzers ----------------------------------------------------------------------------------

values = st.one_of(
    st.none(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=6),
)


@FUZZ
@given(data=st.data())
@example(data=None)
def test_fuzz_damaged_rows_keep_only_what_an_uninterrupted_run_has(
    done: tuple[Campaign, Path, Path], data: Any
) -> None:
    """Any damage to any cells, rows dropped or duplicated: the kept rows are exactly
    rows of the uninterrupted campaign, and nothing raises."""
    campaign, _file, full = done
    reference = {r["run_id"]: r for r in pq.read_table(full).to_pylist()}
    rows = [dict(r) for r in reference.values()]
    if data is not None:
        for _ in range(data.draw(st.integers(1, 4))):
            op = data.draw(st.sampled_from(["cell", "drop", "dup"]))
            if not rows:
                break
            i = data.draw(st.integers(0, len(rows) - 1))
            if op == "cell":
                col = data.draw(st.sampled_from(sorted(rows[i])))
                rows[i][col] = data.draw(values)
            elif op == "drop":
                rows.pop(i)
            else:
                rows.append(dict(rows[i]))
    else:
        rows[0]["seed"] = None
    try:
        table = pa.Table.from_pylist(rows)
    except (pa.ArrowException, OverflowError):
        return  # not even a table: read_results refuses the file
    kept, notes = kept_rows(campaign, table, read_results(full)[1])
    for rid, row in kept.items():
        assert row == reference[rid], (row, reference[rid])
    if len(kept) < len(reference):
        assert notes or len(rows) < len(reference)


@FUZZ
@given(raw=st.binary(max_size=200))
@example(raw=b'{"format": 1, "campaign": []}')
def test_fuzz_damaged_metadata_is_a_config_error(
    done: tuple[Campaign, Path, Path], tmp_path: Path, raw: bytes
) -> None:
    _campaign, _file, full = done
    path = _with_metadata(full, tmp_path / "f.parquet", raw)
    try:
        read_results(path)
    except ConfigError as err:
        assert "\n" not in str(err)


@FUZZ
@given(offset=st.integers(0, 10**6), byte=st.integers(0, 255), cut=st.booleans())
def test_fuzz_damaged_file_is_a_config_error_or_checked_rows(
    done: tuple[Campaign, Path, Path], tmp_path: Path, offset: int, byte: int, cut: bool
) -> None:
    campaign, _file, full = done
    data = bytearray(full.read_bytes())
    offset %= len(data)
    if cut:
        data = data[:offset]
    else:
        data[offset] = byte
    path = tmp_path / "d.parquet"
    path.write_bytes(bytes(data))
    try:
        table, meta = read_results(path)
    except ConfigError:
        return
    kept, _notes = kept_rows(campaign, table, meta)
    reference = {r["run_id"]: r for r in pq.read_table(full).to_pylist()}
    for rid, row in kept.items():
        assert row == reference[rid]


def test_a_results_file_that_cannot_be_written_is_one_line_exit_1(
    done: tuple[Campaign, Path, Path],
) -> None:
    """An OSError of pyarrow's writer (here: /proc takes no files) was a traceback."""
    _campaign, file, _full = done
    res = CliRunner().invoke(
        cli, ["sweep", str(file), "--out", "/proc/hil-results.parquet", "--workers", "1"]
    )
    assert res.exit_code == 1, (res.output, res.exception)
    assert isinstance(res.exception, SystemExit) and "Traceback" not in res.output
    assert res.output.strip().splitlines()[-1].startswith("hil: error: ")

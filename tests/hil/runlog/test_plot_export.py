"""Tests of hil.runlog.plotting, hil.runlog.export and the ``hil plot`` / ``hil export``
commands."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import can
import pytest
from click.testing import CliRunner

from hil.cli.logs import export as export_cmd
from hil.cli.logs import plot as plot_cmd
from hil.control.design import build_controller
from hil.errors import ConfigError, HilError
from hil.runlog.export import (
    PYARROW_MISSING,
    can_messages,
    export_run,
    signal_table,
    wall_clock_base_s,
)
from hil.runlog.mcap_read import read_run
from hil.runlog.plotting import make_figure, plot_runs, run_series
from hil.runlog.recording import McapRecorder
from tests.hil.runlog.synthetic import unit_rig, write_synthetic_run

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("runs")
    rig = unit_rig()
    return {
        "lqr": write_synthetic_run(d / "lqr.mcap", n_cycles=100),
        "pidnnc": write_synthetic_run(
            d / "pidnnc.mcap", controller=build_controller("pidnnc", rig, eta=1e-4), n_cycles=100
        ),
    }


# -- plot ----------------------------------------------------------------------------------


def test_plot_writes_png(runs: dict[str, Path], tmp_path: Path) -> None:
    out = plot_runs([read_run(runs["lqr"])], tmp_path / "fig.png")
    data = out.read_bytes()
    assert data.startswith(PNG_MAGIC)
    assert len(data) > 10_000  # a real figure, not an empty canvas


def test_figure_panels_and_legend(runs: dict[str, Path]) -> None:
    lqr = run_series(read_run(runs["lqr"]))
    pid = run_series(read_run(runs["pidnnc"]))
    assert lqr.dw == {}  # LQR logs no weights
    # PD nodes on 2 outputs: w2j and w3j, i.e. four weight-change series, 0 at k = 0.
    assert sorted(pid.dw) == ["Δw21", "Δw22", "Δw31", "Δw32"]
    assert all(v[0] == 0.0 for v in pid.dw.values())
    fig = make_figure([lqr])
    assert len(fig.axes) == 4  # x, angles, u, lateness
    fig = make_figure([lqr, pid])
    assert len(fig.axes) == 5  # + weights
    x_ax = fig.axes[0]
    assert x_ax.get_ylabel() == "Displacement (m)"
    assert fig.axes[-1].get_xlabel() == "Time (s)"
    labels = [t.get_text() for t in x_ax.get_legend().get_texts()]
    assert labels == ["lqr (lqr)", "pidnnc (pidnnc)"]
    # The plotted displacement is the logged y[0] against the logged t.
    line = x_ax.get_lines()[0]
    fb = read_run(runs["lqr"]).topic("/feedback")
    assert list(line.get_xdata()) == [f["t"] for f in fb]
    assert list(line.get_ydata()) == [f["y"][0] for f in fb]


def test_cli_plot_compare(runs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "cmp.png"
    r = CliRunner().invoke(
        plot_cmd, [str(runs["lqr"]), "--compare", str(runs["pidnnc"]), "-o", str(out)]
    )
    assert r.exit_code == 0, r.output
    assert "2 runs" in r.stdout
    assert out.read_bytes().startswith(PNG_MAGIC)
    r = CliRunner().invoke(plot_cmd, [str(tmp_path / "none.mcap")])
    assert r.exit_code == 2 and r.stderr.startswith("hil: error:")


# -- export: CAN ---------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["blf", "asc"])
def test_export_can_round_trips_through_logreader(
    runs: dict[str, Path], tmp_path: Path, fmt: str
) -> None:
    runlog = read_run(runs["lqr"])
    res = export_run(runlog, fmt, tmp_path / f"frames.{fmt}")
    # Hand count from the synthetic run: per cycle 2 tx (SYNC, command) + 2 rx (encoders).
    assert res.rows == 100 * 4
    with can.LogReader(res.path) as reader:
        got = list(reader)
    expected = can_messages(runlog)
    assert len(got) == len(expected) == 400
    assert [(g.arbitration_id, bytes(g.data), g.is_rx) for g in got] == [
        (e.arbitration_id, bytes(e.data), e.is_rx) for e in expected
    ]
    # Both formats store times relative to the first frame: ASC to 1 µs, BLF to 1 ns.
    tol = 1e-6 if fmt == "asc" else 1e-8
    for g, e in zip(got, expected, strict=True):
        assert g.timestamp - got[0].timestamp == pytest.approx(
            e.timestamp - expected[0].timestamp, abs=tol
        )
    # Time order: rx of cycle k (t + 0.1 ms) after its tx (t + 0, 10 µs).
    assert [g.is_rx for g in got[:4]] == [False, False, True, True]


def test_export_blf_of_a_wall_clock_run_has_unix_times(tmp_path: Path) -> None:
    # Real-time runs log wall-clock ns; the host frame clock starts near 0. Cycle k wakes
    # at log time T0 + k * 5 ms and sends its SYNC at frame time 0.5 s + k * 5 ms, so the
    # frame clock's Unix base is T0 - 0.5 s.
    t0_ns = 1_700_000_000 * 10**9
    path = tmp_path / "rt.mcap"
    with McapRecorder(path) as rec:
        for k in range(3):
            frame = {"t": 0.5 + k * 0.005, "id": 0x20 + k, "data": "0100"}
            rec.write("/can/tx", t0_ns + k * 5_000_000, {"k": k, "frames": [frame]})
    runlog = read_run(path)
    assert wall_clock_base_s(runlog) == pytest.approx(1_700_000_000.0 - 0.5, abs=1e-6)
    res = export_run(runlog, "blf", tmp_path / "rt.blf")
    with can.LogReader(res.path) as reader:
        got = list(reader)
    assert [g.arbitration_id for g in got] == [0x20, 0x21, 0x22]
    for k, g in enumerate(got):
        assert g.timestamp == pytest.approx(1_700_000_000.0 + k * 0.005, abs=1e-5)
    # A lockstep log (log time k * T from 0) has no wall clock.
    lock = tmp_path / "lock.mcap"
    with McapRecorder(lock) as rec:
        rec.write("/can/tx", 5_000_000, {"k": 1, "frames": [{"t": 0.5, "id": 1, "data": ""}]})
    assert wall_clock_base_s(read_run(lock)) == 0.0


def test_export_can_needs_matching_suffix(runs: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"\.blf"):
        export_run(read_run(runs["lqr"]), "blf", tmp_path / "frames.txt")
    with pytest.raises(ConfigError, match="unknown export format"):
        export_run(read_run(runs["lqr"]), "mf4", tmp_path / "frames.mf4")


# -- export: signals -----------------------------------------------------------------------


def test_export_csv_exact_values(runs: dict[str, Path], tmp_path: Path) -> None:
    runlog = read_run(runs["pidnnc"])
    res = export_run(runlog, "csv", tmp_path / "s.csv")
    assert res.rows == 100
    with res.path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == [
        "k",
        "t_s",
        "x_m",
        "theta_rad",
        "u_mps2",
        "u_raw_mps2",
        "saturated",
        "late_us",
        "compute_us",
        "card_time_s",
        "seq",
    ]
    fb = runlog.topic("/feedback")
    cmd = runlog.topic("/command")
    for row, f, c in zip(rows, fb, cmd, strict=True):
        assert int(row["k"]) == f["k"] == c["k"]
        # floats are written with repr, so they read back bit for bit
        assert float(row["x_m"]) == f["y"][0] and float(row["theta_rad"]) == f["y"][1]
        assert float(row["u_mps2"]) == c["u"] and float(row["u_raw_mps2"]) == c["u_raw"]
        assert row["saturated"] == ("1" if c["saturated"] else "0")


def test_signal_table_marks_missing_command(tmp_path: Path) -> None:
    from hil.control.controllers.lqr import LqrController

    # Uncontrolled: the last feedback sample trips 'fallen' and has no command.
    path = write_synthetic_run(
        tmp_path / "fall.mcap", controller=LqrController([0, 0, 0, 0]), n_cycles=400
    )
    header, rows = signal_table(read_run(path))
    last = dict(zip(header, rows[-1], strict=True))
    assert last["u_mps2"] is None and last["late_us"] is None
    assert abs(last["theta_rad"]) > unit_rig().safety.theta_max_rad


def test_export_parquet_without_pyarrow(
    runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow -> ImportError
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(HilError) as exc:
        export_run(read_run(runs["lqr"]), "parquet", tmp_path / "s.parquet")
    assert str(exc.value) == PYARROW_MISSING
    assert not (tmp_path / "s.parquet").exists()
    r = CliRunner().invoke(
        export_cmd, [str(runs["lqr"]), "--format", "parquet", "-o", str(tmp_path / "s.parquet")]
    )
    assert r.exit_code == 1
    assert r.stderr == f"hil: error: {PYARROW_MISSING}\n"


def test_export_parquet_round_trip(runs: dict[str, Path], tmp_path: Path) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    runlog = read_run(runs["lqr"])
    res = export_run(runlog, "parquet", tmp_path / "s.parquet")
    table = pq.read_table(res.path)
    assert table.num_rows == 100
    assert table.column("u_mps2").to_pylist() == [c["u"] for c in runlog.topic("/command")]
    assert table.column("k").to_pylist() == list(range(100))


def test_cli_export_default_output(runs: dict[str, Path], tmp_path: Path) -> None:
    src = tmp_path / "copy.mcap"
    src.write_bytes(runs["lqr"].read_bytes())
    r = CliRunner().invoke(export_cmd, [str(src), "--format", "asc"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "copy.asc").exists()
    assert "400 frames" in r.stdout


def test_foxglove_layout_paths() -> None:
    layout = json.loads((Path(__file__).parents[3] / "docs" / "foxglove-layout.json").read_text())
    paths = {p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])}
    assert {"/feedback.y[0]", "/feedback.y[1]", "/command.u", "/timing.late_us"} <= paths

    # Every panel in the mosaic is configured, and every configured panel is in the mosaic.
    def leaves(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        assert isinstance(node, dict)
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(layout["configById"])

"""What ``hil info``, ``plot``, ``export`` and ``replay`` do with logs they cannot use.

An empty file, 100 random bytes and the first 100 bytes of a real log (magic and
header, no record complete) are one line ``hil: error: ...`` and exit 2, and no output
file; a real log cut in half stays readable up to the cut; a real ``hil sim`` log is
summarised by ``hil info`` and refused (exit 2, one line, no output file) by the
commands that need a host run log. A host run log with nothing to plot or export is
refused the same way.
"""

from __future__ import annotations

import random
import warnings
from pathlib import Path

import click
import pytest
from click.testing import CliRunner, Result
from mcap.reader import make_reader

from hil.cli.logs import export as export_cmd
from hil.cli.logs import info as info_cmd
from hil.cli.logs import plot as plot_cmd
from hil.cli.logs import replay as replay_cmd
from hil.errors import ExitCode
from hil.runlog.contents import require_data
from hil.runlog.mcap_read import RunLogError, read_run
from hil.runlog.plotting import plot_runs
from hil.runlog.recording import McapRecorder
from tests.hil.runlog.synthetic import unit_rig


def _bad_inputs(tmp_path: Path, real: Path) -> dict[str, Path]:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    rnd = tmp_path / "random.mcap"
    rnd.write_bytes(random.Random(9).randbytes(100))
    head = tmp_path / "head100.mcap"
    head.write_bytes(real.read_bytes()[:100])
    return {"empty": empty, "random": rnd, "head100": head}


def _commands(out: Path) -> dict[str, tuple[click.Command, list[str]]]:
    """Each command with its arguments after the log path, writing into ``out``."""
    return {
        "info": (info_cmd, []),
        "info --json": (info_cmd, ["--json"]),
        "plot": (plot_cmd, ["-o", str(out / "fig.png")]),
        "export csv": (export_cmd, ["--format", "csv", "-o", str(out / "t.csv")]),
        "export asc": (export_cmd, ["--format", "asc", "-o", str(out / "t.asc")]),
        "replay --verify": (replay_cmd, ["--verify"]),
        "replay --controller": (replay_cmd, ["--controller", "lqr", "-o", str(out / "cf.mcap")]),
        "replay --to": (replay_cmd, ["--to", "vcan", "--speed", "0"]),
    }


def _one_error_line(r: Result, needle: str) -> None:
    assert r.exit_code == ExitCode.USAGE, (r.exit_code, r.output)
    assert r.stdout == ""
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("hil: error: "), r.stderr
    assert needle in lines[0], lines[0]
    assert "Traceback" not in r.output and "Warning" not in r.output


@pytest.mark.parametrize("what", ["empty", "random", "head100"])
def test_unreadable_files_are_one_line_and_exit_2(
    real_runs: dict[str, Path], tmp_path: Path, what: str
) -> None:
    path = _bad_inputs(tmp_path, real_runs["lqr"])[what]
    needle = "not an MCAP file" if what == "random" else "holds no log data"
    out = tmp_path / "out"
    out.mkdir()
    for name, (cmd, args) in _commands(out).items():
        r = CliRunner().invoke(cmd, [str(path), *args])
        try:
            _one_error_line(r, needle)
        except AssertionError as err:
            raise AssertionError(f"{name} on {what}: {err}") from err
    assert list(out.iterdir()) == []  # no output file, not even an empty one


def test_require_data_tells_empty_from_cut_and_complete(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RunLogError, match=r"holds no log data \(0 bytes\): the file is empty"):
        require_data(read_run(empty))
    nothing = tmp_path / "nothing.mcap"
    McapRecorder(nothing).close()  # a complete file with no message and no metadata
    with pytest.raises(RunLogError, match="a complete MCAP file with no messages"):
        require_data(read_run(nothing))
    meta_only = tmp_path / "meta.mcap"
    with McapRecorder(meta_only) as rec:
        rec.run_config({"rig": unit_rig().to_dict()})
    require_data(read_run(meta_only))  # the configuration is something to show


def _cut_after_the_largest_chunk(src: Path, dst: Path) -> Path:
    """``src`` cut 20 bytes into the record after its largest chunk but the last, as a
    kill leaves a file (a 2 s lockstep run ran too fast for the recorder's time-based
    flushes: its cycles are in one chunk, and the last chunk follows the final event)."""
    with src.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 2
    big = max(chunks[:-1], key=lambda c: c.chunk_length)
    data = src.read_bytes()
    cut_at = big.chunk_start_offset + big.chunk_length + 20
    assert cut_at < len(data)
    dst.write_bytes(data[:cut_at])
    return dst


def test_truncated_real_log_stays_readable(real_runs: dict[str, Path], tmp_path: Path) -> None:
    cut = _cut_after_the_largest_chunk(real_runs["lqr"], tmp_path / "cut.mcap")
    runlog = read_run(cut)
    n = runlog.recovered_count  # the scene's too: info and the note count what was read
    assert runlog.truncated and 0 < n < read_run(real_runs["lqr"]).recovered_count
    assert runlog.topic("/feedback")
    r = CliRunner().invoke(info_cmd, [str(cut)])
    assert r.exit_code == 0, r.output
    assert f"truncated: {n} messages recovered up to t = " in r.stdout
    assert r.stderr == ""
    note = f"hil: note: {cut} is truncated; using the {n} messages recovered\n"
    r = CliRunner().invoke(plot_cmd, [str(cut), "-o", str(tmp_path / "cut.png")])
    assert r.exit_code == 0, r.output
    assert r.stderr == note and (tmp_path / "cut.png").stat().st_size > 0
    r = CliRunner().invoke(export_cmd, [str(cut), "--format", "csv"])
    assert r.exit_code == 0, r.output
    rows = (tmp_path / "cut.csv").read_text().splitlines()
    assert r.stdout == f"wrote {tmp_path / 'cut.csv'} ({len(rows) - 1} rows)\n"
    assert 0 < len(rows) - 1 <= 400
    r = CliRunner().invoke(replay_cmd, [str(cut), "--verify"])
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith("OK: ") and "file truncated" in r.stdout


def test_sim_log_is_refused_where_a_run_is_needed(sim_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    for name, (cmd, args) in _commands(out).items():
        r = CliRunner().invoke(cmd, [str(sim_log), *args])
        if name.startswith("info"):
            assert r.exit_code == 0, r.output
            continue
        what = "hil " + name.split()[0]
        try:
            _one_error_line(r, "is a hil sim log (the simulated card's own log), not a host")
            assert f"{what} needs the log 'hil run --log' wrote" in r.stderr
        except AssertionError as err:
            raise AssertionError(f"{name}: {err}") from err
    assert list(out.iterdir()) == []


def test_run_without_cycles_has_nothing_to_plot_or_export(tmp_path: Path) -> None:
    # A run stopped during its handshake: configuration and events, no cycle.
    path = tmp_path / "no-cycles.mcap"
    with McapRecorder(path) as rec:
        rec.run_config({"rig": unit_rig().to_dict(), "period_s": 0.005})
        rec.write("/events", 0, {"t": 0.0, "kind": "CardTimeout", "message": "no HelloReply"})
    r = CliRunner().invoke(info_cmd, [str(path)])
    assert r.exit_code == 0 and "stop:       CardTimeout" in r.stdout
    out = tmp_path / "out"
    out.mkdir()
    cmds = _commands(out)
    for name, needle in (
        ("plot", "nothing to plot: no /feedback or /command"),
        ("export csv", "no cycles (/feedback, /command, /timing) to export"),
        ("export asc", "no CAN frames (/can/rx, /can/tx) to export"),
        ("replay --to", "no host-to-card frames (/can/tx) to replay"),
    ):
        cmd, args = cmds[name]
        _one_error_line(CliRunner().invoke(cmd, [str(path), *args]), needle)
    assert list(out.iterdir()) == []


def test_plot_of_commands_without_feedback_has_no_matplotlib_warnings(tmp_path: Path) -> None:
    path = tmp_path / "cmds.mcap"
    with McapRecorder(path) as rec:
        rec.run_config({"period_s": 0.005})
        for k in range(3):
            rec.write("/command", k * 5_000_000, {"k": k, "t": k * 0.005, "u": 0.1 * k})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = plot_runs([read_run(path)], tmp_path / "cmds.png")
    assert out.stat().st_size > 0

"""Export a run log: raw CAN frames to python-can log formats, signals to CSV/Parquet.

* ``blf``/``asc``: every logged frame (``/can/rx`` and ``/can/tx``, merged in time order)
  through :class:`can.Logger`, so any tool that reads Vector logs (or python-can's
  :class:`can.LogReader`) can open them. Timestamps are the logged host frame times,
  moved to Unix time for a real-time run (:func:`wall_clock_base_s`); a lockstep run has
  no wall clock, so its times start near 0 (the files' start date then reads 1970).
  ``is_rx`` tells direction: rx = card to host.
* ``csv`` (stdlib :mod:`csv`) / ``parquet`` (optional ``pyarrow``): one row per cycle with
  the feedback outputs, the command and the loop timing.

Nothing here prints.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import can

from hil.errors import ConfigError, HilError
from hil.runlog.contents import logged_frames, require_host_log, run_metadata
from hil.runlog.mcap_read import RunLog, RunLogError

__all__ = [
    "CAN_FORMATS",
    "FORMATS",
    "SIGNAL_FORMATS",
    "ExportResult",
    "can_messages",
    "default_output",
    "export_can",
    "export_csv",
    "export_parquet",
    "export_run",
    "signal_table",
    "wall_clock_base_s",
]

CAN_FORMATS: Final = ("blf", "asc")
SIGNAL_FORMATS: Final = ("csv", "parquet")
FORMATS: Final = (*SIGNAL_FORMATS, *CAN_FORMATS)

PYARROW_MISSING: Final = "parquet export needs pyarrow: pip install pyarrow"


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote.

    Attributes:
        path: the output file.
        fmt: the format.
        rows: rows (signals) or frames (CAN) written.
    """

    path: Path
    fmt: str
    rows: int


def default_output(run_path: str | os.PathLike[str], fmt: str) -> Path:
    """``RUN.mcap`` -> ``RUN.<fmt>`` next to it."""
    return Path(run_path).with_suffix(f".{fmt}")


_WALL_CLOCK_NS: Final = 10**18  # log times above this (Sept 2001) are Unix wall-clock times


def wall_clock_base_s(runlog: RunLog) -> float:
    """Offset that turns logged frame times into Unix times, s (0.0 if unknown).

    A real-time run's log times are wall-clock ns, and the log time of cycle k >= 1 is
    the moment the loop woke, just before it sent that cycle's first frame (the SYNC):
    ``log_time - t(first frame)`` maps the host frame clock to wall-clock time, to within
    the SYNC's send latency. A lockstep run's log times are ``k * T`` from 0: no base.
    """
    tx = runlog.topic("/can/tx")
    for msg in tx[1:2] or tx[:1]:
        ns = msg.get("log_time_ns")
        frames = msg.get("frames") or []
        if isinstance(ns, int) and ns > _WALL_CLOCK_NS and frames:
            t = frames[0].get("t")
            if isinstance(t, int | float):
                return ns / 1e9 - float(t)
    return 0.0


def can_messages(runlog: RunLog, *, base_s: float = 0.0) -> list[can.Message]:
    """All logged frames, rx and tx, sorted by timestamp (a stable sort: frames of one
    direction keep their logged order). ``base_s`` is added to every timestamp.

    Raises:
        RunLogError: a frame record is malformed.
    """
    frames = logged_frames(runlog, "/can/rx") + logged_frames(runlog, "/can/tx")
    if base_s:
        for msg in frames:
            msg.timestamp += base_s
    return sorted(frames, key=lambda m: m.timestamp)


def export_can(runlog: RunLog, out_path: str | os.PathLike[str]) -> int:
    """Write all frames to ``out_path`` (``.blf`` or ``.asc``) through :class:`can.Logger`.

    Returns:
        The number of frames written.

    Raises:
        ConfigError: the suffix is not ``.blf``/``.asc``.
        RunLogError: the log has no frames (nothing is written).
        HilError: the file cannot be written.
    """
    out = Path(out_path)
    if out.suffix.lower().lstrip(".") not in CAN_FORMATS:
        raise ConfigError(f"CAN export writes .blf or .asc files, not '{out.name}'")
    messages = can_messages(runlog, base_s=wall_clock_base_s(runlog))
    if not messages:
        raise RunLogError(f"{runlog.path}: no CAN frames (/can/rx, /can/tx) to export")
    try:
        writer = can.Logger(str(out))
        try:
            for msg in messages:
                writer.on_message_received(msg)
        finally:
            writer.stop()
    except OSError as err:
        raise HilError(f"cannot write {out}: {err.strerror or err}") from err
    return len(messages)


def _output_columns(meta: Mapping[str, Any], n: int) -> list[str]:
    names = meta.get("outputs")
    if not (isinstance(names, list) and len(names) >= n):
        names = ["x"] + [f"y{j}" for j in range(1, n)]
    units: list[str] = []
    rig = meta.get("rig")
    tables = rig.get("tables") if isinstance(rig, Mapping) else None
    encs = tables.get("encoders") if isinstance(tables, Mapping) else None
    if isinstance(encs, list):
        units = [str(e.get("unit", "")) if isinstance(e, Mapping) else "" for e in encs]
    cols = []
    for j in range(n):
        unit = units[j] if j < len(units) and units[j] else ""
        cols.append(f"{names[j]}_{unit}" if unit else str(names[j]))
    return cols


def signal_table(runlog: RunLog) -> tuple[list[str], list[list[Any]]]:
    """One row per cycle ``k`` (sorted), columns::

        k, t_s, <output>_<unit>..., u_mps2, u_raw_mps2, saturated, late_us, compute_us,
        card_time_s, seq

    A value absent from the log (a cycle without a command, a truncated tail) is None;
    a non-finite value logged as null is None too.
    """
    meta = run_metadata(runlog)
    feedback = {int(m["k"]): m for m in runlog.topic("/feedback") if isinstance(m.get("k"), int)}
    commands = {int(m["k"]): m for m in runlog.topic("/command") if isinstance(m.get("k"), int)}
    timing = {int(m["k"]): m for m in runlog.topic("/timing") if isinstance(m.get("k"), int)}
    n_out = max((len(m.get("y") or []) for m in feedback.values()), default=0)
    out_cols = _output_columns(meta, n_out)
    header = [
        "k",
        "t_s",
        *out_cols,
        "u_mps2",
        "u_raw_mps2",
        "saturated",
        "late_us",
        "compute_us",
        "card_time_s",
        "seq",
    ]
    rows: list[list[Any]] = []
    for k in sorted(set(feedback) | set(commands) | set(timing)):
        fb = feedback.get(k, {})
        cmd = commands.get(k, {})
        tim = timing.get(k, {})
        y = fb.get("y") or []
        t = fb.get("t", cmd.get("t"))
        rows.append(
            [
                k,
                t,
                *[y[j] if j < len(y) else None for j in range(n_out)],
                cmd.get("u"),
                cmd.get("u_raw"),
                cmd.get("saturated"),
                tim.get("late_us"),
                tim.get("compute_us"),
                fb.get("card_time_s"),
                fb.get("seq"),
            ]
        )
    return header, rows


def _signal_rows(runlog: RunLog) -> tuple[list[str], list[list[Any]]]:
    header, rows = signal_table(runlog)
    if not rows:
        raise RunLogError(f"{runlog.path}: no cycles (/feedback, /command, /timing) to export")
    return header, rows


def _csv_cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return str(v)


def export_csv(runlog: RunLog, out_path: str | os.PathLike[str]) -> int:
    """Write :func:`signal_table` as CSV (floats with ``repr``: exact; empty = absent).

    Returns:
        Rows written (without the header).

    Raises:
        RunLogError: the log has no cycles (nothing is written).
        HilError: the file cannot be written.
    """
    header, rows = _signal_rows(runlog)
    out = Path(out_path)
    try:
        with out.open("w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            for row in rows:
                w.writerow([_csv_cell(v) for v in row])
    except OSError as err:
        raise HilError(f"cannot write {out}: {err.strerror or err}") from err
    return len(rows)


def _column_type(values: Sequence[Any]) -> str:
    kinds = {type(v) for v in values if v is not None}
    if kinds <= {bool}:
        return "bool"
    if kinds <= {int}:
        return "int64"
    return "float64"


def export_parquet(runlog: RunLog, out_path: str | os.PathLike[str]) -> int:
    """Write :func:`signal_table` as Parquet (needs the optional ``pyarrow``).

    Returns:
        Rows written.

    Raises:
        RunLogError: the log has no cycles (nothing is written).
        HilError: pyarrow is not installed (:data:`PYARROW_MISSING`), or writing failed.
    """
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:
        raise HilError(PYARROW_MISSING) from err
    header, rows = _signal_rows(runlog)
    types = {"bool": pa.bool_(), "int64": pa.int64(), "float64": pa.float64()}
    arrays = {}
    for i, name in enumerate(header):
        col = [r[i] for r in rows]
        kind = _column_type(col)
        if kind == "float64":
            col = [None if v is None else float(v) for v in col]
        arrays[name] = pa.array(col, type=types[kind])
    table = pa.table(arrays)
    out = Path(out_path)
    try:
        pq.write_table(table, str(out))
    except OSError as err:
        raise HilError(f"cannot write {out}: {err}") from err
    return len(rows)


def export_run(
    runlog: RunLog, fmt: str, out_path: str | os.PathLike[str] | None = None
) -> ExportResult:
    """Export ``runlog`` in ``fmt`` (one of :data:`FORMATS`) to ``out_path``
    (default: the run's path with the format's suffix).

    Raises:
        ConfigError: unknown format, a CAN output with the wrong suffix, or the output
            would overwrite the run log.
        RunLogError: a ``hil sim`` log, or nothing to export (no cycles, no frames);
            no file is written then.
        HilError: the output cannot be written, or pyarrow is missing for parquet.
    """
    require_host_log(runlog, "hil export")
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise ConfigError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    out = Path(out_path) if out_path is not None else default_output(runlog.path, fmt)
    if out.resolve() == Path(runlog.path).resolve():
        raise ConfigError(f"refusing to overwrite the run log {runlog.path}")
    if fmt in CAN_FORMATS:
        if out.suffix.lower() != f".{fmt}":
            raise ConfigError(
                f"--format {fmt} needs an output ending in .{fmt} (python-can picks the "
                f"writer by suffix), got '{out.name}'"
            )
        n = export_can(runlog, out)
    elif fmt == "csv":
        n = export_csv(runlog, out)
    else:
        n = export_parquet(runlog, out)
    return ExportResult(path=out, fmt=fmt, rows=n)

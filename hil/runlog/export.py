"""Export a run log: raw CAN frames to python-can log formats, signals to CSV/Parquet.

* ``blf``/``asc``: every logged frame (``/can/rx`` and ``/can/tx``, merged in time order)
  through :class:`can.Logger`, so any tool that reads Vector logs (or python-can's
  :class:`can.LogReader`) can open them. A real-time run keeps its measured host frame
  times, moved to Unix time (:func:`wall_clock_base_s`). A lockstep run ran as fast as the
  CPU allowed, so its measured times are meaningless (a 10 s run lasts ~0.7 s): its frames
  are stamped on the simulated time axis instead (:func:`lockstep_messages`), cycle k at
  the MCAP log time ``k * T`` plus :data:`LOCKSTEP_FRAME_STEP_S` per frame before it in
  that cycle, so the export lines up with the MCAP, the SYNCs are ``T`` apart and
  ``python -m can.player`` replays it at the rig's speed; its times start at 0 (the
  files' start date then reads 1970). ``is_rx`` tells direction: rx = card to host.
* ``csv`` (stdlib :mod:`csv`) / ``parquet`` (optional ``pyarrow``): one row per cycle with
  the feedback outputs, the command and the loop timing, the same types in both
  (``saturated`` true/false); the Parquet file carries the run's provenance and the
  columns' units as key-value metadata (:func:`parquet_metadata`).

Nothing here prints.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import can

from hil.errors import ConfigError, HilError
from hil.provenance import versions
from hil.runlog.contents import logged_frames, require_host_log, run_metadata
from hil.runlog.mcap_read import RunLog, RunLogError

__all__ = [
    "CAN_FORMATS",
    "EXPORT_FORMAT",
    "FORMATS",
    "LOCKSTEP_FRAME_STEP_S",
    "SIGNAL_FORMATS",
    "ExportResult",
    "can_messages",
    "column_units",
    "default_output",
    "export_can",
    "export_csv",
    "export_parquet",
    "export_run",
    "is_lockstep",
    "lockstep_messages",
    "parquet_metadata",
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


LOCKSTEP_FRAME_STEP_S: Final = 10e-6
"""Spacing of the frames of one cycle in a lockstep export, s (shrunk to fit in a cycle)."""


def is_lockstep(runlog: RunLog) -> bool:
    """Whether ``runlog`` is of a lockstep run (run metadata ``lockstep`` is true)."""
    return run_metadata(runlog).get("lockstep") is True


def _frames_with_cycle(runlog: RunLog, topic: str) -> list[tuple[int, can.Message]]:
    """(log time ns of its message, frame) for every frame of ``topic``, in logged order."""
    frames = logged_frames(runlog, topic)
    cycles = [
        int(m.get("log_time_ns", 0))
        for m in runlog.topic(topic)
        for _ in range(len(m.get("frames") or []))
    ]
    return list(zip(cycles, frames, strict=True))


def lockstep_messages(runlog: RunLog) -> list[can.Message]:
    """All frames of a lockstep log, rx and tx, stamped on the simulated time axis.

    The frames logged with one log time (cycle k's rx and tx messages: ``k * T``) keep
    their measured order (host frame time; a stable sort) and are stamped
    ``k * T + i * step``, i their rank in the cycle, ``step`` :data:`LOCKSTEP_FRAME_STEP_S`
    or less so that all of them stay inside the cycle (before ``(k + 1) * T``).

    Raises:
        RunLogError: a frame record is malformed.
    """
    period_s = run_metadata(runlog).get("period_s")
    by_cycle: dict[int, list[can.Message]] = {}
    for topic in ("/can/rx", "/can/tx"):
        for ns, msg in _frames_with_cycle(runlog, topic):
            by_cycle.setdefault(ns, []).append(msg)
    out: list[can.Message] = []
    for ns in sorted(by_cycle):
        group = sorted(by_cycle[ns], key=lambda m: m.timestamp)
        step = LOCKSTEP_FRAME_STEP_S
        if isinstance(period_s, int | float) and period_s > 0:
            step = min(step, float(period_s) / (len(group) + 1))
        for i, msg in enumerate(group):
            msg.timestamp = ns / 1e9 + i * step
        out += group
    return out


def can_messages(runlog: RunLog, *, base_s: float | None = None) -> list[can.Message]:
    """All logged frames, rx and tx, in time order, stamped as the export writes them.

    A lockstep log: :func:`lockstep_messages`. Otherwise the measured host frame times
    plus ``base_s`` (default :func:`wall_clock_base_s`: Unix times), sorted (a stable
    sort: frames of one direction keep their logged order).

    Raises:
        RunLogError: a frame record is malformed.
    """
    if is_lockstep(runlog):
        return lockstep_messages(runlog)
    if base_s is None:
        base_s = wall_clock_base_s(runlog)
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
    messages = can_messages(runlog)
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


def _output_columns(meta: Mapping[str, Any], n: int) -> list[tuple[str, str]]:
    """(column, unit) of the ``n`` outputs: ``<output>_<unit>`` from the rig's encoders."""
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
        cols.append((f"{names[j]}_{unit}" if unit else str(names[j]), unit))
    return cols


_FIXED_UNITS: Final = {
    "k": "1",
    "t_s": "s",
    "u_mps2": "m/s^2",
    "u_raw_mps2": "m/s^2",
    "saturated": "bool",
    "late_us": "us",
    "compute_us": "us",
    "card_time_s": "s",
    "seq": "1",
}
"""Units of the fixed columns (``"1"``: a count or index, ``"bool"``: true/false)."""


def column_units(runlog: RunLog) -> dict[str, str]:
    """Unit of every :func:`signal_table` column, in column order (``"1"``: a count or
    index; ``"bool"``: true/false; an output without a unit in the rig: ``""``)."""
    header, _ = signal_table(runlog)
    return _units(header, run_metadata(runlog))


def _units(header: Sequence[str], meta: Mapping[str, Any]) -> dict[str, str]:
    outputs = dict(_output_columns(meta, len(header) - len(_FIXED_UNITS)))
    return {c: _FIXED_UNITS.get(c, outputs.get(c, "")) for c in header}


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
    out_cols = [c for c, _ in _output_columns(meta, n_out)]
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
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return str(v)


def export_csv(runlog: RunLog, out_path: str | os.PathLike[str]) -> int:
    """Write :func:`signal_table` as CSV (floats with ``repr``: exact; empty = absent;
    ``saturated`` as ``true``/``false``, which pandas and pyarrow read as a bool, the
    type it has in the Parquet export).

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


EXPORT_FORMAT: Final = "hil-export/1"
"""Value of the Parquet key-value metadata ``format``."""


def _sha256(path: str | os.PathLike[str]) -> str | None:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except OSError:
        return None
    return h.hexdigest()


_SWEEP_RUN_FILE: Final = re.compile(r"run_(\d{6})\.mcap")


def parquet_metadata(runlog: RunLog, units: Mapping[str, str]) -> dict[str, str]:
    """The key-value metadata of a Parquet export (all values str; JSON where marked).

    ``format`` (:data:`EXPORT_FORMAT`), ``source`` (the log's absolute path),
    ``source_sha256``, ``run_id`` (only for a log ``hil sweep --keep-mcap`` kept,
    ``run_NNNNNN.mcap``: the sweep's run id), ``rig`` and ``controller`` (names),
    ``rig_config``/``controller_config`` (JSON: the run metadata's), ``backend``,
    ``lockstep`` (``true``/``false``), ``period_s``, ``git_revision`` and ``versions``
    (JSON) of the run, ``mode`` (a counterfactual's), ``exported_by`` (JSON: the
    versions exporting), and ``units`` (JSON: column -> unit, :func:`column_units`).
    A key the run metadata lacks is left out.
    """
    meta = run_metadata(runlog)
    out: dict[str, str] = {"format": EXPORT_FORMAT, "source": str(Path(runlog.path).resolve())}
    digest = _sha256(runlog.path)
    if digest is not None:
        out["source_sha256"] = digest
    run_id = meta.get("run_id")
    m = _SWEEP_RUN_FILE.fullmatch(Path(runlog.path).name)
    if run_id is None and m is not None:
        run_id = int(m.group(1))
    if run_id is not None:
        out["run_id"] = str(run_id)
    rig, ctrl = meta.get("rig"), meta.get("controller")
    if isinstance(rig, Mapping) and rig.get("name") is not None:
        out["rig"] = str(rig["name"])
    if isinstance(ctrl, Mapping) and ctrl.get("type") is not None:
        out["controller"] = str(ctrl["type"])
    for key, name in (("rig", "rig_config"), ("controller", "controller_config")):
        if key in meta:
            out[name] = json.dumps(meta[key], sort_keys=True)
    for key in ("backend", "git_revision", "mode"):
        if isinstance(meta.get(key), str):
            out[key] = meta[key]
    if isinstance(meta.get("lockstep"), bool):
        out["lockstep"] = "true" if meta["lockstep"] else "false"
    if isinstance(meta.get("period_s"), int | float):
        out["period_s"] = repr(float(meta["period_s"]))
    if "versions" in meta:
        out["versions"] = json.dumps(meta["versions"], sort_keys=True)
    out["exported_by"] = json.dumps(versions(), sort_keys=True)
    out["units"] = json.dumps(dict(units))
    return out


def export_parquet(runlog: RunLog, out_path: str | os.PathLike[str]) -> int:
    """Write :func:`signal_table` as Parquet (needs the optional ``pyarrow``), with the
    key-value metadata :func:`parquet_metadata` and each column's unit in its field
    metadata (``unit``).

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
    units = _units(header, run_metadata(runlog))
    types = {"bool": pa.bool_(), "int64": pa.int64(), "float64": pa.float64()}
    fields, arrays = [], []
    for i, name in enumerate(header):
        col = [r[i] for r in rows]
        kind = "bool" if name == "saturated" else _column_type(col)
        if kind == "float64":
            col = [None if v is None else float(v) for v in col]
        fields.append(pa.field(name, types[kind], metadata={"unit": units.get(name, "")}))
        arrays.append(pa.array(col, type=types[kind]))
    schema = pa.schema(fields, metadata=parquet_metadata(runlog, units))
    table = pa.Table.from_arrays(arrays, schema=schema)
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

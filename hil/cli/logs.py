"""``hil info``, ``replay``, ``plot``, ``export`` and ``recover``: working with run logs.

Standalone click commands; :func:`register` adds them to the ``hil`` group. Errors end
as one line on stderr (``hil: error: ...``) with these exit codes:

* 0: done (``replay --verify``: every command reproduced bit for bit);
* 1: ``replay --verify`` found a divergence, or another failure (writing an output);
* 2: a missing, empty, unreadable or corrupt log, a log with nothing the command can
  use (a ``hil sim`` log for replay/plot/export, a run without cycles or frames to plot
  or export) (:class:`RunLogError`), a bad option, or metadata that does not describe a
  rebuildable run (:class:`ConfigError`);
* 3: ``replay --to``: the bus cannot be opened;
* 130: interrupted.
"""

from __future__ import annotations

import json
import logging
import math
import sys
from contextlib import AbstractContextManager
from pathlib import Path
from typing import TYPE_CHECKING

import click

from hil.cli.common import errors_to_exit, printable
from hil.cli.controller import controller_option
from hil.cli.params import number
from hil.errors import ConfigError, ExitCode

if TYPE_CHECKING:
    from hil.control.tuning import AppliedChange
    from hil.runlog.mcap_read import RunLog

__all__ = ["export", "info", "plot", "recover", "register", "replay"]

log = logging.getLogger(__name__)

_PATH = click.Path(dir_okay=False, path_type=Path)


def _errors_to_exit() -> AbstractContextManager[None]:
    # RunLogError is a plain HilError (exit 1 in exit_code_for); a file that cannot be
    # read is a usage problem of these commands, hence 2. The reader (and mcap-python's
    # records) imported here, by the commands that read: not by every hil start.
    from hil.runlog.mcap_read import RunLogError

    return errors_to_exit({RunLogError: ExitCode.USAGE})


def _read(path: Path, what: str | None = None, *, note: bool = True) -> RunLog:
    """Read ``path``; refuse a log with nothing in it and, if ``what`` (the command) needs
    a host run log, a ``hil sim`` log; note a truncated file on stderr (``note``).

    Raises:
        RunLogError: unreadable, corrupt, empty, or a sim log where ``what`` needs a run.
    """
    from hil.runlog.contents import require_data, require_host_log
    from hil.runlog.mcap_read import read_run

    runlog = read_run(path)
    require_data(runlog)
    if what is not None:
        require_host_log(runlog, what)
    if note and runlog.truncated:
        click.echo(
            f"hil: note: {path} is truncated; "
            f"using the {runlog.recovered_count} messages recovered",
            err=True,
        )
    return runlog


# -- info --------------------------------------------------------------------------------


@click.command()
@click.argument("run", type=_PATH)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option(
    "--max-events",
    default=20,
    show_default=True,
    type=number("info --max-events"),
    help="Events listed in the text output.",
)
def info(run: Path, as_json: bool, max_events: int) -> None:
    """Summarise the log RUN: rig, controller, events, timing, performance; for a
    ``hil sim`` log: transport, clock, duration, frame counts, card events."""
    from hil.runlog.contents import log_kind
    from hil.runlog.info import format_info, info_dict, run_info
    from hil.runlog.sim_info import format_sim_info, sim_info, sim_info_dict

    with _errors_to_exit():
        runlog = _read(run, note=False)  # the summary says itself that it is truncated
        if log_kind(runlog) == "sim":
            si = sim_info(runlog)
            d, lines = sim_info_dict(si), format_sim_info(si, max_events=max_events)
        else:
            ri = run_info(runlog)
            d, lines = info_dict(ri), format_info(ri, max_events=max_events)
        if as_json:
            click.echo(json.dumps(d, indent=2, default=str))
            return
        for line in lines:
            click.echo(printable(line))


# -- replay ------------------------------------------------------------------------------


def _echo(text: str) -> None:
    """A line of output that may hold text from the log: escaped (:func:`printable`)."""
    click.echo(printable(text))


def _g(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v:.6g}"


@click.command()
@click.argument("run", type=_PATH)
@click.option(
    "--verify",
    is_flag=True,
    help="Re-run the logged controller offline on the logged feedback and check "
    "every command bit for bit (exit 1 on the first divergence).",
)
@controller_option(
    "none",
    "Open-loop counterfactual: this controller (a name, FILE.py:Class or "
    "package.module:Class) over the logged feedback.",
)
@click.option(
    "--eta", type=number("replay --eta"), default=None, help="Counterfactual PIDNNC: fixed eta."
)
@click.option(
    "--eta-mode",
    type=click.Choice(["fixed", "adaptive"]),
    default=None,
    help="Counterfactual PIDNNC: learning-rate mode.",
)
@click.option(
    "--gains",
    type=click.Choice(["designed", "paper"]),
    default="designed",
    show_default=True,
    help="Counterfactual: initial gains.",
)
@click.option(
    "-o",
    "--output",
    "out_path",
    type=_PATH,
    default=None,
    help="Counterfactual: output MCAP [default: RUN-<controller>-openloop.mcap].",
)
@click.option(
    "--to",
    "to_uri",
    default=None,
    help="Re-send the logged host-to-card frames: vcan (python-can virtual bus "
    "--channel), virtual:NAME, vcanN; real hardware (canN, slcan:, pcan:, ...) "
    "only with --force. Always ends by disabling the drives (EStop if no card "
    "acknowledges).",
)
@click.option(
    "--channel",
    default="hil-replay",
    show_default=True,
    help="--to vcan: the python-can virtual channel.",
)
@click.option(
    "--speed",
    default=1.0,
    show_default=True,
    type=number("replay --speed", also=(0.0,)),
    help="--to: time scale of the frame timing, 0.001..1000 (0: no waiting).",
)
@click.option(
    "--cycle-timing",
    is_flag=True,
    help="--to: time the frames on the cycle grid (k * T) instead of the logged "
    "host frame times (for lockstep runs, which ran as fast as the CPU allowed).",
)
@click.option("--force", is_flag=True, help="--to: allow a real CAN interface.")
def replay(
    run: Path,
    verify: bool,
    controller: str | None,
    eta: float | None,
    eta_mode: str | None,
    gains: str,
    out_path: Path | None,
    to_uri: str | None,
    channel: str,
    speed: float,
    cycle_timing: bool,
    force: bool,
) -> None:
    """Replay the run log RUN: --verify, --controller (counterfactual) or --to (bus)."""
    with _errors_to_exit():
        modes = [
            m
            for m, on in (
                ("--verify", verify),
                ("--controller", controller is not None),
                ("--to", to_uri is not None),
            )
            if on
        ]
        if len(modes) != 1:
            raise ConfigError("choose exactly one of --verify, --controller, --to")
        if controller is None and (eta is not None or eta_mode is not None or out_path):
            raise ConfigError("--eta, --eta-mode and -o apply to --controller only")
        runlog = _read(run, "hil replay")
        if verify:
            _verify(runlog)
        elif controller is not None:
            _counterfactual(runlog, controller, eta, eta_mode, gains, out_path)
        else:
            assert to_uri is not None
            _to_bus(runlog, to_uri, channel, speed, force, cycle_timing)


def _verify(runlog: RunLog) -> None:
    from hil.runlog.verify import verify

    res = verify(runlog)
    if res.ok:
        _echo(
            f"OK: {res.cycles} cycles, every command (u, u_raw, saturated) reproduced bit for "
            f"bit; {res.end}"
        )
        return
    assert res.divergence is not None
    _echo(f"DIVERGED after {res.cycles} identical cycles, at {res.divergence.describe()}")
    sys.exit(int(ExitCode.FAILURE))


def _change(change: AppliedChange) -> str:
    value = change.value
    text = ", ".join(map(_g, value)) if isinstance(value, list) else str(value)
    return f"{change.name} = {text} from k={change.k}"


def _counterfactual(
    runlog: RunLog,
    controller: str,
    eta: float | None,
    eta_mode: str | None,
    gains: str,
    out_path: Path | None,
) -> None:
    from hil.runlog.counterfactual import counterfactual, write_counterfactual
    from hil.runlog.info import controller_summary

    res = counterfactual(runlog, controller, eta=eta, eta_mode=eta_mode, gains=gains)
    out = out_path or Path(runlog.path).with_name(
        f"{Path(runlog.path).stem}-{res.controller.get('type', 'controller')}-openloop.mcap"
    )
    write_counterfactual(runlog, res, out)
    c = res.comparison
    orig = controller_summary(res.original_controller or {})
    _echo(
        "open-loop counterfactual: the commands below were never applied; the "
        "feedback is the logged run's"
    )
    _echo(f"  logged:         {orig}")
    _echo(f"  counterfactual: {controller_summary(res.controller)}")
    for ch in res.limits_applied:
        _echo(f"  a rig limit tuned during the run, in force here too: {_change(ch)}")
    if res.left_out:
        changes = "; ".join(_change(ch) for ch in res.left_out)
        _echo(f"  the run's tuning of its own controller, not applied here: {changes}")
    _echo(f"  cycles compared: {c.cycles}")
    _echo(f"  RMS u: logged {_g(c.rms_a)}, counterfactual {_g(c.rms_b)} m/s²")
    _echo(
        f"  RMS difference {_g(c.rms_difference)} m/s², max |difference| "
        f"{_g(c.max_abs_difference)} m/s² at k={c.max_difference_k}, "
        f"correlation {_g(c.correlation)}"
    )
    if c.identical:
        _echo("  the commands are bit-for-bit identical to the logged ones")
    for s in res.stops:
        what = "would have tripped (carried on, open loop)" if s.continued else "stopped"
        _echo(f"  {what} at k={s.k}: {s.kind}: {s.message}")
    _echo(f"wrote {out}")


def _to_bus(
    runlog: RunLog, uri: str, channel: str, speed: float, force: bool, cycle_timing: bool
) -> None:
    from hil.cli.stop_signals import StopSignals
    from hil.runlog.bus_replay import parse_target, replay_to_bus

    target = parse_target(uri, channel=channel)
    # Every stop signal as Ctrl-C, each one (a second one skips the waits of the end).
    with StopSignals(raise_every=True):
        res = replay_to_bus(runlog, target, force=force, speed=speed, cycle_timing=cycle_timing)
    where = f"{target.interface} channel '{target.channel}'"
    _echo(f"sent {res.frames_sent} logged host-to-card frames on {where}")
    for node in res.shutdown:
        _echo(f"end, node {node.node_id}: {node.state()}")
        for line in node.sent():
            _echo(f"  sent {line}")


# -- plot --------------------------------------------------------------------------------


@click.command()
@click.argument("runs", nargs=-1, required=True, type=_PATH)
@click.option(
    "--compare",
    "compare",
    multiple=True,
    type=_PATH,
    help="Another run log on the same axes (repeatable).",
)
@click.option(
    "-o",
    "--output",
    "out_path",
    type=_PATH,
    default=None,
    help="Figure file (.png, .pdf, .svg) [default: RUN.png].",
)
@click.option("--title", default=None, help="Figure title [default: names the run].")
@click.option(
    "--from", "t_from_s", type=number("plot --from"), default=None, help="Start of the window, s."
)
@click.option(
    "--to", "t_to_s", type=number("plot --to"), default=None, help="End of the window, s."
)
@click.option(
    "--signals",
    default=None,
    metavar="x,theta,u,w,late",
    help="The panels, comma-separated [default: all that the log has; late only for "
    "real-time runs].",
)
def plot(
    runs: tuple[Path, ...],
    compare: tuple[Path, ...],
    out_path: Path | None,
    title: str | None,
    t_from_s: float | None,
    t_to_s: float | None,
    signals: str | None,
) -> None:
    """Plot RUN (and --compare runs): displacement, angles (the true state beside them on
    the simulated rig), command, weights, lateness, with the events as markers."""
    from hil.runlog.plotting import plot_runs

    with _errors_to_exit():
        logs = [_read(p, "hil plot") for p in (*runs, *compare)]
        out = out_path or runs[0].with_suffix(".png")
        chosen = [v.strip() for v in signals.split(",") if v.strip()] if signals else None
        plot_runs(logs, out, title=title, t_from_s=t_from_s, t_to_s=t_to_s, signals=chosen)
        click.echo(f"wrote {out} ({len(logs)} run{'s' if len(logs) > 1 else ''})")


# -- export ------------------------------------------------------------------------------


@click.command()
@click.argument("run", type=_PATH)
@click.option(
    "--format",
    "fmt",
    required=True,
    type=click.Choice(["csv", "parquet", "blf", "asc"]),
    help=(
        "csv/parquet: per-cycle signals (parquet with the run's provenance and units); "
        "blf/asc: raw CAN frames (a lockstep run's on its simulated time axis)."
    ),
)
@click.option(
    "-o",
    "--output",
    "out_path",
    type=_PATH,
    default=None,
    help="Output file [default: RUN.<format>].",
)
def export(run: Path, fmt: str, out_path: Path | None) -> None:
    """Export RUN: signals to CSV/Parquet, raw CAN frames to BLF/ASC."""
    from hil.runlog.export import CAN_FORMATS, export_run

    with _errors_to_exit():
        res = export_run(_read(run, "hil export"), fmt, out_path)
        what = "frames" if fmt in CAN_FORMATS else "rows"
        click.echo(f"wrote {res.path} ({res.rows} {what})")


# -- recover -----------------------------------------------------------------------------


@click.command()
@click.argument("run", type=_PATH)
@click.option(
    "-o", "--output", "out_path", type=_PATH, required=True, help="The rewritten log (not RUN)."
)
def recover(run: Path, out_path: Path) -> None:
    """Rewrite a killed or cut RUN with its index and summary, for tools that need them."""
    from hil.runlog.recover import recover_log

    with _errors_to_exit():
        res = recover_log(run, out_path)
        state = "cut; every complete chunk kept" if res.truncated else "complete"
        click.echo(f"wrote {res.path} ({res.messages} messages; {printable(str(run))} was {state})")


def register(group: click.Group) -> None:
    """Add ``info``, ``replay``, ``plot``, ``export`` and ``recover`` to ``group`` (the
    ``hil`` CLI)."""
    for cmd in (info, replay, plot, export, recover):
        group.add_command(cmd)

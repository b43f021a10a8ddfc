"""``hil sweep``: run a Monte-Carlo robustness campaign (see ``docs/campaigns.md``).

A standalone click command; :func:`register` adds it to the ``hil`` group, and
``python -m hil.cli.sweep`` runs it on its own. Errors end as one line on stderr
(``hil: error: ...``) with the exit codes of :func:`hil.errors.exit_code_for`:
2 for a bad campaign file or option, 3 for an unreachable Dask scheduler, 1 for
other failures, 130 when interrupted (the completed batches are in the results
file; continue with ``--resume``).
"""

from __future__ import annotations

import logging
import math
import sys
from pathlib import Path
from typing import Any

import click

from hil.cli.common import fail, usage_error_line
from hil.cli.params import number
from hil.errors import ExitCode, HilError

__all__ = ["main", "register", "sweep"]

log = logging.getLogger(__name__)

_FILE = click.Path(dir_okay=False, path_type=Path)


def _print_summary(campaign: Any, outcome: Any, n_bins: int) -> None:
    from rich.console import Console
    from rich.table import Table

    from hil.campaigns.sweep.summary import stability_summary, stop_kind_counts

    console = Console()
    table = Table(title=f"{campaign.name}: stable fraction per parameter bin")
    table.add_column("parameter")
    table.add_column("bin")
    table.add_column("runs", justify="right")
    table.add_column("stable", justify="right")
    table.add_column("fraction", justify="right")
    last = None
    for row in stability_summary(campaign, outcome.table, n_bins):
        if last is not None and row.parameter != last:
            table.add_section()
        last = row.parameter
        frac = "-" if math.isnan(row.fraction) else f"{row.fraction:.2f}"
        table.add_row(row.parameter or "(all)", row.label, str(row.runs), str(row.stable), frac)
    console.print(table)
    kinds = ", ".join(f"{k} {n}" for k, n in stop_kind_counts(outcome.table).items())
    console.print(f"ended: {kinds}")
    console.print(
        f"{outcome.n_total} runs in {outcome.path}: {outcome.n_run} executed now "
        f"({outcome.executor}), {outcome.n_skipped} kept from an earlier sweep"
    )


def _fail_if_nothing_ran(outcome: Any) -> None:
    """Exit 1 when every run of the campaign failed to run (``stop_kind`` ``error:*``: a
    value the rig or the simulation refused): nothing was measured."""
    kinds = outcome.table.column("stop_kind").to_pylist()
    if kinds and all(isinstance(k, str) and k.startswith("error:") for k in kinds):
        first = outcome.table.column("error").to_pylist()[0]
        fail(
            HilError(f"all {len(kinds)} runs failed, nothing was measured; the first: {first}"),
            ExitCode.FAILURE,
        )


def _worker_log_level() -> int:
    # Trips are expected outcomes of a campaign: keep the workers' warnings about them
    # quiet unless -v asked for more.
    level = logging.getLogger().getEffectiveLevel()
    return logging.ERROR if level >= logging.WARNING else level


@click.command("sweep")
@click.argument("campaign_file", type=_FILE)
@click.option(
    "--out",
    type=_FILE,
    default=None,
    help="Results file (Parquet). [default: CAMPAIGN_NAME.parquet in the current directory]",
)
@click.option(
    "--scheduler",
    envvar="DASK_SCHEDULER_ADDRESS",
    default=None,
    metavar="ADDRESS",
    help="Run on a Dask cluster (tcp://host:8786; env DASK_SCHEDULER_ADDRESS).",
)
@click.option(
    "--workers",
    type=number("sweep --workers"),
    default=None,
    help="Local worker processes [default: all cores]; 1 runs in this process.",
)
@click.option(
    "--batch-size",
    type=number("sweep --batch-size"),
    default=None,
    help="Runs per task [default: the campaign's batch_size].",
)
@click.option("--resume", is_flag=True, help="Keep the runs already in --out, run the rest.")
@click.option("--force", is_flag=True, help="Replace an existing --out.")
@click.option("--plot", type=_FILE, default=None, help="Write a stability map (PNG) here.")
@click.option("--plot-x", default=None, help="Stability map x axis [default: [plot].x].")
@click.option("--plot-y", default=None, help="Stability map y axis [default: [plot].y].")
@click.option(
    "--keep-mcap",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Write every run's MCAP log into this directory (run_NNNNNN.mcap); without it "
    "no log is written.",
)
@click.option(
    "--bins",
    type=number("sweep --bins"),
    default=5,
    show_default=True,
    help="Bins of continuous parameters in the summary (and the map: 8).",
)
def sweep(
    campaign_file: Path,
    out: Path | None,
    scheduler: str | None,
    workers: int | None,
    batch_size: int | None,
    resume: bool,
    force: bool,
    plot: Path | None,
    plot_x: str | None,
    plot_y: str | None,
    keep_mcap: Path | None,
    bins: int,
) -> None:
    """Run the Monte-Carlo campaign CAMPAIGN_FILE: every run a lockstep simulation of
    the full stack, one Parquet row per run, then a summary (and a stability map)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from hil.campaigns.sweep.execution import run_campaign
    from hil.campaigns.sweep.parsing import load_campaign
    from hil.campaigns.sweep.summary import plot_stability_map

    try:
        campaign = load_campaign(campaign_file)
        out_path = out if out is not None else Path(f"{campaign.name}.parquet")
        err_console = Console(stderr=True)
        with Progress(
            "[progress.description]{task.description}",
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            console=err_console,
            disable=not err_console.is_terminal,
        ) as bar:
            task = bar.add_task(campaign.name, total=campaign.n_runs)

            def progress(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            try:
                outcome = run_campaign(
                    campaign,
                    out_path,
                    scheduler=scheduler,
                    workers=workers,
                    batch_size=batch_size,
                    resume=resume,
                    overwrite=force,
                    keep_mcap=keep_mcap,
                    progress=progress,
                    worker_log_level=_worker_log_level(),
                )
            except KeyboardInterrupt:
                bar.stop()
                click.echo(
                    f"hil: interrupted; completed batches are in {out_path}, continue with "
                    "--resume",
                    err=True,
                )
                sys.exit(int(ExitCode.INTERRUPTED))
        _print_summary(campaign, outcome, bins)
        if outcome.rejected:
            shown = "; ".join(outcome.rejected[:3])
            more = f"; and {len(outcome.rejected) - 3} more" if len(outcome.rejected) > 3 else ""
            click.echo(
                f"hil: note: --resume: rows of {out_path} failed the check against the "
                f"campaign and their runs were run again: {shown}{more}",
                err=True,
            )
        _fail_if_nothing_ran(outcome)
        if plot is not None:
            written = plot_stability_map(campaign, outcome.table, plot, x=plot_x, y=plot_y)
            click.echo(f"stability map: {written}")
    except HilError as err:
        fail(err)
    except OSError as err:  # writing the results or the map (a full disk, no permission)
        where = f"{err.filename}: " if err.filename else ""
        fail(HilError(f"{where}{err.strerror or err}"), ExitCode.FAILURE)


def register(group: click.Group) -> None:
    """Add ``sweep`` to a click group (the ``hil`` CLI)."""
    group.add_command(sweep)


def main() -> None:
    """Entry point of ``python -m hil.cli.sweep``."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        sweep.main(standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("hil: interrupted", err=True)
        sys.exit(int(ExitCode.INTERRUPTED))
    except click.ClickException as err:
        click.echo(usage_error_line(err), err=True)  # one line, as under `hil`
        sys.exit(int(ExitCode.USAGE))


if __name__ == "__main__":
    main()

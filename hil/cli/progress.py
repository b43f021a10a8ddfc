"""The progress display of ``hil experiment paper``: run i of N, the scenario, the time
spent and the time left (a rich progress bar on a terminal, one line per run elsewhere)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import click
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from hil.campaigns.experiments.progress import RunProgress

__all__ = ["paper_progress"]


@contextmanager
def paper_progress() -> Iterator[Callable[[RunProgress], None]]:
    """A ``progress`` callback for :func:`hil.campaigns.experiments.run_paper_experiments`,
    shown on stderr while the context is open."""
    console = Console(stderr=True)
    if not console.is_terminal:
        # A log (CI, a pipe): a plain line per run, flushed, so that a reader sees it move.
        def line(p: RunProgress) -> None:
            click.echo(str(p), err=True)

        yield line
        return
    with Progress(
        TextColumn("run"),
        MofNCompleteColumn(),
        BarColumn(),
        TimeElapsedColumn(),
        TextColumn("elapsed,"),
        TimeRemainingColumn(),
        TextColumn("left  [dim]{task.description}"),
        console=console,
        transient=False,
    ) as bar:
        task = bar.add_task("starting", total=None)

        def update(p: RunProgress) -> None:
            bar.update(
                task, completed=p.done, total=max(p.expected, p.done), description=p.scenario
            )

        yield update

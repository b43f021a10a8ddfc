"""The lab workflow's commands: ``hil zero``, ``hil home``, ``hil jog`` (docs/lab.md).

:func:`register` adds them to the ``hil`` group (:mod:`hil.cli.app`). Each prints what it
measured with units, errors are one line (``hil: error: ...``) with the exit codes of
:class:`hil.errors.ExitCode`; ``--write`` puts the calibration into the rig file, keeping
its comments (:mod:`hil.rig.rig_edit`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from hil.cli.common import errors_to_exit, rig_option, seed_option, set_option

__all__ = ["register", "zero"]

F = TypeVar("F", bound=Callable[..., Any])


def _common(command: F) -> F:
    """``--backend``, ``--rig``, ``--set``, ``--lockstep``, ``--seed``, ``--log``."""
    for option in reversed(
        (
            click.option(
                "--backend",
                default="vcan",
                show_default=True,
                help="Backend URI, as for hil run (vcan: the simulated rig, hanging at rest).",
            ),
            rig_option,
            set_option,
            click.option(
                "--lockstep",
                is_flag=True,
                help="Simulated card only: one period per SYNC (deterministic, fast).",
            ),
            seed_option,
            click.option(
                "--log",
                "log_path",
                type=click.Path(dir_okay=False, path_type=Path),
                default=None,
                help="Also write an MCAP log of the procedure (/feedback, /events).",
            ),
        )
    ):
        command = option(command)
    return command


def _rig(rig_name: str, assignments: tuple[str, ...]) -> Any:
    from hil.rig.config import load_rig, parse_assignment, with_assignments

    rig = load_rig(rig_name)
    if assignments:
        rig = with_assignments(rig, [parse_assignment(a) for a in assignments])
    return rig


@click.command()
@_common
@click.option(
    "--duration",
    "duration_s",
    default=3.0,
    show_default=True,
    type=click.FloatRange(0.1, 60.0),
    help="How long to read the hanging pendulum, s.",
)
@click.option(
    "--write",
    is_flag=True,
    help="Put the new zero_count values into the rig file (comments kept).",
)
def zero(
    backend: str,
    rig_name: str,
    assignments: tuple[str, ...],
    lockstep: bool,
    seed: int,
    log_path: Path | None,
    duration_s: float,
    write: bool,
) -> None:
    """Zero the pendulum encoders: drive off, pendulum hanging at rest.

    Reads the encoders for --duration, checks that every link is still (and reports the
    noise), and computes each link's zero_count so that hanging reads pi and upright 0.
    Prints the TOML lines; --write updates the rig file. Exit 0, 1 if the pendulum moved.
    """
    from rich.console import Console
    from rich.table import Table

    from hil.rig.rig_edit import rig_file_path, write_zero_counts
    from hil.run.zero import measure_zero

    with errors_to_exit():
        path = rig_file_path(rig_name) if write else None
        rig = _rig(rig_name, assignments)
        result = measure_zero(
            backend, rig, duration_s=duration_s, lockstep=lockstep, seed=seed, log_path=log_path
        )
        console = Console()
        table = Table(
            title=f"hil zero: {backend} ({rig.name} rig), drive off, "
            f"{result.samples} samples in {duration_s:g} s"
        )
        for col in (
            "link",
            "mean [counts]",
            "noise σ [counts]",
            "σ [mrad]",
            "spread [counts]",
            "hanging read [rad]",
            "zero_count",
        ):
            table.add_column(col, justify="left" if col == "link" else "right")
        for link in result.links:
            table.add_row(
                link.name,
                f"{link.mean_count:.1f}",
                f"{link.std_counts:.2f}",
                f"{link.noise_rad * 1e3:.3f}",
                str(link.range_counts),
                f"{link.reads_before_rad:+.4f}",
                f"{link.zero_count_before} → {link.zero_count}",
            )
        console.print(table)
        click.echo(result.toml_lines())
        if path is not None:
            write_zero_counts(path, result.zero_counts)
            click.echo(f"wrote zero_count of {len(result.links)} link(s) to {path}")


def register(group: click.Group) -> None:
    """Add the lab commands to a click group (the ``hil`` CLI). Idempotent."""
    for command in (zero,):
        if command.name not in group.commands:
            group.add_command(command)

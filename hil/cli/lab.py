"""The lab workflow's commands: ``hil zero``, ``hil home``, ``hil jog`` (docs/lab.md).

Each stops on Ctrl-C, SIGTERM, SIGHUP, SIGQUIT or Ctrl-Z with the drive disabled and the
reason logged, exit 130 (:mod:`hil.cli.stop_signals`).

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
from hil.cli.params import number
from hil.cli.sim import firmware_option
from hil.cli.stop_signals import StopSignals
from hil.errors import ExitCode

__all__ = ["config", "flatten", "home", "jog", "register", "zero"]

F = TypeVar("F", bound=Callable[..., Any])


def _common(command: F) -> F:
    """``--backend``, ``--rig``, ``--set``, ``--lockstep``, ``--seed``, ``--firmware``,
    ``--log``."""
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
            firmware_option,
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


def _sim_options(firmware: str) -> dict[str, Any]:
    """The simulated card's options of ``--firmware`` (nothing for the default)."""
    return {"firmware": firmware} if firmware != "python" else {}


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
    type=number("zero --duration"),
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
    firmware: str,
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

    from hil.rig.rig_edit import rig_file_path, utc_now, write_zero_counts
    from hil.run.zero import measure_zero

    with errors_to_exit(), StopSignals():
        path = rig_file_path(rig_name) if write else None
        rig = _rig(rig_name, assignments)
        result = measure_zero(
            backend,
            rig,
            duration_s=duration_s,
            lockstep=lockstep,
            seed=seed,
            log_path=log_path,
            sim_options=_sim_options(firmware),
        )
        console = Console()
        table = Table(
            title=f"hil zero: {backend} ({rig.name} rig), drive off, "
            f"{result.samples} samples in {duration_s:g} s"
        )
        for col in (
            "link",
            "mean (counts)",
            "noise σ (counts)",
            "σ (mrad)",
            "spread (counts)",
            "hanging reads (rad)",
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
            calibration = {
                "zeroed_utc": utc_now(),
                "zero_noise_counts": [round(link.std_counts, 3) for link in result.links],
            }
            write_zero_counts(path, result.zero_counts, calibration)
            click.echo(
                f"wrote zero_count of {len(result.links)} link(s) and [calibration] to {path}"
            )


@click.command()
@_common
@click.option(
    "--speed",
    "speed_mps",
    default=0.02,
    show_default=True,
    type=number("home --speed"),
    help="Speed towards each switch, m/s (at most 0.2; the switch's position is measured "
    "to about speed x 1 ms).",
)
@click.option(
    "--tolerance",
    "tolerance_m",
    default=0.005,
    show_default=True,
    type=number("home --tolerance"),
    help="How far the travel may differ from 2 x [rail] limit_switch_m, m.",
)
@click.option("--write", is_flag=True, help="Put the cart's new zero_count into the rig file.")
@click.option("--yes", is_flag=True, help="A real backend: move the cart without asking.")
def home(
    backend: str,
    rig_name: str,
    assignments: tuple[str, ...],
    lockstep: bool,
    seed: int,
    firmware: str,
    log_path: Path | None,
    speed_mps: float,
    tolerance_m: float,
    write: bool,
    yes: bool,
) -> None:
    """Home the cart: find both limit switches at a low speed, then stop at the centre.

    The card stops the cart at each switch; push it off by hand (on the simulated rig a
    scripted operator does). A real backend asks first (--yes: it does not). Reports the
    travel in counts and metres against [rail], and the cart's zero_count (the centre).
    Exit 0, 1 if the travel disagrees with [rail].
    """
    from hil.cli.operator import confirm_motion
    from hil.rig.rig_edit import rig_file_path, utc_now, write_zero_counts
    from hil.run.homing import home as run_home

    with errors_to_exit(), StopSignals():
        path = rig_file_path(rig_name) if write else None
        rig = _rig(rig_name, assignments)
        what = f"hil home moves the cart to both limit switches at {speed_mps:g} m/s"
        result = run_home(
            backend,
            rig,
            speed_mps=speed_mps,
            travel_tolerance_m=tolerance_m,
            lockstep=lockstep,
            seed=seed,
            log_path=log_path,
            sim_options=_sim_options(firmware),
            prompt=lambda msg: click.echo(f"hil home: {msg}"),
            confirm=lambda: confirm_motion(backend, rig, what, yes=yes),
        )
        cpm = result.counts_per_m
        centre = 0.5 * (result.min_count + result.max_count)
        click.echo(f"hil home: {backend} ({rig.name} rig)")
        click.echo(
            f"  min limit switch  count {result.min_count:11.1f}  "
            f"x = {(result.min_count - centre) / cpm:+.5f} m"
        )
        click.echo(
            f"  max limit switch  count {result.max_count:11.1f}  "
            f"x = {(result.max_count - centre) / cpm:+.5f} m"
        )
        click.echo(
            f"  travel            {result.travel_counts:.1f} counts = {result.travel_m:.5f} m; "
            f"[rail] 2 x limit_switch_m = {result.travel_expected_m:.5f} m: "
            f"{result.travel_error_m * 1e3:+.2f} mm "
            f"({'within' if result.ok else 'BEYOND'} ±{tolerance_m * 1e3:g} mm)"
        )
        click.echo(f"  stopped at        x = {result.final_x_m:+.5f} m from the centre")
        click.echo(result.toml_lines())
        if not result.ok:
            click.echo(
                "hil: error: the travel disagrees with [rail]: check limit_switch_m and the "
                "cart encoder's counts_per_unit",
                err=True,
            )
            raise SystemExit(int(ExitCode.FAILURE))
        if path is not None:
            calibration = {
                "homed_utc": utc_now(),
                "travel_m": round(result.travel_m, 6),
                "travel_error_m": round(result.travel_error_m, 6),
            }
            write_zero_counts(path, {0: result.zero_count}, calibration)
            click.echo(f"wrote the cart's zero_count and [calibration] to {path}")


# A negative DISTANCE_M ("-0.05") is not an unknown option: click would refuse it as one.
@click.command(context_settings={"ignore_unknown_options": True})
@click.argument("distance_m", metavar="DISTANCE_M", type=number("jog DISTANCE_M"))
@_common
@click.option(
    "--speed",
    "speed_mps",
    default=0.05,
    show_default=True,
    type=number("jog --speed"),
    help="Speed at most, m/s (at most 0.2).",
)
@click.option("--yes", is_flag=True, help="A real backend: move the cart without asking.")
def jog(
    distance_m: float,
    backend: str,
    rig_name: str,
    assignments: tuple[str, ...],
    lockstep: bool,
    seed: int,
    firmware: str,
    log_path: Path | None,
    speed_mps: float,
    yes: bool,
) -> None:
    """Move the cart by DISTANCE_M metres (negative: towards -x) at a bounded speed.

    The target must be inside [rail] soft_limit_m; the pendulum may hang. A real backend
    asks first (--yes: it does not). Exit 0, 2 for a target beyond the soft limit, the
    safety exit codes otherwise.
    """
    from hil.cli.operator import confirm_motion
    from hil.run.homing import jog as run_jog

    with errors_to_exit(), StopSignals():
        rig = _rig(rig_name, assignments)
        what = f"hil jog moves the cart {distance_m:+.4f} m"
        result = run_jog(
            backend,
            rig,
            distance_m,
            speed_mps=speed_mps,
            lockstep=lockstep,
            seed=seed,
            log_path=log_path,
            sim_options=_sim_options(firmware),
            confirm=lambda: confirm_motion(backend, rig, what, yes=yes),
        )
        click.echo(
            f"hil jog: x {result.start_x_m:+.4f} m -> {result.final_x_m:+.4f} m "
            f"(asked {distance_m:+.4f} m, moved {result.final_x_m - result.start_x_m:+.4f} m)"
        )


def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    """``{"plant.links.0.mass_kg": 0.109, ...}`` of a rig file's tables."""
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for key, item in value.items():
            out.update(flatten(item, f"{prefix}.{key}" if prefix else str(key)))
        return out
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        out = {}
        for i, item in enumerate(value):
            out.update(flatten(item, f"{prefix}.{i}"))
        return out
    return {prefix: value}


@click.group()
def config() -> None:
    """The rig configuration as a run sees it."""


@config.command("show")
@rig_option
@set_option
@click.option("--toml", "as_toml", is_flag=True, help="Print the effective rig file as TOML.")
@click.option("--all", "show_all", is_flag=True, help="Every key, not only what differs.")
def config_show(rig_name: str, assignments: tuple[str, ...], as_toml: bool, show_all: bool) -> None:
    """The effective configuration after every --set, marking what differs from the preset.

    The preset compared with is --rig itself when it is one, else the preset of the rig
    file's kind (single or double). Exit 0, 2 for a bad rig file or --set.
    """
    from rich.console import Console
    from rich.table import Table

    from hil.rig.config import dump_toml, load_rig

    with errors_to_exit():
        rig = _rig(rig_name, assignments)
        tables = rig.to_dict()["tables"]
        if as_toml:
            click.echo(dump_toml(tables), nl=False)
            return
        preset = load_rig(rig.kind)
        mine, theirs = flatten(tables), flatten(preset.to_dict()["tables"])
        keys = sorted(set(mine) | set(theirs), key=lambda k: (k.split(".")[0], k))
        differ = [k for k in keys if mine.get(k, "(absent)") != theirs.get(k, "(absent)")]
        table = Table(
            title=f"hil config show: {rig.source}"
            + (f" with {len(assignments)} --set" if assignments else "")
            + f", compared with preset:{preset.kind}"
        )
        table.add_column("")
        table.add_column("key")
        table.add_column("value", justify="right")
        table.add_column(f"preset {preset.kind}", justify="right")
        for key in keys if show_all else differ:
            mark = "*" if key in differ else ""
            table.add_row(
                mark, key, repr(mine.get(key, "(absent)")), repr(theirs.get(key, "(absent)"))
            )
        Console().print(table)
        click.echo(
            f"{len(differ)} of {len(keys)} values differ from preset:{preset.kind}"
            + ("" if show_all else " (--all lists every value)")
        )


def register(group: click.Group) -> None:
    """Add the lab commands to a click group (the ``hil`` CLI). Idempotent."""
    for command in (zero, home, jog, config):
        if command.name not in group.commands:
            group.add_command(command)

"""``hil identify``: a rig's model from a free swing and a bounded cart excitation
(docs/lab.md, "Identify the rig").

:func:`register` adds the command to the ``hil`` group (:mod:`hil.cli.app`). Exit codes
(:class:`hil.errors.ExitCode`): 0 identified (and written with ``--write``); 1 no swing,
stopped at the rig, or the fit failed; 2 a bad option, rig file or ``--operator``; the
safety and card codes of ``hil run`` for a trip (the drive is disabled).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import click

from hil.cli.common import errors_to_exit, rig_option, seed_option, set_option
from hil.cli.params import number
from hil.cli.sim import firmware_option

__all__ = ["identify", "register"]

#: The scripted operator of a simulated backend when ``--operator`` is not given.
DEFAULT_SIM_OPERATOR = ("swing=1.5",)


def _default_log_path(rig: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-identify-{rig}.mcap"


def _sim_options(backend: str, firmware: str, operator: tuple[str, ...]) -> dict[str, Any]:
    from hil.errors import ConfigError
    from hil.rig.backends import is_simulated

    options: dict[str, Any] = {"firmware": firmware} if firmware != "python" else {}
    if not is_simulated(backend):
        if operator:
            raise ConfigError(f"--operator needs a simulated backend (vcan), not '{backend}'")
        return options
    from hil.identify.setup import sim_operator

    options["operator"] = sim_operator(operator or DEFAULT_SIM_OPERATOR)
    return options


def _print_report(report: Any, design: dict[str, Any] | None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"hil identify: {report.rig} rig, estimates with 95 % intervals")
    for col in ("parameter", "identified", "95 % interval", "unit"):
        table.add_column(col, justify="left" if col in ("parameter", "unit") else "right")
    for name, e in report.estimates.items():
        if e.has_interval:
            interval = f"[{e.low:.5g}, {e.high:.5g}]"
        else:
            interval = f"({e.note or 'carries a combination'})"
        table.add_row(name, f"{e.value:.5g}", interval, e.unit)
    console.print(table)
    click.echo(f"intervals: {report.interval_method}")
    lin = Table(title="linearised upright: thetadd_i = a_ij theta_j + c_ii thetadot_i + b_i u")
    for col in ("coefficient", "rig file", "identified", "change"):
        lin.add_column(col, justify="left" if col == "coefficient" else "right")
    for key, after in report.after.items():
        before = report.before.get(key, math.nan)
        change = f"{(after / before - 1) * 100:+.1f} %" if before else ""
        lin.add_row(key, f"{before:.5g}", f"{after:.5g}", change)
    console.print(lin)
    for rec, channels in report.quality.items():
        parts = [f"{c} fit {q[0]:.1f} %, VAF {q[1]:.2f} %" for c, q in channels.items()]
        click.echo(f"held-out {rec} (last 25 %): " + "; ".join(parts))
    click.echo(f"kept at the preset: {report.kept}")
    if design is not None:
        click.echo(
            "LQR on the identified model: K = ["
            + ", ".join(f"{k:+.3f}" for k in design["K"])
            + "], closed-loop |λ| max "
            + f"{design['spectral_radius']:.4f}"
        )
    click.echo(report.toml_lines())


@click.command()
@click.option(
    "--backend",
    default="vcan",
    show_default=True,
    help="Backend URI, as for hil run (vcan: the simulated rig, hanging at rest).",
)
@rig_option
@set_option
@click.option("--lockstep", is_flag=True, help="Simulated card only: one period per SYNC.")
@seed_option
@firmware_option
@click.option(
    "--log",
    "log_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="MCAP log of the experiments [default: runs/<timestamp>-identify-<rig>.mcap].",
)
@click.option("--write", is_flag=True, help="Put the identified [model] into the rig file.")
@click.option(
    "--plot",
    "plot_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Plot measured against model (the plot extra).",
)
@click.option(
    "--swing-duration",
    "swing_s",
    default=10.0,
    show_default=True,
    type=number("identify --swing-duration"),
    help="How long the free swing is recorded, s.",
)
@click.option(
    "--wait",
    "wait_s",
    default=120.0,
    show_default=True,
    type=number("identify --wait"),
    help="How long to wait for the pendulum to be swung, s.",
)
@click.option(
    "--excitation-duration",
    "excite_s",
    default=16.0,
    show_default=True,
    type=number("identify --excitation-duration"),
    help="How long the chirp lasts, s.",
)
@click.option(
    "--travel",
    "travel_m",
    default=0.03,
    show_default=True,
    type=number("identify --travel"),
    help="The excitation's travel about the cart's rest, ± m (within the soft limit).",
)
@click.option(
    "--accel",
    "accel_mps2",
    default=None,
    type=number("identify --accel"),
    help="The excitation's acceleration, m/s^2 [default: 0.3 x [safety] u_max_mps2].",
)
@click.option(
    "--no-excitation",
    is_flag=True,
    help="The free swing only (the servo and the coupling keep the rig file's values).",
)
@click.option(
    "--operator",
    "operator",
    multiple=True,
    metavar="ACTION=VALUE",
    help="Simulated backend: the scripted person at the rig, swing=T[:AMP[:UPPER]] "
    f"[default: {DEFAULT_SIM_OPERATOR[0]}].",
)
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@click.option("--yes", is_flag=True, help="A real backend: excite the cart without asking.")
def identify(
    backend: str,
    rig_name: str,
    assignments: tuple[str, ...],
    lockstep: bool,
    seed: int,
    firmware: str,
    log_path: Path | None,
    write: bool,
    plot_path: Path | None,
    swing_s: float,
    wait_s: float,
    excite_s: float,
    travel_m: float,
    accel_mps2: float | None,
    no_excitation: bool,
    operator: tuple[str, ...],
    as_json: bool,
    yes: bool,
) -> None:
    """Identify the rig's model: a free swing (drive off), then a cart excitation.

    Asks the person at the rig to give the hanging pendulum a small swing by hand and let
    go, records it, then excites the cart with a chirp within --travel of its rest and
    below [safety] u_max_mps2 (a real backend asks first; space or q stops it, the drive
    is disabled). Fits the nonlinear model to the encoders and prints the identified
    [model] with 95 % intervals and the fit on held-out data; --write puts it into the
    rig file (comments kept).
    """
    from hil.cli.operator import StopKeys
    from hil.control.design import design_report
    from hil.errors import ConfigError
    from hil.identify.estimate import identify_model
    from hil.identify.excitation import Chirp
    from hil.identify.experiment import run_experiments
    from hil.identify.report import build_report, plot_fit
    from hil.identify.setup import model_space
    from hil.rig.config import load_rig, parse_assignment, with_assignments
    from hil.rig.rig_edit import rig_file_path, write_model_table

    with errors_to_exit():
        path = rig_file_path(rig_name) if write else None
        rig = load_rig(rig_name)
        if assignments:
            rig = with_assignments(rig, [parse_assignment(a) for a in assignments])
        u_max = rig.safety.u_max_mps2
        accel = 0.3 * u_max if accel_mps2 is None else accel_mps2
        if accel > u_max:
            raise ConfigError(f"--accel {accel} is beyond [safety] u_max_mps2 = {u_max}")
        try:
            chirp = Chirp(
                duration_s=excite_s, accel_mps2=accel, travel_m=travel_m, u_limit_mps2=u_max
            )
        except ValueError as err:
            raise ConfigError(str(err)) from err
        sim_options = _sim_options(backend, firmware, operator)
        log = log_path or _default_log_path(Path(rig_name).stem)
        what = (
            f"hil identify excites the cart ±{travel_m} m about its rest at ~{accel:g} m/s^2 "
            "after a free swing"
        )
        stop: list[str] = []
        keys = StopKeys(lambda key: stop.append(key))
        with keys:
            experiments = run_experiments(
                backend,
                rig,
                chirp=chirp,
                swing_s=swing_s,
                wait_s=wait_s,
                excite=not no_excitation,
                lockstep=lockstep,
                seed=seed,
                sim_options=sim_options,
                log_path=log,
                prompt=lambda msg: click.echo(f"hil identify: {msg}", err=as_json),
                confirm=lambda: _confirm(keys, backend, rig, what, yes),
                should_stop=lambda: stop[0] if stop else None,
            )
        click.echo(f"hil identify: experiments logged to {log}; fitting", err=as_json)
        space = model_space(rig)
        ident = identify_model(space, experiments.swing, experiments.excitation)
        report = build_report(rig, space, ident)
        design = None
        if path is not None:
            new_rig = write_model_table(path, report.model, "hil identify: identified model")
            design = design_report(new_rig)
        if plot_path is not None:
            plot_fit(ident, rig, plot_path)
        if as_json:
            out = report.to_dict()
            out["log"] = str(log)
            if design is not None:
                out["design"] = {"K": design["K"], "eigenvalues": design["eigenvalues"]}
            click.echo(json.dumps(out, indent=2))
        else:
            _print_report(report, design)
            if path is not None:
                click.echo(f"wrote [model] to {path}: hil design --rig {path} shows its LQR")
            if plot_path is not None:
                click.echo(f"plot: {plot_path}")


def _confirm(keys: Any, backend: str, rig: Any, what: str, yes: bool) -> None:
    from hil.cli.operator import confirm_motion
    from hil.rig.backends import is_simulated

    keys.pause()
    try:
        confirm_motion(backend, rig, what, yes=yes)
        if not is_simulated(backend):
            click.echo("  stop        space or q, once it runs (the drive is disabled)")
    finally:
        keys.resume()


def register(group: click.Group) -> None:
    """Add ``identify`` to a click group (the ``hil`` CLI). Idempotent."""
    if "identify" not in group.commands:
        group.add_command(identify)

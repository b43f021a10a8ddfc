"""The ``hil`` command line.

Every error the project raises on purpose ends as one line on stderr
(``hil: error: ...``) and a documented exit code (:class:`hil.errors.ExitCode`);
what was already logged is kept.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from hil.cli.common import (
    HilGroup,
    check_options,
    duration_option,
    errors_to_exit,
    foxglove_option,
    initial_angle_option,
    live_view,
    rig_option,
    seed_option,
    set_option,
)
from hil.cli.controller import controller_option
from hil.cli.params import number
from hil.cli.sim import fault_option, firmware_option, sim_option
from hil.errors import EXIT_CODE_SUMMARY, ConfigError, ExitCode

if TYPE_CHECKING:
    from hil.run.realtime import RtSettings

log = logging.getLogger(__name__)


#: The commands of the other modules of :mod:`hil.cli`, imported when asked for.
LAZY_SUBCOMMANDS = {
    "config": "hil.cli.lab:config",
    "controller": "hil.cli.controller:controller_group",
    "export": "hil.cli.logs:export",
    "home": "hil.cli.lab:home",
    "identify": "hil.cli.identify:identify",
    "info": "hil.cli.logs:info",
    "jog": "hil.cli.lab:jog",
    "plot": "hil.cli.logs:plot",
    "recover": "hil.cli.logs:recover",
    "replay": "hil.cli.logs:replay",
    "sim": "hil.cli.sim:sim",
    "sweep": "hil.cli.sweep:sweep",
    "zero": "hil.cli.lab:zero",
}


@click.group(
    "hil",
    cls=HilGroup,
    context_settings={"help_option_names": ["-h", "--help"]},
    lazy_subcommands=LAZY_SUBCOMMANDS,
)
@click.option("-v", "--verbose", count=True, help="More log output on stderr (-v info, -vv debug).")
@click.version_option(package_name="hil")
def cli(verbose: int) -> None:
    """hil: hardware-in-the-loop control of linear inverted-pendulum rigs."""
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


@cli.command()
@click.option("--backend", default="vcan", show_default=True, help="Backend URI, as for hil run.")
@rig_option
@click.option(
    "--cycles",
    default=50,
    show_default=True,
    type=number("doctor --cycles"),
    help="SYNC cycles for the latency check.",
)
@set_option
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print the checks as one JSON object (checks: name, ok, detail, hint) instead of a table.",
)
def doctor(
    backend: str, rig_name: str, cycles: int, assignments: tuple[str, ...], as_json: bool
) -> None:
    """Preflight check of a rig: interface, handshake, latency, encoders, limits, and
    real time (a bare-loop lateness measurement; what --rt would get).

    The drive is never enabled. --set overrides the rig file as for the other commands
    (so one $SETS, e.g. the relaxed timing of docs/sim.md, goes to every command of a
    procedure). Exit 0 when every check passes, 1 otherwise.
    """
    from rich.console import Console
    from rich.table import Table

    from hil.rig.backends import is_simulated
    from hil.rig.config import load_rig, parse_assignment, with_assignments
    from hil.rig.doctor import run_doctor
    from hil.rig.rig_edit import calibration_warnings
    from hil.run.rt_check import realtime_checks

    with errors_to_exit():
        rig = load_rig(rig_name)
        if assignments:
            rig = with_assignments(rig, [parse_assignment(a) for a in assignments])
        checks = run_doctor(backend, rig, cycles=cycles)
        checks += realtime_checks(rig)
        warnings = [] if is_simulated(backend) else calibration_warnings(rig)
        if as_json:
            doc = {
                "backend": backend,
                "rig": rig.name,
                "ok": all(c.ok for c in checks),
                "warnings": warnings,
                "checks": [
                    {"name": c.name, "ok": c.ok, "detail": c.detail, "hint": c.hint} for c in checks
                ],
            }
            click.echo(json.dumps(doc, ensure_ascii=False))
            if not doc["ok"]:
                sys.exit(int(ExitCode.FAILURE))
            return
        table = Table(title=f"hil doctor: {backend} ({rig.name} rig)")
        table.add_column("")
        table.add_column("check")
        table.add_column("result")
        table.add_column("hint")
        for c in checks:
            table.add_row("✓" if c.ok else "✗", c.name, c.detail, c.hint)
        Console().print(table)
        for warning in warnings:
            click.echo(f"hil doctor: WARNING: {warning}", err=True)
        if not all(c.ok for c in checks):
            sys.exit(int(ExitCode.FAILURE))


@cli.group()
def experiment() -> None:
    """Experiments in the lockstep simulation."""


@experiment.command("paper")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("runs") / "paper",
    show_default=True,
    help="Where the reports and figures go; `--out docs` regenerates the committed pages.",
)
@click.option(
    "--check",
    "check_dir",
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    default=None,
    help="Generate into --out, then compare the pages with those in CHECK_DIR (e.g. docs): "
    "exit 1 and print the differences if any differs (CI).",
)
@click.option("--quick", is_flag=True, help="Short runs (a smoke test, not the real figures).")
@click.option(
    "--keep-logs",
    is_flag=True,
    help="Keep every run's MCAP log and the scenario rig files in OUT/runs "
    "(about 11 MB per 30 s run); by default they go to a temporary directory that is deleted.",
)
def experiment_paper(out_dir: Path, check_dir: Path | None, quick: bool, keep_logs: bool) -> None:
    """Reproduce the paper's Fig. 3 and Fig. 6 comparisons and sweep eta.

    Writes OUT/paper-reproduction.md, OUT/paper-gains.md and OUT/figures/*.png (OUT is
    runs/paper unless --out is given); with --keep-logs also OUT/runs/*.mcap (one per run)
    and the scenario rig files. Shows run i of N, the scenario, the time spent and left.
    Exit 0; 1 when --check finds a difference.
    """
    import tempfile

    from hil.campaigns.experiments import compare_pages, run_paper_experiments
    from hil.cli.progress import paper_progress

    t0 = time.monotonic()
    with errors_to_exit(), paper_progress() as progress:
        if keep_logs:
            path = run_paper_experiments(
                out_dir, quick, runs_dir=out_dir / "runs", progress=progress
            )
        else:
            with tempfile.TemporaryDirectory(prefix="hil-paper-runs-") as tmp:
                path = run_paper_experiments(out_dir, quick, runs_dir=Path(tmp), progress=progress)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    logs = f" (run logs in {out_dir / 'runs'})" if keep_logs else ""
    click.echo(
        f"wrote {path}{logs}; {time.monotonic() - t0:.0f} s on {os.cpu_count()} CPUs, "
        f"load average {load:.1f} at the end"
    )
    if check_dir is not None:
        diffs = compare_pages(out_dir, check_dir)
        if diffs:
            click.echo("".join(diffs), nl=False)
            raise click.exceptions.Exit(1)
        click.echo(f"the pages are the same as in {check_dir}")


def _exit_codes_help() -> str:
    """The group's help: its first line, then every :class:`ExitCode` (generated, so that
    none is left out)."""
    codes = ", ".join(f"{int(c)} {EXIT_CODE_SUMMARY[c]}" for c in ExitCode)
    return f"{cli.help}\n\nExit codes: {codes}."


cli.help = _exit_codes_help()


def main() -> None:
    """Console-script entry point (errors and exit codes: :class:`hil.cli.common.HilGroup`):
    the process is the command's (:mod:`hil.cli.collector`)."""
    from hil.cli.collector import OWN_PROCESS

    cli.main(prog_name="hil", obj=OWN_PROCESS)


def _log_name(controller: str | None, rig_name: str) -> str:
    """The run's controller as a file-name part (``dir/pp.py:PolePlacement`` -> ``pp``);
    None: the rig file's ``[controller] name``, else ``pidnnc``.

    Raises:
        ConfigError: the rig file is invalid.
    """
    if not controller:
        from hil.rig.config import load_rig

        controller = str(load_rig(rig_name).table("controller").get("name") or "pidnnc")
    left = controller.rpartition(":")[0] or controller
    return Path(left).stem.replace(".", "-") or "run"


def _default_log_path(rig: str, controller: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{rig}-{controller}.mcap"


@cli.command()
@click.option(
    "--backend",
    default="vcan",
    show_default=True,
    help="vcan (simulated rig), can0, serial:PATH[@BAUD], slcan:PATH, pcan:CHANNEL, "
    "virtual:NAME, can:IF:CH.",
)
@rig_option
@controller_option(
    "the rig's [controller] name, else pidnnc",
    "Controller: a name, FILE.py:Class or package.module:Class (docs/controllers.md).",
)
@duration_option(10.0, "Run length in seconds, up to a day.")
@click.option(
    "--lockstep",
    is_flag=True,
    help="Simulated card only: advance one period per SYNC, "
    "as fast as the CPU allows (deterministic).",
)
@click.option(
    "--log",
    "log_path",
    type=click.Path(dir_okay=False, path_type=Path),
    help="MCAP log path [default: runs/<timestamp>-<rig>-<controller>.mcap].",
)
@initial_angle_option
@seed_option
@click.option(
    "--eta",
    type=number("run --eta"),
    default=None,
    help="PIDNNC: fixed learning rate (overrides rig).",
)
@click.option(
    "--eta-mode",
    type=click.Choice(["fixed", "adaptive"]),
    default=None,
    help="PIDNNC: learning-rate mode (overrides rig).",
)
@click.option(
    "--gains",
    type=click.Choice(["designed", "paper"]),
    default="designed",
    show_default=True,
    help="Initial gains: the designed LQR, or the paper's K.",
)
@set_option
@click.option(
    "--pulse",
    "pulses",
    multiple=True,
    metavar="T,WIDTH,FORCE[,cart|pole]",
    help="Simulated rig: a force pulse of FORCE N at T s for WIDTH s (repeatable).",
)
@click.option(
    "--live/--no-live",
    default=None,
    help="Live status display [default: on when stdout is a terminal].",
)
@fault_option
@click.option(
    "--start",
    type=click.Choice(["catch", "swing-up", "now"]),
    default=None,
    help="catch: drive off until the pendulum is raised by hand into the capture window; "
    "swing-up: swing it up from hanging (single rig); now: balance at once "
    "[default: catch on a real backend, now on vcan]. See docs/lab.md.",
)
@click.option(
    "--yes",
    is_flag=True,
    help="A real backend: enable the drive without asking (scripts).",
)
@click.option(
    "--rt",
    is_flag=True,
    help="Real time on a lab PC: SCHED_FIFO, locked memory, the loop pinned to one CPU, "
    "no garbage collection (each with a warning where not permitted). Not with --lockstep.",
)
@click.option(
    "--rt-cpu",
    type=number("run --rt-cpu"),
    default=None,
    help="--rt: the CPU to pin the loop to [default: the first isolated CPU, else the last].",
)
@click.option(
    "--tune",
    "tunes",
    multiple=True,
    metavar="K:NAME=VALUE",
    help="Change a tunable setting at cycle K, e.g. 400:pidnnc.eta=0.002 (repeatable; "
    "as from Foxglove's Parameters panel, docs/live-tuning.md).",
)
@firmware_option
@sim_option
@foxglove_option
@click.option(
    "--scene/--no-scene",
    default=True,
    show_default=True,
    help="Draw the rig in 3D on /rig/scene (Foxglove's 3D panel), 25 per second.",
)
def run(
    backend: str,
    rig_name: str,
    controller: str | None,
    duration_s: float,
    lockstep: bool,
    log_path: Path | None,
    initial_angle_rad: float,
    seed: int,
    eta: float | None,
    eta_mode: str | None,
    gains: str,
    assignments: tuple[str, ...],
    pulses: tuple[str, ...],
    live: bool | None,
    faults: tuple[str, ...],
    start: str | None,
    yes: bool,
    rt: bool,
    rt_cpu: int | None,
    tunes: tuple[str, ...],
    firmware: str,
    sim_impl: str,
    foxglove: str | None,
    foxglove_clients: int,
    scene: bool,
) -> None:
    """Balance the pendulum: the 200 Hz loop against BACKEND, logged to MCAP.

    On a real backend it asks before it enables the drive (--yes: it does not). In the
    live display, space or q disables the drive at once and ends the run.
    """
    from hil.cli.collector import OWN_PROCESS, start_up_collector

    # the collector paused until the run is set up (left when the command ends)
    ctx = click.get_current_context()
    started = ctx.with_resource(start_up_collector(ctx.find_root().obj == OWN_PROCESS))
    from hil.cli.operator import resolve_start, run_with_display
    from hil.rig.config import parse_assignment
    from hil.run.runner import RunOptions

    with errors_to_exit():
        check_options(
            {
                "--duration": duration_s,
                "--initial-angle": initial_angle_rad,
                "--seed": seed,
                "--eta": eta,
            }
        )
        opts = RunOptions(
            backend=backend,
            rig=rig_name,
            controller=controller,
            duration_s=duration_s,
            lockstep=lockstep,
            log_path=log_path
            or _default_log_path(Path(rig_name).stem, _log_name(controller, rig_name)),
            initial_angle_rad=initial_angle_rad,
            seed=seed,
            eta=eta,
            eta_mode=eta_mode,
            gains=gains,
            assignments=tuple(parse_assignment(a) for a in assignments),
            pulses=tuple(_parse_pulse(p) for p in pulses),
            faults=faults,
            start=resolve_start(backend, start),
            rt=_rt_settings(rt_cpu) if rt else None,
            sim_options=_run_sim_options(firmware, sim_impl),
            scene=scene,
            tune=_parse_tunes(tunes),
        )
        if rt_cpu is not None and not rt:
            raise ConfigError("--rt-cpu needs --rt")
        from hil.runlog.topics import RUN_TOPICS

        topics = RUN_TOPICS if scene else tuple(t for t in RUN_TOPICS if t != "/rig/scene")
        with live_view(foxglove, topics, foxglove_clients, parameters=True) as sinks:
            run_with_display(opts, live, yes=yes, sinks=sinks, started=started)


def _rt_settings(cpu: int | None) -> RtSettings:
    """``--rt``'s :class:`hil.run.realtime.RtSettings` (the module only for ``--rt``)."""
    from hil.run.realtime import RtSettings

    return RtSettings(cpu=cpu)


def _parse_tunes(tunes: tuple[str, ...]) -> tuple[tuple[int, str, Any], ...]:
    """``--tune`` changes (:func:`hil.control.tuning.parse_tune`; the module only when
    one is given).

    Raises:
        ConfigError: a malformed change.
    """
    if not tunes:
        return ()
    from hil.control.tuning import parse_tune

    return tuple(parse_tune(t) for t in tunes)


def _run_sim_options(firmware: str, sim_impl: str) -> dict[str, Any]:
    """``--firmware`` and ``--sim`` as the vcan backend's options (none for the defaults)."""
    options: dict[str, Any] = {"firmware": firmware} if firmware != "python" else {}
    if sim_impl != "auto":
        options["sim"] = sim_impl
    return options


def _parse_pulse(text: str) -> dict[str, Any]:
    """``T,WIDTH,FORCE[,cart|pole]`` as a ``[[disturbance.pulse]]`` table, checked
    against the rig file's ranges.

    Raises:
        ConfigError: malformed, or a value out of range.
    """
    from hil.rig.validate import check_pulse

    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (3, 4):
        raise ConfigError(f"--pulse expects T,WIDTH,FORCE[,cart|pole], got {text!r}")
    try:
        t_start, width, force = (float(v) for v in parts[:3])
    except ValueError as err:
        raise ConfigError(f"--pulse {text!r}: {err}") from err
    target = parts[3] if len(parts) == 4 else "cart"
    pulse = {"t_start_s": t_start, "width_s": width, "force_N": force, "target": target}
    check_pulse(pulse, f"--pulse {text!r}")
    return pulse


@cli.command()
@rig_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def design(rig_name: str, as_json: bool) -> None:
    """Print the LQR gain K and the matching PIDNNC initial weights (and the
    controllers installed by name)."""
    from hil.control.design import design_report
    from hil.rig.config import load_rig

    with errors_to_exit():
        rig = load_rig(rig_name)
        report = design_report(rig)
        from hil.cli.controller import installed_names

        report["controllers"] = installed_names()
        if as_json:
            click.echo(json.dumps(report, indent=2))
            return
        from rich.console import Console

        from hil.cli.ui import print_design

        print_design(Console(), report)
        click.echo(f"controllers installed: {', '.join(report['controllers'])}")


if __name__ == "__main__":
    main()

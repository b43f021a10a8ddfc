"""``hil sim``: run the simulated rig and card as a process of its own.

A click command that :func:`register` adds to the ``hil`` group
(:mod:`hil.cli.app`). The first line on stdout names
the port and the ``hil run --backend`` URI that drives it, flushed at once so that a
script can read it::

    hil sim: serial card on /dev/pts/7 (use: hil run --backend serial:/dev/pts/7)

Exit codes (:class:`hil.errors.ExitCode`): 0 after ``--duration``; 2 a bad rig file,
override or option; 3 the transport is unavailable (no pty, no ``vcan0``) or
``--firmware c`` cannot be built (no C compiler), or ``--firmware qemu`` has no QEMU or
cross compiler; 1 the card
or its log failed while running; 130 stopped by SIGINT (Ctrl-C) or SIGTERM. Errors are
one line on stderr, ``hil: error: ...``.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from hil.cli.common import (
    check_options,
    duration_option,
    errors_to_exit,
    fail,
    foxglove_option,
    initial_angle_option,
    live_view,
    rig_option,
    seed_option,
    set_option,
)
from hil.errors import ExitCode

__all__ = ["fault_option", "firmware_option", "register", "sim", "sim_option"]

log = logging.getLogger(__name__)


def _default_log_path(rig: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-sim-{rig}.mcap"


def fault_option(command: Callable[..., Any]) -> Callable[..., Any]:
    """The ``--fault`` option (repeatable; parameter ``faults: tuple[str, ...]``) of ``hil
    sim`` and ``hil run``: lab faults injected into the simulated card
    (:mod:`sim_backend.faults`, docs/fault-policy.md). Parsed where the card is built, so a
    bad one is a ConfigError there (exit 2)."""
    return click.option(
        "--fault",
        "faults",
        multiple=True,
        metavar="KIND[:KEY=VALUE,...]",
        help="Simulated card: inject a lab fault (repeatable; times in s of simulation "
        "time): drop:p=P, burst:t=T,n=N, latency:ms=MS[,jitter_ms=J], corrupt:p=P (serial), "
        "mute:t=T, reboot:t=T, glitch:t=T[,axis=A,counts=C], limit:t=T[,side=min|max], "
        "busoff:t=T (CAN); drop/latency/corrupt/mute also take t= and until=. "
        "See docs/fault-policy.md.",
    )(command)


def firmware_option(command: Callable[..., Any]) -> Callable[..., Any]:
    """The ``--firmware python|c`` option (parameter ``firmware: str``) of ``hil sim`` and
    ``hil run``: the simulated card's firmware (:data:`hil.rig.backends.FIRMWARES`)."""
    return click.option(
        "--firmware",
        type=click.Choice(["python", "c"]),
        default="python",
        show_default=True,
        help="Simulated card: its firmware, the Python model or the portable C one "
        "(firmware_protocol/c; built on first use, needs a C compiler).",
    )(command)


def sim_option(command: Callable[..., Any]) -> Callable[..., Any]:
    """The ``--sim auto|python|c`` option (parameter ``sim_impl: str``) of ``hil run``: the
    simulated rig's implementation (:data:`hil.rig.backends.SIMS`)."""
    return click.option(
        "--sim",
        "sim_impl",
        type=click.Choice(["auto", "python", "c"]),
        default="auto",
        show_default=True,
        help="Simulated rig: c = compiled (the C card and the physics in C, bit for bit the "
        "Python sim, built on first use with the C compiler); python = the reference in "
        "Python (its card per --firmware); auto = c for a lockstep run where a C compiler "
        "exists, else python.",
    )(command)


@click.command()
@rig_option
@click.option(
    "--transport",
    type=click.Choice(["pty", "slcan-pty", "vcan0"]),
    default="pty",
    show_default=True,
    help="pty: the card's serial framing (hil run --backend serial:PATH); slcan-pty: an "
    "emulated slcan USB-CAN adapter (--backend slcan:PATH); vcan0: SocketCAN vcan0.",
)
@click.option(
    "--lockstep",
    is_flag=True,
    help="Advance one period per SYNC instead of following the wall clock.",
)
@click.option(
    "--log",
    "log_path",
    type=click.Path(dir_okay=False, path_type=Path),
    help="MCAP log of the sim [default: runs/<timestamp>-sim-<rig>.mcap].",
)
@initial_angle_option
@seed_option
@set_option
@duration_option(
    None, "Stop after this many seconds, up to a day [default: run until SIGTERM or Ctrl-C]."
)
@click.option(
    "--hold/--no-hold",
    default=True,
    show_default=True,
    help="Real time: hold the pendulum at its initial angle until the host enables the drive.",
)
@click.option(
    "--operator",
    "operator",
    multiple=True,
    metavar="ACTION[=VALUE]",
    help="A scripted person at the simulated rig (repeatable): raise-at=T takes the hanging "
    "pole at T s of simulation time and raises it into the capture window in 3 s (hil run "
    "--start catch; the pendulum then starts hanging unless --initial-angle is given); "
    "push-off[=DELAY] pushes the cart off a limit switch the card stopped it on, after "
    "DELAY s (default 1) at rest there (a --protocol 1.0 card: hil home); "
    "swing=T[:AMP[:UPPER]] gives the hanging pendulum a swing by hand at T s, AMP rad "
    "(default 0.1; UPPER: the upper link's, double rig), for hil identify.",
)
@click.option(
    "--protocol",
    "protocol",
    type=click.Choice(["1.0", "1.1"]),
    default="1.1",
    show_default=True,
    help="The protocol version the card announces: 1.0 has no homing mode "
    "(PROTOCOL.md §6.9), so hil home needs a person (--operator push-off).",
)
@fault_option
@click.option(
    "--firmware",
    type=click.Choice(["python", "c", "qemu"]),
    default="python",
    show_default=True,
    help="The card's firmware: the Python model, the portable C one (firmware_protocol/c; "
    "built on first use, needs a C compiler), or qemu: its STM32F4 image on an emulated "
    "STM32F405 (QEMU netduinoplus2; needs qemu-system-arm and arm-none-eabi-gcc; pty only, "
    "real time). See docs/porting.md.",
)
@foxglove_option
def sim(
    rig_name: str,
    transport: str,
    lockstep: bool,
    log_path: Path | None,
    initial_angle_rad: float,
    seed: int,
    assignments: tuple[str, ...],
    duration_s: float | None,
    hold: bool,
    operator: tuple[str, ...],
    protocol: str,
    faults: tuple[str, ...],
    firmware: str,
    foxglove: str | None,
    foxglove_clients: int,
) -> None:
    """Run the simulated rig and card on a pty or vcan0 for a separate `hil run`."""
    import math

    ctx = click.get_current_context()
    if any(a.startswith("raise-at") for a in operator) and (
        ctx.get_parameter_source("initial_angle_rad") is click.core.ParameterSource.DEFAULT
    ):
        initial_angle_rad = math.pi  # a lab pendulum hangs until the operator raises it
    from hil.rig.config import parse_assignment
    from hil.sim.sim_process import SimOptions, run_sim

    with errors_to_exit():
        check_options(
            {"--duration": duration_s, "--initial-angle": initial_angle_rad, "--seed": seed}
        )
        opts = SimOptions(
            rig=rig_name,
            transport=transport,
            lockstep=lockstep,
            log_path=log_path or _default_log_path(Path(rig_name).stem),
            initial_angle_rad=initial_angle_rad,
            seed=seed,
            assignments=tuple(parse_assignment(a) for a in assignments),
            duration_s=duration_s,
            hold=hold,
            faults=faults,
            firmware=firmware,
            operator=operator,
            protocol_version=(1, int(protocol.split(".")[1])),
        )
        from hil.runlog.topics import SIM_TOPICS

        with live_view(foxglove, SIM_TOPICS, foxglove_clients) as sinks:
            # click.echo flushes: a script waiting for the first line gets it at once
            result = run_sim(opts, announce=click.echo, handle_signals=True, sinks=sinks)
        stats = result.stats
        last = f"; last card event: {result.events[-1].kind}" if result.events else ""
        click.echo(
            f"hil sim: stopped ({result.stop_reason}) after {result.wall_time_s:.1f} s, "
            f"sim time {result.sim_time_s:.3f} s: {stats.syncs} Syncs, "
            f"{stats.commands} Commands, {len(result.events)} card events{last}; "
            f"log {result.log_path}"
        )
        if result.error is not None:
            fail(result.error)
        if result.stop_reason in ("SIGINT", "SIGTERM"):
            click.echo(f"hil: interrupted ({result.stop_reason})", err=True)
            sys.exit(int(ExitCode.INTERRUPTED))


def register(group: click.Group) -> None:
    """Add ``sim`` to a click group (the ``hil`` CLI). Idempotent."""
    if "sim" not in group.commands:
        group.add_command(sim)

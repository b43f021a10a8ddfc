"""What every ``hil`` command shares: one-line errors and their exit codes."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any, NoReturn, TypeVar

import click

from hil.errors import ExitCode, HilError, exit_code_for


def fail(err: BaseException, code: int | None = None) -> NoReturn:
    """Print ``hil: error: <first line>`` on stderr and exit with ``code``
    (default: :func:`hil.errors.exit_code_for`)."""
    msg = str(err).splitlines()[0] if str(err) else type(err).__name__
    click.echo(f"hil: error: {msg}", err=True)
    sys.exit(int(exit_code_for(err) if code is None else code))


@contextmanager
def errors_to_exit(codes: Mapping[type[BaseException], ExitCode] | None = None) -> Iterator[None]:
    """Turn the project's errors (and OS errors) into one line and an exit code.

    Args:
        codes: exit codes that override :func:`hil.errors.exit_code_for` for some
            error types (checked in order).
    """
    try:
        yield
    except HilError as err:
        for kind, code in (codes or {}).items():
            if isinstance(err, kind):
                fail(err, code)
        fail(err)
    except OSError as err:
        where = f"{err.filename}: " if err.filename else ""
        fail(HilError(f"{where}{err.strerror or err}"), ExitCode.FAILURE)
    except KeyboardInterrupt:
        click.echo("hil: interrupted", err=True)
        sys.exit(int(ExitCode.INTERRUPTED))


F = TypeVar("F", bound=Callable[..., Any])

#: ``--rig``: a preset name or a rig TOML file (parameter ``rig_name``).
rig_option: Callable[[F], F] = click.option(
    "--rig",
    "rig_name",
    default="single",
    show_default=True,
    help="Preset (single, double) or a rig TOML file.",
)

#: ``--set TABLE.KEY=VALUE`` (repeatable; parameter ``assignments``).
set_option: Callable[[F], F] = click.option(
    "--set",
    "assignments",
    multiple=True,
    metavar="TABLE.KEY=VALUE",
    help="Override a rig-file value, e.g. plant.cart_mass_kg=1.2 (repeatable).",
)

#: ``--initial-angle`` of the simulated pendulum, rad from upright.
initial_angle_option: Callable[[F], F] = click.option(
    "--initial-angle",
    "initial_angle_rad",
    default=0.05,
    show_default=True,
    type=float,
    help="Simulated rig: initial angle of the pendulum (rad from upright).",
)

#: ``--seed`` of the simulated rig's encoder noise.
seed_option: Callable[[F], F] = click.option(
    "--seed", default=0, show_default=True, type=int, help="Simulated rig: encoder-noise seed."
)

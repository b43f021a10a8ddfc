"""What every ``hil`` command shares: one-line errors and their exit codes."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any, NoReturn, TypeVar

import click

from hil.cli.params import INITIAL_ANGLE, SEED, Number, number
from hil.errors import ExitCode, HilError, exit_code_for


def printable(text: str) -> str:
    """``text`` with every control or format character (a NUL, an escape sequence, a
    line break of its own, a bidi override) written as its ``\\x..``/``\\u....``
    escape: what a log or a file holds is never sent raw to the terminal."""
    if text.isprintable():
        return text
    return "".join(
        ch if ch.isprintable() or ch == " " else ch.encode("unicode_escape").decode("ascii")
        for ch in text
    )


def fail(err: BaseException, code: int | None = None) -> NoReturn:
    """Print ``hil: error: <first line>`` on stderr (control characters escaped) and exit
    with ``code`` (default: :func:`hil.errors.exit_code_for`)."""
    msg = printable(str(err).splitlines()[0]) if str(err).strip() else type(err).__name__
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


def check_options(values: Mapping[str, Any]) -> None:
    """Check the options ``hil run`` and ``hil sim`` share (``{"--duration": 10.0, ...}``;
    None: not given) against their ranges in :data:`hil.rig.schema.OPTION_SPECS`.

    Raises:
        ConfigError: a value out of range, not finite (one line naming the option).
    """
    from hil.rig.schema import check_option

    for name, value in values.items():
        if value is not None:
            check_option(name, value)


class HilGroup(click.Group):
    """The ``hil`` group: click's usage errors as one line (``hil: error: ...``, exit 2)
    instead of click's three, Ctrl-C as exit 130, the project's errors as their exit
    code; the same under the console script and under ``click.testing.CliRunner``.

    ``lazy_subcommands`` (``{name: "module:attribute"}``) are commands whose module is
    imported only when the command is asked for: ``hil run`` does not import the modules
    of ``hil sweep`` or ``hil replay`` (click's documented lazy loading, "Complex
    Applications"); ``hil --help`` lists them with the others (it imports them all).
    """

    def __init__(
        self, *args: Any, lazy_subcommands: Mapping[str, str] | None = None, **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        self.lazy_subcommands = dict(lazy_subcommands or {})

    def list_commands(self, ctx: click.Context) -> list[str]:
        """Every command's name, the lazy ones too, sorted (as click lists its own)."""
        return sorted({*super().list_commands(ctx), *self.lazy_subcommands})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        """The command ``cmd_name``, its module imported first if it is a lazy one."""
        if cmd_name in self.commands or cmd_name not in self.lazy_subcommands:
            return super().get_command(ctx, cmd_name)
        module_name, _, attribute = self.lazy_subcommands[cmd_name].partition(":")
        command = getattr(importlib.import_module(module_name), attribute)
        if not isinstance(command, click.Command):
            raise TypeError(f"{self.lazy_subcommands[cmd_name]} is not a click command")
        return command

    def main(
        self,
        args: Any = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        **extra: Any,
    ) -> Any:
        """Run the command line; with ``standalone_mode`` exit with its code."""
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, False, **extra)
        except click.exceptions.Abort:
            click.echo("hil: interrupted", err=True)
            sys.exit(int(ExitCode.INTERRUPTED))
        except click.exceptions.NoArgsIsHelpError as err:
            err.show()  # `hil` alone: the help text, as click prints it
            sys.exit(int(ExitCode.USAGE))
        except click.ClickException as err:
            click.echo(usage_error_line(err), err=True)
            sys.exit(int(ExitCode.USAGE))
        except HilError as err:
            fail(err)
        sys.exit(rv if isinstance(rv, int) else int(ExitCode.OK))


def usage_error_line(err: click.ClickException) -> str:
    """A click usage error as one line, ``hil: error: ...`` (click's own is three), its
    "did you mean" hint kept and the command's ``--help`` named."""
    msg = printable(" ".join(err.format_message().split()))
    ctx = getattr(err, "ctx", None)
    hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
    return f"hil: error: {msg}{hint}"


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
    type=Number(INITIAL_ANGLE),
    help="Simulated rig: initial angle of the pendulum (rad from upright, -pi..pi).",
)

#: ``--seed`` of the simulated rig's encoder noise.
seed_option: Callable[[F], F] = click.option(
    "--seed",
    default=0,
    show_default=True,
    type=Number(SEED),
    help="Simulated rig: encoder-noise seed (0..2**32-1).",
)


def duration_option(default: float | None, help_text: str) -> Callable[[F], F]:
    """``--duration`` in seconds (parameter ``duration_s``), (0, 1 day]."""
    return click.option(
        "--duration",
        "duration_s",
        default=default,
        show_default=default is not None,
        type=number("run --duration"),
        help=help_text,
    )


_foxglove_address: Callable[[F], F] = click.option(
    "--foxglove",
    "foxglove",
    default=None,
    metavar="[HOST:]PORT",
    help="Serve the log's topics live over the Foxglove WebSocket protocol on HOST:PORT "
    "(HOST 127.0.0.1 unless given; 0.0.0.0 opens it to the network). In Foxglove: Open "
    "connection, Foxglove WebSocket, ws://HOST:PORT.",
)
_foxglove_clients: Callable[[F], F] = click.option(
    "--foxglove-clients",
    "foxglove_clients",
    default=4,
    show_default=True,
    type=number("run --foxglove-clients"),
    help="--foxglove: clients served at once; more are refused (HTTP 503), so that "
    "serving them never takes the loop's CPU.",
)


def foxglove_option(f: F) -> F:
    """``--foxglove [HOST:]PORT`` and ``--foxglove-clients N`` of ``hil run`` and ``hil
    sim``: the live view (:mod:`hil.runlog.live`; parameters ``foxglove: str | None`` and
    ``foxglove_clients: int``)."""
    return _foxglove_address(_foxglove_clients(f))


@contextmanager
def live_view(
    address: str | None, topics: tuple[str, ...], max_clients: int = 4, parameters: bool = False
) -> Iterator[list[Any]]:
    """The sinks of a run's recorder: a started :class:`hil.runlog.live.LiveView` for
    ``--foxglove ADDRESS`` (its URL on stderr), none without; stopped on leaving.
    ``parameters``: it serves the run's live tuning (``hil run``).

    Raises:
        ConfigError: ``ADDRESS`` is not ``[HOST:]PORT``.
        BackendUnavailable: foxglove-sdk is missing, or the port cannot be listened on.
    """
    if address is None:
        yield []
        return
    from hil.runlog.live import LiveView, parse_address

    host, port = parse_address(address)
    with LiveView(
        host, port, topics=topics, max_clients=max_clients, parameters=parameters
    ) as view:
        click.echo(
            f"hil: live view on {view.url} (Foxglove: Open connection, Foxglove WebSocket)",
            err=True,
        )
        yield [view]

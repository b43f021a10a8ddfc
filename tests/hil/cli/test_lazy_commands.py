"""The ``hil`` group loads the other modules' commands when asked for (issue #24): its
help and its commands are those the modules register, module by module."""

from __future__ import annotations

import click
from click.testing import CliRunner

from hil.cli import controller, identify, lab, logs, sim, sweep
from hil.cli.app import LAZY_SUBCOMMANDS, cli


def _eager_group() -> click.Group:
    """``hil`` as it was built before: every module's ``register`` called at import."""
    group = click.Group("hil")
    for command in cli.commands.values():
        group.add_command(command)
    for module in (controller, identify, lab, logs, sim, sweep):
        module.register(group)
    return group


def _commands_section(group: click.Group) -> str:
    """The ``Commands:`` part of ``hil --help`` (click's own listing)."""
    res = CliRunner().invoke(group, ["--help"])
    assert res.exit_code == 0, res.output
    return res.output[res.output.index("Commands:") :]


def test_every_module_command_is_named_and_loads_as_itself() -> None:
    eager = _eager_group()
    ctx = click.Context(cli)
    assert cli.list_commands(ctx) == sorted(eager.commands)
    for name in cli.list_commands(ctx):
        assert cli.get_command(ctx, name) is eager.commands[name], name
    assert not set(LAZY_SUBCOMMANDS) & set(cli.commands)  # one way in for each


def test_hil_help_lists_every_command_with_its_short_help() -> None:
    listed = _commands_section(cli)
    eager = _eager_group()
    assert listed == _commands_section(eager)
    assert listed.count("\n") == len(eager.commands) + 1  # "Commands:", one line each
    assert "\n  replay      Replay the run log RUN" in listed


def test_a_lazy_command_runs_and_an_unknown_one_is_one_line() -> None:
    res = CliRunner().invoke(cli, ["controller", "list"])
    assert res.exit_code == 0, res.output
    assert "pidnnc" in res.output
    bad = CliRunner().invoke(cli, ["replya", "x.mcap"])
    assert bad.exit_code == 2
    assert bad.output.startswith("hil: error: No such command 'replya'.")

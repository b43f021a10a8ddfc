"""Controllers on the command line: ``--controller`` (with the installed names in its
help), ``hil controller list`` and ``hil controller new NAME`` (docs/controllers.md)."""

from __future__ import annotations

import keyword
import re
from pathlib import Path
from typing import Any

import click

from hil.cli.common import errors_to_exit
from hil.errors import ConfigError

__all__ = ["ControllerOption", "installed_names", "register", "template"]


def installed_names() -> list[str]:
    """The controllers installed by name (entry points of ``hil.controllers``)."""
    from hil.control.controllers.registry import installed

    return list(installed())


class ControllerOption(click.Option):
    """``--controller``: its help lists the installed names, read when help is shown
    (reading the entry points at every start of ``hil`` would cost each command)."""

    def get_help_record(self, ctx: click.Context) -> tuple[str, str] | None:
        record = super().get_help_record(ctx)
        if record is None:
            return None
        names = ", ".join(installed_names())
        return record[0], f"{record[1]} Installed: {names}."


def controller_option(default_text: str, help_text: str) -> Any:
    """The ``--controller`` option of ``hil run`` and ``hil replay``."""
    return click.option(
        "--controller",
        cls=ControllerOption,
        default=None,
        metavar="NAME|FILE.py:CLASS|MODULE:CLASS",
        help=f"{help_text} [default: {default_text}]",
    )


_TEMPLATE = '''"""{title}: a controller for hil (docs/controllers.md).

Run it on the simulated rig, check the replay, then sweep a setting:

    hil run --backend vcan --lockstep --duration 5 --controller {file}:{cls} --log run.mcap
    hil replay run.mcap --verify

As written it is full-state feedback ``u = -gain_scale * K x_hat`` with K from the rig's
LQR design: it balances the preset rigs. Change ``step`` (and ``__init__``) to your law.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from hil.control.controllers import ControlOutput, DesignModel, Measurement, Num


class {cls}:
    """State feedback; ``u`` is the cart acceleration in m/s^2."""

    #: the settings table [controller.{name}] of the rig file
    name = "{name}"
    #: its keys, each with its type, range and default (checked when the rig is read)
    settings: ClassVar = {{
        "gain_scale": Num(0.0, 10.0, default=1.0, doc="multiplies the LQR gain"),
    }}
    #: the fields of its internals on /controller (Foxglove plots them)
    internals_schema: ClassVar = {{
        "x_hat": {{"type": "array", "items": {{"type": "number"}}, "description": "state, SI"}},
        "u_raw": {{"type": "number", "description": "-K x_hat, m/s^2"}},
    }}
    #: a step longer than this is counted as an overrun, s
    step_budget_s = 0.0005

    def __init__(self, model: DesignModel, settings: Mapping[str, Any]) -> None:
        self.settings = dict(settings)
        # Design once, here: K of the rig's LQR (model.A, model.B, model.period_s are
        # there for a design of your own).
        self.K = np.asarray(model.lqr().K, dtype=np.float64).ravel() * settings["gain_scale"]

    def reset(self) -> None:
        """Forget everything: a run (and its replay) starts here."""

    def step(self, meas: Measurement) -> ControlOutput:
        """One period: no I/O, no clocks, no randomness (replay runs it again)."""
        u = -float(self.K @ meas.x_hat)
        return ControlOutput(u, {{"x_hat": meas.x_hat.tolist(), "u_raw": u}})

    def describe(self) -> dict[str, Any]:
        """Logged with the run: what it is."""
        return {{"type": self.name, "K": self.K.tolist(), **self.settings}}
'''


def template(name: str, file_name: str) -> tuple[str, str]:
    """The starting file of controller ``name``: ``(class name, source)``.

    Raises:
        ConfigError: ``name`` is not letters, digits, ``-`` and ``_`` starting with a
            letter.
    """
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_-]{0,63}", name):
        raise ConfigError(
            f"controller name {name!r}: letters, digits, '-' and '_', starting with a letter"
        )
    cls = "".join(p[:1].upper() + p[1:] for p in re.split(r"[-_]", name) if p)
    if keyword.iskeyword(cls):
        cls += "Controller"
    title = name.replace("-", " ").replace("_", " ")
    return cls, _TEMPLATE.format(
        title=title, file=file_name, cls=cls, name=name.lower().replace("-", "_")
    )


@click.group("controller")
def controller_group() -> None:
    """Controllers of one's own (docs/controllers.md)."""


@controller_group.command("new")
@click.argument("name")
@click.option(
    "-o",
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="File to write [default: NAME.py, with '-' as '_'].",
)
@click.option("--force", is_flag=True, help="Replace an existing file.")
def controller_new(name: str, out_path: Path | None, force: bool) -> None:
    """Write a starting controller NAME: the protocol filled in, balancing as written."""
    with errors_to_exit():
        path = out_path or Path(f"{name.replace('-', '_')}.py")
        cls, text = template(name, path.name)
        if path.exists() and not force:
            raise ConfigError(f"{path} exists (--force replaces it)")
        path.write_text(text, encoding="utf-8")
        click.echo(f"wrote {path}: class {cls}")
        click.echo(f"  hil run --backend vcan --lockstep --controller {path}:{cls}")


@controller_group.command("list")
def controller_list() -> None:
    """The controllers installed by name, and where each comes from."""
    from hil.control.controllers.registry import installed

    with errors_to_exit():
        for entry in installed().values():
            click.echo(f"{entry.name:<16} {entry.ref}  ({entry.origin})")


def register(group: click.Group) -> None:
    """Add ``controller`` to ``group`` (the ``hil`` CLI)."""
    group.add_command(controller_group)

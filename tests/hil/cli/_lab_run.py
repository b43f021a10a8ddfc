"""``hil`` with ``hil run --start/--yes`` and the lab commands wired in, as hil/cli/app.py
will have them once the config branch (which owns app.py) has landed: the tests of the
confirmation prompt and the stop key run this through a pseudo-terminal."""

from __future__ import annotations

import dataclasses
from typing import Any

import click

import hil.cli.app as app
from hil.cli import lab, operator
from hil.control.start import START_MODES

_state: dict[str, Any] = {}


def _run_with_display(opts: Any, live: bool | None) -> None:
    opts = dataclasses.replace(opts, start=operator.resolve_start(opts.backend, _state["start"]))
    operator.run_with_display(opts, live, yes=_state["yes"])


def _wire() -> None:
    app._run_with_display = _run_with_display  # type: ignore[assignment]
    run = app.run
    run.params.append(click.Option(["--start"], type=click.Choice(START_MODES), default=None))
    run.params.append(click.Option(["--yes"], is_flag=True))
    callback = run.callback
    assert callback is not None

    def wired(**kw: Any) -> Any:
        _state["start"] = kw.pop("start")
        _state["yes"] = kw.pop("yes")
        return callback(**kw)

    run.callback = wired
    lab.register(app.cli)


if __name__ == "__main__":
    _wire()
    app.main()

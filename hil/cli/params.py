"""Every numeric option of the ``hil`` CLI, checked in one place: finite and in range.

:class:`Number` is a click parameter type built on the rig file's own value
specification (:class:`hil.rig.specs.Num`): a value that does not parse, is not finite
(``nan``, ``inf``), or is outside its documented range is a click usage error, which
:class:`hil.cli.common.HilGroup` prints as one line (``hil: error: ...``) with exit code 2,
before anything is opened or enabled. :data:`CLI_NUMBERS` holds the range of every
numeric option of every command in :mod:`hil.cli` (docs/cli.md carries its table,
:func:`ranges_markdown`; tests keep the two equal and every numeric option on this type).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

import click

from hil.rig.schema import OPTION_SPECS
from hil.rig.specs import DAY_S, Num

__all__ = ["CLI_NUMBERS", "BadNumber", "Number", "number", "ranges_markdown"]


class BadNumber(click.BadParameter):
    """A numeric option out of range: ``--duration must be a finite number, got nan``
    (the option first, as the rig file's errors name their key)."""

    def format_message(self) -> str:
        """The option and what is wrong with its value."""
        param = self.param
        if isinstance(param, click.Option):
            name = param.opts[0]
        elif param is not None:
            name = param.human_readable_name
        else:
            name = "value"
        return f"{name} {self.message}"


class Number(click.ParamType):
    """A finite number (or integer) in the range of ``spec``; ``also``: values accepted
    outside it (``replay --speed 0``: no waiting).

    Raises (at parse time):
        BadNumber: (a click.BadParameter) not a number, not finite, or out of range (exit code 2).
    """

    def __init__(self, spec: Num, also: tuple[float, ...] = ()) -> None:
        self.spec = spec
        self.also = also
        self.name = spec.kind()

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        """``value`` (a string from the command line, or a default) as int/float."""
        number: Any = value
        if isinstance(value, str):
            text = value.strip()
            try:
                number = int(text, 10) if self.spec.integer else float(text)
            except ValueError:
                kind = "an integer" if self.spec.integer else "a number"
                raise BadNumber(f"must be {kind}, got {_shown(value)}", ctx, param) from None
        elif isinstance(value, int) and not isinstance(value, bool) and not self.spec.integer:
            number = float(value)
        if self.also and isinstance(number, int | float) and number in self.also:
            return number
        problem = self.spec.problem(number)
        if problem is not None:
            bounds = self.spec.bounds()
            extra = "".join(f" or {v:g}" for v in self.also)
            raise BadNumber(problem.replace(bounds, f"{bounds}{extra}", 1), ctx, param)
        return number

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        """``FLOAT`` or ``INTEGER`` in the usage line."""
        return "INTEGER" if self.spec.integer else "FLOAT"

    def __repr__(self) -> str:
        return f"Number({self.spec.bounds()})"


def _shown(value: str) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


_SPEED_MAX_MPS: Final = 0.2  # hil.run.homing.SPEED_MAX_MPS (the rig is approached slowly)

#: Every numeric option of the CLI: ``"command --option"`` -> its range.
CLI_NUMBERS: Final[Mapping[str, Num]] = {
    "run --duration": OPTION_SPECS["--duration"],
    "run --initial-angle": OPTION_SPECS["--initial-angle"],
    "run --seed": OPTION_SPECS["--seed"],
    "run --eta": OPTION_SPECS["--eta"],
    "run --rt-cpu": Num(0, 4095, integer=True, doc="the CPU the loop is pinned to"),
    "run --foxglove-clients": Num(
        1, 64, integer=True, doc="live view: clients served at once (also hil sim)"
    ),
    "sim --duration": OPTION_SPECS["--duration"],
    "doctor --cycles": Num(1, 10_000, integer=True, doc="SYNC cycles of the latency check"),
    "zero --duration": Num(0.1, 60.0, "s", doc="how long the hanging pendulum is read"),
    "home --speed": Num(0.005, _SPEED_MAX_MPS, "m/s", doc="speed towards each switch"),
    "home --tolerance": Num(0.0, 0.1, "m", doc="travel against 2 x limit_switch_m"),
    "jog DISTANCE_M": Num(-100.0, 100.0, "m", doc="how far (inside the soft limit)"),
    "jog --speed": Num(0.005, _SPEED_MAX_MPS, "m/s", doc="speed at most"),
    "identify --swing-duration": Num(2.0, 120.0, "s", doc="how long the free swing is recorded"),
    "identify --wait": Num(1.0, 600.0, "s", doc="how long to wait for the swing"),
    "identify --excitation-duration": Num(4.0, 120.0, "s", doc="how long the chirp lasts"),
    "identify --travel": Num(0.005, 0.2, "m", doc="the excitation's travel about the rest, ±"),
    "identify --accel": Num(0.1, 50.0, "m/s^2", doc="the excitation's acceleration"),
    "info --max-events": Num(0, 1_000_000, integer=True, doc="events listed"),
    "replay --eta": OPTION_SPECS["--eta"],
    "replay --speed": Num(0.001, 1000.0, doc="time scale of the frames (or 0: no waiting)"),
    "plot --from": Num(0.0, DAY_S, "s", doc="start of the window"),
    "plot --to": Num(0.0, DAY_S, "s", lo_open=True, doc="end of the window"),
    "sweep --workers": Num(1, 1024, integer=True, doc="local worker processes"),
    "sweep --batch-size": Num(1, 1_000_000, integer=True, doc="runs per task"),
    "sweep --bins": Num(1, 100, integer=True, doc="bins of continuous parameters"),
}
"""The ranges: wide enough for any use, narrow enough that nothing downstream overflows
(``replay --speed 5e-324`` once made a frame's wait overflow)."""

#: ``--seed`` of every command (the simulated rig's numpy seed).
SEED: Final = OPTION_SPECS["--seed"]
#: ``--initial-angle`` of every command.
INITIAL_ANGLE: Final = OPTION_SPECS["--initial-angle"]


def number(key: str, also: tuple[float, ...] = ()) -> Number:
    """The parameter type of ``key`` in :data:`CLI_NUMBERS` (``"home --speed"``).

    Raises:
        KeyError: no such option.
    """
    return Number(CLI_NUMBERS[key], also)


def ranges_markdown() -> str:
    """The table of :data:`CLI_NUMBERS` (docs/cli.md carries it; a test keeps it)."""
    rows = ["| option | type | range | meaning |", "|---|---|---|---|"]
    for key, spec in CLI_NUMBERS.items():
        rows.append(f"| `hil {key}` | {spec.kind()} | {spec.bounds()} | {spec.doc} |")
    rows.append(f"| `--seed` (every command) | integer | {SEED.bounds()} | {SEED.doc} |")
    rows.append(
        f"| `--initial-angle` (every command) | number | {INITIAL_ANGLE.bounds()} | "
        f"{INITIAL_ANGLE.doc} |"
    )
    return "\n".join(rows) + "\n"

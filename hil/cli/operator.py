"""The person at the rig and ``hil run``: the confirmation before a real drive is enabled,
the stop key, and the run with its live display.

* :func:`confirm_enable`: on a hardware backend, ``hil run`` shows the rig, backend,
  controller, start, limits and watchdog and asks before the first enable. ``--yes``
  skips the question (scripts); without ``--yes`` a stdin that is not a terminal is
  refused with one line (exit 2). Answering no ends with exit 1, nothing enabled.
* :class:`StopKeys`: while a run shows its live display on a terminal, space or ``q``
  asks the loop to stop at once (``ControlLoop.request_stop(..., operator=True)``): the
  drive is disabled, the run ends cleanly with an ``operator_stop`` event, exit 0.
* :func:`run_with_display`: ``hil run``'s body: the two above, the live display
  (:class:`hil.cli.ui.LiveStatus`), the stop signals (Ctrl-C, SIGTERM, SIGHUP, SIGQUIT,
  Ctrl-Z: :mod:`hil.cli.stop_signals`), the summary and the exit code.

A stop signal, Ctrl-C or the end of input while a question waits for its answer ends the
command at once, nothing enabled (:class:`QuestionInterrupted`, exit 130).
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import threading
from collections.abc import Callable, Sequence
from typing import IO, Any

import click

from hil.cli.common import fail
from hil.cli.stop_signals import StopSignals
from hil.errors import ConfigError, HilError, Interrupted

__all__ = [
    "STOP_KEYS",
    "NotConfirmed",
    "QuestionInterrupted",
    "StopKeys",
    "confirm_enable",
    "confirm_motion",
    "resolve_start",
    "run_with_display",
]


class NotConfirmed(HilError):
    """The person at the rig answered no: nothing was enabled (exit code 1)."""


class QuestionInterrupted(Interrupted):
    """Ctrl-C, a stop signal or the end of input came while a question waited for its
    answer: nothing was enabled (exit code 130)."""


#: How often a question wakes up while it waits for its answer, s.
_ASK_POLL_S = 0.1


def _ask(question: str, stream: IO[str]) -> bool:
    """Ask ``question [y/N]`` on the terminal ``stream`` (y/yes, n/no, empty: no).

    The wait polls the terminal every :data:`_ASK_POLL_S` instead of blocking in
    ``input()``: a signal the kernel hands to another thread of the process would not wake
    a blocked read, and its handler (:class:`hil.cli.stop_signals.StopSignals`, which
    raises inside a question) would only run after the answer, "y" included.

    Raises:
        QuestionInterrupted: Ctrl-C, a stop signal or end of input at the question.
    """
    fd = stream.fileno()
    while True:
        click.echo(f"{question} [y/N]: ", nl=False)
        line = b""
        try:
            while not line.endswith(b"\n"):
                ready, _, _ = select.select([fd], [], [], _ASK_POLL_S)
                if not ready:
                    continue
                data = os.read(fd, 1024)
                if not data:
                    raise QuestionInterrupted(
                        "end of input at the question: not started, nothing was enabled"
                    )
                line += data
        except KeyboardInterrupt as err:
            why = str(err) or "Ctrl-C"
            raise QuestionInterrupted(
                f"{why} at the question: not started, nothing was enabled"
            ) from None
        answer = line.decode(errors="replace").strip().lower()
        if answer in ("y", "yes"):
            return True
        if answer in ("", "n", "no"):
            return False
        click.echo("Error: invalid input")


#: The keys that stop a run from its live display.
STOP_KEYS = (" ", "q", "Q")


def resolve_start(backend: str, start: str | None) -> str:
    """``--start``'s default: ``catch`` on a real backend (the pendulum hangs when the
    drive is off), ``now`` on the simulated rig (it starts near upright)."""
    from hil.rig.backends import is_simulated

    if start is not None:
        return start
    return "now" if is_simulated(backend) else "catch"


def enable_summary(opts: Any, rig: Any) -> list[tuple[str, str]]:
    """What the person confirms: ``(what, value)`` rows, with units."""
    s = rig.safety
    return [
        ("rig", f"{rig.name} ({rig.kind}, {rig.source})"),
        ("backend", opts.backend),
        (
            "controller",
            f"{opts.controller or rig.table('controller').get('name') or 'pidnnc'} "
            f"(gains {opts.gains})",
        ),
        ("start", opts.start),
        ("duration", f"{opts.duration_s:g} s"),
        ("rail", f"soft limit ±{rig.rail.soft_limit_m} m, switches ±{rig.rail.limit_switch_m} m"),
        (
            "limits",
            f"|θ| < {s.theta_max_rad} rad, |u| ≤ {s.u_max_mps2} m/s² "
            f"(saturated at most {s.saturation_trip_s} s)",
        ),
        (
            "watchdog",
            f"{s.watchdog_ms} ms on the card; "
            f"feedback timeout {s.feedback_timeout_periods} periods",
        ),
        ("stop", "space or q in the live display, Ctrl-C"),
    ]


def confirm_enable(
    opts: Any,
    rig: Any,
    *,
    yes: bool,
    stdin: IO[str] | None = None,
    echo: Callable[[str], None] = click.echo,
) -> None:
    """Ask before a real drive is enabled (module docstring); nothing to ask for ``vcan``.
    ``hil run`` calls it after the handshake (the card is there), before the first enable.

    Raises:
        ConfigError: stdin is not a terminal and ``--yes`` was not given (exit 2).
        NotConfirmed: the person said no (exit 1).
        QuestionInterrupted: Ctrl-C, a stop signal or end of input at the question (130).
    """
    from hil.rig.backends import is_simulated

    if is_simulated(opts.backend):
        return
    from hil.rig.rig_edit import calibration_warnings

    echo(f"hil run is about to enable a real drive on {opts.backend}:")
    for what, value in enable_summary(opts, rig):
        echo(f"  {what:<11} {value}")
    for warning in calibration_warnings(rig):
        echo(f"  WARNING     {warning}")
    if yes:
        echo("  --yes given: enabling without asking")
        return
    stream = stdin if stdin is not None else sys.stdin
    if not stream.isatty():
        raise ConfigError(
            "refusing to enable a real drive without confirmation: stdin is not a terminal "
            "(pass --yes to skip the question)"
        )
    if not _ask("Enable the drive?", stream):
        raise NotConfirmed("not started: the answer was no, nothing was enabled")


class StopKeys:
    """Reads the terminal while a run goes on: space or ``q`` calls ``stop`` with the key.

    The terminal is put in cbreak mode (keys arrive at once, unechoed) and restored at the
    end; a thread polls it every 50 ms. :meth:`pause` hands the terminal back (while a
    question is asked). Not a terminal: does nothing.
    """

    def __init__(self, stop: Callable[[str], None], stream: IO[str] | None = None) -> None:
        self._stop = stop
        self._stream = stream if stream is not None else sys.stdin
        self._thread: threading.Thread | None = None
        self._done = threading.Event()
        self._saved: Any = None
        self.pressed: str | None = None

    def _fd(self) -> int | None:
        try:
            fd = self._stream.fileno()
        except (OSError, ValueError, AttributeError):
            return None
        return fd if os.isatty(fd) else None

    def resume(self) -> None:
        """Start reading the keys (cbreak mode)."""
        fd = self._fd()
        if fd is None or self._thread is not None or self.pressed is not None:
            return
        import termios
        import tty

        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        self._done.clear()
        self._thread = threading.Thread(target=self._read, args=(fd,), daemon=True)
        self._thread.start()

    def pause(self) -> None:
        """Stop reading the keys and give the terminal back as it was."""
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if self._saved is not None:
            import termios

            try:
                termios.tcsetattr(self._stream.fileno(), termios.TCSADRAIN, self._saved)
            except (termios.error, OSError, ValueError):
                pass  # the terminal hung up (SIGHUP): nothing left to restore
            self._saved = None

    def __enter__(self) -> StopKeys:
        self.resume()
        return self

    def _read(self, fd: int) -> None:
        while not self._done.is_set():
            ready, _, _ = select.select([fd], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(fd, 1)
            except OSError:
                return
            if not data:
                return  # end of input: the terminal hung up
            key = data.decode(errors="replace")
            if key in STOP_KEYS:
                self.pressed = "space" if key == " " else "q"
                self._stop(f"key {self.pressed!r} pressed")
                return

    def __exit__(self, *exc: object) -> None:
        self.pause()


def _confirm(
    status: Any, keys: StopKeys | None, opts: Any, rig: Any, yes: bool, signals: StopSignals
) -> None:
    """The question, with the live display and the stop keys out of its way; a stop
    signal while it waits ends it at once."""
    if status is not None:
        status.stop()
    if keys is not None:
        keys.pause()
    try:
        with signals.raising():
            confirm_enable(opts, rig, yes=yes)
    finally:
        if keys is not None:
            keys.resume()
        if status is not None:
            status.start()


def _unconfirmed(err: BaseException | None) -> bool:
    """A run that ended at the question (no summary of zeros for it)."""
    return isinstance(err, NotConfirmed | QuestionInterrupted) or (
        isinstance(err, ConfigError) and "without confirmation" in str(err)
    )


def confirm_motion(
    backend: str, rig: Any, what: str, *, yes: bool, stdin: IO[str] | None = None
) -> None:
    """``hil home`` and ``hil jog`` on a real backend: say what will move and ask, as
    ``hil run`` does (``--yes`` skips; a non-terminal stdin without it is refused).

    Raises:
        ConfigError: stdin is not a terminal and ``--yes`` was not given (exit 2).
        NotConfirmed: the person said no (exit 1).
        QuestionInterrupted: Ctrl-C, a stop signal or end of input at the question (130).
    """
    from hil.rig.backends import is_simulated

    if is_simulated(backend):
        return
    s = rig.safety
    click.echo(f"{what} on {backend} ({rig.name} rig): the drive will be enabled")
    rail = rig.rail
    click.echo(
        f"  rail        soft limit ±{rail.soft_limit_m} m, switches ±{rail.limit_switch_m} m"
    )
    click.echo(f"  watchdog    {s.watchdog_ms} ms on the card")
    click.echo("  stop        Ctrl-C (the drive is disabled)")
    if yes:
        return
    stream = stdin if stdin is not None else sys.stdin
    if not stream.isatty():
        raise ConfigError(
            "refusing to move a real cart without confirmation: stdin is not a terminal "
            "(pass --yes to skip the question)"
        )
    if not _ask("Move the cart?", stream):
        raise NotConfirmed("not started: the answer was no, nothing was enabled")


def _may_be_terminal() -> bool:
    """Whether rich might see a terminal on stdout (a tty, or rich told so by FORCE_TERMINAL
    or TTY_COMPATIBLE); only then is rich imported before the run."""
    return (
        sys.stdout.isatty()
        or "FORCE_TERMINAL" in os.environ
        or "TTY_COMPATIBLE" in os.environ
        or "JUPYTER_COLUMNS" in os.environ
    )


def run_with_display(
    opts: Any,
    live: bool | None,
    *,
    yes: bool = False,
    sinks: Sequence[Any] = (),
    started: Callable[[], None] | None = None,
) -> None:
    """``hil run``: confirm (hardware), run with the live display and the stop keys, print
    the summary, exit with the run's code (an operator stop is a clean end: 0). ``sinks``
    get every message of the log (``--foxglove``'s live view); ``started`` is called when
    the run is set up (:func:`hil.run.runner.run_once`)."""
    from hil.run.runner import run_once

    console: Any = None
    status: Any = None
    # rich (~90 ms of imports) only comes before the run if there is a live display;
    # otherwise it is imported for the summary, after the run.
    if live or (live is None and _may_be_terminal()):
        from hil.cli.ui import LiveStatus, run_console

        console = run_console()
        if live or console.is_terminal:
            status = LiveStatus(console, opts)
    show_live = status is not None
    stopper: list[Callable[..., None]] = []
    signals = StopSignals()

    def register_stop(stop: Callable[..., None]) -> None:
        stopper.append(stop)
        signals.add_stopper(stop)

    def key_stop(reason: str) -> None:
        if stopper:
            stopper[0](reason, operator=True)

    keys = StopKeys(key_stop) if show_live else None
    with signals, keys if keys is not None else contextlib.nullcontext():
        if status is not None:
            status.start()
        try:
            result = run_once(
                opts,
                on_status=status.update if status is not None else None,
                register_stop=register_stop,
                confirm=lambda rig: _confirm(status, keys, opts, rig, yes, signals),
                sinks=sinks,
                started=started,
            )
        finally:
            if status is not None:
                status.stop()
    if not (result.summary.drive_at_end == "not_enabled" and _unconfirmed(result.error)):
        from hil.cli.ui import print_summary, run_console

        print_summary(console if console is not None else run_console(), result)
    if result.error is not None:
        fail(result.error)
